#!/usr/bin/env python3
"""Where the online mapper's loop-closure updates spend their time, profiled inside a real online run.

    PYTHONPATH=. python scripts/dev/profile_closures.py cave_20min [--share 0.4] [--after 4000] [--top 30] \
        [--budget 120] [--sort cumulative]

Runs the online benchmark of one log (`slam-ogm bench --online-only --online-logs LOG`: the offline
run, then the online run with cold rebuilds at up to three closures) and wraps every update that
re-traces at least --share of the scans, once more than --after scans are in, in cProfile: it prints
the update's CPU seconds and its functions by their own time (--sort cumulative: with their callees'),
and how many sweeps its solve made. The profile's clock is the process's CPU time, every thread's, as
the bench's figures count it: a parallel kernel on two cores shows twice its wall time, and a serial
numpy step while a kernel's idle thread spins (see slam_ogm/__init__.py) shows the spinning too. The
bench's own figures go to --json (default: a temporary file, so that no recorded bench.json is
overwritten).

--budget: the bench's (`bench --budget`, default 30 s), of which each update's solve gets a tenth of wall-clock
time: on a machine shared with other jobs 3 s can stop a closure's update after one of its three sweeps (the
20-minute run's 54 % closure, load 8 on 2 cores: 15 % above the cold rebuild's energy against 0.01 % unloaded),
so pass 120 there; the solves that converge stop before it.

Why inside the run: an update's cost on this project's machine depends on the memory it finds (first
touches of memory the host took back cost ~4 ms a MB), and a mapper pickled at a closure and replayed
elsewhere does not keep it: numpy pickles a view as an array of its own, so after unpickling the graph's
arrays are no longer the starts of the mapper's buffers, and the replayed update traced and spliced in
5.4 CPU s what took 2.3 in the run (the 20-minute run's 54 % closure: 0.38-0.40 of a cold rebuild against
0.22).
"""

import argparse
import cProfile
import io
import pstats
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from slam_ogm.app import cli  # noqa: E402
from slam_ogm.mapping import online as online_mapper  # noqa: E402

LOGS = ("cave", "intel", "cave_20min", "cave_5min")


def profile_updates(share: float, after: int, top: int, sort: str = "tottime") -> None:
    """Wrap OnlineMapper.update: the warm updates that move at least `share` of the scans are profiled."""
    update = online_mapper.OnlineMapper.update

    def profiled(self, values, *, full=False):
        if self._result is None or full or self.n_scans <= after:
            return update(self, values, full=full)
        moved = self.moved(self.sensor_poses(values))
        if moved.mean() < share or moved.all():
            return update(self, values, full=full)
        profile = cProfile.Profile(time.process_time)
        cpu = time.process_time()
        profile.enable()
        try:
            return update(self, values, full=full)
        finally:
            profile.disable()
            text = io.StringIO()
            pstats.Stats(profile, stream=text).sort_stats(sort).print_stats(top)
            sweeps = self._result.info.get("iterations") if self._result is not None else None
            print(f"=== update at {self.n_scans} scans, {moved.mean():.0%} of them moved: "
                  f"{time.process_time() - cpu:.2f} CPU s, {sweeps} sweeps\n{text.getvalue()}", flush=True)

    online_mapper.OnlineMapper.update = profiled


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("log", choices=LOGS, help="the online benchmark's log")
    parser.add_argument("--share", type=float, default=0.4,
                        help="profile updates that re-trace at least this share of the scans (default 0.4)")
    parser.add_argument("--after", type=int, default=0, help="only once more than this many scans are in (default 0)")
    parser.add_argument("--top", type=int, default=30, help="functions listed per update (default 30)")
    parser.add_argument("--sort", choices=("tottime", "cumulative"), default="tottime",
                        help="order the functions by their own CPU time or with their callees' (default tottime)")
    parser.add_argument("--budget", type=float, default=30.0,
                        help="the bench's budget (s): each update's solve gets a tenth of it (default 30)")
    parser.add_argument("--json", type=Path, default=None,
                        help="where the bench writes its figures (default: a temporary file)")
    args = parser.parse_args(argv)
    if not 0.0 < args.share <= 1.0:
        parser.error(f"--share must be a share of the scans in (0, 1], got {args.share}")
    if args.top < 1 or args.after < 0:
        parser.error("--top must be at least 1 and --after at least 0")
    profile_updates(args.share, args.after, args.top, args.sort)
    with tempfile.TemporaryDirectory() as tmp:
        out = args.json if args.json is not None else Path(tmp) / "bench.json"
        return cli.main(["bench", "--online-only", "--online-logs", args.log, "--budget", str(args.budget),
                         "--json", str(out)])


if __name__ == "__main__":
    sys.exit(main())
