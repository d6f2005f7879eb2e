"""Online mapping beside a gtsam backend: a map that follows iSAM2 and its loop closures."""

from .mapper import OnlineMap, OnlineMapper, UpdateReport

__all__ = ["OnlineMap", "OnlineMapper", "UpdateReport"]
