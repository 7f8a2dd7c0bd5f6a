-- KEYS: workers, stream. ARGV: group. What admission needs, in one round trip by the
-- server's clock. → {live workers, stream length, pending, runs ended, over how many ms}
local live = redis.call('ZCOUNT', KEYS[1], now, '+inf')
local length = redis.call('XLEN', KEYS[2])
local pending = 0
local summary = redis.pcall('XPENDING', KEYS[2], ARGV[1])
if type(summary) == 'table' and not summary.err then pending = summary[1] end
-- The window's full buckets and the current one, so far: the last minute and a bit, or
-- less when runs began to end within it (a new or long-idle system is not slower for
-- the quiet part of the minute); never less than one bucket.
local current = math.floor(now / BUCKET_MS)
local ended, since = 0, nil
for b = current - DRAIN_WINDOW_MS / BUCKET_MS, current do
  local n = tonumber(redis.call('GET', FINISHED .. b) or 0)
  if n > 0 and not since then since = b * BUCKET_MS end
  ended = ended + n
end
return {live, length, pending, ended, math.max(BUCKET_MS, now - (since or now))}
