-- KEYS: run, events. ARGV: finish_run.lua's. A queued run ends here; a running one is
-- flagged for its worker. → {'missing'} | {'cancelled', entry, now} | {'requested'} |
-- {'finished'}
local status = redis.call('HGET', KEYS[1], 'status')
if not status then return {'missing'} end
if status == 'queued' then
  finish(1)
  return {'cancelled', redis.call('HGET', KEYS[1], 'entry') or '', now}
end
if status == 'running' then
  redis.call('HSET', KEYS[1], 'cancel', '1')
  return {'requested'}
end
return {'finished'}
