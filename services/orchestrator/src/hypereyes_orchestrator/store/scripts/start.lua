-- KEYS: run. ARGV: worker, ttl, entry. A run still owned by another worker is taken over
-- (its owner stopped renewing it): a strike, until the run next finishes a turn. Its own
-- owner starting it again (it left it when Redis failed) takes nothing over. An entry
-- other than the run's own (queued twice) starts nothing.
-- → {'missing'} | {'done'} | {'stale'} | {'run', attempts, now, request, state,
-- created_ms, cancel, strikes, taken over (1 | 0), started_ms (its first start)}
local status = redis.call('HGET', KEYS[1], 'status')
if not status then return {'missing'} end
if status ~= 'queued' and status ~= 'running' then return {'done'} end
local bound = redis.call('HGET', KEYS[1], 'entry')
if bound and bound ~= ARGV[3] then return {'stale'} end
if not bound then redis.call('HSET', KEYS[1], 'entry', ARGV[3]) end
local owner = redis.call('HGET', KEYS[1], 'owner')
local taken = 0
if status == 'running' and owner and owner ~= ARGV[1] then
  redis.call('HINCRBY', KEYS[1], 'strikes', 1)
  local from = taken_from(KEYS[1])
  table.insert(from, owner)
  redis.call('HSET', KEYS[1], 'taken_from', cjson.encode(from))
  taken = 1
end
redis.call('HSET', KEYS[1], 'owner', ARGV[1], 'status', 'running')
redis.call('HSETNX', KEYS[1], 'started_ms', now)
local attempts = redis.call('HINCRBY', KEYS[1], 'attempts', 1)
redis.call('EXPIRE', KEYS[1], ARGV[2])
local f = redis.call('HMGET', KEYS[1], 'request', 'state', 'created_ms', 'cancel', 'strikes',
                     'started_ms')
return {'run', attempts, now, f[1], f[2] or '', f[3], f[4] or '', f[5] or '0', taken, f[6]}
