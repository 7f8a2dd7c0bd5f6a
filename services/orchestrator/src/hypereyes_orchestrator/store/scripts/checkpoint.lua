-- KEYS: run. ARGV: worker, state, turns, ttl. → -1 (not ours), 0, 1 (cancel requested)
if redis.call('HGET', KEYS[1], 'owner') ~= ARGV[1] then return -1 end
redis.call('HSET', KEYS[1], 'state', ARGV[2], 'turns', ARGV[3])
redis.call('HDEL', KEYS[1], 'strikes', 'taken_from')
redis.call('EXPIRE', KEYS[1], ARGV[4])
return redis.call('HEXISTS', KEYS[1], 'cancel')
