"""The backend seam: one small abstract class between the loop and the bench I/O.

A backend gives the latest sample, takes a command, and reports its health. Lifecycle methods
(``open``, ``close``, ``health``, ``bind_clock``, ``on_scenario``, ``on_state``) run outside the
real-time path, and the hooks among them default to doing nothing, so a backend overrides only what
it needs; ``wait``, ``read`` and ``write`` run inside it and must not allocate, log or block beyond
their timeout.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

from tdfh_rt.errors import SetupError


class BackendError(SetupError):
    """The bench I/O failed (device gone, bus error, bad frame stream). The loop trips FAILSAFE with
    ``reason`` (a ``tdfh_rt.states`` failsafe reason)."""

    reason = "backend error"
    where = "--backend"


class McuResetError(BackendError):
    """The MCU rebooted under a running daemon: a boot HELLO nobody asked for, its BOOT flag again
    after it had cleared, or a jump of its sequence or clock that no frame loss explains."""

    reason = "MCU reset"


class Sample:
    """One sensor sample, mutated in place by the backend (no allocation per tick)."""

    __slots__ = ("seq", "t_us", "theta", "psi", "valid", "estop", "watchdog", "arrival_ns",
                 "theta_true", "psi_true")

    def __init__(self) -> None:
        self.seq = 0
        self.t_us = 0
        self.theta = 0.0
        self.psi = 0.0
        self.valid = False
        self.estop = False
        self.watchdog = False
        self.arrival_ns = 0
        self.theta_true = float("nan")
        self.psi_true = float("nan")


class Command:
    """One actuator command, mutated in place by the loop."""

    __slots__ = ("seq", "pulse_mr", "pulse_tr", "pulse_servo", "armed", "active", "u_theta", "u_psi",
                 "phi")

    def __init__(self) -> None:
        self.seq = 0
        self.pulse_mr = 800
        self.pulse_tr = 800
        self.pulse_servo = 1500
        self.armed = False
        self.active = False
        self.u_theta = 0.0
        self.u_psi = 0.0
        self.phi = 0.0


class Backend(ABC):
    """Abstract bench I/O.

    ``paced`` is True when the device paces the loop (serial, CAN: the MCU's sensor frames), False when
    the loop paces itself with its clock (``sim://``).
    """

    paced: bool = False
    url: str = ""

    def __init__(self) -> None:
        self.sample = Sample()

    # lifecycle side ------------------------------------------------------------
    def open(self) -> None:
        """Open the device. Raises BackendError with a clear message."""

    @abstractmethod
    def close(self) -> None:
        """Send the zero command, then release the device. Must be safe to call twice."""

    def health(self) -> dict:
        return {"url": self.url}

    def bind_clock(self, clock) -> None:
        """The loop's clock (``tdfh_rt.rt.timing``), given by the loop before its first tick.
        Self-paced backends stamp their samples' arrival with it; the default ignores it. Lifecycle
        side."""

    def on_scenario(self, scenario) -> None:
        """The scenario of the next arm, given by the loop when the operator selects another one
        (SELECT, only while DISARMED). A backend whose plant depends on the scenario (``sim://``)
        takes it here; the default ignores it. Rare path, called from the loop."""

    def on_state(self, state: int) -> None:
        """The supervisor changed state (a ``tdfh_rt.states`` code; rare). The default ignores it.
        Lifecycle side, called from the loop."""

    # real-time side ------------------------------------------------------------
    def wait(self, timeout_ns: int) -> bool:
        """Paced backends: block until a new sample arrives or the timeout passes. Real-time side."""
        return True

    @abstractmethod
    def read(self) -> Sample:
        """Refresh and return ``self.sample`` (the same object every tick). Real-time side."""

    @abstractmethod
    def write(self, cmd: Command) -> None:
        """Send the command. Real-time side."""
