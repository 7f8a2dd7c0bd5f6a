-- KEYS: stream. ARGV: worker, group, idle ms, entries. Sets the idle time of the entries
-- still pending with `worker` (one reclaimed by another meanwhile is left to it): 0 keeps
-- them from the next reclaim, past the visibility timeout hands them to it. → those entries
local kept = {}
for i = 4, #ARGV do
  local p = redis.call('XPENDING', KEYS[1], ARGV[2], ARGV[i], ARGV[i], 1)
  if p[1] and p[1][2] == ARGV[1] then
    redis.call('XCLAIM', KEYS[1], ARGV[2], ARGV[1], 0, ARGV[i], 'IDLE', ARGV[3], 'JUSTID')
    table.insert(kept, ARGV[i])
  end
end
return kept
