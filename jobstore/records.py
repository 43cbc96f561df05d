"""Durable job records in Redis, the system of record (Celery's own state cannot tell unknown from pending).

Layout, all under ``<prefix>:``:

- ``job:<id>``             hash: one job (fields below, JSON-encoded where structured)
- ``status:<status>``      set of job ids per status (metrics, operators)
- ``idem:<scope>:<key>``   string: Idempotency-Key -> job or batch id
- ``batch:<id>``           hash: a batch (created_at, job ids in order)
- ``lease:<id>``           string with a short TTL (``lease_seconds``): the run of a job is alive. Its
                           worker renews it while the run goes on; a lease that lapsed means the run
                           died (killed, hard time limit), and the reaper requeues or fails the job
- ``outbox``               sorted set: jobs whose record exists but whose message is not known to be
                           sent yet (by time); an API that died in between leaves them for a sweep
- ``finished``             sorted set: terminal jobs by the time they ended, for the retention sweep
- ``owner:<principal>``    sorted set: the jobs of one API key (or client address) by creation time, for
                           ``GET /v1/jobs`` (entries of deleted jobs are removed with them)
- ``callbacks``            sorted set: jobs with a ``callback_url`` whose callback is not delivered yet, by
                           when to look at them next (``jobstore.callbacks``)
- ``unfinished:<principal>`` sorted set: the slots of one principal's cap on unfinished jobs, by when each
                           was taken: a job id, taken by the Lua script that writes the job's record (count,
                           reserve and write at once), so concurrent submissions never pass the cap together

Status changes go through Lua scripts so the hash and the status sets never disagree, and so a
transition only happens from the states it is allowed from (a canceled job is never marked succeeded).
A run owns its job through the hash's ``run`` field (a random token, set when it starts): its terminal
transitions are refused once the job was requeued or taken over by another run. Nothing but ``create``
writes a job hash that does not exist, so a write racing an expiry or a delete never leaves a record
without an id; a corrupt record reads as missing.
"""

from __future__ import annotations

import json
import logging
import re
import time
import uuid
from dataclasses import dataclass, field
from typing import Any, Iterable

import redis

log = logging.getLogger("nficp.jobstore")

QUEUED, RUNNING, SUCCEEDED, FAILED, CANCELED = "queued", "running", "succeeded", "failed", "canceled"
STATUSES = (QUEUED, RUNNING, SUCCEEDED, FAILED, CANCELED)
TERMINAL = frozenset({SUCCEEDED, FAILED, CANCELED})
KIND_REGISTER, KIND_CORRESPONDENCE = "register", "correspondence"

_ID_RE = re.compile(r"^[0-9a-f]{32}$")
_JSON_FIELDS = ("options", "inputs", "progress", "error", "result", "timings")

# Shared by the scripts below: move a job from status ``cur`` to ``to`` (hash, status sets and, when
# ``ended`` is a time, the finished set), and the verdict on a running job whose lease lapsed.
_LUA_COMMON = """
local function move(job, sets, fin, id, cur, to, extra, ended)
  for k, v in pairs(extra) do redis.call('HSET', job, k, v) end
  redis.call('HSET', job, 'status', to)
  redis.call('SREM', sets .. cur, id)
  redis.call('SADD', sets .. to, id)
  if ended ~= '' then redis.call('ZADD', fin, ended, id) end
end
local function lapsed_verdict(job, now, max_attempts)
  local deadline = tonumber(redis.call('HGET', job, 'deadline') or '')
  if deadline and now >= deadline then return 'timeout' end
  if tonumber(redis.call('HGET', job, 'attempts') or '0') >= max_attempts then return 'too_many_attempts' end
  return nil
end
local function fail(job, sets, fin, id, cur, code, messages, now)
  move(job, sets, fin, id, cur, 'failed', {error = cjson.encode({code = code, message = messages[code]}),
       finished_at = now, updated_at = now, run = ''}, now)
end
"""

