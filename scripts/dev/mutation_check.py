"""Mutation check: do the tests notice a wrong model term, reader rule, record field or calibration step?

Each mutation is applied to a temporary copy of the package and its tests (never to the working
tree); the test files that should notice it run on the copy, and the script prints the test that
failed. Every mutation must make at least one test fail; the exit status is 1 otherwise.

    python scripts/dev/mutation_check.py [--all-failures] [--no-baseline] [--list] [--patterns] [NAME ...]

Mutations are found by content, not by line or module: each edit names a file or folder of the
package and an exact text that must occur once there (modules get split and moved; a pattern that
no longer matches stops the script with "mutation X: pattern not found in FILE", before any test
runs, so that a moved piece of code can never pass as caught).

A run stops at the first failing test (pytest -x) unless --all-failures. The tests that caught
something are then run once on an unmutated copy: a test that fails there too caught nothing, and
the mutations it was credited with are run again without any test of their files that fails on the
unmutated copy (--no-baseline skips this).

The copy always sits at one path (numba names its cache folders after the source's path), and the
package keys numba's cache by a hash of its sources, so a mutant compiles its kernels afresh. A mutant
whose kernels cannot differ from the unmutated tree's starts from the tree's cache instead (a module
no kernel reads from: no kernel in it that another module's kernel inlines, no constant a kernel
bakes in), and leaves what it compiled there for the next one.
"""

from __future__ import annotations

import argparse
import ast
import fcntl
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
WORK = Path(tempfile.gettempdir()) / "slam_ogm-mutation-check"
CHECKOUT = WORK / "checkout"  # every copy here: numba's cache folders are named after the source's path
NUMBA_BASE = WORK / "numba"   # the runs' NUMBA_CACHE_DIR; the package adds a folder per hash of its sources


@dataclass(frozen=True)
class Mutation:
    name: str
    what: str
    where: str                          # a file or folder of the checkout: the edits are looked for there
    edits: tuple[tuple[str, str], ...]  # (exact text, replacement); each must occur exactly once under `where`
    tests: tuple[str, ...]              # test files (or node ids) that should catch it, the fastest first


def m(name: str, what: str, where: str, edits, tests) -> Mutation:
    edits = (edits,) if isinstance(edits[0], str) else tuple(edits)
    return Mutation(name, what, where, edits, tuple(tests))


MODEL = "slam_ogm/model"
READER = "slam_ogm/io/carmen"
MAPPING = "slam_ogm/mapping"
BEAM_TESTS = ("tests/test_beam_model.py", "tests/test_energy_oracle.py", "tests/test_factors.py")
MODEL_TESTS = ("tests/test_energy_oracle.py", "tests/test_factors.py", "tests/test_beam_model.py",
               "tests/solvers/test_gtsam_oracle.py")
READER_TESTS = ("tests/datasets/test_carmen.py", "tests/datasets/test_no_return.py")
RECORD_TESTS = ("tests/test_maprecord.py",)
CALIBRATION_TESTS = ("tests/test_calibrate.py",)
NOISE_TESTS = ("tests/test_noise.py",)
CHOICE_TESTS = ("tests/test_selection.py",)
PROBABILITY_TESTS = ("tests/test_probability.py", "tests/test_auc.py")

