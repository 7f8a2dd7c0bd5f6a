-- The workers a run's strikes were taken from, a JSON list in `taken_from` (a name alone
-- before: read as a list of one).
local function taken_from(key)
  local raw = redis.call('HGET', key, 'taken_from')
  if not raw then return {} end
  local ok, list = pcall(cjson.decode, raw)
  if ok and type(list) == 'table' then return list end
  return {raw}
end