# KEYS[1] job hash, KEYS[2] status-set prefix, KEYS[3] finished zset; ARGV[1] new status, ARGV[2] JSON
# list of allowed current statuses (empty list = any), ARGV[3] JSON object of extra fields, ARGV[4] the
# time, when the new status is terminal ('' otherwise), ARGV[5] the run token that must own the job (''
# = any). Returns 1 if moved, 0 if refused, -1 if the job does not exist (or has no id: corrupt).
_TRANSITION = _LUA_COMMON + """
local cur = redis.call('HGET', KEYS[1], 'status')
local id = redis.call('HGET', KEYS[1], 'id')
if not cur or not id then return -1 end
local allowed = cjson.decode(ARGV[2])
if #allowed > 0 then
  local ok = false
  for _, s in ipairs(allowed) do if s == cur then ok = true end end
  if not ok then return 0 end
end
if ARGV[5] ~= '' and redis.call('HGET', KEYS[1], 'run') ~= ARGV[5] then return 0 end
move(KEYS[1], KEYS[2], KEYS[3], id, cur, ARGV[1], cjson.decode(ARGV[3]), ARGV[4])
return 1
"""

# Start a run. KEYS[1] job, KEYS[2] status-set prefix, KEYS[3] finished zset, KEYS[4] lease; ARGV[1] run
# token, ARGV[2] lease ms, ARGV[3] now, ARGV[4] max attempts, ARGV[5] the run's deadline, ARGV[6] worker
# name, ARGV[7] JSON {code: message} for the failures. Returns {verdict, detail}: {'started', attempt},
# {'busy', ''} (a live run holds the lease), {'failed', code}, {'missing', ''} or {<terminal status>, ''}.
_START = _LUA_COMMON + """
local cur = redis.call('HGET', KEYS[1], 'status')
local id = redis.call('HGET', KEYS[1], 'id')
if not cur or not id then return {'missing', ''} end
if cur ~= 'queued' and cur ~= 'running' then return {cur, ''} end
if redis.call('EXISTS', KEYS[4]) == 1 then return {'busy', ''} end
local now, max_attempts = tonumber(ARGV[3]), tonumber(ARGV[4])
local messages = cjson.decode(ARGV[7])
if cur == 'running' then  -- its last run died without a word
  local verdict = lapsed_verdict(KEYS[1], now, max_attempts)
  if verdict then fail(KEYS[1], KEYS[2], KEYS[3], id, cur, verdict, messages, ARGV[3]) return {'failed', verdict} end
end
local attempt = redis.call('HINCRBY', KEYS[1], 'attempts', 1)
if attempt > max_attempts then
  fail(KEYS[1], KEYS[2], KEYS[3], id, cur, 'too_many_attempts', messages, ARGV[3])
  return {'failed', 'too_many_attempts'}
end
redis.call('SET', KEYS[4], ARGV[1], 'PX', ARGV[2])
move(KEYS[1], KEYS[2], KEYS[3], id, cur, 'running', {started_at = ARGV[3], updated_at = ARGV[3], worker = ARGV[6],
     run = ARGV[1], deadline = ARGV[5]}, '')
return {'started', tostring(attempt)}
"""

# Keep a run's lease alive while the run still owns a running job. KEYS[1] job, KEYS[2] lease; ARGV[1]
# token, ARGV[2] lease ms. Returns 1 if renewed, 0 if the run no longer owns the job.
_RENEW = """
if redis.call('HGET', KEYS[1], 'run') == ARGV[1] and redis.call('HGET', KEYS[1], 'status') == 'running' then
  redis.call('SET', KEYS[2], ARGV[1], 'PX', ARGV[2])
  return 1
end
return 0
"""