MUTATIONS = (
    # --- the paper's models: each term of PCSM (eq. 26) and GSM (eq. 25) ---------------------------------
    m("pcsm-inverted", "PCSM: hit-last and all-free energies swapped in the kernels' parameter vector", MODEL,
      [("p[P_HIT_LAST] = self.e_hit_last", "p[P_HIT_LAST] = self.e_hit_free"),
       ("p[P_HIT_FREE] = self.e_hit_free", "p[P_HIT_FREE] = self.e_hit_last")], MODEL_TESTS),
    m("pcsm-other", "PCSM: the 'otherwise' pattern costs the all-free energy", MODEL,
      ("p[P_OTHER] = self.e_other", "p[P_OTHER] = self.e_hit_free"), MODEL_TESTS),
    m("pcsm-miss-free", "PCSM: a no-return ray with every cell free costs a return's all-free energy", MODEL,
      ("p[P_MISS_FREE] = self.e_miss_free", "p[P_MISS_FREE] = self.e_hit_free"), MODEL_TESTS),
    m("pcsm-last-without-return", "PCSM: a no-return ray's last cell gets the 'all free but last' energy", MODEL,
      [("    if hit and n > 0:\n        g[n - 1] = params[P_HIT_LAST]", "    if n > 0:\n        g[n - 1] = params[P_HIT_LAST]"),
       ("    if hit and m == n - 1:\n        return params[P_HIT_LAST]", "    if m == n - 1:\n        return params[P_HIT_LAST]")],
      MODEL_TESTS),
    m("gsm-sigma", "GSM: 1 / (2 sigma^2) replaced by 1 / sigma", MODEL,
      ("p[P_INV2VAR] = 1.0 / (2.0 * self.sigma**2)", "p[P_INV2VAR] = 1.0 / self.sigma"), MODEL_TESTS),
    m("gsm-lognorm", "GSM: the normal's log(sqrt(2 pi) sigma) written log(sigma)", MODEL,
      ("p[P_LOGNORM] = np.log(np.sqrt(2.0 * np.pi) * self.sigma)", "p[P_LOGNORM] = np.log(self.sigma)"), MODEL_TESTS),
    m("gsm-free-swapped", "GSM: all-free costs of a return and of a no-return swapped", MODEL,
      ("return params[P_GSM_FREE] if hit else params[P_LOGNORM]", "return params[P_LOGNORM] if hit else params[P_GSM_FREE]"),
      MODEL_TESTS),
    # --- the beam model: each term of its mixture -------------------------------------------------------
    m("beam-weights-unnormalised", "beam: the mixture's weights used as given, not normalised to sum 1", MODEL,
      ("total = model.w_hit + model.w_short + model.w_max + model.w_rand", "total = 1.0"), BEAM_TESTS),
    m("beam-hit-density", "beam hit (normal): the density lacks its 1 / sigma", MODEL,
      ("p += params[P_B_HIT] * 0.3989422804014327 * np.exp(-0.5 * e * e / s2) / np.sqrt(s2)",
       "p += params[P_B_HIT] * 0.3989422804014327 * np.exp(-0.5 * e * e / s2)"), BEAM_TESTS),
    m("beam-hit-scale", "beam hit: hit_scale not applied to sigma1", MODEL,
      ("p[P_B_SIGMA1] = model.hit_scale * model.sigma1", "p[P_B_SIGMA1] = model.sigma1"), BEAM_TESTS),
    m("beam-cell-term", "beam hit: the cell term left out of the width", MODEL,
      ("p[P_B_CELL2] = (model.cell_sigma * res) ** 2", "p[P_B_CELL2] = 0.0"), BEAM_TESTS),
    m("beam-chord-hit", "beam hit (chord): the chord's uniform not divided by the chord's length", MODEL,
      ("p += params[P_B_HIT] * inside / max(2.0 * half, params[P_B_CHORD_MIN])", "p += params[P_B_HIT] * inside"),
      BEAM_TESTS),
    m("beam-short-side", "beam short: a reading counted short of a cell that lies before it", MODEL,
      ("        if e < 0.0:\n            p += params[P_B_SHORT]", "        if e > 0.0:\n            p += params[P_B_SHORT]"),
      BEAM_TESTS),
    m("beam-short-rate", "beam short: lambda e^(-lambda z) without its lambda", MODEL,
      ("p[P_B_SHORT] = w_short * model.lambda_short", "p[P_B_SHORT] = w_short"), BEAM_TESTS),
    m("beam-max-all-free", "beam max: a return with every cell free lacks the max term", MODEL,
      ("p += params[P_B_MAX] * np.exp(-0.5 * u * u) / (2.5066282746310002 * s)", "p += 0.0"), BEAM_TESTS),
    m("beam-max-no-return", "beam max: a no-return ray, all free, costs -log w_hit (w_max forgotten)", MODEL,
      ("p[P_B_MISS_FREE] = -np.log(w_hit + w_max) + p[P_B_OFFSET]", "p[P_B_MISS_FREE] = -np.log(w_hit) + p[P_B_OFFSET]"),
      BEAM_TESTS),
    m("beam-no-return-tail", "beam: a no-return's hit read past z_max takes the lower tail, not the upper", MODEL,
      ("math.erfc(e / np.sqrt(2.0 * s2))", "math.erfc(-e / np.sqrt(2.0 * s2))"), BEAM_TESTS),
    m("beam-rand-density", "beam random: w_rand not divided by z_max", MODEL,
      ("p[P_B_RANDD] = w_rand / z_max", "p[P_B_RANDD] = w_rand"), BEAM_TESTS),
    m("beam-rand-pass", "beam random: a cell far before the reading costs -log w_rand (z_max forgotten)", MODEL,
      ("p[P_B_PASS] = -np.log(w_rand / z_max) + p[P_B_OFFSET]", "p[P_B_PASS] = -np.log(w_rand) + p[P_B_OFFSET]"),
      BEAM_TESTS),
    m("beam-offset", "beam: energies without the log of the bound on p (negative where p > 1)", MODEL,
      ("p[P_B_OFFSET] = max(float(np.log(min(top, 1e300))), 0.0)", "p[P_B_OFFSET] = 0.0"), BEAM_TESTS),
    # --- the CARMEN reader: each rule it applies ----------------------------------------------------------
    m("no-return-spread-0.32", "no-return detection: the cluster's spread limit 0.16 -> 0.32 m", READER,
      ("NO_RETURN_SPREAD = 0.16", "NO_RETURN_SPREAD = 0.32"), READER_TESTS),
    m("no-return-spread-1.0", "no-return detection: the cluster's spread limit 0.16 -> 1.0 m", READER,
      ("NO_RETURN_SPREAD = 0.16", "NO_RETURN_SPREAD = 1.0"), READER_TESTS),
    m("no-return-separation", "no-return detection: a cluster 1x, not 5x, as dense as the metre below", READER,
      ("_MIN_SEPARATION = 5.0", "_MIN_SEPARATION = 1.0"), READER_TESTS),
    m("max-range-param", "max range: the PARAM is ignored", READER,
      ("elif param_name is not None and (cluster is None", "elif False and (cluster is None"), READER_TESTS),
    m("max-range-message", "max range: ROBOTLASER/RAWLASER's max_range field is ignored", READER,
      ("elif message_max is not None:", "elif False:"), READER_TESTS),
    m("max-range-longest", "max range from nothing: the longest reading itself, which makes it a no-return", READER,
      ("chosen = float(np.nextafter(np.float32(finite.max()), np.float32(np.inf)))", "chosen = float(finite.max())"),
      READER_TESTS),
    m("angle-spacing-auto", "FLASER angles: 'auto' picks n-1 for 180/360 beams and n otherwise", READER,
      ('spacing = "n" if n in (180, 360) else "n-1"', 'spacing = "n-1" if n in (180, 360) else "n"'), READER_TESTS),
    m("angle-spacing-divisions", "FLASER angles: 180 / n whatever the spacing", READER,
      ('divisions = n if spacing == "n" or n == 1 else n - 1', "divisions = n"), READER_TESTS),
    m("angle-writer-params", "FLASER angles: the writer's start/resolution PARAMs are ignored", READER,
      ('if spacing == "auto" and isinstance(start, float) and isinstance(step, float):', "if False:"), READER_TESTS),
    m("offset-forward", "laser offset: the forward offset applied backwards", READER,
      ("robot[:, 0] + dx * c - dy * s", "robot[:, 0] - dx * c - dy * s"), READER_TESTS),
    m("offset-side", "laser offset: the side offset to the right, not the left", READER,
      ("robot[:, 1] + dx * s + dy * c", "robot[:, 1] + dx * s - dy * c"), READER_TESTS),
    m("offset-angle", "laser offset: the angular offset is not added", READER,
      ("robot[:, 2] + dth]", "robot[:, 2]]"), READER_TESTS),
    m("offset-corrected", "laser offset: a corrected log's poses moved by its mounting PARAMs", READER,
      ("if corrected and forward is None:", "if False:"), READER_TESTS),
    m("malformed-length", "malformed lines: a FLASER line's field count is not checked", READER,
      ("_check_length(fields, n + 11, tag)", "len(fields)"), READER_TESTS),
    m("malformed-finite", "malformed lines: NaN and inf accepted where a finite number is needed", READER,
      ("if not all(map(math.isfinite, values.tolist())):", "if False:"), READER_TESTS),
    m("malformed-bounds", "malformed lines: a pose beyond the world's bounds accepted", READER,
      ("        why = bounds.problem(v)\n        if why is not None:\n            raise _BadLine",
       "        why = None\n        if why is not None:\n            raise _BadLine"), READER_TESTS),
    m("param-bounds", "PARAMs: a surely wrong number the reader uses (max range, mounting, fan) is taken", READER,
      ("    why = None if bounds is None else bounds.problem(value)\n", "    why = None\n"), READER_TESTS),
    m("malformed-kept", "malformed lines: the bounded list keeps the first reported, not the first in the file",
      READER, ("self.kept = sorted(self.kept)[:MALFORMED_KEPT]", "self.kept = self.kept[:MALFORMED_KEPT]"),
      READER_TESTS),
    m("malformed-order", "malformed lines: reported in the order of the passes, not of the file", READER,
      ("first = sorted(self.kept)[:MALFORMED_KEPT]", "first = self.kept[:MALFORMED_KEPT]"), READER_TESTS),
    m("malformed-strict", "malformed lines: strict mode skips them too", READER,
      ("        if self.strict:\n            raise UserError", "        if False:\n            raise UserError"),
      READER_TESTS),
    m("beam-layout-first", "beam layout: the first scan's wins, not the most common", READER,
      ("layout = Counter(lay for _, _, lay in items).most_common(1)[0][0]", "layout = items[0][2]"), READER_TESTS),
    # --- the map record: each field it writes and reads back --------------------------------------------
    m("record-z-max", "map record: the model's z_max is not written", MAPPING,
      ('"config": config.to_dict(),',
       '"config": {**config.to_dict(), "model": {k: v for k, v in config.to_dict()["model"].items() if k != "z_max"}},'),
      RECORD_TESTS),
    m("record-config-seed", "map record: the config's seed is not written", MAPPING,
      ('"config": config.to_dict(),', '"config": {k: v for k, v in config.to_dict().items() if k != "seed"},'),
      RECORD_TESTS),
    m("record-added-fields", "map record: an older beam record takes today's hit_scale, not the 1.0 it was made with",
      MAPPING, ('_MODEL_FIELDS_ADDED = {"hit_scale": 1.0,', '_MODEL_FIELDS_ADDED = {"hit_scale": 0.5,'), RECORD_TESTS),
    m("record-grid-origin", "map record: the grid's origin written (y, x)", MAPPING,
      ('"origin": list(grid.origin)', '"origin": list(grid.origin)[::-1]'), RECORD_TESTS),
    m("record-grid-shape", "map record: the grid's shape written (nx, ny)", MAPPING,
      ('"shape": list(grid.shape)', '"shape": list(grid.shape)[::-1]'), RECORD_TESTS),
    m("record-grid-resolution", "map record: the grid's resolution taken from the config", MAPPING,
      ('"resolution": grid.resolution}', '"resolution": config.resolution}'), RECORD_TESTS),
    m("record-version", "map record: the version is not read back", MAPPING,
      ('version=record.get("version")', "version=None"), RECORD_TESTS),
    m("record-inputs", "map record: the inputs (log, poses, hold-out) are not read back", MAPPING,
      ('inputs=dict(record.get("inputs") or {})', "inputs={}"), RECORD_TESTS),
    m("record-format", "map record: a newer format is read as if it were this one", MAPPING,
      ('if record.get("format", RECORD_FORMAT) > RECORD_FORMAT:', "if False:"), RECORD_TESTS),
    m("record-legacy-hold-out", "map record of an older map: its hold-out is dropped", MAPPING,
      ('inputs = {"hold_out": int(extra["hold_out"])} if extra.get("hold_out") is not None else {}', "inputs = {}"),
      RECORD_TESTS),
    m("record-legacy-model", "map record of an older map: its model is replaced by the default", MAPPING,
      ('model = SensorModel(**_as_recorded(extra["model"]))', "model = SensorModel()"), RECORD_TESTS),
    # --- calibration ----------------------------------------------------------------------------------
    m("calibration-unnormalised", "calibration: the mixture's weights left unnormalised", MAPPING,
      ("        w[k] /= total\n", "        w[k] /= 1.0\n"), CALIBRATION_TESTS),
    m("calibration-share-unnormalised", "calibration: the EM's shares not renormalised after the floor", MAPPING,
      ("        share /= share.sum()\n", "        share /= 1.0\n"), CALIBRATION_TESTS),
    m("calibration-lambda-inverted", "calibration: the short-reading rate estimated as their mean, not 1 / mean",
      MAPPING, ('w["lambda_short"] = float(np.clip(rs.sum() / max(float((rs * z).sum()), 1e-9), 1e-3, 1e3))',
                'w["lambda_short"] = float(np.clip(float((rs * z).sum()) / max(rs.sum(), 1e-9), 1e-3, 1e3))'),
      CALIBRATION_TESTS),
    m("calibration-short-side", "calibration: a reading counted short of a cell that lies before it", MAPPING,
      ("c[1, a] = np.where(z[a] < dd[a], short[a], 0.0)", "c[1, a] = np.where(z[a] > dd[a], short[a], 0.0)"),
      CALIBRATION_TESTS),
    m("noise-no-outliers", "the sensor's noise: every triple counted as one surface (no outlier part)", MAPPING,
      ("        outliers = float(np.clip(1.0 - w.mean(), 1e-4, 0.99))\n",
       "        outliers = 1e-4\n        w = np.ones_like(w)\n"), NOISE_TESTS),
    m("noise-gradient", "the sensor's noise: the residual's gradient in z1 taken with the wrong reading", MAPPING,
      ("    g1 = z3 * z3 * s31 * s32", "    g1 = z3 * z1 * s31 * s32"), NOISE_TESTS),
    m("choice-worst", "model choice: the candidate that predicts the held-out scans worst wins", MAPPING,
      ('    best = max(r["within1"] for r in rows)\n    tied', '    best = min(r["within1"] for r in rows)\n    tied'),
      CHOICE_TESTS),
    m("choice-judged-on-own-scans", "model choice: candidates scored on the scans they were fitted on", MAPPING,
      ("        measured, predicted = predicted_ranges(held, grid, occupied)",
       "        measured, predicted = predicted_ranges(fitting, grid, occupied)"), CHOICE_TESTS),
    m("probability-scale-sign", "probabilities: the belief scale fitted with the labels swapped", MAPPING,
      ("        return float((n_occupied * np.logaddexp(0.0, tb)).sum() + (n_free * np.logaddexp(0.0, -tb)).sum())",
       "        return float((n_free * np.logaddexp(0.0, tb)).sum() + (n_occupied * np.logaddexp(0.0, -tb)).sum())"),
      PROBABILITY_TESTS),
    m("auc-labels-swapped", "AUC: end points scored as free and free points as occupied", "slam_ogm/eval",
      ('    return {"auc": roc_auc(scores, occupied),', '    return {"auc": roc_auc(scores, ~occupied),'),
      PROBABILITY_TESTS),
    # --- the stop rule, the benches, the experiment's data --------------------------------------------
    m("gap-ignored", "stop rule: the gap tolerance is never tested", "slam_ogm/solvers",
      ("gap_tol = self.stop.gap_tol\n", "gap_tol = 0.0  # mutated: ignored\n"),
      ("tests/solvers/test_dd.py", "tests/solvers/test_srmp.py", "tests/solvers/test_registry.py")),
    m("bench-models-verdict", "bench --model-cost: the target judged on the best ratio, not the worst",
      "slam_ogm/app/bench", ("worst = max(ratios.values())", "worst = min(ratios.values())"),
      ("tests/tools/test_bench_models.py",)),
    m("bench-per-iteration", "bench: the per-iteration figure counts the step into the first timed row",
      "slam_ogm/app/bench", ("cpu = np.diff(trace[:, 0])[1:]", "cpu = np.diff(trace[:, 0])"),
      ("tests/tools/test_bench_models.py",)),
    m("bench-srmp-first-mean", "bench srmp: the warm first iteration is the mean of the calls, not the median",
      "slam_ogm/app/bench", ('"cpu_seconds": statistics.median(c for c, _ in firsts)',
                             '"cpu_seconds": statistics.mean(c for c, _ in firsts)'), ("tests/tools/test_bench_srmp.py",)),
    m("bench-srmp-state-bytes", "bench srmp: SRMP's edge state recorded as float64", "slam_ogm/app/bench",
      ('"state_bytes_per_edge": 4.0}', '"state_bytes_per_edge": 8.0}'), ("tests/tools/test_bench_srmp.py",)),
    m("experiment-stage-ignored", "experiment: the simulated datasets always take the built-in stand-ins",
      "slam_ogm/app/experiment", ("    stage = stage_world_path(bitmap)\n    if stage is not None:\n        world",
                                  "    stage = None\n    if stage is not None:\n        world"),
      ("tests/tools/test_experiment.py",)),
)

