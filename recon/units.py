"""Length units. Everything inside vascsim is millimetres; convert at the boundary."""

from .errors import InputError

__all__ = ["UNIT_TO_MM", "to_mm_factor", "M_PER_MM", "MM_PER_M"]

UNIT_TO_MM = {"um": 1e-3, "mm": 1.0, "cm": 10.0, "m": 1000.0}
#: ``length_m = length_mm * M_PER_MM`` (MuJoCo scenes and USD stages are in metres)
M_PER_MM = 1e-3
#: ``length_mm = length_m * MM_PER_M``
MM_PER_M = 1e3


def to_mm_factor(units: str) -> float:
    """Factor that converts a length in ``units`` to millimetres.

    Raises :class:`InputError` for an unknown unit name.
    """
    try:
        return UNIT_TO_MM[str(units).strip().lower()]
    except KeyError:
        raise InputError(
            f"units={units!r} is not a known length unit; expected one of {sorted(UNIT_TO_MM)}"
        ) from None
