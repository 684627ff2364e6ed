"""The names the whole system agrees on: supervisor states, command modes, failsafe reasons and
refusal reasons, each with the code that travels in the per-tick record or the mailbox.

A leaf (it imports nothing): the loop, the supervisor, the record layout, the
sidecar, the command-line tools and the reports all read these from here. The state machine itself is
``tdfh_rt.rt.supervisor``; the wire layout is docs/architecture.md.
"""

from __future__ import annotations

# -- supervisor states (the record's ``state`` byte)
DISARMED, ARMING, ACTIVE, FAILSAFE = 0, 1, 2, 3
STATE_NAMES = ("DISARMED", "ARMING", "ACTIVE", "FAILSAFE")

# -- command modes (the record's ``mode`` byte, the mailbox's MODE argument)
MODE_NAMES = ("scenario", "hold", "setpoint")
MODE_SCENARIO, MODE_HOLD, MODE_SETPOINT = range(3)

# -- failsafe reasons: why the supervisor latched FAILSAFE
STALE = "stale sample"
INVALID = "invalid sample"
NONFINITE = "non-finite sample"
THETA_RANGE = "theta out of range"
THETA_RATE = "theta rate too high"
PSI_RATE = "psi rate too high"
OUTPUT = "non-finite controller output"
OVERRUNS = "overrun streak"
BACKEND = "backend error"
ESTOP = "MCU e-stop"
WATCHDOG = "MCU watchdog"
OPERATOR = "operator stop"
MCU_RESET = "MCU reset"
LINK_DEGRADED = "link degraded"
SIDECAR = "sidecar lost"
#: failsafe reason code -> text; the code travels in the per-tick record's flags (bits 10-15)
FAILSAFE_REASONS = ("", STALE, INVALID, NONFINITE, THETA_RANGE, THETA_RATE, PSI_RATE, OUTPUT, OVERRUNS,
                    BACKEND, ESTOP, WATCHDOG, OPERATOR, MCU_RESET, LINK_DEGRADED, SIDECAR)
#: failsafe reason text -> code
FAILSAFE_CODE = {r: i for i, r in enumerate(FAILSAFE_REASONS)}

# -- refusal reasons: why the loop refused a mailbox command (the ack's ``reason`` word)
REASON_NONE = 0
REFUSED_FAILSAFE_LATCHED = 1
REFUSED_NOT_DISARMED = 2
REFUSED_SYSTEMD_ARM = 3
REFUSED_BAD_MODE = 4
REFUSED_ARMED = 5
REFUSED_NOT_ACTIVE = 6
REFUSED_BAD_SETPOINT = 7
REFUSED_BACKEND = 8
REFUSED_UNKNOWN_COMMAND = 9
REFUSED_SHUTTING_DOWN = 10
REFUSED_EXPIRED = 11
REFUSED_BAD_SELECTION = 12
REFUSED_BAD_GAIN = 13
REFUSED_MCU_RESET = 14
REFUSED_NOT_READY = 15
REFUSED_GAIN_VALUE = 16
REFUSED_GAIN_UNSTABLE = 17
REFUSED_GAIN_DESIGN = 18
#: refusal code -> text, for the operator
REFUSAL_REASONS: dict[int, str] = {
    REASON_NONE: "",
    REFUSED_FAILSAFE_LATCHED: "the failsafe is latched: disarm first to clear it",
    REFUSED_NOT_DISARMED: "not DISARMED: arm is accepted only from DISARMED",
    REFUSED_SYSTEMD_ARM: "arming this way is not allowed when started by systemd",
    REFUSED_BAD_MODE: "unknown mode",
    REFUSED_ARMED: "not allowed while armed: disarm first",
    REFUSED_NOT_ACTIVE: "not ACTIVE",
    REFUSED_BAD_SETPOINT: "setpoint outside the allowed range",
    REFUSED_BACKEND: "the backend is not healthy",
    REFUSED_UNKNOWN_COMMAND: "unknown command code",
    REFUSED_SHUTTING_DOWN: "the daemon is shutting down",
    REFUSED_EXPIRED: "the command expired before the loop took it",
    REFUSED_BAD_SELECTION: "no such scenario or disturbance case",
    REFUSED_BAD_GAIN: "this controller has no gain of that index",
    REFUSED_GAIN_VALUE: "a gain must be a finite number of magnitude 1e6 or less",
    REFUSED_GAIN_UNSTABLE: ("with that value the axis's design polynomial is not Hurwitz (an unstable "
                            "closed loop): the gains are unchanged"),
    REFUSED_GAIN_DESIGN: "the discrete design of these gains failed: the gains are unchanged",
    REFUSED_MCU_RESET: ("the MCU rebooted under this daemon (MCU reset), so the encoder zero is not "
                        "verified: arming stays refused until the daemon is restarted. Stop it, let "
                        "the body rest on its lower stop, reset the MCU there, check the rest angle "
                        "with 'tdfh-rt check sensors', then start the daemon again"),
    REFUSED_NOT_READY: ("the body is not ready to arm: the last sample fails a failsafe check (pitch "
                        "out of range or moving too fast, e-stop, MCU watchdog, invalid sample), so "
                        "arming would latch FAILSAFE at once; see 'tdfh-rt ctl status'"),
}


def state_name(state: int) -> str:
    """The name of a state code, or ``state N`` for a code no state has."""
    return STATE_NAMES[state] if 0 <= state < len(STATE_NAMES) else f"state {state}"


def refusal_text(reason: int, detail: int = 0, x1: float = 0.0, x2: float = 0.0) -> str:
    """The operator's text of a refusal code (a code no reason has is named by its number), with
    the ack's detail where the reason has one (REFUSED_NOT_READY: the check and the angles)."""
    if reason == REFUSED_NOT_READY and 0 < detail < len(FAILSAFE_REASONS):
        return (f"the body is not ready to arm: {FAILSAFE_REASONS[detail]} (theta {x1:.3f} rad, "
                f"psi {x2:.3f} rad), so arming would latch FAILSAFE at once; see 'tdfh-rt ctl status'")
    return REFUSAL_REASONS.get(reason) or f"refused (reason code {reason})"
