"""CARMEN laser logs: the reader (with its summary and no-return detection) and the writer."""
