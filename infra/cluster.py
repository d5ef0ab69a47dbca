"""Running many independent jobs on Dask: a local cluster of processes, or an existing scheduler.

One machine is the default (``--workers N``: a ``distributed.LocalCluster`` of N single-threaded worker processes,
bound to 127.0.0.1, no dashboard); ``--scheduler tcp://HOST:PORT`` hands the same jobs to a cluster someone else runs
(``dask scheduler`` + ``dask worker``, or dask's Kubernetes / HPC deployers). Nothing here schedules: Dask does.

What this module adds on top of ``client.submit``:

- a bounded window of jobs in flight (one per worker thread), so 100 000 jobs never sit in the scheduler at once and
  the client holds only the small result of each finished job;
- one retry per job, for an exception raised by the job or a worker that died under it (``KilledWorker``); the second
  failure is reported, the other jobs go on. The retry of a job whose worker died waits until the scheduler's set
  of workers has been still for :data:`SETTLE_S` and one of them is idle, and goes to that one: when several workers
  die at nearly the same time, a retry is never handed to a worker that is already dying (it would die with it and
  fail a good job). On the local cluster a worker runs one job at a time and the scheduler
  holds no second one (see :data:`WINDOW_PER_THREAD`; ``allowed-failures`` 0), so a worker that dies takes only the job that
  killed it. An external scheduler keeps its own settings (its default retries a killed job three times first);
- local workers end with this process, even when it is killed (``PR_SET_PDEATHSIG``).

Jobs must be plain functions importable on the workers (module-level in an installed package), and return a small
picklable result; bad input is the job's business (it returns an error row), not an exception.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

from distributed import WorkerPlugin

from infra.errors import LogError

#: Jobs in flight per worker thread. One: the scheduler then hands each idle worker exactly one job, so a worker
#: that dies takes only the job it was running (independent jobs are not "root-ish", so the scheduler does not queue
#: them itself: it would place a second one on a busy worker). The cost is one round trip per job (~ms).
WINDOW_PER_THREAD = 1

#: Seconds to wait for an external scheduler and its first worker.
CONNECT_TIMEOUT_S = 10.0

#: A killed job's retry waits until the scheduler's worker set has not changed for this long (every death near the
#: first one is known by then: a local worker's death is seen within milliseconds, its nanny restarts it in ~1 s) ...
SETTLE_S = 0.5
#: ... and gives up, reporting the job failed, when no worker is idle for this long.
NO_WORKER_TIMEOUT_S = 120.0
#: A local worker whose nanny has not brought it back within this long is replaced (Dask's nanny sometimes gives up
#: restarting a worker killed in the same instant as another: measured 1 round in ~15 here).
REVIVE_AFTER_S = 3.0


@dataclass
class JobFailure:
    """A job that failed twice (or whose worker died twice): what is reported in place of its result."""
    key: str
    error: str
    attempts: int


@dataclass
class RunStats:
    done: int = 0
    failed: int = 0
    retried: int = 0
    wall_s: float = 0.0
    workers: int = 0
    failures: list = field(default_factory=list)


def _die_with_parent() -> None:
    """Linux: the kernel ends this worker when the process that started it dies."""
    try:
        import ctypes
        import signal
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)          # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class _DieWithParent(WorkerPlugin):
    """Worker plugin for the local cluster's workers (see :func:`_die_with_parent`); the client's pid is checked once
    armed, in case it died before."""

    name = "hybrid-uav-die-with-parent"

    def __init__(self, parent_pid: int):
        self.parent_pid = parent_pid

    def setup(self, worker):
        _die_with_parent()
        if os.getppid() != self.parent_pid:
            os._exit(1)


class Cluster:
    """``with Cluster(workers=2) as c: c.map(fn, items)``; or ``Cluster(scheduler="tcp://127.0.0.1:8786")``.

    Parameters
    ----------
    workers : local worker processes (default: the CPU count); ignored with ``scheduler``.
    scheduler : address of an existing Dask scheduler.
    dashboard : ``HOST:PORT`` for the local cluster's Dask dashboard (it needs the ``bokeh`` package; without it the
        address serves Dask's page saying so); None (default): no dashboard.
    """

    def __init__(self, workers: int | None = None, scheduler: str | None = None, dashboard: str | None = None):
        if workers is not None and workers < 1:
            raise LogError(None, f"--workers must be at least 1, got {workers}")
        self.workers = workers or os.cpu_count() or 1
        self.scheduler = scheduler
        self.dashboard = dashboard          # HOST:PORT of the local cluster's dashboard; None: none
        self.client = None
        self._cluster = None

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> "Cluster":
        import logging

        import dask
        import distributed

        for name in ("distributed", "distributed.scheduler", "distributed.worker", "distributed.nanny",
                     "distributed.core", "distributed.comm"):
            logging.getLogger(name).setLevel(logging.CRITICAL)
        if self.scheduler:
            try:
                self.client = distributed.Client(self.scheduler, timeout=CONNECT_TIMEOUT_S)
                self.client.wait_for_workers(1, timeout=CONNECT_TIMEOUT_S)
            except (OSError, TimeoutError, ValueError) as e:
                self.close()
                raise LogError(None, f"--scheduler {self.scheduler}: cannot reach it or it has no workers "
                                     f"({type(e).__name__}: {str(e)[:80]})") from None
            return self
        with dask.config.set({"distributed.scheduler.allowed-failures": 0,
                              # the nanny's default (65536) makes glibc hand memory back after every free: 18x the
                              # page faults and +0.2-0.5 s per 2-h log (bench_fleet); None leaves the user's own
                              "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
                              "distributed.admin.system-monitor.gil.enabled": False}):
            self._cluster = distributed.LocalCluster(
                n_workers=self.workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                dashboard_address=None, silence_logs=logging.CRITICAL,
                # without a dashboard, the scheduler's HTTP server (health, metrics) would still take 8787 if free
                scheduler_kwargs={"dashboard": self.dashboard is not None,
                                  "dashboard_address": self.dashboard or "127.0.0.1:0"})
            self.client = distributed.Client(self._cluster)
            self.client.register_plugin(_DieWithParent(os.getpid()))
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        for obj in (self.client, self._cluster):
            if obj is not None:
                try:
                    obj.close()
                except Exception:       # closing after an interrupt: the processes go with us anyway
                    pass
        self.client = self._cluster = None

    def revive_local_workers(self) -> int:
        """On the local cluster, replace the workers that are gone and were not restarted (their nanny has no live
        process); returns how many were replaced. An external scheduler's workers are its own business (0)."""
        cl = self._cluster
        if cl is None:
            return 0
        dead = [name for name, w in list(cl.workers.items())
                if getattr(w, "process", None) is None or not w.process.is_alive()]
        for name in dead:
            cl.worker_spec.pop(name, None)
        if dead:
            cl.scale(self.workers)        # new names: the dead ones are closed, fresh ones started
        return len(dead)

    def _whole(self) -> None:
        """The local cluster at its size before a run: workers still restarting get :data:`REVIVE_AFTER_S`, then
        those whose nanny gave up are replaced (and waited for, briefly: a run also goes on with fewer)."""
        if self._cluster is None or len(self.client.nthreads()) >= self.workers:
            return
        try:
            self.client.wait_for_workers(self.workers, timeout=REVIVE_AFTER_S)
            return
        except Exception:               # TimeoutError / WorkerStartTimeoutError, by distributed version
            pass
        if self.revive_local_workers():
            try:
                self.client.wait_for_workers(self.workers, timeout=CONNECT_TIMEOUT_S)
            except Exception:
                pass

    # ------------------------------------------------------------------ running
    def map(self, fn: Callable, items: Iterable[tuple[str, tuple]], on_result: Callable[[str, Any], None],
            retries: int = 1) -> RunStats:
        """Run ``fn(*args)`` for every ``(key, args)`` of ``items``; ``on_result(key, result)`` in the client as each
        finishes (in completion order), ``on_result(key, JobFailure)`` for a job that failed ``retries + 1`` times.

        Keys must be unique; they name the job in Dask and in the failure report.
        """
        from distributed import as_completed

        t0 = time.perf_counter()
        self._whole()
        stats = RunStats(workers=len(self.client.nthreads()))
        pending = iter(items)
        args_of: dict[str, tuple] = {}
        attempts: dict[str, int] = {}
        ac = as_completed()

        def submit(key: str, args: tuple, worker: str | None = None) -> None:
            n = attempts.get(key, 0) + 1
            attempts[key] = n
            args_of[key] = args
            where = {} if worker is None else {"workers": [worker], "allow_other_workers": True}
            ac.add(self.client.submit(fn, *args, key=f"{key}#{n}", pure=False, retries=0, **where))

        held: list[str] = []           # killed jobs waiting for a settled cluster with an idle worker
        settle = {"workers": frozenset(self.client.nthreads()), "since": time.monotonic(), "held_since": None}

        def fail(key: str, error: str) -> None:
            stats.failed += 1
            args_of.pop(key, None)
            failure = JobFailure(key, error, attempts[key])
            stats.failures.append(failure)
            on_result(key, failure)

        def release_held() -> None:
            now = time.monotonic()
            workers = frozenset(self.client.nthreads())
            if workers != settle["workers"]:
                settle["workers"], settle["since"] = workers, now
            if self._cluster is not None and len(workers) < self.workers and \
                    now - settle["since"] >= REVIVE_AFTER_S and now - settle.get("revived", 0.0) >= REVIVE_AFTER_S:
                settle["revived"] = now
                self.revive_local_workers()
            if workers and now - settle["since"] >= SETTLE_S:
                busy = self.client.processing()
                for w in sorted(workers):
                    if not held:
                        break
                    if not busy.get(w):
                        stats.retried += 1
                        key = held.pop(0)
                        submit(key, args_of[key], w)
            if held and now - settle["held_since"] > NO_WORKER_TIMEOUT_S:
                while held:
                    fail(held.pop(0), f"its worker process died and no worker was free to retry it on within "
                                      f"{NO_WORKER_TIMEOUT_S:g} s")
            if not held:
                settle["held_since"] = None

        def top_up() -> None:
            # the window follows the workers alive now: while a dead one restarts, the others are not doubled up
            window = max(1, WINDOW_PER_THREAD * sum(self.client.nthreads().values()))
            while ac.count() < window:
                try:
                    key, args = next(pending)
                except StopIteration:
                    return
                if key in attempts:
                    raise ValueError(f"duplicate job key {key!r}")
                submit(key, args)

        top_up()
        while not ac.is_empty() or held:
            if held:                   # poll: the held retries are released between results
                release_held()
                batch = ac.next_batch(block=False) if not ac.is_empty() else []
                if not batch:
                    time.sleep(0.02)
                    continue
            else:
                batch = [next(ac)]
            for fut in batch:
                key = fut.key.rsplit("#", 1)[0]
                if fut.status == "finished":
                    result = fut.result()
                    stats.done += 1
                    args_of.pop(key, None)
                    on_result(key, result)
                else:
                    try:
                        exc = fut.exception()
                    except Exception as e:          # the future itself could not be read back
                        exc = e
                    if attempts[key] > retries:
                        fail(key, describe_job_failure(exc))
                    elif type(exc).__name__ == "KilledWorker":
                        held.append(key)            # retried once the cluster has settled (see SETTLE_S)
                        if settle["held_since"] is None:
                            settle["held_since"] = time.monotonic()
                    else:
                        stats.retried += 1
                        submit(key, args_of[key])
                fut.release()
            top_up()
        stats.wall_s = time.perf_counter() - t0
        return stats


