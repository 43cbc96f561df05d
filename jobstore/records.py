"""Durable job records in Redis, the system of record (Celery's own state cannot tell unknown from pending).

Layout, all under ``<prefix>:``:

- ``job:<id>``             hash: one job (fields below, JSON-encoded where structured)
- ``status:<status>``      set of job ids per status (metrics, operators)
- ``idem:<scope>:<key>``   string: Idempotency-Key -> job or batch id
- ``batch:<id>``           hash: a batch (created_at, job ids in order)
- ``lease:<id>``           string with TTL: which worker delivery is running a job right now
- ``outbox``               sorted set: jobs whose record exists but whose message is not known to be
                           sent yet (by time); an API that died in between leaves them for a sweep
- ``finished``             sorted set: terminal jobs by the time they ended, for the retention sweep

Status changes go through one Lua script so the hash and the status sets never disagree, and so a
transition only happens from the states it is allowed from (a canceled job is never marked succeeded).
"""

from __future__ import annotations

import json
import re
import time
import uuid
from dataclasses import dataclass, field
from typing import Any, Iterable

import redis

QUEUED, RUNNING, SUCCEEDED, FAILED, CANCELED = "queued", "running", "succeeded", "failed", "canceled"
STATUSES = (QUEUED, RUNNING, SUCCEEDED, FAILED, CANCELED)
TERMINAL = frozenset({SUCCEEDED, FAILED, CANCELED})
KIND_REGISTER, KIND_CORRESPONDENCE = "register", "correspondence"

_ID_RE = re.compile(r"^[0-9a-f]{32}$")
_JSON_FIELDS = ("options", "inputs", "progress", "error", "result", "timings")

# KEYS[1] job hash, KEYS[2] status-set prefix, KEYS[3] finished zset; ARGV[1] new status, ARGV[2] JSON
# list of allowed current statuses (empty list = any), ARGV[3] JSON object of extra fields, ARGV[4] the
# time, when the new status is terminal ('' otherwise). Returns 1 if moved, 0 if refused, -1 if the job
# does not exist.
_TRANSITION = """
local cur = redis.call('HGET', KEYS[1], 'status')
if not cur then return -1 end
local allowed = cjson.decode(ARGV[2])
if #allowed > 0 then
  local ok = false
  for _, s in ipairs(allowed) do if s == cur then ok = true end end
  if not ok then return 0 end
end
local extra = cjson.decode(ARGV[3])
for k, v in pairs(extra) do redis.call('HSET', KEYS[1], k, v) end
redis.call('HSET', KEYS[1], 'status', ARGV[1])
local id = redis.call('HGET', KEYS[1], 'id')
redis.call('SREM', KEYS[2] .. cur, id)
redis.call('SADD', KEYS[2] .. ARGV[1], id)
if ARGV[4] ~= '' then redis.call('ZADD', KEYS[3], ARGV[4], id) end
return 1
"""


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

    @property
    def terminal(self) -> bool:
        return self.status in TERMINAL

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

    def create_many(self, specs: list[dict[str, Any]]) -> list[Job]:
        """Write new queued records (each spec: job_id, kind, options, inputs, batch_id?, principal?) in one
        transaction, each also in the outbox until its message is known to be sent. The returned jobs
        are built from what was written, not read back: a submit pays one round trip, not two."""
        now = time.time()
        pipe = self.r.pipeline(transaction=True)
        jobs = []
        for spec in specs:
            job_id = spec["job_id"]
            fields = _encode({
                "id": job_id, "kind": spec["kind"], "status": QUEUED, "created_at": now, "updated_at": now,
                "attempts": 0, "options": spec["options"], "inputs": spec["inputs"], "progress": {},
                "batch_id": spec.get("batch_id"), "principal": spec.get("principal", ""),
            })
            pipe.hset(self.k("job", job_id), mapping=fields)
            pipe.sadd(self.k("status", QUEUED), job_id)
            pipe.zadd(self.k("outbox"), {job_id: now})
            jobs.append(Job.from_hash(fields))
        pipe.execute()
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
        h = self.r.hgetall(self.k("job", job_id))
        return Job.from_hash(h) if h else None

    def status(self, job_id: str) -> str | None:
        return self.r.hget(self.k("job", job_id), "status")

    def update(self, job_id: str, **fields: Any) -> None:
        """Set fields that are not the status (progress, timings...)."""
        fields["updated_at"] = time.time()
        self.r.hset(self.k("job", job_id), mapping=_encode(fields))

    def transition(self, job_id: str, to: str, allowed_from: Iterable[str] = (), **fields: Any) -> int:
        now = fields["updated_at"] = time.time()
        return int(self._transition(
            keys=[self.k("job", job_id), self.k("status", ""), self.k("finished")],
            args=[to, json.dumps(list(allowed_from)), json.dumps(_encode(fields)),
                  repr(now) if to in TERMINAL else ""],
        ))

    def finished_before(self, t: float, limit: int = 500) -> list[str]:
        """Ids of jobs that ended (succeeded, failed, canceled) before time ``t``, oldest first."""
        return list(self.r.zrangebyscore(self.k("finished"), "-inf", t, start=0, num=limit))

    def delete(self, job_id: str) -> None:
        status = self.status(job_id)
        pipe = self.r.pipeline(transaction=True)
        pipe.delete(self.k("job", job_id))
        pipe.zrem(self.k("outbox"), job_id)
        pipe.zrem(self.k("finished"), job_id)
        if status:
            pipe.srem(self.k("status", status), job_id)
        pipe.execute()

    def incr_attempts(self, job_id: str) -> int:
        return int(self.r.hincrby(self.k("job", job_id), "attempts", 1))

    def count_by_status(self) -> dict[str, int]:
        pipe = self.r.pipeline(transaction=False)
        for s in STATUSES:
            pipe.scard(self.k("status", s))
        return dict(zip(STATUSES, (int(n) for n in pipe.execute())))

    # --- leases: one live run per job ----------------------------------------------------------------
    def acquire_lease(self, job_id: str, token: str, ttl_s: int) -> bool:
        return bool(self.r.set(self.k("lease", job_id), token, nx=True, ex=max(1, int(ttl_s))))

    def release_lease(self, job_id: str, token: str) -> None:
        key = self.k("lease", job_id)
        # Only the holder releases: compare-and-delete.
        self.r.eval("if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('DEL', KEYS[1]) end "
                    "return 0", 1, key, token)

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
    def create_batch(self, batch_id: str, job_ids: list[str], principal: str = "") -> None:
        self.r.hset(self.k("batch", batch_id), mapping={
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
        return [Job.from_hash(h) if h else None for h in pipe.execute()]