# A running job whose lease lapsed: fail it (timeout past its deadline, too_many_attempts once its
# attempts are used up) or put it back to queued (and into the outbox, so its message is sent again even
# if the reaper dies now). KEYS[1] job, KEYS[2] status-set prefix, KEYS[3] finished zset, KEYS[4] lease,
# KEYS[5] outbox; ARGV[1] now, ARGV[2] max attempts, ARGV[3] JSON messages, ARGV[4] the job id.
_REAP = _LUA_COMMON + """
local cur = redis.call('HGET', KEYS[1], 'status')
if cur ~= 'running' then
  if not cur then redis.call('SREM', KEYS[2] .. 'running', ARGV[4]) end  -- record gone: drop the entry
  return 'skip'
end
if redis.call('EXISTS', KEYS[4]) == 1 then return 'alive' end
local verdict = lapsed_verdict(KEYS[1], tonumber(ARGV[1]), tonumber(ARGV[2]))
if verdict then
  fail(KEYS[1], KEYS[2], KEYS[3], ARGV[4], cur, verdict, cjson.decode(ARGV[3]), ARGV[1])
  return verdict
end
move(KEYS[1], KEYS[2], KEYS[3], ARGV[4], cur, 'queued', {run = '', updated_at = ARGV[1]}, '')
redis.call('ZADD', KEYS[5], ARGV[1], ARGV[4])
return 'requeued'
"""

# Take slots of a principal's cap on unfinished jobs (shared by the scripts below): ``key`` the principal's
# unfinished zset, ``prefix`` the job-hash key prefix, ``ids`` the new job ids (a batch takes all or none).
# When they do not fit, entries that no longer count are dropped first: jobs that ended, and ids with no
# record that are older than a reservation lives (a job deleted since, or a submit that died). Returns
# {1, count before} or {0, count}.
_LUA_RESERVE = """
local function reserve(key, prefix, cap, now, ttl, ids)
  local count = redis.call('ZCARD', key)
  if count + #ids > cap then
    local entries = redis.call('ZRANGE', key, 0, -1, 'WITHSCORES')
    for i = 1, #entries, 2 do
      local id, taken = entries[i], tonumber(entries[i + 1])
      local status = redis.call('HGET', prefix .. id, 'status')
      if status == 'succeeded' or status == 'failed' or status == 'canceled' or (not status and taken < now - ttl) then
        redis.call('ZREM', key, id)
        count = count - 1
      end
    end
    if count + #ids > cap then return {0, count} end
  end
  for _, id in ipairs(ids) do redis.call('ZADD', key, now, id) end
  return {1, count}
end
"""

# Reserve slots alone. KEYS[1] the principal's unfinished zset; ARGV[1] the job-hash key prefix, ARGV[2] the
# cap, ARGV[3] now, ARGV[4] how long a reservation without a record lives, ARGV[5..] the new job ids.
_RESERVE = _LUA_RESERVE + """
return reserve(KEYS[1], ARGV[1], tonumber(ARGV[2]), tonumber(ARGV[3]), tonumber(ARGV[4]), {unpack(ARGV, 5)})
"""

# Write new jobs (their records and whatever goes with them: messages, batch, counters), taking their
# slots of a cap first when one is given: the slots and the records exist together or not at all, in one
# round trip. KEYS[1] the principal's unfinished zset ('' = no cap); ARGV[1..4] as _RESERVE's (cap, now and
# lifetime ignored without a cap), ARGV[5] the number n of new job ids, ARGV[6..5+n] the ids, then the writes,
# each as its number of words and its words (``HSET key field value ...``). Returns {1, count before} or
# {0, count} (nothing written).
_COMMIT = _LUA_RESERVE + """
local n = tonumber(ARGV[5])
local verdict = {1, 0}
if KEYS[1] ~= '' then
  verdict = reserve(KEYS[1], ARGV[1], tonumber(ARGV[2]), tonumber(ARGV[3]), tonumber(ARGV[4]), {unpack(ARGV, 6, 5 + n)})
  if verdict[1] == 0 then return verdict end
end
local i = 6 + n
while i <= #ARGV do
  local words = tonumber(ARGV[i])
  redis.call(unpack(ARGV, i + 1, i + words))
  i = i + 1 + words
end
return verdict
"""

