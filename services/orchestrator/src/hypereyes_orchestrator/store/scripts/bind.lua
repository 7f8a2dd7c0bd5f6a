-- KEYS: run. ARGV: entry. A run has one entry for good: the first bound (here, or by the
-- worker that starts it). → 1, or 0 (another is, or the run is gone: this one is extra)
if redis.call('EXISTS', KEYS[1]) == 0 then return 0 end
local bound = redis.call('HGET', KEYS[1], 'entry')
if bound then return bound == ARGV[1] and 1 or 0 end
redis.call('HSET', KEYS[1], 'entry', ARGV[1])
return 1
