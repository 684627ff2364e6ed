"""The per-tick record's fixed layout: ``RECORD_FIELDS`` (name and struct code, little-endian, no
padding), its ``struct``, the ``FLAG_*`` bits, the layout checksum that a ring checks on attach, the
preallocated ``TickRecord`` the loop fills every tick, and decoding. The fields and the flags:
docs/daemon.md ("The per-tick record"); the state and mode codes: ``tdfh_rt.states``.
"""

from __future__ import annotations

import math
import struct
import zlib

from tdfh_rt.states import ACTIVE, ARMING, DISARMED, FAILSAFE, MODE_NAMES, STATE_NAMES  # noqa: F401


#: name and struct code of every field, in wire order
RECORD_FIELDS: list[tuple[str, str]] = [
    ("seq", "Q"),           # tick index since loop start
    ("t_loop", "d"),        # s since loop start
    ("t", "d"),             # scenario time, s; 0 before the first ACTIVE tick
    ("state", "B"),         # STATE_NAMES
    ("mode", "B"),          # MODE_NAMES
    ("flags", "H"),         # FLAG_* bits
    ("theta", "d"),
    ("psi", "d"),
    ("theta_ref", "d"),
    ("theta_ref_d", "d"),
    ("theta_ref_dd", "d"),
    ("psi_ref", "d"),
    ("psi_ref_d", "d"),
    ("psi_ref_dd", "d"),
    ("e_theta", "d"),
    ("e_psi", "d"),
    ("u_theta", "d"),
    ("u_psi", "d"),
    ("u_theta_raw", "d"),
    ("u_psi_raw", "d"),
    ("pulse_mr", "H"),      # main rotor ESC pulse, us
    ("pulse_tr", "H"),      # tail rotor ESC pulse, us
    ("pulse_servo", "H"),   # phi-tilt servo pulse, us
    ("phi", "d"),
    ("x0", "d"),            # controller internal states, zero-padded
    ("x1", "d"),
    ("x2", "d"),
    ("x3", "d"),
    ("x4", "d"),
    ("x5", "d"),
    ("theta_true", "d"),    # true plant state on the simulated plant, NaN on hardware
    ("psi_true", "d"),
    ("wake_ns", "q"),       # wake lateness
    ("compute_ns", "q"),    # compute time
    ("completion_ns", "q"), # deadline to command written
    ("sample_age_ns", "q"), # sample age when the command was written
    ("sample_seq", "I"),    # sequence number of the sensor sample used
]

RECORD_FORMAT: str = "<" + "".join(code for _, code in RECORD_FIELDS)
RECORD_STRUCT = struct.Struct(RECORD_FORMAT)
RECORD_SIZE: int = RECORD_STRUCT.size
FIELD_NAMES: tuple[str, ...] = tuple(name for name, _ in RECORD_FIELDS)
#: position of each field in a decoded tuple
FIELD_INDEX: dict[str, int] = {name: i for i, name in enumerate(FIELD_NAMES)}

STATE_DISARMED, STATE_ARMING, STATE_ACTIVE, STATE_FAILSAFE = DISARMED, ARMING, ACTIVE, FAILSAFE

FLAG_STALE = 1
FLAG_INVALID = 2
FLAG_NONFINITE = 4
FLAG_OVERRUN = 8
FLAG_SAT_THETA = 16
FLAG_SAT_PSI = 32
FLAG_ESTOP = 64
FLAG_WATCHDOG = 128
FLAG_HELD = 512        # no new MCU sample this tick: the controller did not step, the command was held
FLAG_NAMES: dict[int, str] = {
    FLAG_STALE: "stale", FLAG_INVALID: "invalid", FLAG_NONFINITE: "nonfinite",
    FLAG_OVERRUN: "overrun", FLAG_SAT_THETA: "sat_theta", FLAG_SAT_PSI: "sat_psi",
    FLAG_ESTOP: "estop", FLAG_WATCHDOG: "watchdog", FLAG_HELD: "held",
}

_INT_CODES = frozenset("BHIQq")
_NAN_FIELDS = frozenset(("theta_true", "psi_true"))
#: checksum of the layout, stored in the ring header so that a mismatched build refuses to attach
LAYOUT_CRC: int = zlib.crc32((RECORD_FORMAT + "|" + ",".join(FIELD_NAMES)).encode())


def flag_names(flags: int) -> list[str]:
    """Names of the bits set in ``flags`` (unknown bits as ``bit<N>``)."""
    out = []
    for bit in range(16):
        v = 1 << bit
        if flags & v:
            out.append(FLAG_NAMES.get(v, f"bit{bit}"))
    return out


class TickRecord:
    """One tick's record, preallocated once; the loop assigns its attributes every tick.

    Integer fields (seq, state, mode, flags, pulse_*, *_ns, sample_seq) must hold ints in range of
    their struct code; the others hold floats. Unused controller states stay 0.0; theta_true and
    psi_true start as NaN (hardware has no true state).
    """

    __slots__ = FIELD_NAMES

    def __init__(self) -> None:
        for name, code in RECORD_FIELDS:
            if name in _NAN_FIELDS:
                setattr(self, name, math.nan)
            else:
                setattr(self, name, 0 if code in _INT_CODES else 0.0)

    def as_dict(self) -> dict:
        """The fields as a dict (not real-time: allocates)."""
        return {name: getattr(self, name) for name in FIELD_NAMES}


def decode(data) -> dict:
    """One record's bytes (exactly RECORD_SIZE) to a dict keyed by field name."""
    return dict(zip(FIELD_NAMES, RECORD_STRUCT.unpack(data)))


def as_dict(values: tuple) -> dict:
    """A tuple from ``RecordRing.pop_into`` (FIELD_NAMES order) to a dict."""
    return dict(zip(FIELD_NAMES, values))
