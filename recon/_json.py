"""The one JSON encoding of the project's reports: NumPy scalars and arrays, sets and tuples,
paths; anything else by ``str``."""

from __future__ import annotations

import json
from pathlib import PurePath

import numpy as np

__all__ = ["json_default", "dumps"]


def json_default(o):
    """``default=`` for :func:`json.dumps`."""
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (set, tuple)):
        return list(o)
    if isinstance(o, PurePath):
        return str(o)
    return str(o)


def dumps(obj, *, indent: int | None = 1) -> str:
    """``json.dumps`` with :func:`json_default`."""
    return json.dumps(obj, indent=indent, default=json_default)
