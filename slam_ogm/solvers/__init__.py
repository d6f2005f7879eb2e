"""Solvers of the ray factor graph; every one has the signature of `base` and a typed options dataclass.

`registry.METHODS` maps the method names (ism, mh, mh-heat, bp-sum, bp-max, dd, srmp) to them.
"""

from . import warmup as _warmup  # noqa: F401,E402  numba's cache saves locked between processes (its _lock_cache_saves)
from .base import Options, Result, Stop
from .registry import DEFAULT_METHOD, METHODS, Method, available_methods, bounded_methods, get_method, solve

__all__ = ["DEFAULT_METHOD", "METHODS", "Method", "Options", "Result", "Stop", "available_methods", "bounded_methods",
           "get_method", "solve"]
