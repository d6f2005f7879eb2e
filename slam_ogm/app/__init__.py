"""The application layer: the `slam-ogm` command line and the tools it runs (demo, benchmark,
experiment, scan-to-map), each a thin layer over the package's Python API."""
