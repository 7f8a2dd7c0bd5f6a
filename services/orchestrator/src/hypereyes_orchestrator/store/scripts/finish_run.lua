-- KEYS: run, events. ARGV[a…]: status, result, event data, ttl, events cap. Ends the run;
-- its stream entry is acked after, on the queue's shard (`RunStore.drop`).
local function finish(a)
  redis.call('HSET', KEYS[1], 'status', ARGV[a], 'result', ARGV[a + 1], 'finished_ms', now)
  redis.call('HDEL', KEYS[1], 'owner')
  local event = redis.call('XADD', KEYS[2], 'MAXLEN', '~', ARGV[a + 4], '*',
                          'type', 'run.finished', 'data', ARGV[a + 2])
  redis.call('PUBLISH', KEYS[1] .. LIVE, event .. ' ' .. ARGV[a + 2])
  redis.call('EXPIRE', KEYS[1], ARGV[a + 3])
  redis.call('EXPIRE', KEYS[2], ARGV[a + 3])
end
