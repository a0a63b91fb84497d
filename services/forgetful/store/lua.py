"""The store's server-side Lua scripts. Every key they touch is passed in KEYS, and all of a run's
keys share the hash tag ``{run_id}``, so they run unchanged on a single server or a Redis Cluster.

The index is one sorted set whose score packs origin round and length: ``round * 2**21 + steps``
(exact in a double for rounds below 2**31 and T below 2**21). A boundary therefore learns the
round and the step count of every trajectory it deletes from the same ZRANGE that finds it, and
removes exactly two things per trajectory (index member, payload key) - nothing per-trajectory is
kept anywhere else.
"""

# Index the trajectories whose payloads the same pipeline has just written (SETs before this
# script on the same connection). This script is the commit point of a batch: the whole batch
# becomes visible at once, and only ids whose payload is really stored are indexed (a SET refused
# for lack of memory leaves its id out, so counts never include a missing trajectory).
# KEYS: idx, count, stat, then the payload key of each trajectory.
# ARGV: (id, origin round, steps, score)* in the order of the payload keys. The score is formatted
# by Python: Lua would print a number above 1e14 with %.14g and lose digits.
# Returns {new, refused}. Refused: ids not stored whose origin round has already ended (a late or
# replayed write from a finished round - it would dodge that round's deletion, and a deleted
# trajectory would come back); their payload is removed again and they are counted in stat.
INDEX = r"""
local n = #ARGV / 4
local ids = {}
for i = 1, n do ids[i] = ARGV[4 * i - 3] end
local last = tonumber(redis.call('HGET', KEYS[3], 'last_round') or '-1')
-- One ZMSCORE (Redis >= 6.2) for the batch: server cost per batch, not per trajectory.
local score = redis.call('ZMSCORE', KEYS[1], unpack(ids))
local new, seen = 0, {}
local zadd, upd, late, dn, ds = {}, {}, {}, {}, {}
for i = 1, n do
  local id, r, t, sc = ids[i], ARGV[4 * i - 2], tonumber(ARGV[4 * i - 1]), ARGV[4 * i]
  if redis.call('EXISTS', KEYS[3 + i]) == 0 then
    -- payload not stored (refused for memory): do not index it
  elseif score[i] then
    -- A rewrite: the payload was replaced; keep the step sums exact if its length changed.
    local old = tonumber(score[i])
    if old ~= tonumber(sc) then
      upd[#upd + 1] = sc; upd[#upd + 1] = id
      ds[r] = (ds[r] or 0) + tonumber(sc) - old
    end
  elseif seen[id] then
    -- the same id twice in one batch: the later payload won; nothing more to count
  elseif tonumber(r) <= last then
    late[#late + 1] = KEYS[3 + i]
  else
    seen[id] = true
    zadd[#zadd + 1] = sc; zadd[#zadd + 1] = id
    dn[r] = (dn[r] or 0) + 1; ds[r] = (ds[r] or 0) + t
    new = new + 1
  end
end
if #late > 0 then
  redis.call('DEL', unpack(late))
  redis.call('HINCRBY', KEYS[3], 'refused_late', #late)
end
if #zadd > 0 then redis.call('ZADD', KEYS[1], 'NX', unpack(zadd)) end
if #upd > 0 then redis.call('ZADD', KEYS[1], 'XX', unpack(upd)) end
for r, v in pairs(dn) do redis.call('HINCRBY', KEYS[2], 'n:' .. r, v) end
for r, v in pairs(ds) do if v ~= 0 then redis.call('HINCRBY', KEYS[2], 's:' .. r, v) end end
return {new, #late}
"""

