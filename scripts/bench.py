#!/usr/bin/env python3
"""Benchmark: the same as `slam-ogm bench` (see --help)."""

import sys

from slam_ogm.app.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