_IGNORE = shutil.ignore_patterns(".git", ".venv", "results", "demo_output", "*.egg-info", ".pytest_cache")


class PatternError(Exception):
    pass


def _files(checkout: Path, where: str) -> list[Path]:
    path = checkout / where
    if path.is_file():
        return [path]
    if path.is_dir():
        return sorted(path.rglob("*.py"))
    raise PatternError(f"{where} does not exist")


def mutated_texts(mutation: Mutation, checkout: Path) -> dict[Path, str]:
    """{file: its text with the mutation's edits}; PatternError unless each edit's text occurs exactly once
    under the mutation's `where` (a second occurrence would leave unsaid which one is meant)."""
    files = _files(checkout, mutation.where)
    texts = {f: f.read_text() for f in files}
    changed: dict[Path, str] = {}
    for old, new in mutation.edits:
        hits = [(f, (changed.get(f) or texts[f]).count(old)) for f in files]
        hits = [(f, n) for f, n in hits if n]
        if not hits:
            raise PatternError(f"mutation {mutation.name}: pattern not found in {mutation.where}: {old!r}")
        if len(hits) > 1 or hits[0][1] > 1:
            where = ", ".join(f"{f.relative_to(checkout)} ({n}x)" for f, n in hits)
            raise PatternError(f"mutation {mutation.name}: pattern found more than once ({where}): {old!r}")
        f = hits[0][0]
        changed[f] = (changed.get(f) or texts[f]).replace(old, new)
    return changed


