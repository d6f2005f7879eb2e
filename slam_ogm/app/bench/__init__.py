"""The benchmark: speed of every kernel and method in one run, online mapping, large logs and model costs."""
