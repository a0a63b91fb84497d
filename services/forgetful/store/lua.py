"""The store's server-side Lua scripts. Every key they touch is passed in KEYS, and all of a run's
keys share the hash tag ``{run_id}``, so they run unchanged on a single server or a Redis Cluster."""

# Index the trajectories just written by the same MULTI/EXEC (HSET of their payloads precedes this
# script in the transaction, so payload and index appear together or not at all).
# KEYS: idx, traj, steps, bytes, count, tomb, stat.  ARGV: (id, origin round, steps, payload bytes)*
# Returns {new, refused}: refused = ids deleted at an earlier boundary (their payload is removed
# again: a deleted trajectory stays deleted, even when a retried writer sends it once more).
INDEX = r"""
local n = #ARGV / 4
local ids, tids = {}, {}
for i = 1, n do ids[i] = ARGV[4 * i - 3] end
-- Batch lookups (ZMSCORE needs Redis >= 6.2): cost per batch, not per trajectory, on the server.
local tomb = redis.call('HMGET', KEYS[6], unpack(ids))
local score = redis.call('ZMSCORE', KEYS[1], unpack(ids))
local new, refused, seen = 0, 0, {}
local zadd, steps, bytes, dn, ds, db, old = {}, {}, {}, {}, {}, {}, {}
for i = 1, n do
  local id, r, t, b = ids[i], ARGV[4 * i - 2], tonumber(ARGV[4 * i - 1]), tonumber(ARGV[4 * i])
  if tomb[i] then
    tids[#tids + 1] = id
    refused = refused + 1
  elseif not score[i] and not seen[id] then
    seen[id] = true
    zadd[#zadd + 1] = r; zadd[#zadd + 1] = id
    steps[#steps + 1] = id; steps[#steps + 1] = t
    bytes[#bytes + 1] = id; bytes[#bytes + 1] = b
    dn[r] = (dn[r] or 0) + 1; ds[r] = (ds[r] or 0) + t; db[r] = (db[r] or 0) + b
    new = new + 1
  else
    old[#old + 1] = i  -- a rewrite: payload replaced; sizes checked below
  end
end
if #tids > 0 then redis.call('HDEL', KEYS[2], unpack(tids)) end
if #zadd > 0 then
  redis.call('ZADD', KEYS[1], 'NX', unpack(zadd))
  redis.call('HSET', KEYS[3], unpack(steps))
  redis.call('HSET', KEYS[4], unpack(bytes))
end
for _, i in ipairs(old) do
  -- Keep the per-round sums exact if a rewrite changed the trajectory's size.
  local id, r, t, b = ids[i], ARGV[4 * i - 2], tonumber(ARGV[4 * i - 1]), tonumber(ARGV[4 * i])
  local ot = tonumber(redis.call('HGET', KEYS[3], id) or t)
  local ob = tonumber(redis.call('HGET', KEYS[4], id) or b)
  if ot ~= t then redis.call('HSET', KEYS[3], id, t); ds[r] = (ds[r] or 0) + t - ot end
  if ob ~= b then redis.call('HSET', KEYS[4], id, b); db[r] = (db[r] or 0) + b - ob end
end
for r, v in pairs(ds) do
  if dn[r] then redis.call('HINCRBY', KEYS[5], 'n:' .. r, dn[r]) end
  if v ~= 0 then redis.call('HINCRBY', KEYS[5], 's:' .. r, v) end
end
for r, v in pairs(db) do
  if v ~= 0 then redis.call('HINCRBY', KEYS[5], 'b:' .. r, v) end
end
if refused > 0 then redis.call('HINCRBY', KEYS[7], 'refused_deleted', refused) end
return {new, refused}
"""

