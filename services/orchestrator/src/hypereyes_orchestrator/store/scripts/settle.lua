-- KEYS: run, events. ARGV: finish_run.lua's. Ends a run an interrupted submit left queued
-- with no entry. → 1, or 0 (it has its entry, has started or ended, or is gone)
if redis.call('HGET', KEYS[1], 'status') ~= 'queued' then return 0 end
if redis.call('HEXISTS', KEYS[1], 'entry') == 1 then return 0 end
finish(1)
return 1
