"""Recording overhead: one route driven by an agent with and without a rerun recording, alternately.

The same route (same seed, same agent) runs unrecorded and recorded in turn, `--repeats` times each, in
this process; the overhead is the median recorded wall time over the median unrecorded one, minus one.
Alternating the two puts them under the same load on a shared machine. The goal (issue 8): at most 20 %
with the small SpaRC-AD agent, whose observations already carry the camera images the recording stores.

    python bench/recording.py [--agent sparcad] [--route smoke_cut_in] [--repeats 2]
"""

from __future__ import annotations

import argparse
import functools
import statistics
import sys
import tempfile
import time
from pathlib import Path

# The repository first: bench/agent.py would otherwise shadow the agent package.
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agent.registry import make_agent  # noqa: E402
from bench.machine import describe  # noqa: E402
from eval.cli import resolve_suite  # noqa: E402
from eval.runner import RouteJob, run_route  # noqa: E402


def timed_route(agent: str, route: str, record: bool, work: Path) -> tuple[float, int]:
    suite = resolve_suite("smoke")
    spec = next(s for s in suite.routes if s.route_id == route)
    run_dir = Path(tempfile.mkdtemp(dir=work))
    job = RouteJob(
        index=0,
        spec=spec,
        suite_seed=suite.seed,
        repetition=0,
        run_dir=run_dir,
        agent_factory=functools.partial(make_agent, agent, None),
        record_dir=run_dir / "rec" if record else None,
    )
    start = time.perf_counter()
    outcome = run_route(job)
    wall = time.perf_counter() - start
    size = sum(f.stat().st_size for f in (run_dir / "rec").glob("*.rrd")) if record else 0
    if outcome.record is None:
        raise SystemExit(f"route {route} did not finish: {outcome}")
    return wall, size


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--agent", default="sparcad")
    parser.add_argument("--route", default="smoke_cut_in", help="a route id of the smoke suite")
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    print(describe())
    plain, recorded, sizes = [], [], []
    with tempfile.TemporaryDirectory() as work:
        for _ in range(args.repeats):
            plain.append(timed_route(args.agent, args.route, False, Path(work))[0])
            wall, size = timed_route(args.agent, args.route, True, Path(work))
            recorded.append(wall)
            sizes.append(size)
    base, rec = statistics.median(plain), statistics.median(recorded)
    print("| agent | route | unrecorded s | recorded s | overhead | .rrd MB |")
    print("|---|---|---|---|---|---|")
    print(
        f"| {args.agent} | {args.route} | {base:.1f} | {rec:.1f} | {100 * (rec / base - 1):+.1f} % "
        f"| {statistics.median(sizes) / 2**20:.1f} |"
    )


if __name__ == "__main__":
    main()
