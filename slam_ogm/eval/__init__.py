"""Judging a map: against a floor plan (map_metrics), by how well it predicts scans it was not built from
(scan_prediction), and by the ROC AUC of its probabilities on those scans (auc)."""