# One round boundary, atomically. Mirrors forgetful.store.deletion.plan_deletion exactly.
# The deletion itself is this script: the chosen ids leave the index (the only way readers and
# counts reach a trajectory) in one atomic step. Their payload keys are not in KEYS - which ones
# is decided here - so the caller frees them right after from the returned list (UNLINK, keys
# declared), and the 'gc_round' mark set here makes a later call finish that if the caller died.
# KEYS: idx, count, ends, dels, stat, cfg
# ARGV: round, strategy, alpha (repr), 1 - alpha (repr), seed words w1..w4, run seed (decimal)
# Returns {report JSON, newline-joined deleted ids}; a second call for the same round returns the
# recorded pair and changes nothing. Cost: O(k log N) for k deleted of N stored.
END_ROUND = r"""
local SH = 2097152
local round = ARGV[1]
local prev = redis.call('HGET', KEYS[3], round)
if prev then return {prev, redis.call('HGET', KEYS[4], round) or ''} end
local seed_prev = redis.call('HGET', KEYS[6], 'seed')
if seed_prev and seed_prev ~= ARGV[9] then
  return redis.error_reply('ERR run seed ' .. seed_prev .. ' was used for earlier rounds, not ' .. ARGV[9])
end
local last = redis.call('HGET', KEYS[5], 'last_round')
if last and tonumber(round) <= tonumber(last) then
  return redis.error_reply('ERR round ' .. round .. ' cannot end after round ' .. last .. ' ended')
end

local n = redis.call('ZCARD', KEYS[1])
local strategy = ARGV[2]
local k = 0
if strategy == 'random' or strategy == 'stale' or strategy == 'adaptive' then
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
-- Floyd: kk distinct positions of 0..m-1, appended to out ascending and shifted by off.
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

local ids, scores = {}, {}
if k > 0 then
  local pos = {}
  if strategy == 'random' or strategy == 'adaptive' then
    floyd(n, k, 0, pos)
  else
    -- stale: every round older than the k-th oldest member's round goes; that round gives the rest.
    local b = redis.call('ZRANGE', KEYS[1], k - 1, k - 1, 'WITHSCORES')
    local r0 = math.floor(tonumber(b[2]) / SH)
    local m = redis.call('ZCOUNT', KEYS[1], '-inf', '(' .. string.format('%d', r0 * SH))
    local c = redis.call('ZCOUNT', KEYS[1], string.format('%d', r0 * SH), '(' .. string.format('%d', (r0 + 1) * SH))
    if m > 0 then
      local old = redis.call('ZRANGE', KEYS[1], 0, m - 1, 'WITHSCORES')
      for i = 1, #old, 2 do ids[#ids + 1] = old[i]; scores[#scores + 1] = old[i + 1] end
    end
    floyd(c, k - m, m, pos)
  end
  -- Resolve positions to members before removing anything (ranks shift as members leave).
  -- Nearby positions are read with one ZRANGE over their window: at most GAP members are read
  -- per deleted one, so the cost stays proportional to k, not to N.
  local GAP, i = 4, 1
  while i <= #pos do
    local j = i
    while j < #pos and pos[j + 1] - pos[j] <= GAP and pos[j + 1] - pos[i] < 2000 do j = j + 1 end
    local win = redis.call('ZRANGE', KEYS[1], pos[i], pos[j], 'WITHSCORES')
    for q = i, j do
      local o = 2 * (pos[q] - pos[i])
      ids[#ids + 1] = win[o + 1]; scores[#scores + 1] = win[o + 2]
    end
    i = j + 1
  end
  local dn, ds = {}, {}
  for q = 1, #ids do
    local sc = tonumber(scores[q])
    local r = math.floor(sc / SH)
    dn[r] = (dn[r] or 0) + 1
    ds[r] = (ds[r] or 0) + sc % SH
  end
  local CH = 1000
  for a = 1, #ids, CH do
    local sl = {}
    for q = a, math.min(a + CH - 1, #ids) do sl[#sl + 1] = ids[q] end
    redis.call('ZREM', KEYS[1], unpack(sl))
  end
  for r, v in pairs(dn) do
    local rs = string.format('%d', r)
    redis.call('HINCRBY', KEYS[2], 'n:' .. rs, -v)
    redis.call('HINCRBY', KEYS[2], 's:' .. rs, -ds[r])
  end
end
local report = cjson.encode({round = tonumber(round), strategy = strategy, alpha = ARGV[3], before = n,
                             deleted = k, remaining = n - k})
local joined = table.concat(ids, '\n')
redis.call('HSET', KEYS[3], round, report)
redis.call('HSET', KEYS[4], round, joined)
redis.call('HSET', KEYS[5], 'last_round', round)
redis.call('HINCRBY', KEYS[5], 'deleted_total', k)
if k > 0 then redis.call('HSET', KEYS[5], 'gc_round', round) end
redis.call('HSETNX', KEYS[6], 'seed', ARGV[9])
return {report, joined}
"""

# Free the payloads of ids a boundary took out of the index. KEYS: idx, then one payload key per
# id in ARGV. A payload whose id is (again) in the index is kept: a writer may legitimately have
# stored that id since, and the index is the truth. Returns the number of keys freed.
FREE = r"""
local sc = redis.call('ZMSCORE', KEYS[1], unpack(ARGV))
local gone = {}
for i = 1, #ARGV do
  if not sc[i] then gone[#gone + 1] = KEYS[1 + i] end
end
if #gone == 0 then return 0 end
return redis.call('UNLINK', unpack(gone))
"""
