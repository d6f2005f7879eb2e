#!/usr/bin/env python3
"""Reproduce the paper's Figures 2, 3 and 4 and the results table: the same as `slam-ogm experiment`."""

import sys

from slam_ogm.app.cli import main

if __name__ == "__main__":
    sys.exit(main(["experiment", *sys.argv[1:]]))
