-- KEYS: run, events. ARGV: worker, finish_run.lua's, the final state. → {1, now}, or {0}
-- (not ours)
if redis.call('HGET', KEYS[1], 'owner') ~= ARGV[1] then return {0} end
if ARGV[7] ~= '' then redis.call('HSET', KEYS[1], 'state', ARGV[7]) end
finish(2)
return {1, now}
