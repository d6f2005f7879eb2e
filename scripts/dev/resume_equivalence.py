#!/usr/bin/env python3
"""Save and resume against never stopping, on a log split in two (issue 28's resume-equivalence target).

    PYTHONPATH=. python scripts/dev/resume_equivalence.py /work/shared/data/radish/intel-corrected.log.gz --out /tmp/eq

CLI: `slam-ogm map` of the whole log against `map` of its first half then `map SECOND --resume FIRST`, both with
`--hold-out 10` (the held-out style): the share of cells with the same label and the energies. API: an
`OnlineMapper` (the default model fitted at its first update, every 10th scan held out) fed the first half and
updated, saved, loaded, fed the second half and updated (warm, then full), against one fed the same scans with the
same updates that never stopped; and, for what an online map's schedule changes, against a mapper given every scan
at its first update (on the cells both observe).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from slam_ogm.eval.scan_prediction import split_hold_out
from slam_ogm.graph.splice import grid_offset
from slam_ogm.io.carmen.writer import write_carmen
from slam_ogm.io.recorded import read_recording
from slam_ogm.mapping.online import OnlineMapper, online_config


def cli(log: Path, out: Path) -> None:
    scans = read_recording(log).scans
    half = scans.n_scans // 2
    write_carmen(out / "whole.log", scans)
    write_carmen(out / "a.log", scans.subset(slice(0, half)))
    write_carmen(out / "b.log", scans.subset(slice(half, None)))
    for argv in (["whole.log", "--out", "whole"], ["a.log", "--out", "first"],
                 ["b.log", "--resume", "first", "--out", "resumed"]):
        subprocess.run([sys.executable, "-m", "slam_ogm", "map", *argv, "--hold-out", "10"], cwd=out, check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    a, b = np.load(out / "whole.npz"), np.load(out / "resumed.npz")
    ea, eb = float(a["energy"]), float(b["energy"])
    same = np.mean(a["labels"] == b["labels"])
    print(f"CLI map: {scans.n_scans} scans, {a['labels'].size} cells: same labels {same:.6f}, energy {ea:.10g} "
          f"against {eb:.10g} (relative {abs(ea - eb) / abs(ea):.1e})")


def api(log: Path, resolution: float) -> None:
    scans, _ = split_hold_out(read_recording(log).scans, 10)
    n, half = scans.n_scans, scans.n_scans // 2
    config = online_config(max_seconds=float("inf"), resolution=resolution)  # stopped by convergence, not time

    def values(k):
        v = gtsam.Values()
        for i in range(k):
            v.insert(X(i), gtsam.Pose2(*scans.poses[i]))
        return v

    def feed(m, lo, hi):
        for i in range(lo, hi):
            m.add_scan(X(i), np.where(scans.valid[i], scans.ranges[i], np.nan), scans.angles, max_range=scans.max_range)

    def run(folder):
        m = OnlineMapper(config, calibrate=True)
        feed(m, 0, half)
        m.update(values(half))
        if folder is not None:
            m.save(Path(folder) / "saved")
            m = OnlineMapper.load(Path(folder) / "saved")
        feed(m, half, n)
        maps = []
        for full in (False, True):
            m.update(values(n), full=full)
            maps.append((m.map().labels.copy(), m.map().energy))
        return m, maps

    with tempfile.TemporaryDirectory() as folder:
        _, never = run(None)
        resumed, again = run(folder)
    for name, (la, ea), (lb, eb) in zip(("warm update", "full update"), never, again):
        print(f"API {name}, never stopped against resumed: same labels {np.mean(la == lb):.6f} of {la.size} cells, "
              f"energy relative difference {abs(ea - eb) / abs(ea):.1e}")
    one = OnlineMapper(config, calibrate=True)
    feed(one, 0, n)
    one.update(values(n))
    o, r = one.map(), resumed.map()
    dx, dy = grid_offset(o.grid, r.grid)
    window = np.s_[dy:dy + o.grid.ny, dx:dx + o.grid.nx]
    labels = again[1][0].reshape(r.grid.shape)[window].reshape(-1)
    both = r.observed.reshape(r.grid.shape)[window].reshape(-1) & o.observed
    print(f"API: a mapper given every scan at once (model fitted and usable range fixed on all of them) against the "
          f"resumed one's full update: same labels on {np.mean(labels[both] == o.labels[both]):.6f} of the "
          f"{both.sum()} cells both observe")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("log", type=Path)
    p.add_argument("--out", type=Path, required=True, help="folder for the split logs and the maps")
    p.add_argument("--resolution", type=float, default=0.05, help="the API mappers' cell size (default 0.05)")
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    cli(args.log, args.out)
    api(args.log, args.resolution)


if __name__ == "__main__":
    main()