def copy_checkout(dest: Path) -> None:
    """The package and its tests, mtimes kept (numba checks a cached kernel against its file's time stamp)."""
    if dest.exists():
        shutil.rmtree(dest)
    for name in ("slam_ogm", "tests"):
        shutil.copytree(ROOT / name, dest / name, ignore=_IGNORE, copy_function=shutil.copy2)
    for name in ("pyproject.toml",):
        if (ROOT / name).exists():
            shutil.copy2(ROOT / name, dest / name)


def data_root() -> str | None:
    """The working tree's reference data (slam_ogm.io.locate), which the copy, elsewhere, would not find."""
    proc = subprocess.run([sys.executable, "-c", "from slam_ogm.io.locate import data_root; print(data_root() or '')"],
                          cwd=ROOT, capture_output=True, text=True, check=False)
    return (proc.stdout.strip() or None) if proc.returncode == 0 else None


def cache_folder(checkout: Path, env: dict) -> Path | None:
    """The numba cache folder the package at `checkout` uses under NUMBA_BASE (its own choice: a hash of its
    sources), or None when it does not say."""
    proc = subprocess.run([sys.executable, "-c", "import os, slam_ogm; print(os.environ.get('NUMBA_CACHE_DIR', ''))"],
                          cwd=checkout, env={**env, "PYTHONPATH": str(checkout)}, capture_output=True, text=True,
                          check=False)
    folder = Path(proc.stdout.strip()) if proc.returncode == 0 and proc.stdout.strip() else None
    return folder if folder is not None and folder.parent == NUMBA_BASE else None


