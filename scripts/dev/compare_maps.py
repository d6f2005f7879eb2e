#!/usr/bin/env python3
"""Prove that a refactor kept the maps bit-identical: digest every method's map of two logs, compare.

Run it on the tree before the refactor, then on the tree after it, and compare:

    python scripts/dev/compare_maps.py --tree ../base --out /tmp/digests_before.json
    python scripts/dev/compare_maps.py --out /tmp/digests_after.json --against /tmp/digests_before.json

Every step goes through the command line of the tree under test (`python -m slam_ogm ...` with
PYTHONPATH set to that tree, as a subprocess), so the script imports nothing from the package and
works on any revision that has `slam_ogm/__main__.py`. It

1. simulates the Stage cave floor plan (`<repo>/../shared/data/stage/cave.png`, 16 x 16 m, 60 s,
   seed 1) into `cave.log`, and takes the real Radish log `radish/intel-corrected.log.gz`;
2. maps each log with ism, mh, bp-sum, bp-max, dd, srmp and the default method (no --method),
   each with the default model (a beam model calibrated on the log first), plus one map of the
   cave with `--model pcsm` and one of intel with `--hit-shape chord` (`--quick`: the cave only);
3. digests each map: sha256 of every array in PREFIX.npz, the energy (exactly, as float.hex),
   sha256 of the .pgm raster and of the .yaml, and sha256 of the simulated log.

Determinism. Solvers stop by iteration counts (`--iters`, per method below), never by time:
`--seconds 1e7` (the CLI's largest budget) keeps every wall-clock rule from firing, which covers
the budget itself and the rules derived from it (MH's burn-in ends at burn_in x max_seconds or
max_iters; DD's warm start gets what is left of the budget; SRMP computes beliefs early when it
predicts the budget ends). Convergence rules compare energies only, so they stay on (the defaults
are part of what is checked). Seeds are explicit, and PYTHONHASHSEED is pinned. NUMBA_NUM_THREADS
is pinned too (--threads): the maps are the same on 1 and 2 threads (checked at 0a7b24b), but SRMP
records its thread count in its summary, which would otherwise follow the machine's core count.
One wall-clock rule is out of reach of the CLI: the calibration's ISM pass and 10 BP-max sweeps
run under `MappingConfig`'s default budget of 60 s. They take 1-3 s on the logs here, so only a
machine 20x slower would see different calibrated models (and then every calibrated map differs).

Left out of the digests, because they vary from run to run by design (listed per map under
"excluded" in the JSON):
- npz `generation`: a random id shared by a map's four files (the .pgm's and .yaml's copies of
  it are skipped too: the .pgm digest covers its raster only, the .yaml's drops that line);
- the trace's cpu_seconds and wall_seconds columns (its iteration, energy and bound are kept);
- keys of the solver's summary (npz result_json, and extra_json if any) named for time: *seconds*,
  *wall*, *per_second* (SRMP's sweep_seconds, sweep_wall_seconds, edges_per_second_median);
  record_json says what made the map (config, grid, inputs, version) and is kept whole.
  JSON fields are digested key by key, so that a difference names the key that moved;
- the .png: the same image as the .pgm, scaled up, with the generation id in its metadata.

Exit status: 0; with --against, 1 when any map (or the simulated log) differs, or was not in the
earlier file, or was made with other arguments; 2 when a command fails or a map stopped by time.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
SHARED = REPO.parent / "shared" / "data"  # reference data beside the checkout (shared/data/README.md)
CAVE_WORLD = SHARED / "stage" / "cave.png"
INTEL_LOG = SHARED / "radish" / "intel-corrected.log.gz"
FORMAT = 1

# The cave log: the world size is given, not left to the CLI's table of known Stage worlds.
SIMULATE = ("--world-size", "16", "16", "--seconds", "60", "--seed", "1")
# What every map gets: the log's own poses, an explicit seed, and a budget no run reaches.
MAP_COMMON = ("--poses", "log", "--seed", "0", "--seconds", "10000000")
# Iterations per method: enough for each to move well away from its start, small enough that all 16
# maps take 3-4 minutes on 2 idle cores, 3.5 CPU minutes (MH, on one core, costs most: 0.8 s a sweep on
# intel).
# MH: 5 sweeps of burn-in, then 5 of sampling. DD: 5 BP-max warm-start sweeps, then passes until its
# convergence rule stops it (at pass 10: the warm start's row has no bound, so the bound's rise is not
# counted; the old tree's behaviour, kept). None: the method's own limit (the ISM is one pass).
ITERS = {"ism": None, "mh": 10, "bp-sum": 10, "bp-max": 10, "dd": 20, "srmp": 15, "default": 10}
METHODS = ("ism", "mh", "bp-sum", "bp-max", "dd", "srmp")

# Keys of the npz's JSON fields and trace columns that hold times: they differ on every run.
TIMING_KEY = re.compile(r"seconds|wall|per_second")
GENERATION_LINE = re.compile(rb"^# slam_ogm generation\b.*\n?", re.MULTILINE)


@dataclass(frozen=True)
class MapJob:
    name: str          # key in the digest file, e.g. "cave/bp-max"
    log: str           # file name inside the work folder
    prefix: str        # --out prefix inside the work folder
    args: tuple        # map options besides MAP_COMMON and --out

    def command(self) -> list[str]:
        return ["map", self.log, *self.args, *MAP_COMMON, "--out", self.prefix]


def method_args(method: str) -> tuple:
    """--method and --iters of one method ("default": no --method, so the CLI's default runs)."""
    args = () if method == "default" else ("--method", method)
    iters = ITERS[method]
    return args if iters is None else (*args, "--iters", str(iters))


def plan(quick: bool) -> list[MapJob]:
    """Every map the script makes, in order (--quick: the cave's only)."""
    logs = {"cave": "cave.log"} if quick else {"cave": "cave.log", "intel": INTEL_LOG.name}
    jobs = []
    for key, log in logs.items():
        for method in (*METHODS, "default"):
            jobs.append(MapJob(f"{key}/{method}", log, f"{key}_{method}", method_args(method)))
    # the models' other branches: PCSM (no calibration) and the chord hit shape (traced past the reading)
    jobs.append(MapJob("cave/pcsm", "cave.log", "cave_pcsm", ("--model", "pcsm", *method_args("default"))))
    if not quick:
        jobs.append(MapJob("intel/chord", INTEL_LOG.name, "intel_chord",
                           ("--hit-shape", "chord", *method_args("default"))))
    return jobs


# ----------------------------------------------------------------------------------------------
# running the tree under test
# ----------------------------------------------------------------------------------------------

def tree_env(tree: Path, threads: int) -> dict:
    """The environment of every command: the tree first on the path, thread count and hashing pinned."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(tree)  # replaces any inherited path: only this tree's slam_ogm may load
    env["NUMBA_NUM_THREADS"] = str(threads)
    env["PYTHONHASHSEED"] = "0"
    env["TQDM_DISABLE"] = "1"  # progress bars only clutter the captured output
    return env


def fail(message: str) -> None:
    print(f"compare_maps: {message}", file=sys.stderr)
    sys.exit(2)


def run_cli(args: list[str], *, env: dict, cwd: Path, name: str) -> None:
    """`python -m slam_ogm ARGS` in `cwd`; its output goes to cwd/NAME.out. A failure ends the script."""
    cmd = [sys.executable, "-m", "slam_ogm", *args]
    proc = subprocess.run(cmd, check=False, cwd=cwd, env=env, capture_output=True, text=True)
    (cwd / f"{name}.out").write_text(f"$ {' '.join(cmd)}\n{proc.stdout}{proc.stderr}")
    if proc.returncode != 0:
        tail = "\n".join((proc.stdout + proc.stderr).strip().splitlines()[-15:])
        fail(f"failed (exit {proc.returncode}): {' '.join(args)}\n{tail}")


def probe_tree(tree: Path, env: dict) -> dict:
    """Which slam_ogm the commands load (it must be the tree's) and the versions that shape numerics."""
    code = ("import json, sys, numpy, numba, slam_ogm; print(json.dumps({'slam_ogm': slam_ogm.__file__, "
            "'python': sys.version.split()[0], 'numpy': numpy.__version__, 'numba': numba.__version__}))")
    out = subprocess.run([sys.executable, "-c", code], check=False, env=env, capture_output=True, text=True,
                         cwd=tempfile.gettempdir())  # not the caller's folder, which may hold a slam_ogm
    if out.returncode != 0:
        fail(f"cannot import slam_ogm from {tree}:\n{out.stderr.strip()}")
    info = json.loads(out.stdout)
    if not Path(info["slam_ogm"]).resolve().is_relative_to(tree.resolve()):
        fail(f"PYTHONPATH={tree} loads slam_ogm from {info['slam_ogm']}, not from the tree")
    return info


def git_state(tree: Path) -> dict:
    """The tree's commit and whether it has uncommitted changes (None outside git)."""
    def git(*args):
        out = subprocess.run(["git", "-C", str(tree), *args], check=False, capture_output=True, text=True)
        return out.stdout.strip() if out.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no")
    return {"commit": commit, "dirty": None if status is None else bool(status)}


# ----------------------------------------------------------------------------------------------
# digests
# ----------------------------------------------------------------------------------------------

def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def array_digest(a: np.ndarray) -> str:
    """dtype and shape are part of the digest: bit-identical means the same layout too."""
    a = np.ascontiguousarray(a)
    return sha256(f"{a.dtype.str}|{a.shape}|".encode() + a.tobytes())


def json_digests(obj, path: str, excluded: list[str], *, timings: bool) -> dict:
    """{PATH.KEY: sha256} of every leaf of a parsed JSON field (lists are leaves), so that a difference
    names its key. timings: the field holds measurements, whose keys named for time are left out."""
    if not isinstance(obj, dict):
        return {path: sha256(json.dumps(obj, sort_keys=True).encode())}
    digests = {}
    for key, value in obj.items():
        if timings and TIMING_KEY.search(str(key)):
            excluded.append(f"{path}.{key}")
        else:
            digests.update(json_digests(value, f"{path}.{key}", excluded, timings=timings))
    return digests or {path: sha256(b"{}")}


def trace_digest(z, excluded: list[str]) -> str:
    """The trace without its time columns (found by name in trace_columns)."""
    trace = z["trace"]
    if "trace_columns" not in z.files or trace.ndim != 2:
        return array_digest(trace)
    columns = [str(c) for c in z["trace_columns"]]
    keep = [i for i, c in enumerate(columns) if not TIMING_KEY.search(c)]
    excluded.extend(f"npz.trace[{c}]" for c in columns if TIMING_KEY.search(c))
    return array_digest(trace[:, keep]) + "|" + ",".join(columns[i] for i in keep)


def npz_digests(path: Path, excluded: list[str]) -> tuple[dict, float | None]:
    """{npz.KEY: sha256} of every field but `generation`, and the map's energy."""
    digests = {}
    with np.load(path, allow_pickle=False) as z:
        for key in sorted(z.files):
            if key == "generation":
                excluded.append("npz.generation")
            elif key == "trace":
                digests["npz.trace"] = trace_digest(z, excluded)
            elif key.endswith("_json"):  # the record is what made the map (config, grid, inputs): no timings
                digests.update(json_digests(json.loads(str(z[key])), f"npz.{key}", excluded,
                                            timings=key != "record_json"))
            else:
                digests[f"npz.{key}"] = array_digest(z[key])
        energy = float(z["energy"]) if "energy" in z.files else None
    return digests, energy


def pgm_raster(data: bytes) -> bytes:
    """The raster of a binary PGM: what follows the header (magic, width, height, maxval, comments)."""
    pos, fields = 2, []
    while len(fields) < 3:
        while data[pos:pos + 1].isspace() or data[pos:pos + 1] == b"#":
            pos = data.index(b"\n", pos) + 1 if data[pos:pos + 1] == b"#" else pos + 1
        start = pos
        while not data[pos:pos + 1].isspace():
            pos += 1
        fields.append(int(data[start:pos]))
    return data[pos + 1:]  # a single whitespace byte ends the header


def map_digest(work: Path, job: MapJob) -> dict:
    """The digest entry of one finished map."""
    excluded: list[str] = []
    digests, energy = npz_digests(work / f"{job.prefix}.npz", excluded)
    digests["pgm.raster"] = sha256(pgm_raster((work / f"{job.prefix}.pgm").read_bytes()))
    digests["yaml"] = sha256(GENERATION_LINE.sub(b"", (work / f"{job.prefix}.yaml").read_bytes()))
    excluded += ["pgm.comments", "yaml.generation", "png"]
    digests["energy"] = None if energy is None else float.hex(energy)
    with np.load(work / f"{job.prefix}.npz", allow_pickle=False) as z:
        info = json.loads(str(z["result_json"])).get("info", {}) if "result_json" in z.files else {}
    return {"command": job.command(), "energy": energy, "stopped_by": info.get("stopped_by"),
            "digests": digests, "excluded": sorted(set(excluded))}


# ----------------------------------------------------------------------------------------------
# the run
# ----------------------------------------------------------------------------------------------

def make_inputs(work: Path, env: dict) -> dict:
    """Simulate the cave log and link the intel log into `work`, so that maps record bare file names."""
    sim = ["simulate", "--world", str(CAVE_WORLD), *SIMULATE, "--out", "cave.log"]
    run_cli(sim, env=env, cwd=work, name="cave_simulate")
    link = work / INTEL_LOG.name
    if not link.exists():
        link.symlink_to(INTEL_LOG)
    shown = [a.replace(str(SHARED), "<shared>") for a in sim]  # the same wherever the checkout is
    return {"cave.log": {"command": shown, "sha256": sha256((work / "cave.log").read_bytes())},
            INTEL_LOG.name: {"command": None, "sha256": sha256(INTEL_LOG.read_bytes())}}


def run_all(tree: Path, work: Path, *, quick: bool, threads: int) -> dict:
    """Make every input and map with `tree`'s CLI in `work`; return the digest document."""
    env = tree_env(tree, threads)
    started = time.perf_counter()
    meta = {"tree": str(tree), **git_state(tree), **probe_tree(tree, env), "threads": threads, "quick": quick}
    inputs = make_inputs(work, env)
    maps = {}
    for k, job in enumerate(plan(quick), 1):
        t0 = time.perf_counter()
        run_cli(job.command(), env=env, cwd=work, name=job.prefix)
        maps[job.name] = map_digest(work, job)
        entry = maps[job.name]
        print(f"[{k:2d}] {job.name:14s} energy {entry['energy']}  stopped by {entry['stopped_by']}  "
              f"({time.perf_counter() - t0:.1f} s)", flush=True)
        if entry["stopped_by"] == "max_seconds":  # would make the digest depend on the machine's speed
            fail(f"{job.name} stopped by its time budget; raise --seconds in MAP_COMMON")
    meta["wall_seconds"] = round(time.perf_counter() - started, 1)  # for the reader; never compared
    return {"format": FORMAT, "meta": meta, "inputs": inputs, "maps": maps}


# ----------------------------------------------------------------------------------------------
# comparing two digest files
# ----------------------------------------------------------------------------------------------

def compare_entry(old: dict | None, new: dict, *, keys: str) -> tuple[str, str]:
    """(verdict, detail) of one input or map: same, DIFFERENT, NEW (not in the earlier file), ARGS."""
    if old is None:
        return "NEW", "not in the earlier file: nothing to compare with"
    if old.get("command") != new.get("command"):
        return "ARGS", "made with other arguments: " + " ".join(map(str, old.get("command") or []))
    a, b = old[keys], new[keys]
    if isinstance(a, str):  # an input's digest is one sha256
        return ("same", "") if a == b else ("DIFFERENT", "sha256")
    fields = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    if not fields:
        return "same", ""
    detail = ", ".join(f + ("" if f in a and f in b else " (only " + ("before" if f in a else "after") + ")")
                       for f in fields)
    if "energy" in fields and old.get("energy") is not None and new.get("energy") is not None:
        detail += f"; energy {old['energy']:.10g} -> {new['energy']:.10g}"
    return "DIFFERENT", detail


def compare(before: dict, after: dict) -> bool:
    """Print a table of every input and map of `after` against `before`; True when all are the same."""
    rows = [(name, *compare_entry(before["inputs"].get(name), entry, keys="sha256"))
            for name, entry in after["inputs"].items()]
    rows += [(name, *compare_entry(before["maps"].get(name), entry, keys="digests"))
             for name, entry in after["maps"].items()]
    width = max(len(r[0]) for r in rows)
    print(f"\n{'map':{width}s}  result     differing fields")
    for name, verdict, detail in rows:
        print(f"{name:{width}s}  {verdict:9s}  {detail}")
    skipped = sorted(set(before["maps"]) - set(after["maps"]))
    if skipped:
        print(f"(not run this time: {', '.join(skipped)})")
    for key in ("threads", "python", "numpy", "numba"):
        if before["meta"].get(key) != after["meta"].get(key):
            print(f"note: {key} {before['meta'].get(key)} before, {after['meta'].get(key)} now")
    same = all(verdict == "same" for _, verdict, _ in rows)
    print(f"\n{sum(v == 'same' for _, v, _ in rows)} of {len(rows)} the same: "
          + ("bit-identical." if same else "NOT identical."))
    return same


# ----------------------------------------------------------------------------------------------

def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                epilog="See the module docstring for what is digested and why.")
    p.add_argument("--tree", type=Path, default=REPO,
                   help=f"source tree whose slam_ogm runs (default: this checkout, {REPO})")
    p.add_argument("--out", type=Path, help="write the digests to this JSON file")
    p.add_argument("--against", type=Path,
                   help="an earlier digest file: print same/different per map, exit 1 if any differs")
    p.add_argument("--work", type=Path,
                   help="scratch folder for the logs, maps and each command's output (kept; default: a temp dir)")
    p.add_argument("--quick", action="store_true", help="the cave's maps only (about half the time)")
    p.add_argument("--threads", type=int, default=2,
                   help="NUMBA_NUM_THREADS of every command (default 2; recorded, and noted when files differ)")
    args = p.parse_args(argv)
    if args.out is None and args.against is None:
        p.error("nothing to keep: give --out, --against or both")
    if not (args.tree / "slam_ogm" / "__main__.py").is_file():
        p.error(f"--tree {args.tree}: no slam_ogm/__main__.py there")
    for path in (CAVE_WORLD, INTEL_LOG):
        if not path.is_file():
            p.error(f"reference data missing: {path} (the shared/ folder beside the checkout)")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    before = json.loads(args.against.read_text()) if args.against else None  # a bad file fails before the run
    tree = args.tree.resolve()
    scratch = contextlib.nullcontext(args.work) if args.work else tempfile.TemporaryDirectory(prefix="compare_maps_")
    with scratch as folder:
        work = Path(folder).resolve()
        work.mkdir(parents=True, exist_ok=True)
        doc = run_all(tree, work, quick=args.quick, threads=args.threads)
    print(f"{len(doc['maps'])} maps in {doc['meta']['wall_seconds']:.0f} s")
    if args.out:
        args.out.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
        print(f"wrote {args.out}")
    return 0 if before is None or compare(before, doc) else 1


if __name__ == "__main__":
    sys.exit(main())
