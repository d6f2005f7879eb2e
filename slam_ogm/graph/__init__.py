"""The ray factor graph's structure: tracing scans into a CSR ray graph, its transpose, splices, and the deterministic parallel splits every kernel uses."""
