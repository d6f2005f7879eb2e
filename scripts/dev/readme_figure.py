#!/usr/bin/env python3
"""The README's picture: the ISM's map and the default map of one real log, side by side.

Both maps leave every 10th scan out, and each is judged by how well it predicts those scans:
the share of held-out beams whose range the map gets within one cell. Every figure comes from
the command line, as a user would run it:

    slam-ogm map LOG --poses log --hold-out 10 --method ism --out ism
    slam-ogm map LOG --poses log --hold-out 10 --out default
    slam-ogm evaluate ism.yaml --log LOG --hold-out 10 --json       (and default.yaml)

    python scripts/dev/readme_figure.py [--log LOG] [--out scripts/dev/readme_figure.png] [--keep DIR]

LOG defaults to radish/intel-corrected.log.gz under the data root ($SLAM_OGM_DATA, data/ or
../shared/data: slam_ogm.io.locate). The PNG is grey levels only, saved as an 8-bit grey image
to stay small (the README's limit is 200 KB). Takes a few minutes: the default map calibrates
its beam model on the log first.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image

from slam_ogm.io.locate import describe_search, find_data
from slam_ogm.maps.files import load_map
from slam_ogm.viz.plots import map_image, plt, save_figure

HERE = Path(__file__).resolve().parent
MAPS = (("ism", "ISM (--method ism)", ["--method", "ism"]),
        ("default", "default (BP-max, the model chosen for the log)", []))
MAX_BYTES = 200_000


def slam_ogm(*args: str) -> str:
    """Run `slam-ogm ARGS` as a user would (this interpreter's package); its stdout."""
    done = subprocess.run([sys.executable, "-m", "slam_ogm", *args], check=True, text=True, stdout=subprocess.PIPE)
    return done.stdout


def make_maps(log: Path, work: Path) -> dict[str, dict]:
    """Map the log both ways with every 10th scan held out; the evaluate figures of each map."""
    figures = {}
    for name, _, method in MAPS:
        prefix = work / name
        print(f"mapping {log.name} -> {prefix} {' '.join(method) or '(default method)'}", flush=True)
        slam_ogm("map", str(log), "--poses", "log", "--hold-out", "10", *method, "--out", str(prefix))
        figures[name] = json.loads(slam_ogm("evaluate", f"{prefix}.yaml", "--log", str(log), "--hold-out", "10",
                                            "--json"))
    return figures


def cropped(yaml_path: Path) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """The map's grey image cut to its observed cells, and that image's extent in metres."""
    grid, labels, observed = load_map(yaml_path)
    image = map_image(labels, observed, labels.shape)
    rows, cols = np.nonzero(observed)
    r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    res, (ox, oy) = grid.resolution, grid.origin
    return image[r0:r1, c0:c1], (ox + c0 * res, ox + c1 * res, oy + r0 * res, oy + r1 * res)


def draw(work: Path, figures: dict[str, dict], log: Path, out: Path) -> Path:
    fig, axes = plt.subplots(1, len(MAPS), figsize=(3.6 * len(MAPS), 4.0))
    for ax, (name, title, _) in zip(axes, MAPS):
        image, extent = cropped(work / f"{name}.yaml")
        ax.imshow(image, cmap="gray", vmin=0, vmax=1, origin="lower", extent=extent,
                  interpolation="antialiased", interpolation_stage="rgba")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(title, fontsize=9)
        ax.set_xlabel(f"held-out beams within one cell: {figures[name]['within1']:.3f}", fontsize=9)
    fig.suptitle(f"{log.name}, every 10th scan held out", fontsize=9)
    fig.tight_layout()
    save_figure(fig, out, dpi=100)
    Image.open(out).convert("L").save(out, optimize=True)  # grey levels only: 8 bits a pixel
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--log", type=Path, help="a log with poses (default: radish/intel-corrected.log.gz)")
    ap.add_argument("--out", type=Path, default=HERE / "readme_figure.png", help="the PNG to write")
    ap.add_argument("--keep", type=Path, help="keep the maps in this folder (default: a temporary one)")
    args = ap.parse_args(argv)
    log = args.log or find_data("radish", "intel-corrected.log.gz")
    if log is None:
        sys.exit(f"radish/intel-corrected.log.gz not found ({describe_search()}); give --log")
    with tempfile.TemporaryDirectory() as tmp:
        work = args.keep or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        figures = make_maps(log, work)
        out = draw(work, figures, log, args.out)
    for name, _, _ in MAPS:
        f = figures[name]
        print(f"{name}: within1 {f['within1']:.4f}, within2 {f['within2']:.4f}, median error {f['median_err']:.4f} m, "
              f"{f['n_beams']} held-out beams")
    size = out.stat().st_size
    print(f"wrote {out} ({size / 1000:.0f} KB)")
    if size > MAX_BYTES:
        print(f"warning: {out} is above {MAX_BYTES // 1000} KB", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
