-- KEYS: run. ARGV: worker, why. Hands a run back (its entry is then marked idle, so the
-- next reclaim takes it). A worker shutting down gives it up (not an attempt); one whose
-- task for it failed counts a strike against it now (whoever starts it next, this worker
-- too); one cut off from Redis under it did neither: an attempt, no strike. → 1, or 0
-- (not ours)
if redis.call('HGET', KEYS[1], 'owner') ~= ARGV[1] then return 0 end
redis.call('HDEL', KEYS[1], 'owner')
if ARGV[2] == 'failed' then
  redis.call('HINCRBY', KEYS[1], 'strikes', 1)
elseif ARGV[2] == 'shutdown' then
  redis.call('HINCRBY', KEYS[1], 'attempts', -1)
end
return 1
