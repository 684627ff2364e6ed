"""Supervisor: the latched failsafe state machine DISARMED -> ARMING -> ACTIVE -> FAILSAFE, and the
sidecar's liveness watch. ``arm`` is the one way to arm and is accepted only in DISARMED; every trigger
latches FAILSAFE with a reason (``tdfh_rt.states``) until ``disarm``; an MCU reset also locks arming
for the rest of the process. ``check_*`` and the transitions are real-time side (scalar comparisons;
only the rare event tuple of a state change allocates). The triggers and their defaults:
docs/daemon.md ("Lifecycle and states", "Failsafe triggers").
"""

from __future__ import annotations

import math
import os
import signal

# the states and reasons live in tdfh_rt.states; these names stay importable from here
from tdfh_rt.states import (ACTIVE, ARMING, BACKEND, DISARMED, ESTOP, FAILSAFE, FAILSAFE_CODE,
                            FAILSAFE_REASONS, INVALID, LINK_DEGRADED, MCU_RESET, NONFINITE, OPERATOR,
                            OUTPUT, OVERRUNS, PSI_RATE, SIDECAR, STALE, STATE_NAMES, THETA_RANGE,
                            THETA_RATE, WATCHDOG)

__all__ = ["ACTIVE", "ARMING", "BACKEND", "DISARMED", "ESTOP", "FAILSAFE", "INVALID", "LINK_DEGRADED",
           "MCU_RESET", "NONFINITE", "OPERATOR", "OUTPUT", "OVERRUNS", "PSI_RATE", "SIDECAR",
           "STALE", "STATE_NAMES", "THETA_RANGE", "THETA_RATE", "WATCHDOG", "Supervisor", "SidecarWatch",
           "supervisor_from_config"]


