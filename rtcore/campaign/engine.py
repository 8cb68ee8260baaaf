"""Runs of a campaign as Dask tasks: a local cluster of worker processes, or an existing one.

``execute`` submits every run not yet in the table as a task (``distributed.Client.submit``),
at most ``in_flight`` at a time, and writes each row as its task finishes. What a run needs
of its robot's commissioning (Cahill's Step 1 trial and planning) is a task of its own keyed
by the content hash of what the plan depends on (``plan_key``): every run on that robot
depends on that one task, so the cluster plans each robot once, wherever its runs go, and
the plan is released when its last run is done.

Failures are data: a run that raises or times out (the runner's own wall-clock limit)
comes back as an error; a run whose worker died, or that the scheduler gave up on
(``KilledWorker``), raises on the client. Either is retried once, then written as a row
with ``run.status = failed`` and the error; the campaign goes on. An interrupt (Ctrl-C)
cancels the runs in flight and keeps every row written.
"""

from __future__ import annotations

import dataclasses
import datetime
import logging
import os
import socket
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass

from rtcore.campaign.spec import fault_class
from rtcore.campaign.table import Table, flatten

RETRIES = 1


@dataclass
class Progress:
    """What a campaign has done so far (``rate_per_min`` and ``left_s`` over this session)."""

    total: int
    skipped: int = 0          # already in the table (--resume)
    done: int = 0
    failed: int = 0
    retried: int = 0
    started: float = dataclasses.field(default_factory=time.monotonic)

    @property
    def finished(self) -> int:
        return self.done + self.failed

    @property
    def rate_per_min(self) -> float | None:
        dt = time.monotonic() - self.started
        return 60.0 * self.finished / dt if self.finished and dt > 0 else None

    @property
    def left_s(self) -> float | None:
        rate = self.rate_per_min
        return 60.0 * (self.total - self.skipped - self.finished) / rate if rate else None

    def line(self) -> str:
        rate, left = self.rate_per_min, self.left_s
        return (f"{self.skipped + self.finished}/{self.total} runs ({self.done} done now, "
                f"{self.skipped} from before, {self.failed} failed, {self.retried} retried), "
                f"{'-' if rate is None else f'{rate:.1f}'} runs/min, "
                f"{'-' if left is None else _duration(left)} left")


def _duration(s: float) -> str:
    s = round(s)
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


@dataclass(frozen=True)
class Attempt:
    """One try of a run, as its task returns it."""

    ok: bool
    report: dict | None
    error: str | None
    worker: str
    wall_s: float


def _where() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def commission_task(plan_fn: Callable, record: dict):
    """A robot's commissioning on a worker: ``(True, plan)`` or ``(False, error)``."""
    try:
        return True, plan_fn(record)
    except Exception as exc:  # noqa: BLE001  a run's failure is data
        return False, f"commissioning failed: {''.join(traceback.format_exception_only(exc)).strip()}"


def run_task(run_fn: Callable, record: dict, plan) -> Attempt:
    """One run on a worker; an exception (a timeout too) is the attempt's error."""
    t0 = time.perf_counter()
    if plan is not None and not plan[0]:
        return Attempt(False, None, plan[1], _where(), time.perf_counter() - t0)
    try:
        report = run_fn(record, plan[1] if plan is not None else None)
        return Attempt(True, report, None, _where(), time.perf_counter() - t0)
    except Exception as exc:  # noqa: BLE001  a run's failure is data
        why = "".join(traceback.format_exception_only(exc)).strip()
        return Attempt(False, None, why, _where(), time.perf_counter() - t0)


@dataclass
class Cluster:
    """The Dask client of a campaign, and the local cluster when it made one."""

    client: object
    local: object | None = None

    @classmethod
    def connect(cls, scheduler: str | None = None, workers: int | None = None) -> Cluster:
        """``scheduler`` (``tcp://HOST:8786``): an existing cluster; else a local cluster of
        ``workers`` single-threaded worker processes (default: the core count)."""
        import dask
        from distributed import Client, LocalCluster

        if scheduler:
            return cls(Client(scheduler, timeout="20s"))
        # A worker that dies is a failure of the runs it held, recorded and retried once by
        # execute (the scheduler's own silent re-tries would hide it).
        dask.config.set({"distributed.scheduler.allowed-failures": 0})
        local = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1,
                             processes=True, dashboard_address="127.0.0.1:0", host="127.0.0.1",
                             silence_logs=logging.ERROR)
        return cls(Client(local), local)

    @property
    def dashboard(self) -> str | None:
        return getattr(self.client, "dashboard_link", None)

    @property
    def scheduler_address(self) -> str:
        return self.client.scheduler.address

    @property
    def threads(self) -> int:
        return max(1, sum(self.client.nthreads().values()))

    def close(self) -> None:
        self.client.close()
        if self.local is not None:
            self.local.close()


