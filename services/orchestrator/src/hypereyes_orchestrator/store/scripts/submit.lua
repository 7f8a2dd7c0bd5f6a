-- KEYS: run. ARGV: request, ttl. → 'new' | 'enqueue' (it exists, queued, with no entry
-- yet: a submit that failed half-way, tried again) | 'exists'. Its entry is queued after,
-- then bound (BIND): a worker that reads the entry first finds the run.
if redis.call('EXISTS', KEYS[1]) == 1 then
  local f = redis.call('HMGET', KEYS[1], 'status', 'entry')
  if f[1] == 'queued' and not f[2] then return 'enqueue' end
  return 'exists'
end
redis.call('HSET', KEYS[1], 'request', ARGV[1], 'status', 'queued', 'created_ms', now,
           'attempts', 0, 'turns', 0)
redis.call('EXPIRE', KEYS[1], ARGV[2])
return 'new'