def describe_job_failure(exc: BaseException | None) -> str:
    """The one line a failed job's row reports: the exception's type and first line (160 characters at most), or
    what a lost worker means in words."""
    if exc is None:
        return "unknown failure"
    name = type(exc).__name__
    if name == "KilledWorker":
        return "its worker process died while running it (twice)"
    return f"{name}: {str(exc).splitlines()[0][:160] if str(exc) else ''}".rstrip(": ")


class Progress:
    """A tqdm bar on a terminal; otherwise one plain line per finished job (``every`` lines at most per second)."""

    def __init__(self, total: int, label: str, stream=None, enabled: bool = True):
        import sys
        self.stream = stream or sys.stderr
        self.total, self.label, self.enabled = total, label, enabled
        self.n = 0
        self.bar = None
        if enabled and hasattr(self.stream, "isatty") and self.stream.isatty():
            from tqdm import tqdm
            self.bar = tqdm(total=total, desc=label, file=self.stream, unit="job", dynamic_ncols=True)

    def step(self, key: str, status: str) -> None:
        self.n += 1
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.set_postfix_str(f"{os.path.basename(key)} {status}", refresh=False)
            self.bar.update(1)
        else:
            self.stream.write(f"{self.label}: [{self.n}/{self.total}] {key} {status}\n")
            self.stream.flush()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
