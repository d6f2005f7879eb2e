#!/usr/bin/env python3
"""Reproduce Dhiman et al. (ICRA 2014): Figures 2, 3 and 4 and a results table, by `slam-ogm experiment`.

What runs: every method (ism, mh, mh-heat, bp-sum, bp-max, dd, srmp) under one wall-clock budget
per method and dataset, on
- the simulated Stage worlds: cave, hospital section, the cave with 5 % range noise and with pose
  noise (120 s of the wander driver each; occupied F1 against the floor plan);
- the paper authors' own cave and hospital recordings, at the paper's 16/111 m cells, beside the
  paper's result images;
- the Radish logs intel, aces, csail and freiburg-101 with their corrected poses, every 10th scan
  held out and predicted from the map (no floor plan: held-out scan prediction instead of F1);
and subgradient DD's step sizes on the cave (Fig. 2), energy against CPU time (Fig. 3), the maps
(Fig. 4), and energy against F1 across the solvers and along their iterations.

What it writes, under --out (default results/, which git ignores): REPORT.md (settings, datasets,
figures, one table a dataset, findings), results.json, config.json, the figures (PNG), every
solver's trace (traces/*.csv) and every map (maps/).

    python scripts/reproduce_paper.py                              # the paper's model (PCSM), 60 s a run
    python scripts/reproduce_paper.py --budget 8 --model beam      # the committed report (~10 min)
    python scripts/reproduce_paper.py --quick --out /tmp/quick     # coarse grids, a minute or two

Any option of `slam-ogm experiment --help` is passed through. The report kept in
scripts/studies/paper_reproduction/ came from the second command; the Radish logs and the paper's
recordings are read from the data root (slam_ogm.io.locate) and skipped with a note when missing.
"""

import shlex
import sys

from slam_ogm.app.cli import main

if __name__ == "__main__":
    args = ["experiment", *sys.argv[1:]]
    print("running: slam-ogm " + " ".join(shlex.quote(a) for a in args), flush=True)
    # the report records the command that made it: the CLI's, which is what reproduces it
    sys.argv = ["slam-ogm", *args]
    sys.exit(main(args))
