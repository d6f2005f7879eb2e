#!/usr/bin/env python3
"""End-to-end scan-to-map: the same as `slam-ogm run` (see --help)."""

import sys

from slam_ogm.app.cli import main

if __name__ == "__main__":
    sys.exit(main(["run", *sys.argv[1:]]))
