"""Sweep throughput: routes per minute on the local pool and on local Ray, 1 and 2 workers, and each
executor's overhead per route against calling the route function directly.

The same N short routes (StaticCutIn, 100 m, the expert, distinct gaps) run: directly (`run_route`
in this process, then the record written, after one warm-up route that pays the imports), on
`LocalExecutor` with 1 and 2 workers, and on a local Ray instance with 1 and 2 tasks in flight. One-off
costs (the fork server's imports, Ray's start and its workers' first imports) are timed apart, since
they are paid once per sweep, not per route. Overhead per route = (workers x wall - the time the routes
themselves measured inside `run_route`) / N: the worker-seconds each route costs beyond its own drive,
which is robust to the load of a shared machine changing between rows (routes/min is not).

    python bench/sweep.py [--routes 8] [--no-ray]
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import tempfile
import time
from collections.abc import Callable, Iterable
from pathlib import Path

# The repository first: bench/agent.py would otherwise shadow the agent package.
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agent.registry import make_agent  # noqa: E402
from bench.machine import describe  # noqa: E402
from eval.executors import LocalExecutor, RayExecutor  # noqa: E402
from eval.runner import RouteJob, RouteOutcome, run_route, write_outcome  # noqa: E402
from eval.sweep import sweep_jobs  # noqa: E402
from scenarios.sweep import SweepSpec  # noqa: E402


def jobs_for(count: int, run_dir: Path, tag: str) -> list[RouteJob]:
    """count routes of one sweep; `tag` names the sweep so warm-up routes differ from timed ones."""
    spec = SweepSpec.model_validate(
        {
            "name": f"bench_{tag}",
            "type": "StaticCutIn",
            "base": {"road": {"length": 100.0}},
            "axes": [
                {
                    "name": "gap",
                    "target": "params.trigger_distance",
                    "offset": 6.15,
                    "range": {"start": 2.0, "stop": 2.0 + 0.5 * (count - 1), "step": 0.5},
                },
                {"target": "params.cut_speed", "values": [8.0]},
            ],
        }
    )
    return sweep_jobs(spec, run_dir, functools.partial(make_agent, "expert"))


def timed(run: Callable[[], Iterable[RouteOutcome]], run_dir: Path) -> tuple[float, float]:
    """Wall time of the run (records written as they come) and the routes' own time inside it."""
    start = time.perf_counter()
    inside = 0.0
    for outcome in run():
        write_outcome(run_dir, outcome)
        inside += outcome.wall_time
    return time.perf_counter() - start, inside


def direct(jobs: list[RouteJob]) -> Iterable[RouteOutcome]:
    return (run_route(job) for job in jobs)


HEADER = ("executor", "workers", "wall s", "routes/min", "vs direct", "overhead/route s")


def row(cells: tuple[object, ...]) -> str:
    return "{:<30} {:>7} {:>7} {:>10} {:>9} {:>16}".format(*cells)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--routes", type=int, default=8)
    parser.add_argument("--no-ray", action="store_true", help="skip the Ray rows")
    args = parser.parse_args()
    print(describe())
    n = args.routes
    rows: list[tuple[str, int, float, float]] = []
    one_off: list[str] = []
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp)
        timed(lambda: direct(jobs_for(1, run_dir, "warm")), run_dir)
        jobs = jobs_for(n, run_dir, "timed")
        rows.append(("direct (run_route in-process)", 1, *timed(lambda: direct(jobs), run_dir)))
        start, _ = timed(lambda: LocalExecutor(1).run(jobs_for(1, run_dir, "forkwarm")), run_dir)
        one_off.append(f"fork server start + 1 route {start:.1f} s")
        for workers in (1, 2):
            rows.append(
                ("local pool", workers, *timed(lambda w=workers: LocalExecutor(w).run(jobs), run_dir))
            )
        if not args.no_ray:
            import ray

            t0 = time.perf_counter()
            ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
            one_off.append(f"Ray local start {time.perf_counter() - t0:.1f} s")
            warm, _ = timed(lambda: RayExecutor(workers=2).run(jobs_for(2, run_dir, "raywarm")), run_dir)
            one_off.append(f"Ray workers' imports + 2 routes in parallel {warm:.1f} s")
            for workers in (1, 2):
                rows.append(
                    (
                        "ray (local)",
                        workers,
                        *timed(lambda w=workers: RayExecutor(workers=w).run(jobs), run_dir),
                    )
                )
            ray.shutdown()
    base = rows[0][2]
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    print(f"{n} routes of StaticCutIn, 100 m, expert; {os.cpu_count()} cores, load average {load}")
    print(row(HEADER))
    for name, workers, wall, inside in rows:
        # worker-seconds not spent inside a route, per route
        overhead = (workers * wall - inside) / n
        print(
            row(
                (
                    name,
                    workers,
                    f"{wall:.1f}",
                    f"{60 * n / wall:.1f}",
                    f"{base / wall:.2f}x",
                    f"{overhead:.2f}",
                )
            )
        )
    print(f"mean time inside a route: {sum(r[3] for r in rows) / (n * len(rows)):.2f} s")
    print("one-off: " + "; ".join(one_off))


if __name__ == "__main__":
    main()
