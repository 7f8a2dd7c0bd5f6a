-- KEYS: run, events. ARGV: worker, type, data, ttl, cap. An event of the run's owner only,
-- so a worker that lost the run can't interleave its events. → -1 (not ours), its id
if redis.call('HGET', KEYS[1], 'owner') ~= ARGV[1] then return -1 end
local event = redis.call('XADD', KEYS[2], 'MAXLEN', '~', ARGV[5], '*',
                         'type', ARGV[2], 'data', ARGV[3])
redis.call('EXPIRE', KEYS[2], ARGV[4])
redis.call('PUBLISH', KEYS[1] .. LIVE, event .. ' ' .. ARGV[3])
return event