class Supervisor:
    """Safety state machine. Times are in loop ticks; the event list holds (tick, kind, detail)."""

    def __init__(self, T: float, *, arm_time: float = 2.0, stale_ms: float = 20.0,
                 theta_min: float = -1.2, theta_max: float = 1.2, theta_rate_max: float = 5.0,
                 psi_rate_max: float = 10.0, rate_filter: float = 30.0, overrun_streak: int = 10,
                 link_loss_max: float = 0.2, link_window: int = 1000) -> None:
        self.T = T
        self.arm_ticks = int(round(arm_time / T))
        self.stale_ns = int(stale_ms * 1e6)
        self.theta_min = theta_min
        self.theta_max = theta_max
        self.theta_rate_max = theta_rate_max
        self.psi_rate_max = psi_rate_max
        self._a = math.exp(-rate_filter * T)
        self._b = (1.0 - self._a) / T
        self.overrun_limit = overrun_streak
        self.state = DISARMED
        self.reason = ""
        self.reason_code = 0
        self.events: list[tuple[int, str, str]] = []
        self.arm_count = 0
        self.arm_lock = ""             # why arming is refused for good (MCU_RESET), else ''
        self._arming_left = 0
        self._streak = 0
        self._fresh = True
        self._prev_th = self._prev_ps = 0.0
        self.rate_th = self.rate_ps = 0.0
        # the link: one byte per MCU sample period of the sliding window, 1 = that sample was lost
        self.link_window = int(link_window)
        self.link_loss_max = link_loss_max
        self._link_limit = link_loss_max * self.link_window
        self._link_ring = bytearray(self.link_window)
        self._link_i = 0
        self.link_lost_window = 0      # lost samples in the window now
        self.link_lost_peak = 0        # the most the window ever held
        self.link_lost = 0             # lost samples in the run
        self.link_samples = 0          # samples received

    # ------------------------------------------------------------------ transitions
    def note(self, tick: int, kind: str, detail: str) -> None:
        """Add an event (tick, kind, detail) to the run's event list: the supervisor's own state
        changes, and what the loop reports (the run's completion, a lost sidecar). Rare path (appends
        one tuple)."""
        self.events.append((tick, kind, detail))

    def arm(self, tick: int) -> str:
        """Request arming. Returns '' when accepted, else the reason it is refused. Real-time side."""
        if self.arm_lock:
            return f"{self.arm_lock}: arming is refused until the daemon is restarted"
        if self.state == FAILSAFE:
            return "failsafe latched: disarm first"
        if self.state != DISARMED:
            return "already armed"
        self.state = ARMING
        self._arming_left = self.arm_ticks
        self.arm_count += 1
        self.note(tick, "state", "ARMING")
        return ""

    def arm_blocker(self, theta: float, psi: float, valid: bool, estop: bool, watchdog: bool) -> str:
        """Why arming on this sample would trip at once ('' when it would not): ``check_sample``'s
        own checks (``_sensor_fault``) but the age, on the last sample and the rate estimate. The
        loop refuses an operator's arm for it. Before the first sample there is nothing to judge:
        the first tick's checks apply. Real-time side (scalar comparisons)."""
        if self._fresh:
            return ""
        finite = theta == theta and psi == psi and abs(theta) < 1e9 and abs(psi) < 1e9
        return self._sensor_fault(theta, valid, 0, estop, watchdog, finite)

    def disarm(self, tick: int) -> None:
        """Back to DISARMED from any state; clears a latched failsafe. Real-time side."""
        if self.state != DISARMED:
            self.state = DISARMED
            self.reason = ""
            self.reason_code = 0
            self.note(tick, "state", "DISARMED")

    def trip(self, tick: int, reason: str, detail: str = "") -> None:
        """Latch FAILSAFE (the first reason is kept). An MCU reset also locks arming, even when a
        failsafe was already latched or the state was DISARMED. Real-time side."""
        if reason == MCU_RESET:
            self.arm_lock = MCU_RESET
        if self.state != FAILSAFE:
            self.state = FAILSAFE
            self.reason = reason
            self.reason_code = FAILSAFE_CODE.get(reason, 0)
            self.note(tick, "failsafe", reason + (f": {detail}" if detail else ""))

    def advance_arming(self, tick: int) -> bool:
        """Count down ARMING; returns True on the tick that becomes ACTIVE. Real-time side."""
        if self.state != ARMING:
            return False
        if self._arming_left > 0:
            self._arming_left -= 1
            return False
        self.state = ACTIVE
        self.note(tick, "state", "ACTIVE")
        return True

    # ------------------------------------------------------------------ checks
    def check_sample(self, tick: int, theta: float, psi: float, valid: bool, age_ns: int,
                     estop: bool, watchdog: bool) -> None:
        """Sensor-side triggers; trips only while ARMING or ACTIVE. Real-time side."""
        # the rate estimate runs in every state so it is settled when the run starts
        if theta == theta and psi == psi and abs(theta) < 1e9 and abs(psi) < 1e9:
            if self._fresh:
                self._prev_th = theta
                self._prev_ps = psi
                self._fresh = False
            a = self._a
            b = self._b
            self.rate_th = a * self.rate_th + b * (theta - self._prev_th)
            self.rate_ps = a * self.rate_ps + b * (psi - self._prev_ps)
            self._prev_th = theta
            self._prev_ps = psi
            finite = True
        else:
            finite = False
        st = self.state
        if st != ARMING and st != ACTIVE:
            return
        why = self._sensor_fault(theta, valid, age_ns, estop, watchdog, finite)
        if why:
            detail = (f"{age_ns / 1e6:.1f} ms old" if why == STALE else
                      f"{theta:.3f} rad" if why == THETA_RANGE else
                      f"{self.rate_th:.2f} rad/s" if why == THETA_RATE else
                      f"{self.rate_ps:.2f} rad/s" if why == PSI_RATE else "")
            self.trip(tick, why, detail)

    def _sensor_fault(self, theta: float, valid: bool, age_ns: int, estop: bool, watchdog: bool,
                      finite: bool) -> str:
        """The first sensor-side trigger a sample fails, in the order they latch, or ''. One copy
        for ``check_sample`` and ``arm_blocker``. Real-time side (returns a constant)."""
        if estop:
            return ESTOP
        if watchdog:
            return WATCHDOG
        if age_ns > self.stale_ns:
            return STALE
        if not valid:
            return INVALID
        if not finite:
            return NONFINITE
        if theta < self.theta_min or theta > self.theta_max:
            return THETA_RANGE
        if abs(self.rate_th) > self.theta_rate_max:
            return THETA_RATE
        if abs(self.rate_ps) > self.psi_rate_max:
            return PSI_RATE
        return ""

    def check_link(self, tick: int, adv: int) -> None:
        """One new MCU sample, ``adv`` sample periods after the previous one (``adv - 1`` lost). More
        than ``link_loss_max`` of the last ``link_window`` samples lost trips "link degraded" while
        ARMING or ACTIVE. A preallocated ring of one byte per period, updated in place. Real-time
        side."""
        ring = self._link_ring
        n = self.link_window
        i = self._link_i
        c = self.link_lost_window
        lost = adv - 1
        self.link_lost += lost
        self.link_samples += 1
        m = lost if lost < n else n
        while m > 0:
            c += 1 - ring[i]
            ring[i] = 1
            i += 1
            if i == n:
                i = 0
            m -= 1
        c -= ring[i]
        ring[i] = 0
        i += 1
        if i == n:
            i = 0
        self._link_i = i
        self.link_lost_window = c
        if c > self.link_lost_peak:
            self.link_lost_peak = c
        if c > self._link_limit and (self.state == ACTIVE or self.state == ARMING):
            self.trip(tick, LINK_DEGRADED, f"{c} of the last {n} MCU samples lost "
                      f"(limit {self.link_loss_max:g})")

    def link_summary(self) -> dict:
        """The link's loss figures for the run summary. Lifecycle side."""
        return {"samples": self.link_samples, "lost": self.link_lost,
                "window_samples": self.link_window, "loss_max": self.link_loss_max,
                "peak_lost_in_window": self.link_lost_peak}

    def check_output(self, tick: int, u1: float, u2: float) -> None:
        """Controller-output trigger. Real-time side."""
        if not (u1 - u1 == 0.0 and u2 - u2 == 0.0):  # NaN or inf
            self.trip(tick, OUTPUT)

    def overrun(self, tick: int, late: bool) -> None:
        """Count consecutive overruns; a streak trips the failsafe in any armed state. Real-time side."""
        if late:
            self._streak += 1
            if self._streak >= self.overrun_limit and (self.state == ACTIVE or self.state == ARMING):
                self.trip(tick, OVERRUNS, f"{self._streak} in a row")
        else:
            self._streak = 0