#: Seconds a slot taken by :meth:`JobStore.reserve_unfinished` stays counted without a job record: past
#: that, a full key drops it (a submit takes its slots with its records, see :meth:`JobStore.create_many`).
RESERVATION_TTL_S = 900

# Set fields of a job only if its record exists (HSET alone would create a hash without an id).
_UPDATE = """
if redis.call('HEXISTS', KEYS[1], 'id') == 0 then return 0 end
redis.call('HSET', KEYS[1], unpack(ARGV))
return 1
"""


class CapReached(Exception):
    """New jobs did not fit their principal's cap on unfinished jobs (``count``: how many it has)."""

    def __init__(self, count: int):
        super().__init__(f"{count} unfinished jobs")
        self.count = count


def new_id() -> str:
    return uuid.uuid4().hex


def valid_id(job_id: str) -> bool:
    """Ids are 32 lowercase hex digits; anything else is unknown without touching Redis or the disk."""
    return bool(_ID_RE.match(job_id or ""))


@dataclass
class Job:
    id: str
    kind: str
    status: str
    created_at: float
    updated_at: float
    attempts: int = 0
    options: dict = field(default_factory=dict)
    inputs: list = field(default_factory=list)
    progress: dict = field(default_factory=dict)
    error: dict | None = None
    result: dict | None = None
    timings: dict = field(default_factory=dict)
    started_at: float | None = None
    finished_at: float | None = None
    batch_id: str | None = None
    checkpoint_id: str | None = None
    worker: str | None = None
    files_deleted: bool = False
    principal: str = ""  # who submitted it (a hash of their API key, or of their address without auth)
    callback_url: str | None = None  # POSTed to, signed, once the job ends (jobstore.callbacks)
    # its delivery, written by jobstore.callbacks: status delivered | retrying | failed (None: not tried yet)
    callback_status: str | None = None
    callback_attempts: int = 0
    callback_error: str | None = None
    callback_delivered_at: float | None = None

    @property
    def terminal(self) -> bool:
        return self.status in TERMINAL

    @classmethod
    def parse(cls, job_key: str, h: dict[str, str]) -> "Job | None":
        """The job of a stored hash; None for no hash or a corrupt one (no id or status, bad JSON), which
        the API then answers as unknown (404) instead of failing on it."""
        if not h:
            return None
        try:
            return cls.from_hash(h)
        except (KeyError, ValueError, TypeError):
            log.warning("corrupt job record %s (fields: %s): treated as missing", job_key, sorted(h)[:20])
            return None

    @classmethod
    def from_hash(cls, h: dict[str, str]) -> "Job":
        def f(name: str) -> float | None:
            v = h.get(name)
            return float(v) if v not in (None, "") else None

        data: dict[str, Any] = {}
        for name in _JSON_FIELDS:
            raw = h.get(name)
            data[name] = json.loads(raw) if raw else None
        return cls(
            id=h["id"],
            kind=h.get("kind", KIND_REGISTER),
            status=h["status"],
            created_at=f("created_at") or 0.0,
            updated_at=f("updated_at") or 0.0,
            attempts=int(h.get("attempts") or 0),
            options=data["options"] or {},
            inputs=data["inputs"] or [],
            progress=data["progress"] or {},
            error=data["error"],
            result=data["result"],
            timings=data["timings"] or {},
            started_at=f("started_at"),
            finished_at=f("finished_at"),
            batch_id=h.get("batch_id") or None,
            checkpoint_id=h.get("checkpoint_id") or None,
            worker=h.get("worker") or None,
            files_deleted=h.get("files_deleted") == "1",
            principal=h.get("principal") or "",
            callback_url=h.get("callback_url") or None,
            callback_status=h.get("callback_status") or None,
            callback_attempts=int(h.get("callback_attempts") or 0),
            callback_error=h.get("callback_error") or None,
            callback_delivered_at=f("callback_delivered_at"),
        )


