"""One convention for every ``*Params`` dataclass: built from a dict (a TOML table), unknown
keys refused, every value checked against its field's type, nested parameter dataclasses
from nested tables; errors are one line naming ``[table] key``, the value and what was expected."""

from __future__ import annotations

from dataclasses import fields, is_dataclass, replace

import numpy as np

from .errors import InputError

__all__ = ["check_param_types", "params_from_dict"]


_TYPE_WORDS = {"bool": "true or false", "int": "an integer", "float": "a finite number", "str": "a string",
               "tuple": "a list"}


def check_param_types(cls, d: dict, name: str, *, skip=()) -> dict:
    """``d`` (parameters of dataclass ``cls``) with each value checked against its field's type.

    Booleans are refused where a number is expected (``True`` is an ``int`` in Python), strings
    and tables where a number or a flag is, NaN and infinities everywhere; an integral float
    where an integer is expected becomes that integer, an integer where a float is expected a
    float. Fields annotated ``X | None`` also take None. Other annotations are not checked.

    Raises
    ------
    InputError
        One line naming ``[name] key``, the value and the expected type.
    """
    ann = {f.name: f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
           for f in fields(cls)}
    out = dict(d)
    for key, v in d.items():
        if key in skip or key not in ann:
            continue
        kinds = [t.strip() for t in ann[key].split("|")]
        if v is None and "None" in kinds:
            continue
        kind = next((k for k in kinds if k in _TYPE_WORDS), None)
        if kind is None:
            continue
        ok = False
        if kind == "bool":
            ok = isinstance(v, (bool, np.bool_))
            v = bool(v) if ok else v
        elif kind == "int":
            if isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_)):
                ok, v = True, int(v)
            elif isinstance(v, (float, np.floating)) and np.isfinite(v) and float(v).is_integer():
                ok, v = True, int(v)
        elif kind == "float":
            if isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_)):
                ok, v = bool(np.isfinite(v)), float(v)
        elif kind == "str":
            ok = isinstance(v, str)
        elif kind == "tuple":
            ok = isinstance(v, (list, tuple))
        if not ok:
            want = _TYPE_WORDS[kind] + (" or left out (None)" if "None" in kinds else "")
            raise InputError(f"[{name}] {key} = {v!r}: expected {want}")
        out[key] = v
    return out


def params_from_dict(cls, d, name: str, *, skip=()):
    """``cls()`` with the values of ``d`` (a dict; an instance of ``cls`` passes through).

    A field whose default is itself a parameter dataclass takes a nested table (or an instance).
    ``skip``: fields passed through unchecked (the caller builds them).
    """
    if isinstance(d, cls):
        return d
    if d is None:
        return cls()
    if not isinstance(d, dict):
        raise InputError(f"[{name}] parameters: expected a table of parameters, got {d!r}")
    base = cls()
    names = {f.name for f in fields(cls)}
    bad = sorted(set(d) - names)
    if bad:
        raise InputError(f"[{name}] parameters: unknown keys {bad}; expected some of {sorted(names)}")
    nested = {k: params_from_dict(type(getattr(base, k)), v, f"{name}.{k}")
              for k, v in d.items() if k not in skip and is_dataclass(getattr(base, k))}
    flat = check_param_types(cls, {k: v for k, v in d.items() if k not in nested}, name,
                             skip=tuple(skip) + tuple(nested))
    return replace(base, **flat, **nested)
