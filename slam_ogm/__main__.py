"""`python -m slam_ogm ...` is `slam-ogm ...`."""

from .app.cli import main

raise SystemExit(main())
