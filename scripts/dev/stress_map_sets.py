#!/usr/bin/env python3
"""Map sets under stress: two concurrent writers, and a signal at every step of a save.

    PYTHONPATH=. python scripts/dev/stress_map_sets.py --rounds 200 --cli-rounds 20

Reports how often a map's four files ended as one save's (old or new) and how often as a
mix (or with temp files left): the target is 0 mixed. --cli-rounds also races two real
`slam-ogm map` runs writing one --out prefix (resolutions 0.05 and 0.0501).
"""

import argparse
import signal
import subprocess
import sys
import tempfile
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the checkout: tests/ is not installed

from slam_ogm.app import cli  # noqa: E402
from slam_ogm.core.errors import UserError  # noqa: E402
from slam_ogm.maps import files as mapio  # noqa: E402
from tests.map_sets import consistent, leftovers, race_two_writers, signal_sweep  # noqa: E402


def cli_race(folder: Path, rounds: int) -> Counter:
    log = folder / "sim.log"
    subprocess.run([sys.executable, "-m", "slam_ogm", "simulate", "--seconds", "10", "--out", str(log)], check=True,
                   capture_output=True)
    prefix = folder / "m"
    outcomes: Counter = Counter()
    for _ in range(rounds):
        procs = [subprocess.Popen([sys.executable, "-m", "slam_ogm", "map", str(log), "--resolution", res,
                                   "--out", str(prefix)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
                 for res in ("0.05", "0.0501")]
        codes = [p.wait() for p in procs]
        state = "whole" if consistent(prefix) else "mixed"
        try:
            mapio.load_map(prefix.with_name("m.yaml"))
        except UserError as exc:
            state += f" (load_map: {exc})"
        left = leftovers(folder)
        outcomes[f"{state}, exit {codes}" + (f", leftovers {left}" if left else "")] += 1
    return outcomes


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=200, help="rounds of two concurrent writers (default 200)")
    parser.add_argument("--cli-rounds", type=int, default=0, help="rounds of two 'slam-ogm map' runs (default 0)")
    args = parser.parse_args()
    bad = 0
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for slow in (0.0, 0.01):
            folder = tmp / f"race{slow}"
            folder.mkdir()
            outcomes = race_two_writers(folder, args.rounds, slow=slow)
            bad += sum(v for k, v in outcomes.items() if k not in ("a", "b"))
            print(f"two writers, {args.rounds} rounds, random waits up to {slow * 1000:g} ms before each rename: "
                  + ", ".join(f"{k} {v}" for k, v in outcomes.most_common()))
        previous = cli._handle_termination()
        try:
            for name in ("SIGINT", "SIGTERM", "SIGHUP"):
                folder = tmp / name
                folder.mkdir()
                outcomes = signal_sweep(folder, getattr(signal, name))
                bad += sum(v for k, v in outcomes.items() if k not in ("a", "b"))
                print(f"{name} at each of the {sum(outcomes.values())} steps of a save over an older map: "
                      + ", ".join(f"{'old set' if k == 'a' else 'new set' if k == 'b' else k} {v}"
                                  for k, v in outcomes.most_common()))
        finally:
            for signum, handler in previous.items():
                signal.signal(signum, handler)
        if args.cli_rounds:
            folder = tmp / "cli"
            folder.mkdir()
            outcomes = cli_race(folder, args.cli_rounds)
            bad += sum(v for k, v in outcomes.items() if not k.startswith("whole, exit [0, 0]"))
            print(f"two 'slam-ogm map' runs on one --out, {args.cli_rounds} rounds: "
                  + ", ".join(f"{k} {v}" for k, v in outcomes.most_common()))
    print(f"mixed or unclean: {bad}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