class SidecarWatch:
    """Liveness of the sidecar process (which logs and serves the control socket), checked by the
    loop every ``every`` ticks with ``check``.

    - Dead (exited, killed) or stopped (SIGSTOP): one ``waitid(WEXITED | WSTOPPED | WNOHANG |
      WNOWAIT)`` system call on its pid. It does not block, it allocates nothing while the child runs,
      and ``WNOWAIT`` leaves the child for ``Sidecar`` to reap.
    - Stalled (alive but not draining): the ring's read count has not moved for ``stall_ms`` while
      records wait in the ring.
    """

    def __init__(self, pid: int, ring, *, every: int = 4, stall_ms: float = 5000.0) -> None:
        self.pid = pid
        self.ring = ring
        self.every = every
        self.stall_ns = int(stall_ms * 1e6)
        self._waitid = os.waitid
        self._P_PID = os.P_PID
        self._flags = os.WEXITED | os.WSTOPPED | os.WNOHANG | os.WNOWAIT
        self._last_read = -1
        self._last_ns = 0

    def check(self, now_ns: int) -> str:
        """'' while the sidecar lives and drains, else what happened to it. Real-time side: one
        non-blocking system call and two shared-memory reads; the text is built only on a loss."""
        try:
            info = self._waitid(self._P_PID, self.pid, self._flags)
        except ChildProcessError:
            return "the process is gone"
        if info is not None:
            return _child_fate(info)
        ring = self.ring
        r = ring.read
        if r != self._last_read:
            self._last_read = r
            self._last_ns = now_ns
        elif now_ns - self._last_ns > self.stall_ns and ring.pending() > 0:
            return f"stalled: no record drained for {(now_ns - self._last_ns) / 1e6:.0f} ms"
        return ""


def _child_fate(info) -> str:
    """Text of a ``waitid`` result (rare path)."""
    def name(n):
        try:
            return signal.Signals(n).name
        except ValueError:
            return f"signal {n}"
    code = info.si_code
    if code == os.CLD_EXITED:
        return f"exited with code {info.si_status}"
    if code in (os.CLD_KILLED, os.CLD_DUMPED):
        return f"killed by {name(info.si_status)}"
    if code in (os.CLD_STOPPED, os.CLD_TRAPPED):
        return f"stopped by {name(info.si_status)}"
    return f"state change {code}"


def supervisor_from_config(cfg) -> Supervisor:
    """Lifecycle side."""
    s = cfg.safety
    return Supervisor(cfg.loop.period, arm_time=cfg.esc.arm_time, stale_ms=s.stale_ms,
                      theta_min=s.theta_min, theta_max=s.theta_max, theta_rate_max=s.theta_rate_max,
                      psi_rate_max=s.psi_rate_max, rate_filter=s.rate_filter,
                      overrun_streak=s.overrun_streak, link_loss_max=cfg.bridge.link_loss_max,
                      link_window=cfg.bridge.link_window_ms)
