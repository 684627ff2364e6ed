"""Controller gains by name, for the MAVLink parameter protocol (``tdfh_rt.sidecar.telemetry``).

- FFC (``ffc``, ``ffc-paper``, ``ffc-tuned``): the continuous gains k0..k_{m+2} of each axis,
  ``FFC_P_K0``... for pitch and ``FFC_Y_K0``... for yaw: the coefficients of the design polynomial
  s^(m+3) + k_{m+2} s^(m+2) + ... + k0 (docs/control.md). A new value re-runs the discrete pole
  placement of that axis; a value that makes the polynomial non-Hurwitz is refused.
- LQR (``lqr``, ``lqr-paper``, ``lqr-tuned``): the 12 entries of K, ``LQR_K1_1``..``LQR_K2_6``: row 1
  gives U_theta, row 2 U_psi; the columns are e_theta, e_psi, e_theta', e_psi', int e_theta,
  int e_psi.

``gain_table`` is lifecycle side. ``set_gain`` runs in the loop's process, on the rare path of the
SET_GAIN mailbox command, which the loop accepts only while DISARMED.
"""

from __future__ import annotations

import math

from tdfh_rt.control.ffc import FFC, AxisDesign, FFCAxis, is_hurwitz
from tdfh_rt.control.lqr import LQR

#: largest magnitude accepted for any gain
GAIN_LIMIT = 1e6


def gain_table(ctrl) -> list[tuple[str, float]]:
    """(name, value) of every settable gain of ``ctrl``, in index order (names fit MAVLink's 16)."""
    if isinstance(ctrl, FFC):
        out = []
        for tag, design in zip(("P", "Y"), ctrl.designs):
            out += [(f"FFC_{tag}_K{j}", float(v)) for j, v in enumerate(design.k)]
        return out
    if isinstance(ctrl, LQR):
        return [(f"LQR_K{r + 1}_{c + 1}", float(ctrl.K[r][c])) for r in range(2) for c in range(6)]
    return []


#: why ``set_gain`` refused a value (its answer; "" is accepted)
NO_SUCH_GAIN = "index"
BAD_VALUE = "value"
NOT_HURWITZ = "unstable"
DESIGN_FAILED = "design"


def set_gain(ctrl, index: int, value: float) -> str:
    """Set gain ``index`` of ``gain_table(ctrl)`` to ``value``: "" when done, else why it was refused
    (``NO_SUCH_GAIN``, ``BAD_VALUE``, ``NOT_HURWITZ``, ``DESIGN_FAILED``), and nothing changes.
    Also how ``replay --verify`` repeats a logged gain change, so the replayed controller is the
    loop's to the bit."""
    if not 0 <= index < len(gain_table(ctrl)):
        return NO_SUCH_GAIN
    if not (isinstance(value, float) and math.isfinite(value) and abs(value) <= GAIN_LIMIT):
        return BAD_VALUE
    if isinstance(ctrl, FFC):
        n1 = len(ctrl.designs[0].k)
        axis = 0 if index < n1 else 1
        j = index - (0 if axis == 0 else n1)
        old = ctrl.designs[axis]
        k = list(old.k)
        k[j] = value
        try:
            if not is_hurwitz(k):
                return NOT_HURWITZ
            design = AxisDesign.from_gains(k, old.T)
        except (ValueError, ArithmeticError):
            return DESIGN_FAILED
        net = FFCAxis(design)
        if axis == 0:
            ctrl.pitch = net
        else:
            ctrl.yaw = net
        ctrl.designs[axis] = design
        return ""
    r, c = divmod(index, 6)
    rows = [list(row) for row in ctrl.K]
    rows[r][c] = value
    ctrl.K = tuple(tuple(row) for row in rows)
    setattr(ctrl, f"_k{r + 1}{c}", value)
    return ""
