"""JSON the project writes: numpy values made JSON-safe (NaN and inf as null), files written atomically."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from .atomic import atomic_output


def jsonable(value: Any) -> Any:
    """JSON-safe copy: numpy scalars to Python, arrays to lists, NaN/inf to None, anything else to str."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return jsonable(dataclasses.asdict(value))
    return str(value)


def write_json(path: str | os.PathLike, value: Any) -> Path:
    """Strict JSON (NaN and inf become null), written atomically."""
    with atomic_output(path, "w") as fh:
        json.dump(jsonable(value), fh, indent=2, allow_nan=False)
    return Path(path)
