#!/usr/bin/env python3
"""Fuzz every reader of user files (logs, trajectories, map YAML/PGM/PNG/NPZ) with seeded mangled inputs.

    PYTHONPATH=. python scripts/dev/fuzz.py --cases 10000 --seed 1

Prints counts by outcome and by kind; a failure is anything but a result or a one-line
UserError (another exception, a warning such as numpy's RuntimeWarning, a hang). Replay
one case with --only INDEX. Exit status 1 when there was a failure.
"""

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the checkout: tests/ is not installed

from tests.fuzzing import CASE_SECONDS, run_cases  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", type=int, default=10_000, help="number of cases (default 10000)")
    parser.add_argument("--seed", type=int, default=1, help="seed (default 1)")
    parser.add_argument("--only", type=int, nargs="+", help="replay these case indices")
    args = parser.parse_args()
    indices = args.only or range(args.cases)
    t0 = time.perf_counter()

    def progress(report):
        if report.n_cases % 1000 == 0:
            print(f"  {report.n_cases} cases, {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)

    with tempfile.TemporaryDirectory() as tmp:
        report = run_cases(args.seed, indices, Path(tmp), progress=progress)
    print(f"{report.n_cases} cases (seed {args.seed}) in {time.perf_counter() - t0:.0f} s; "
          f"a case over {CASE_SECONDS:g} s counts as a hang")
    print("outcome counts: " + ", ".join(f"{k} {v}" for k, v in report.counts.most_common()))
    for kind, counts in report.by_kind.items():
        print(f"  {kind}: " + ", ".join(f"{k} {v}" for k, v in counts.most_common()))
    for outcome, examples in report.examples.items():
        print(f"FAILURE {outcome}:")
        for kind, index, detail in examples:
            print(f"  case {index} ({kind}): replay with --seed {args.seed} --only {index}\n    "
                  + detail.strip().replace("\n", "\n    "))
    return 1 if report.failures else 0


if __name__ == "__main__":
    sys.exit(main())
