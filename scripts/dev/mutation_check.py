"""Mutation check: do the tests notice a wrong model or an ignored stop rule?

Each mutation is applied to a temporary copy of the package and its tests (never to the
working tree); the tests that should notice it run on the copy, and the script prints which
failed. Every mutation must make at least one test fail; the exit status is 1 otherwise.

    python scripts/dev/mutation_check.py [--show N] [NAME ...]

Mutations:
  pcsm-inverted   PCSM's "all free but last" and "all free" cases swapped (1 <-> 900)
  gsm-sigma       GSM's 1 / (2 sigma^2) written as 1 / sigma
  gap-ignored     the stop rule's gap tolerance ignored
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]  # the checkout (scripts/dev/ is two below it)


@dataclass(frozen=True)
class Mutation:
    name: str
    what: str
    path: str                      # file inside the checkout
    edits: tuple[tuple[str, str], ...]  # (exact text, replacement); each must occur exactly once
    tests: tuple[str, ...]


MODEL_TESTS = ("tests/test_energy_oracle.py", "tests/test_factors.py", "tests/solvers/test_gtsam_oracle.py",
               "tests/solvers/test_dd.py", "tests/solvers/test_bp.py")
MUTATIONS = (
    Mutation("pcsm-inverted", "PCSM: hit-last and all-free energies swapped in the kernels' parameter vector",
             "slam_ogm/model/sensor.py",
             (("p[P_HIT_LAST] = self.e_hit_last", "p[P_HIT_LAST] = self.e_hit_free"),
              ("p[P_HIT_FREE] = self.e_hit_free", "p[P_HIT_FREE] = self.e_hit_last")), MODEL_TESTS),
    Mutation("gsm-sigma", "GSM: 1 / (2 sigma^2) replaced by 1 / sigma", "slam_ogm/model/sensor.py",
             (("p[P_INV2VAR] = 1.0 / (2.0 * self.sigma**2)", "p[P_INV2VAR] = 1.0 / self.sigma"),), MODEL_TESTS),
    Mutation("gap-ignored", "Stop rule: the gap tolerance is never tested", "slam_ogm/solvers/base.py",
             (("gap_tol = self.stop.gap_tol\n", "gap_tol = 0.0  # mutated: ignored\n"),),
             ("tests/solvers/test_dd.py", "tests/solvers/test_srmp.py", "tests/solvers/test_registry.py")),
)

_IGNORE = shutil.ignore_patterns(".git", ".venv", "results", "demo_output", "*.egg-info", ".pytest_cache")


def copy_checkout(dest: Path) -> None:
    """The package and its tests (with numba's caches, mtimes kept, so only the mutated module recompiles)."""
    for name in ("slam_ogm", "tests"):
        shutil.copytree(ROOT / name, dest / name, ignore=_IGNORE, copy_function=shutil.copy2)
    for name in ("pyproject.toml",):
        if (ROOT / name).exists():
            shutil.copy2(ROOT / name, dest / name)


def apply(mutation: Mutation, checkout: Path) -> None:
    path = checkout / mutation.path
    text = path.read_text()
    for old, new in mutation.edits:
        count = text.count(old)
        if count != 1:
            raise SystemExit(f"{mutation.name}: expected {old!r} once in {mutation.path}, found it {count} times "
                             "(the code moved: update this script)")
        text = text.replace(old, new)
    path.write_text(text)


def run_tests(checkout: Path, tests: tuple[str, ...]) -> tuple[int, list[str], float]:
    env = {**os.environ, "PYTHONPATH": str(checkout), "PYTHONDONTWRITEBYTECODE": "1"}
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rf", *tests],
                          cwd=checkout, env=env, capture_output=True, text=True)
    order = {t: i for i, t in enumerate(tests)}  # in the order the mutation lists its test files
    failed = sorted(set(re.findall(r"^FAILED (\S+)", proc.stdout, re.MULTILINE)),
                    key=lambda name: (order.get(name.split("::")[0], len(order)), name))
    return proc.returncode, failed, time.perf_counter() - t0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", help="mutations to run (default all): "
                        + ", ".join(m.name for m in MUTATIONS))
    parser.add_argument("--show", type=int, default=8, help="failed tests listed per mutation (default 8)")
    args = parser.parse_args(argv)
    chosen = [m for m in MUTATIONS if not args.names or m.name in args.names]
    unknown = set(args.names) - {m.name for m in MUTATIONS}
    if unknown:
        parser.error(f"unknown mutation(s): {', '.join(sorted(unknown))}")
    survived = []
    for mutation in chosen:
        with tempfile.TemporaryDirectory(prefix=f"mutant-{mutation.name}-") as tmp:
            checkout = Path(tmp)
            copy_checkout(checkout)
            apply(mutation, checkout)
            code, failed, seconds = run_tests(checkout, mutation.tests)
        verdict = f"caught by {len(failed)} test(s)" if failed else "NOT CAUGHT"
        print(f"{mutation.name}: {mutation.what}\n  ran {' '.join(mutation.tests)} ({seconds:.0f} s): {verdict}")
        for name in failed[:args.show]:
            print(f"    FAILED {name}")
        if len(failed) > args.show:
            print(f"    ... and {len(failed) - args.show} more")
        if not failed:
            survived.append(mutation.name)
            if code not in (0, 1):
                print(f"  (pytest exit status {code}: the run itself failed)")
    print("every mutation was caught" if not survived else f"survived: {', '.join(survived)}")
    return 1 if survived else 0


if __name__ == "__main__":
    raise SystemExit(main())