# One round boundary, atomically. Mirrors forgetful.store.deletion.plan_deletion exactly.
# KEYS: idx, traj, steps, bytes, count, tomb, ends, dels, stat, cfg
# ARGV: round, strategy, alpha (repr), 1 - alpha (repr), seed words w1..w4, run seed (decimal)
# Returns {report JSON, newline-joined deleted ids}; a second call for the same round returns the
# recorded pair and changes nothing.
END_ROUND = r"""
local round = ARGV[1]
local prev = redis.call('HGET', KEYS[7], round)
if prev then return {prev, redis.call('HGET', KEYS[8], round) or ''} end
local seed_prev = redis.call('HGET', KEYS[10], 'seed')
if seed_prev and seed_prev ~= ARGV[9] then
  return redis.error_reply('ERR run seed ' .. seed_prev .. ' was used for earlier rounds, not ' .. ARGV[9])
end
local last = redis.call('HGET', KEYS[9], 'last_round')
if last and tonumber(round) <= tonumber(last) then
  return redis.error_reply('ERR round ' .. round .. ' cannot end after round ' .. last .. ' ended')
end

local n = redis.call('ZCARD', KEYS[1])
local strategy = ARGV[2]
local k = 0
if strategy == 'random' or strategy == 'stale' then
  k = math.floor(tonumber(ARGV[4]) * n + 0.5)
end

-- xorshift128 (Marsaglia); LuaBitOp works modulo 2^32, results are signed, so % 2^32 unsigns.
local x, y, z, w = tonumber(ARGV[5]), tonumber(ARGV[6]), tonumber(ARGV[7]), tonumber(ARGV[8])
local function nxt()
  local t = bit.bxor(x, bit.lshift(x, 11))
  x, y, z = y, z, w
  w = bit.bxor(bit.bxor(w, bit.rshift(w, 19)), bit.bxor(t, bit.rshift(t, 8)))
  return w % 4294967296
end
local function below(m)
  local limit = math.floor(4294967296 / m) * m
  local r = nxt()
  while r >= limit do r = nxt() end
  return r % m
end
-- Floyd: kk distinct positions of 0..m-1, returned ascending and shifted by off.
local function floyd(m, kk, off, out)
  local chosen, list = {}, {}
  for j = m - kk, m - 1 do
    local t = below(j + 1)
    if chosen[t] then t = j end
    chosen[t] = true
    list[#list + 1] = t
  end
  table.sort(list)
  for _, p in ipairs(list) do out[#out + 1] = p + off end
end

local ids, rounds = {}, {}
if k > 0 then
  local positions = {}
  if strategy == 'random' then
    floyd(n, k, 0, positions)
  else
    local b = redis.call('ZRANGE', KEYS[1], k - 1, k - 1, 'WITHSCORES')
    local s = b[2]
    local m = redis.call('ZCOUNT', KEYS[1], '-inf', '(' .. s)
    local c = redis.call('ZCOUNT', KEYS[1], s, s)
    if m > 0 then
      local old = redis.call('ZRANGE', KEYS[1], 0, m - 1, 'WITHSCORES')
      for i = 1, #old, 2 do ids[#ids + 1] = old[i]; rounds[#rounds + 1] = old[i + 1] end
    end
    floyd(c, k - m, m, positions)
  end
  -- Resolve every position before removing anything: ranks shift as members leave.
  for _, p in ipairs(positions) do
    local e = redis.call('ZRANGE', KEYS[1], p, p, 'WITHSCORES')
    ids[#ids + 1] = e[1]; rounds[#rounds + 1] = e[2]
  end
  local dn, ds, db = {}, {}, {}
  local CH = 500
  for a = 1, #ids, CH do
    local bnd = math.min(a + CH - 1, #ids)
    local sl, tomb = {}, {}
    for i = a, bnd do sl[#sl + 1] = ids[i]; tomb[#tomb + 1] = ids[i]; tomb[#tomb + 1] = round end
    local st = redis.call('HMGET', KEYS[3], unpack(sl))
    local by = redis.call('HMGET', KEYS[4], unpack(sl))
    for j = 1, #sl do
      local r = rounds[a + j - 1]
      dn[r] = (dn[r] or 0) + 1
      ds[r] = (ds[r] or 0) + (tonumber(st[j]) or 0)
      db[r] = (db[r] or 0) + (tonumber(by[j]) or 0)
    end
    redis.call('ZREM', KEYS[1], unpack(sl))
    redis.call('HDEL', KEYS[2], unpack(sl))
    redis.call('HDEL', KEYS[3], unpack(sl))
    redis.call('HDEL', KEYS[4], unpack(sl))
    redis.call('HSET', KEYS[6], unpack(tomb))
  end
  for r, v in pairs(dn) do
    redis.call('HINCRBY', KEYS[5], 'n:' .. r, -v)
    redis.call('HINCRBY', KEYS[5], 's:' .. r, -ds[r])
    redis.call('HINCRBY', KEYS[5], 'b:' .. r, -db[r])
  end
end
local report = cjson.encode({round = tonumber(round), strategy = strategy, alpha = ARGV[3], before = n,
                             deleted = k, remaining = n - k})
local joined = table.concat(ids, '\n')
redis.call('HSET', KEYS[7], round, report)
redis.call('HSET', KEYS[8], round, joined)
redis.call('HSET', KEYS[9], 'last_round', round)
redis.call('HINCRBY', KEYS[9], 'deleted_total', k)
redis.call('HSETNX', KEYS[10], 'seed', ARGV[9])
return {report, joined}
"""
