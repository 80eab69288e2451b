"""The separation standard: how far apart two aircraft must stay.

Two aircraft are **in conflict** when they are closer than `min_horizontal_m` horizontally
*and* closer than `min_vertical_m` vertically at the same moment; either distance alone at or
above its minimum keeps them separated (the rule of ICAO's horizontal/vertical minima). The
scenario keys are `[safety] min_horizontal_separation_m` and `min_vertical_separation_m`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

BoolArray = npt.NDArray[np.bool_]

HORIZONTAL_KEY: Final = "safety.min_horizontal_separation_m"
VERTICAL_KEY: Final = "safety.min_vertical_separation_m"
DEFAULT_HORIZONTAL_M: Final = 100.0
DEFAULT_VERTICAL_M: Final = 30.0
MAX_HORIZONTAL_M: Final = 10_000.0
"""Larger than any field a team of small UAVs flies: a bigger value is a unit mistake (feet,
or a distance in some other key)."""
MAX_VERTICAL_M: Final = 1_000.0


def horizontal_problem(value_m: float) -> str | None:
    """Why `value_m` cannot be the horizontal minimum (None when it can)."""
    return _problem(value_m, MAX_HORIZONTAL_M)


def vertical_problem(value_m: float) -> str | None:
    """Why `value_m` cannot be the vertical minimum (None when it can)."""
    return _problem(value_m, MAX_VERTICAL_M)


def _problem(value_m: float, upper_m: float) -> str | None:
    if isinstance(value_m, bool) or not isinstance(value_m, int | float):
        return f"expected a number of metres, got {type(value_m).__name__}"
    if not math.isfinite(value_m):
        return "must be a finite number of metres"
    if value_m <= 0.0:
        return "must be > 0 m (a separation standard of zero keeps nobody apart)"
    if value_m > upper_m:
        return f"must be at most {upper_m:g} m"
    return None


@dataclass(frozen=True)
class SeparationStandard:
    """Minimum horizontal and vertical distances (metres); raises ValueError when unusable."""

    min_horizontal_m: float = DEFAULT_HORIZONTAL_M
    min_vertical_m: float = DEFAULT_VERTICAL_M

    def __post_init__(self) -> None:
        for key, value, check in (
            (HORIZONTAL_KEY, self.min_horizontal_m, horizontal_problem),
            (VERTICAL_KEY, self.min_vertical_m, vertical_problem),
        ):
            problem = check(value)
            if problem is not None:
                raise ValueError(f"{key} = {value!r}: {problem}")

    def in_conflict(self, dh_m: float, dv_m: float) -> bool:
        """Both minima violated at once (distances in metres; `dv_m` may be signed)."""
        return dh_m < self.min_horizontal_m and abs(dv_m) < self.min_vertical_m

    def conflicts(self, dh_m: npt.ArrayLike, dv_m: npt.ArrayLike) -> BoolArray:
        """`in_conflict` element-wise over arrays."""
        dh = np.asarray(dh_m, dtype=np.float64)
        dv = np.abs(np.asarray(dv_m, dtype=np.float64))
        return np.asarray((dh < self.min_horizontal_m) & (dv < self.min_vertical_m))

    def margin(self, dh_m: npt.ArrayLike, dv_m: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """`max(dh / H, |dv| / V) - 1`: negative exactly when in conflict, 0 on the boundary.
        Dimensionless, so one number ranks how close a pair came in either direction."""
        dh = np.asarray(dh_m, dtype=np.float64) / self.min_horizontal_m
        dv = np.abs(np.asarray(dv_m, dtype=np.float64)) / self.min_vertical_m
        return np.asarray(np.maximum(dh, dv) - 1.0, dtype=np.float64)
