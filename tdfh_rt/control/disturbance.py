"""Tail-rotor tilt schedules phi(t), the five disturbance cases of SPEC §5 (rad).

Case 2's step schedule and case 5's reading of the garbled formula are ours (SPEC §5). ``phi_case``
returns a scalar function; evaluating it is real-time side.
"""

from __future__ import annotations

import math
from typing import Callable

CASES = (1, 2, 3, 4, 5)

#: case 2: (time from which the value holds, phi)
CASE2_STEPS = ((0.0, 0.0), (30.0, 0.3), (50.0, -0.3), (70.0, 0.5), (90.0, -0.5), (110.0, 0.0))


def _case1(t: float) -> float:
    return 0.0


def _case2(t: float) -> float:
    value = 0.0
    for start, phi in CASE2_STEPS:
        if t >= start:
            value = phi
        else:
            break
    return value


def _case3(t: float) -> float:
    return 0.6 * math.sin(t)


def _case4(t: float) -> float:
    return 0.2 * math.sin(t)


def _case5(t: float) -> float:
    u = t + 6.0
    return 0.6 * math.sin(0.2 * u * math.sin(0.05 * u))


_TABLE: dict[int, Callable[[float], float]] = {1: _case1, 2: _case2, 3: _case3, 4: _case4, 5: _case5}


def phi_case(case: int) -> Callable[[float], float]:
    """The phi(t) function of a disturbance case 1-5."""
    try:
        return _TABLE[case]
    except KeyError:
        raise ValueError(f"disturbance case must be one of 1-5, got {case}") from None


def case5_frequency(t: float) -> float:
    """Instantaneous angular frequency of case 5: d/dt of 0.2 u sin(0.05 u), u = t + 6."""
    u = t + 6.0
    return abs(0.2 * math.sin(0.05 * u) + 0.2 * u * 0.05 * math.cos(0.05 * u))
