"""`python -m slam_ogm ...` is `slam-ogm ...`."""

from .tools.cli import main

raise SystemExit(main())