def _encode(fields: dict[str, Any]) -> dict[str, str]:
    out: dict[str, str] = {}
    for k, v in fields.items():
        if v is None:
            out[k] = ""
        elif k in _JSON_FIELDS:
            out[k] = json.dumps(v, separators=(",", ":"))
        elif isinstance(v, bool):
            out[k] = "1" if v else "0"
        else:
            out[k] = str(v)
    return out


class JobStore:
    """Job and batch records. One instance per process; thread-safe (redis-py pools connections)."""

    def __init__(self, client: redis.Redis, prefix: str = "nficp"):
        self.r = client
        self.prefix = prefix
        self._transition = self.r.register_script(_TRANSITION)
        self._start = self.r.register_script(_START)
        self._renew = self.r.register_script(_RENEW)
        self._reap = self.r.register_script(_REAP)
        self._update = self.r.register_script(_UPDATE)
        self._reserve = self.r.register_script(_RESERVE)
        self._commit = self.r.register_script(_COMMIT)

    @classmethod
    def from_url(cls, url: str, prefix: str = "nficp") -> "JobStore":
        return cls(redis.Redis.from_url(url, decode_responses=True, health_check_interval=30), prefix)

    # --- keys ----------------------------------------------------------------------------------------
    def k(self, *parts: str) -> str:
        return ":".join((self.prefix, *parts))

    def ping(self) -> bool:
        return bool(self.r.ping())

    # --- jobs ----------------------------------------------------------------------------------------
    def create(self, job_id: str, kind: str, *, options: dict, inputs: list, batch_id: str | None = None,
               principal: str = "") -> Job:
        return self.create_many([dict(job_id=job_id, kind=kind, options=options, inputs=inputs,
                                      batch_id=batch_id, principal=principal)])[0]

    def create_many(self, specs: list[dict[str, Any]], *, also=None, cap: int = 0) -> list[Job]:
        """Write new queued records (each spec: job_id, kind, options, inputs, batch_id?, principal?) in one
        atomic step, one round trip. ``also(pipe, jobs)`` adds writes to that step (the jobs' messages, their
        batch: then a record and its message exist together or not at all); without it, each job is also put
        in the outbox until its message is known to be sent. ``cap`` > 0: the jobs take slots of their
        principal's cap on unfinished jobs in the same step (the first spec's principal; all or none), and
        :class:`CapReached` is raised, with nothing written, when they do not fit. The returned jobs are
        built from what was written, not read back."""
        now = time.time()
        pipe = self.r.pipeline(transaction=False)  # only collects the writes: they go in one script below
        jobs = []
        for spec in specs:
            job_id = spec["job_id"]
            fields = _encode({
                "id": job_id, "kind": spec["kind"], "status": QUEUED, "created_at": now, "updated_at": now,
                "attempts": 0, "options": spec["options"], "inputs": spec["inputs"], "progress": {},
                "batch_id": spec.get("batch_id"), "principal": spec.get("principal", ""),
            })
            if spec.get("callback_url"):
                fields["callback_url"] = spec["callback_url"]
                pipe.zadd(self.k("callbacks"), {job_id: now})
            pipe.hset(self.k("job", job_id), mapping=fields)
            pipe.sadd(self.k("status", QUEUED), job_id)
            if also is None:
                pipe.zadd(self.k("outbox"), {job_id: now})
            pipe.zadd(self.k("owner", spec.get("principal", "")), {job_id: now})
            jobs.append(Job.from_hash(fields))
        if also is not None:
            also(pipe, jobs)
        writes = [w for args, _ in pipe.command_stack for w in (len(args), *args)]
        pipe.reset()
        ids = [j.id for j in jobs]
        slots = self.k("unfinished", specs[0].get("principal", "")) if cap > 0 else ""
        ok, count = self._commit(keys=[slots], args=[self.k("job", ""), int(cap), repr(now), RESERVATION_TTL_S,
                                                     len(ids), *ids, *writes])
        if not ok:
            raise CapReached(int(count))
        return jobs

    # --- outbox: record written, message maybe not sent --------------------------------------------
    def outbox_done(self, *job_ids: str, pipe=None) -> None:
        """The messages of these jobs are sent (``pipe``: queue the command on the caller's pipeline)."""
        if job_ids:
            (pipe or self.r).zrem(self.k("outbox"), *job_ids)

    def outbox_stale(self, older_than_s: float, limit: int = 500) -> list[str]:
        return list(self.r.zrangebyscore(self.k("outbox"), "-inf", time.time() - older_than_s, start=0,
                                         num=limit))

    def get(self, job_id: str) -> Job | None:
        if not valid_id(job_id):
            return None
        key = self.k("job", job_id)
        return Job.parse(key, self.r.hgetall(key))

    def status(self, job_id: str) -> str | None:
        return self.r.hget(self.k("job", job_id), "status")

    def update(self, job_id: str, **fields: Any) -> bool:
        """Set fields that are not the status (progress, timings...), only if the job's record exists: an
        update racing an expiry or a delete writes nothing. Returns whether it wrote."""
        fields["updated_at"] = time.time()
        flat = [x for kv in _encode(fields).items() for x in kv]
        return bool(self._update(keys=[self.k("job", job_id)], args=flat))

    def transition(self, job_id: str, to: str, allowed_from: Iterable[str] = (), run: str = "",
                   **fields: Any) -> int:
        """Move a job to ``to`` if it is in one of ``allowed_from`` (any, if empty) and, when ``run`` is
        given, still owned by that run. Returns 1 if moved, 0 if refused, -1 if there is no such job."""
        now = fields["updated_at"] = time.time()
        return int(self._transition(
            keys=[self.k("job", job_id), self.k("status", ""), self.k("finished")],
            args=[to, json.dumps(list(allowed_from)), json.dumps(_encode(fields)),
                  repr(now) if to in TERMINAL else "", run],
        ))

    def finished_before(self, t: float, limit: int = 500) -> list[str]:
        """Ids of jobs that ended (succeeded, failed, canceled) before time ``t``, oldest first."""
        return list(self.r.zrangebyscore(self.k("finished"), "-inf", t, start=0, num=limit))

    def delete(self, job_id: str) -> None:
        status, principal = self.r.hmget(self.k("job", job_id), ["status", "principal"])
        pipe = self.r.pipeline(transaction=True)
        if status:
            pipe.zrem(self.k("owner", principal or ""), job_id)
            pipe.zrem(self.k("unfinished", principal or ""), job_id)
        pipe.zrem(self.k("callbacks"), job_id)
        pipe.delete(self.k("job", job_id))
        pipe.zrem(self.k("outbox"), job_id)
        pipe.zrem(self.k("finished"), job_id)
        if status:
            pipe.srem(self.k("status", status), job_id)
        pipe.execute()

    def owned(self, principal: str, limit: int, after: tuple[float, str] | None = None) -> list[tuple[str, float]]:
        """Up to ``limit`` (job id, created_at) of ``principal``'s jobs, newest first, after the entry
        ``after`` (the last one of the previous page). Jobs created in the same instant (a batch) are
        ordered by id, so a page boundary among them neither repeats nor skips one."""
        key = self.k("owner", principal)
        if after is None:
            return self.r.zrevrangebyscore(key, "+inf", "-inf", start=0, num=limit, withscores=True)
        score, last = after
        ties = self.r.zcount(key, score, score)  # the cursor's own instant: skip those up to it
        rows = self.r.zrevrangebyscore(key, score, "-inf", start=0, num=limit + ties, withscores=True)
        return [(m, s) for m, s in rows if s < score or m < last][:limit]

    def disown(self, principal: str, *job_ids: str) -> None:
        """Drop index entries of jobs whose records are gone (expired by a sweep that predates the index)."""
        if job_ids:
            self.r.zrem(self.k("owner", principal), *job_ids)

    def incr_attempts(self, job_id: str) -> int:
        return int(self.r.hincrby(self.k("job", job_id), "attempts", 1))

    def count_by_status(self) -> dict[str, int]:
        pipe = self.r.pipeline(transaction=False)
        for s in STATUSES:
            pipe.scard(self.k("status", s))
        return dict(zip(STATUSES, (int(n) for n in pipe.execute())))

    # --- runs and leases: one live run per job, and no job left running by a dead one ---------------
    def start_run(self, job_id: str, token: str, *, lease_s: float, max_attempts: int, time_limit_s: float,
                  worker: str, messages: dict[str, str]) -> tuple[str, str]:
        """Atomically: count an attempt, take the lease (``lease_s``) and mark the job running, owned by
        ``token``, with a deadline ``time_limit_s`` from now. Returns ``("started", attempt)``, ``("busy",
        "")`` when a live run holds the lease, ``("failed", code)`` when the job ended instead (its last run
        died past its deadline: ``timeout``; its attempts are used up: ``too_many_attempts``, with the
        messages given), ``("missing", "")``, or ``(<terminal status>, "")``."""
        now = time.time()
        verdict, detail = self._start(
            keys=[self.k("job", job_id), self.k("status", ""), self.k("finished"), self.k("lease", job_id)],
            args=[token, max(1, int(lease_s * 1000)), repr(now), int(max_attempts), repr(now + time_limit_s),
                  worker, json.dumps(messages)])
        return str(verdict), str(detail)

    def renew_lease(self, job_id: str, token: str, lease_s: float) -> bool:
        """Extend the lease of run ``token``; False once the run no longer owns a running job."""
        return bool(self._renew(keys=[self.k("job", job_id), self.k("lease", job_id)],
                                args=[token, max(1, int(lease_s * 1000))]))

    def run_state(self, job_id: str, token: str) -> str:
        """``ok`` while run ``token`` owns the running job; ``canceled`` when the job was canceled or
        deleted; ``lost`` when it was requeued, failed or taken over by another run."""
        status, run = self.r.hmget(self.k("job", job_id), ["status", "run"])
        if status in (None, CANCELED):
            return "canceled"
        return "ok" if status == RUNNING and run == token else "lost"

    def reap_lapsed(self, *, max_attempts: int, messages: dict[str, str], now: float | None = None) -> dict[str, str]:
        """For every running job whose lease lapsed (its run died): fail it (``timeout`` past its
        deadline, ``too_many_attempts`` with its attempts used up) or put it back to queued, in the
        outbox. Atomic per job, so any number of reapers may run at once. Returns {job id: verdict} for
        the jobs acted on (``requeued``, ``timeout`` or ``too_many_attempts``)."""
        ids = sorted(self.r.smembers(self.k("status", RUNNING)))
        if not ids:
            return {}
        pipe = self.r.pipeline(transaction=False)
        for job_id in ids:
            pipe.exists(self.k("lease", job_id))
        lapsed = [j for j, alive in zip(ids, pipe.execute()) if not alive]
        now = time.time() if now is None else now
        out = {}
        for job_id in lapsed:
            verdict = self._reap(
                keys=[self.k("job", job_id), self.k("status", ""), self.k("finished"), self.k("lease", job_id),
                      self.k("outbox")],
                args=[repr(now), int(max_attempts), json.dumps(messages), job_id])
            if verdict not in ("skip", "alive"):
                out[job_id] = str(verdict)
        return out

    def acquire_lease(self, job_id: str, token: str, ttl_s: int) -> bool:
        return bool(self.r.set(self.k("lease", job_id), token, nx=True, ex=max(1, int(ttl_s))))

    def release_lease(self, job_id: str, token: str) -> None:
        key = self.k("lease", job_id)
        # Only the holder releases: compare-and-delete.
        self.r.eval("if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('DEL', KEYS[1]) end "
                    "return 0", 1, key, token)

    # --- the cap on unfinished jobs per principal ------------------------------------------------------
    def reserve_unfinished(self, principal: str, job_ids: list[str], cap: int,
                           now: float | None = None) -> tuple[bool, int]:
        """Take one slot of ``principal``'s cap for each of ``job_ids`` (a batch takes all or none), in one
        Lua script: the check and the reservation cannot be split by a concurrent submission. Returns
        (reserved, the unfinished count before them). The slots count from now on; a job that ends frees
        its slot (dropped the next time the key looks full). The same check as a submit's, which takes its
        slots with its records (:meth:`create_many` with ``cap``)."""
        ok, count = self._reserve(keys=[self.k("unfinished", principal)],
                                  args=[self.k("job", ""), int(cap), repr(time.time() if now is None else now),
                                        RESERVATION_TTL_S, *job_ids])
        return bool(ok), int(count)

    def release_unfinished(self, principal: str, *job_ids: str) -> None:
        """Give back the slots of a submission that created no job (refused upload, failed enqueue)."""
        if job_ids:
            self.r.zrem(self.k("unfinished", principal), *job_ids)

    # --- idempotency -----------------------------------------------------------------------------------
    def reserve_idempotency(self, scope: str, key: str, target_id: str, ttl_s: int = 86400) -> str | None:
        """Claim ``key`` for ``target_id``. Returns None if claimed now, else the id it already names."""
        k = self.k("idem", scope, key)
        if self.r.set(k, target_id, nx=True, ex=ttl_s):
            return None
        return self.r.get(k)

    def reclaim_idempotency(self, scope: str, key: str, old_id: str, target_id: str, ttl_s: int,
                            settled_after_s: int) -> bool:
        """Point ``key`` at ``target_id`` instead of ``old_id``, but only if the key is settled (its TTL was
        extended past ``settled_after_s`` once ``old_id`` was created) and still names ``old_id``: the caller
        found ``old_id`` gone (expired), so a retry is a new request. A key still reserved for a request in
        flight is left alone."""
        k = self.k("idem", scope, key)
        return bool(self.r.eval(
            "if redis.call('GET', KEYS[1]) == ARGV[1] and redis.call('TTL', KEYS[1]) > tonumber(ARGV[4]) then "
            "redis.call('SET', KEYS[1], ARGV[2], 'EX', ARGV[3]) return 1 end return 0",
            1, k, old_id, target_id, int(ttl_s), int(settled_after_s)))

    def release_idempotency(self, scope: str, key: str, target_id: str) -> None:
        k = self.k("idem", scope, key)
        self.r.eval("if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('DEL', KEYS[1]) end "
                    "return 0", 1, k, target_id)

    # --- batches ---------------------------------------------------------------------------------------
    def create_batch(self, batch_id: str, job_ids: list[str], principal: str = "", pipe=None) -> None:
        (pipe or self.r).hset(self.k("batch", batch_id), mapping={
            "id": batch_id, "created_at": str(time.time()), "jobs": json.dumps(job_ids), "principal": principal})

    def get_batch(self, batch_id: str) -> dict | None:
        if not valid_id(batch_id):
            return None
        h = self.r.hgetall(self.k("batch", batch_id))
        if not h:
            return None
        return {"id": h["id"], "created_at": float(h["created_at"]), "jobs": json.loads(h["jobs"]),
                "principal": h.get("principal", "")}

    def delete_batch_if_empty(self, batch_id: str) -> bool:
        """Remove a batch record once none of its jobs is left (they expired or were deleted)."""
        batch = self.get_batch(batch_id)
        if batch is None or any(j is not None for j in self.get_many(batch["jobs"])):
            return False
        self.r.delete(self.k("batch", batch_id))
        return True

    def get_many(self, job_ids: list[str]) -> list[Job | None]:
        pipe = self.r.pipeline(transaction=False)
        for j in job_ids:
            pipe.hgetall(self.k("job", j))
        return [Job.parse(self.k("job", j), h) for j, h in zip(job_ids, pipe.execute())]