def _module(checkout: Path, path: Path) -> str:
    parts = list(path.relative_to(checkout).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def kernel_readers(checkout: Path) -> dict[str, set[str]]:
    """{module: the names modules with numba kernels import from it} ("*": the module itself, imported whole)."""
    out: dict[str, set[str]] = {}
    for path in (checkout / "slam_ogm").rglob("*.py"):
        text = path.read_text()
        if "njit" not in text:
            continue
        me = _module(checkout, path)
        package = me.split(".") if path.name == "__init__.py" else me.split(".")[:-1]
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.ImportFrom):
                base = package[:len(package) - node.level + 1] if node.level else []
                source = ".".join(base + ([node.module] if node.module else []))
                for alias in node.names:
                    out.setdefault(source, set()).add(alias.name)
                    out.setdefault(f"{source}.{alias.name}", set()).add("*")  # it may be a module
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    out.setdefault(alias.name, set()).add("*")
    return out


def _bindings(text: str, names: set[str]) -> list[str]:
    """The module-level statements of `text` that bind any of `names`."""
    out = []
    for node in ast.parse(text).body:
        targets = node.targets if isinstance(node, ast.Assign) else [node.target] \
            if isinstance(node, (ast.AnnAssign, ast.AugAssign)) else []
        bound = {n.id for t in targets for n in ast.walk(t) if isinstance(n, ast.Name)}
        if bound & names:
            out.append(ast.dump(node))
    return out


