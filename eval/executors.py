"""Executors: where the routes of a run drive, one route per task.

`LocalExecutor` drives each route in a fresh worker process of this machine, `workers` at a time
(by default one per core); `RayExecutor` submits the same route function, `eval.runner.run_route`,
as Ray tasks of one CPU each, to a Ray instance it starts locally or to a cluster at an address.
Both yield each route's `RouteOutcome` as it finishes and the driver writes it, so the records do
not depend on the executor or the worker count, and a cluster needs no shared file system.

Both isolate failures: a route past its wall-clock budget (plus a grace period) has its process
killed, and a worker process that dies is replaced and its route run once more; either way the
route becomes a `Failed - Simulation crashed` record with the error in its meta, and the run goes on.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import threading
import time
from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from multiprocessing.context import BaseContext
from multiprocessing.process import BaseProcess
from types import ModuleType
from typing import Any, Protocol

from eval.runner import RouteJob, RouteOutcome, run_route, stopped_outcome

logger = logging.getLogger(__name__)

KILL_GRACE_S = 30.0  # past a route's wall budget (which the route checks itself) before it is killed
RETRIES = 1  # times the route of a worker that died runs again before it is recorded as failed
# Imported once by the fork server, so each route's fresh process starts without the imports.
PRELOAD = ("eval.runner", "agent.registry", "agent.expert", "sim.backends.highway")
EXECUTORS = ("local", "ray")
# Ray's raylet gives up after 30 s, which a loaded machine can exceed; starting again usually works.
RAY_START_ATTEMPTS = 2

Queue = deque[tuple[RouteJob, int]]


class ExecutorError(RuntimeError):
    """An executor that cannot be used (Ray not installed, no cluster at the address); one line."""


class Executor(Protocol):
    """Runs route jobs and yields their outcomes in the order they finish."""

    def run(self, jobs: Sequence[RouteJob]) -> Iterator[RouteOutcome]: ...


def default_workers() -> int:
    """The cores this process may use."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def make_executor(kind: str, workers: int | None = None, address: str | None = None) -> Executor:
    """The executor the CLI names: `local` (workers default to the cores) or `ray` (workers default
    to the CPUs of the local instance or the cluster)."""
    if kind == "local":
        if address is not None:
            raise ExecutorError("--ray-address needs --executor ray")
        return LocalExecutor(workers or default_workers())
    if kind == "ray":
        return RayExecutor(address, workers)
    raise ExecutorError(f"unknown executor {kind!r}; allowed: {', '.join(EXECUTORS)}")


def _retry_or_fail(
    job: RouteJob, attempt: int, retries: int, error: str, started: float, queue: Queue
) -> RouteOutcome | None:
    """After a worker died: queue the route again (None) or, out of retries, its failed outcome."""
    if attempt < retries:
        logger.warning("route %s: %s; running it again", job.meta_route_id, error)
        queue.appendleft((job, attempt + 1))
        return None
    return stopped_outcome(job, error, time.monotonic() - started)


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return f"{type(error).__name__}: {text.splitlines()[0]}" if text else type(error).__name__


def _killed_error(job: RouteJob, grace: float) -> str:
    return f"killed after exceeding its wall-clock budget of {job.wall_budget:g} s (+{grace:g} s grace)"


# --------------------------------------------------------------------------------------------
# Local process pool


def _child_main(job: RouteJob, conn: Connection) -> None:
    """A worker process: drive the route and send its outcome; exit if the driver goes away."""
    threading.Thread(target=_exit_when_driver_gone, args=(conn,), daemon=True).start()
    conn.send(run_route(job))


def _exit_when_driver_gone(conn: Connection) -> None:
    # The driver never writes to this pipe: it becomes readable when the driver's end closes,
    # after the driver has read the outcome or because it died (kill -9), so nothing outlives it.
    conn.poll(None)
    os._exit(1)


def _context() -> BaseContext:
    if "forkserver" in multiprocessing.get_all_start_methods():
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload(list(PRELOAD))
        return context
    return multiprocessing.get_context("spawn")


@dataclass(frozen=True)
class _Worker:
    job: RouteJob
    attempt: int
    process: BaseProcess
    conn: Connection
    started: float
    deadline: float

    @classmethod
    def start(cls, context: BaseContext, job: RouteJob, attempt: int, grace: float) -> _Worker:
        ours, theirs = context.Pipe(duplex=True)
        process = context.Process(target=_child_main, args=(job, theirs))
        started = time.monotonic()
        process.start()
        theirs.close()
        return cls(job, attempt, process, ours, started, started + job.wall_budget + grace)

    def collect(self) -> RouteOutcome | None:
        """The outcome the process sent, None if it died without one; the process is gone after."""
        outcome = None
        try:
            if self.conn.poll():
                outcome = self.conn.recv()
        except (EOFError, OSError):
            outcome = None
        self.process.join(timeout=5.0)
        self.stop()
        return outcome

    def stop(self) -> None:
        if self.process.is_alive():
            self.process.kill()
            self.process.join()
        self.conn.close()


