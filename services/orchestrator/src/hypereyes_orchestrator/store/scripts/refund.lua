-- KEYS: run. ARGV: worker. A worker that finds a run taken from it was alive (paused, or
-- too slow to renew, or cut off from Redis): the take-over was not the run's doing, and
-- its strike is undone, once, whoever holds the run now (it may have been taken over
-- again since). → 1 | 0 (not taken from it since the run's last turn, or refunded already)
local from = taken_from(KEYS[1])
for i, worker in ipairs(from) do
  if worker == ARGV[1] then
    table.remove(from, i)
    if #from == 0 then
      redis.call('HDEL', KEYS[1], 'taken_from')
    else
      redis.call('HSET', KEYS[1], 'taken_from', cjson.encode(from))
    end
    if tonumber(redis.call('HGET', KEYS[1], 'strikes') or '0') > 0 then
      redis.call('HINCRBY', KEYS[1], 'strikes', -1)
    end
    return 1
  end
end
return 0