def kernels_unchanged(before: dict[Path, str], after: dict[Path, str], checkout: Path) -> bool:
    """Whether every kernel compiled for the mutant is the unmutated tree's: no mutated module is imported whole
    by a module with kernels, or, when it has kernels itself, imported from at all (a kernel inlined into
    another's cached code), and none of the constants it gives them (upper-case names, which a kernel bakes
    in when compiled) is bound otherwise than before."""
    readers = kernel_readers(checkout)
    for path, text in after.items():
        names = readers.get(_module(checkout, path), set())
        if "*" in names or (names and "njit" in text):
            return False
        constants = {n for n in names if n.isupper()}
        if constants and _bindings(before[path], constants) != _bindings(text, constants):
            return False
    return True


def run_tests(checkout: Path, tests, *, env: dict, stop_first: bool, deselect=()) -> tuple[int, list[str], str, float]:
    """(pytest's exit status, the failed tests in the order the files are listed, its last lines, seconds)."""
    t0 = time.perf_counter()
    env = {**env, "PYTHONPATH": str(checkout)}  # the copy's package before the installed (editable) one
    argv = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rf", *(["-x"] if stop_first else []),
            *(f"--deselect={t}" for t in deselect), *tests]
    proc = subprocess.run(argv, check=False, cwd=checkout, env=env, capture_output=True, text=True)
    files = [t.split("::")[0] for t in tests]
    order = {f: i for i, f in reversed(list(enumerate(files)))}
    failed = sorted(set(re.findall(r"^FAILED (\S+)", proc.stdout, re.MULTILINE)),
                    key=lambda name: (order.get(name.split("::")[0], len(order)), name))
    tail = "\n".join((proc.stdout + proc.stderr).strip().splitlines()[-6:])
    return proc.returncode, failed, tail, time.perf_counter() - t0