@dataclass(frozen=True)
class LocalExecutor:
    """A pool of `workers` processes on this machine, a fresh one per route (from a fork server
    that has the simulator imported, so a route starts in milliseconds and shares no state)."""

    workers: int = field(default_factory=default_workers)
    kill_grace: float = KILL_GRACE_S
    retries: int = RETRIES

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise ExecutorError(f"--workers must be at least 1, not {self.workers}")

    def run(self, jobs: Sequence[RouteJob]) -> Iterator[RouteOutcome]:
        context = _context()
        queue: Queue = deque((job, 0) for job in jobs)
        running: list[_Worker] = []
        try:
            while queue or running:
                while queue and len(running) < self.workers:
                    job, attempt = queue.popleft()
                    running.append(_Worker.start(context, job, attempt, self.kill_grace))
                timeout = max(0.0, min(w.deadline for w in running) - time.monotonic())
                ready = set(wait([h for w in running for h in (w.conn, w.process.sentinel)], timeout))
                for worker in list(running):
                    if worker.conn in ready or worker.process.sentinel in ready:
                        running.remove(worker)
                        outcome = worker.collect()
                        if outcome is None:
                            error = f"worker process died (exit code {worker.process.exitcode})"
                            outcome = _retry_or_fail(
                                worker.job, worker.attempt, self.retries, error, worker.started, queue
                            )
                    elif time.monotonic() >= worker.deadline:
                        running.remove(worker)
                        worker.stop()
                        error = _killed_error(worker.job, self.kill_grace)
                        outcome = stopped_outcome(worker.job, error, time.monotonic() - worker.started)
                    else:
                        continue
                    if outcome is not None:
                        yield outcome
        finally:
            for worker in running:
                worker.stop()


# --------------------------------------------------------------------------------------------
# Ray


def _import_ray() -> ModuleType:
    try:
        import ray
    except ImportError:
        raise ExecutorError(
            "--executor ray needs Ray, which is not installed: pip install 'sparc-sim[ray]'"
        ) from None
    return ray


@dataclass(frozen=True)
class RayExecutor:
    """Ray tasks of one CPU, one route each. address: a running cluster (`auto`, `HOST:6379`,
    `ray://HOST:10001`); None starts a local instance with `workers` CPUs (default: the cores).
    workers: at most that many routes in flight (default: the cluster's CPUs)."""

    address: str | None = None
    workers: int | None = None
    kill_grace: float = KILL_GRACE_S
    retries: int = RETRIES

    def __post_init__(self) -> None:
        _import_ray()
        if self.workers is not None and self.workers < 1:
            raise ExecutorError(f"--workers must be at least 1, not {self.workers}")

    def _init(self, ray: ModuleType) -> None:
        options: dict[str, Any] = {
            "include_dashboard": False,
            "log_to_driver": False,
            "logging_level": logging.WARNING,
        }
        if self.address is None:
            options["num_cpus"] = self.workers or default_workers()
        where = self.address or "a local instance"
        for attempt in range(RAY_START_ATTEMPTS):
            try:
                # "local" starts a fresh instance even when a cluster runs on this machine.
                ray.init(address=self.address or "local", **options)
                return
            except Exception as error:  # noqa: BLE001 - Ray raises bare Exceptions on a slow start
                ray.shutdown()
                if attempt + 1 == RAY_START_ATTEMPTS:
                    raise ExecutorError(f"Ray at {where}: cannot start: {_first_line(error)}") from None
                logger.warning("Ray at %s did not start (%s); trying again", where, _first_line(error))

    def run(self, jobs: Sequence[RouteJob]) -> Iterator[RouteOutcome]:
        ray = _import_ray()
        started_here = not ray.is_initialized()
        if started_here:
            self._init(ray)
        remote = ray.remote(num_cpus=1, max_retries=0)(run_route)
        capacity = self.workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        queue: Queue = deque((job, 0) for job in jobs)
        running: dict[Any, tuple[RouteJob, int, float, float]] = {}  # ref -> job, attempt, start, deadline
        try:
            while queue or running:
                while queue and len(running) < capacity:
                    job, attempt = queue.popleft()
                    now = time.monotonic()
                    running[remote.remote(job)] = (job, attempt, now, now + job.wall_budget + self.kill_grace)
                timeout = max(0.0, min(entry[3] for entry in running.values()) - time.monotonic())
                ready, _ = ray.wait(list(running), num_returns=1, timeout=timeout)
                for ref in ready:
                    job, attempt, started, _ = running.pop(ref)
                    try:
                        outcome = ray.get(ref)
                    except ray.exceptions.RayError as error:
                        text = f"Ray task failed: {_first_line(error)}"
                        outcome = _retry_or_fail(job, attempt, self.retries, text, started, queue)
                    if outcome is not None:
                        yield outcome
                now = time.monotonic()
                for ref, (job, _, started, deadline) in list(running.items()):
                    if now >= deadline:
                        del running[ref]
                        ray.cancel(ref, force=True)
                        yield stopped_outcome(job, _killed_error(job, self.kill_grace), now - started)
        finally:
            for ref in running:
                ray.cancel(ref, force=True)
            if started_here:
                ray.shutdown()