def base_row(record: dict, *, digest: str, command: str, version: str) -> dict:
    """The run's own columns: ``run.*`` (what it is and how to re-run it) and ``param.*``."""
    row = {"run.id": record["run_id"], "run.kind": record["kind"], "run.fault_class": fault_class(record["fault"]),
           "run.robot": record["robot"], "run.seed": record["seed"], "run.campaign": record["campaign"],
           "run.campaign_digest": digest, "run.command": command, "run.software_version": version}
    params = {k: v for k, v in record.items() if k not in ("run_id", "kind", "robot", "seed", "campaign")}
    row.update(flatten(params, "param"))
    from rtcore import jsonout

    row["run.record"] = jsonout.dumps(record)
    return row


def execute(records: list[dict], *, cluster: Cluster, table: Table, run_fn: Callable, plan_fn: Callable,
            plan_key: Callable[[dict], str | None], row_of: Callable[[dict], dict],
            progress: Callable[[Progress], None] | None = None, in_flight: int | None = None,
            done_ids=frozenset()) -> Progress:
    """Run every record not in ``done_ids`` on ``cluster``, writing a row per run to ``table``.

    ``run_fn(record, plan) -> report`` and ``plan_fn(record) -> plan`` run on the workers
    (module-level functions: Dask sends them by name); ``plan_key(record)`` names the plan a
    run needs (None: none); ``row_of(record)`` is the row's own columns (``base_row``)."""
    from distributed import as_completed

    client = cluster.client
    todo = [r for r in records if r["run_id"] not in done_ids]
    keys = {r["run_id"]: plan_key(r) for r in todo}
    # Runs of one robot next to each other, so that its plan is made once and soon released.
    order = {k: i for i, k in enumerate(dict.fromkeys(keys.values()))}
    todo.sort(key=lambda r: (order[keys[r["run_id"]]], r["run_id"]))
    waiting = {}                                   # plan key -> runs still to finish
    for r in todo:
        if keys[r["run_id"]] is not None:
            waiting[keys[r["run_id"]]] = waiting.get(keys[r["run_id"]], 0) + 1
    plans: dict[str, object] = {}
    state = Progress(total=len(records), skipped=len(records) - len(todo))
    in_flight = in_flight or 2 * cluster.threads + 2
    attempts: dict[int, list[str]] = {}
    futures: dict[object, dict] = {}
    pending = iter(todo)
    queue = as_completed()

    def plan_for(record, retry: bool):
        key = keys[record["run_id"]]
        if key is None:
            return None
        name = f"commission-{key}" + ("-retry" if retry else "")
        if name not in plans:
            plans[name] = client.submit(commission_task, plan_fn, record, key=name, pure=False)
        return plans[name]

    def submit(record, attempt: int):
        plan = plan_for(record, retry=attempt > 0)
        fut = client.submit(run_task, run_fn, record, plan, key=f"run-{record['run_id']}-{attempt}-{time.time_ns()}",
                            pure=False, retries=0)
        futures[fut] = record
        queue.add(fut)

    def release(record):
        key = keys[record["run_id"]]
        if key is None:
            return
        waiting[key] -= 1
        if waiting[key] == 0:
            for name in (f"commission-{key}", f"commission-{key}-retry"):
                plans.pop(name, None)

    def top_up():
        while len(futures) < in_flight:
            record = next(pending, None)
            if record is None:
                return
            submit(record, 0)

    def finish(record, result: Attempt | None, error: str | None):
        rid = record["run_id"]
        errors = attempts.setdefault(rid, [])
        if result is not None and result.ok:
            row = dict(row_of(record), **{"run.status": "ok", "run.attempts": len(errors) + 1,
                                          "run.error": errors[-1] if errors else None})
            row.update({"run.worker": result.worker, "run.wall_s": result.wall_s,
                        "run.finished_at": datetime.datetime.now(datetime.UTC).isoformat()})
            row.update(flatten(result.report))
            table.write_row(row)
            state.done += 1
            release(record)
            return
        errors.append(error if result is None else result.error)
        if len(errors) <= RETRIES:
            state.retried += 1
            submit(record, len(errors))
            return
        row = dict(row_of(record), **{"run.status": "failed", "run.attempts": len(errors),
                                      "run.error": errors[-1], "run.first_error": errors[0],
                                      "run.worker": result.worker if result is not None else None,
                                      "run.finished_at": datetime.datetime.now(datetime.UTC).isoformat()})
        table.write_row(row)
        state.failed += 1
        release(record)

    top_up()
    try:
        for fut in queue:
            record = futures.pop(fut)
            try:
                result, error = fut.result(), None
            except Exception as exc:  # noqa: BLE001  the worker died, or the scheduler gave up
                result, error = None, f"{type(exc).__name__}: {exc}"
            finish(record, result, error)
            fut.release()
            top_up()
            if progress is not None:
                progress(state)
    finally:
        for fut in list(futures):
            fut.cancel()
    return state