def run_mutation(mutation: Mutation | None, env: dict, tests=None, *, stop_first: bool,
                 deselect=()) -> tuple[int, list[str], str, float]:
    """Run `mutation`'s tests (or `tests`) on a copy of the tree with it (None: without any)."""
    copy_checkout(CHECKOUT)
    tree = cache_folder(CHECKOUT, env)
    mutated = mutated_texts(mutation, CHECKOUT) if mutation is not None else {}
    before = {path: path.read_text() for path in mutated}
    for path, text in mutated.items():
        path.write_text(text)
    folder = cache_folder(CHECKOUT, env) if mutated else tree
    shared = (tree is not None and folder is not None and folder != tree
              and kernels_unchanged(before, mutated, CHECKOUT))
    if shared and tree.is_dir():
        shutil.copytree(tree, folder, dirs_exist_ok=True)
    try:
        return run_tests(CHECKOUT, tests or mutation.tests, env=env, stop_first=stop_first, deselect=deselect)
    finally:
        if folder is not None and folder != tree:
            if shared:  # the same kernels: what this run compiled is the tree's too
                shutil.copytree(folder, tree, dirs_exist_ok=True)
            shutil.rmtree(folder, ignore_errors=True)
        shutil.rmtree(CHECKOUT, ignore_errors=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", help="mutations to run (default all; --list names them)")
    parser.add_argument("--all-failures", action="store_true", help="run every test named, not up to the first failure")
    parser.add_argument("--no-baseline", action="store_true",
                        help="do not run the catching tests on an unmutated copy (faster, trusts the tree's tests)")
    parser.add_argument("--show", type=int, default=8, help="failed tests listed per mutation (default 8)")
    parser.add_argument("--list", action="store_true", help="list the mutations and exit")
    parser.add_argument("--patterns", action="store_true", help="check that every pattern matches once, and exit")
    args = parser.parse_args(argv)
    if args.list:
        for mutation in MUTATIONS:
            print(f"{mutation.name:32s} {mutation.what}")
        return 0
    names = {mu.name for mu in MUTATIONS}
    unknown = set(args.names) - names
    if unknown:
        parser.error(f"unknown mutation(s): {', '.join(sorted(unknown))}")
    chosen = [mu for mu in MUTATIONS if not args.names or mu.name in args.names]
    # every pattern is checked on the working tree before anything runs: a moved piece of code stops the check
    problems = []
    for mutation in chosen:
        try:
            mutated_texts(mutation, ROOT)
        except PatternError as e:
            problems.append(str(e))
        problems += [f"mutation {mutation.name}: test file {t.split('::')[0]} does not exist" for t in mutation.tests
                     if not (ROOT / t.split("::")[0]).exists()]
    if problems:
        print("\n".join(problems) + "\n(the code or the tests moved: update scripts/dev/mutation_check.py)",
              file=sys.stderr)
        return 2
    if args.patterns:
        print(f"every pattern of the {len(chosen)} mutations matches once")
        return 0
    WORK.mkdir(parents=True, exist_ok=True)
    with open(WORK / "lock", "w") as lock:  # one check at a time: every copy sits at CHECKOUT
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            print(f"another mutation check is running ({WORK / 'lock'})", file=sys.stderr)
            return 2
        return check(chosen, args)


def check(chosen: list[Mutation], args) -> int:
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1", "NUMBA_CACHE_DIR": str(NUMBA_BASE)}
    root = data_root()
    if root:
        env["SLAM_OGM_DATA"] = root  # the copy sits elsewhere: give it the tree's data, so data tests run as there
    start = time.perf_counter()
    outcome: dict[str, tuple[int, list[str], str, float]] = {}
    for mutation in chosen:
        outcome[mutation.name] = run_mutation(mutation, env, stop_first=not args.all_failures)
        report(mutation, outcome[mutation.name], args.show)
    broken: set[str] = set()
    credited = sorted({t for _, failed, _, _ in outcome.values() for t in failed})
    if credited and not args.no_baseline:  # a test credited with a catch must pass on the unmutated tree
        _, failed, _, seconds = run_mutation(None, env, credited, stop_first=False)
        print(f"baseline: {len(credited)} catching test(s) on the unmutated tree ({seconds:.0f} s): "
              + (f"{len(failed)} fail there too: {', '.join(failed)}" if failed else "all pass"))
        again = [mu for mu in chosen if set(outcome[mu.name][1]) & set(failed)]
        if again:  # every failure of those mutations' files without any mutation, then those mutations without them
            files = sorted({t.split("::")[0] for mu in again for t in mu.tests})
            broken = set(failed)
            _, failed, _, seconds = run_mutation(None, env, files, stop_first=False)
            broken |= set(failed)
            print(f"baseline: {' '.join(files)} on the unmutated tree ({seconds:.0f} s): {len(broken)} fail"
                  + "".join(f"\n    FAILED {t}" for t in sorted(broken)))
            for mutation in again:
                print(f"  {mutation.name}: run again without them")
                outcome[mutation.name] = run_mutation(mutation, env, stop_first=not args.all_failures,
                                                      deselect=sorted(broken))
                report(mutation, outcome[mutation.name], args.show)
    prune_caches()
    survived = [mu.name for mu in chosen if not (set(outcome[mu.name][1]) - broken)]
    minutes = (time.perf_counter() - start) / 60
    if survived:
        print(f"survived ({len(survived)} of {len(chosen)}, {minutes:.1f} min): {', '.join(survived)}")
        return 1
    print(f"every mutation was caught ({len(chosen)} mutations, {minutes:.1f} min)")
    return 0


def prune_caches() -> None:
    """Keep the kernels of the newest tree only (the next check of the same sources starts warm)."""
    folders = sorted((f for f in NUMBA_BASE.iterdir() if f.is_dir()), key=lambda f: f.stat().st_mtime) \
        if NUMBA_BASE.is_dir() else []
    for folder in folders[:-1]:
        shutil.rmtree(folder, ignore_errors=True)


def report(mutation: Mutation, outcome, show: int) -> None:
    code, failed, tail, seconds = outcome
    verdict = f"caught by {failed[0]}" if len(failed) == 1 else f"caught by {len(failed)} tests" if failed else "NOT CAUGHT"
    print(f"{mutation.name}: {mutation.what}\n  ran {' '.join(mutation.tests)} ({seconds:.0f} s): {verdict}", flush=True)
    if len(failed) > 1:
        for name in failed[:show]:
            print(f"    FAILED {name}")
        if len(failed) > show:
            print(f"    ... and {len(failed) - show} more")
    if not failed and code not in (0, 1):
        print(f"  (pytest exit status {code}: the run itself failed)\n" + "\n".join(f"    {ln}" for ln in tail.splitlines()))


if __name__ == "__main__":
    raise SystemExit(main())
