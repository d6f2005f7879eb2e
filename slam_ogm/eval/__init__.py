"""Judging a map: against a floor plan (map_metrics) and by how well it predicts scans it was not built from (scan_prediction)."""
