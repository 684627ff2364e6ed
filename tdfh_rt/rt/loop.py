"""The 1 kHz loop: read -> supervise -> control -> actuate -> write, plus the per-tick record. The same
code runs against every backend: self-paced ones (``sim://``) on absolute deadlines of the injected
clock, device-paced ones (serial, CAN) on the MCU's sensor frames, where time follows the MCU and a
tick without a new sample holds the last command. ``Loop.run`` is the real-time side (scalar code on
preallocated state); construction, the rare-path commands and the summary are lifecycle side. The
loop gets built objects and a ``LoopSettings``, never the config. Pacing, holding, the figures and
why: docs/daemon.md ("The loop and its figures") and docs/control.md.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from time import perf_counter_ns

from tdfh_rt.backends.base import BackendError, Command
from tdfh_rt.control.actuation import ESC_ZERO_US, pulse_us
from tdfh_rt.control.disturbance import phi_case
from tdfh_rt.control.gains import BAD_VALUE, DESIGN_FAILED, NO_SUCH_GAIN, NOT_HURWITZ, set_gain
from tdfh_rt.control.reference import Move, Reference, scenario_references
from tdfh_rt.ipc.layout import (FLAG_ESTOP, FLAG_HELD, FLAG_INVALID, FLAG_NONFINITE, FLAG_OVERRUN,
                                FLAG_SAT_PSI, FLAG_SAT_THETA, FLAG_WATCHDOG)
from tdfh_rt.ipc.mailbox import ARM, DISARM, MODE, SELECT, SET_GAIN, STOP
from tdfh_rt.rt.timing import LatencyHist
from tdfh_rt.states import (ACTIVE, ARMING, BACKEND, DISARMED, FAILSAFE, FAILSAFE_CODE, MODE_HOLD,
                            MODE_NAMES, MODE_SCENARIO, MODE_SETPOINT, OPERATOR, REFUSED_ARMED,
                            REFUSED_BAD_GAIN, REFUSED_BAD_MODE, REFUSED_BAD_SELECTION,
                            REFUSED_BAD_SETPOINT, REFUSED_FAILSAFE_LATCHED, REFUSED_GAIN_DESIGN,
                            REFUSED_GAIN_UNSTABLE, REFUSED_GAIN_VALUE, REFUSED_MCU_RESET,
                            REFUSED_NOT_DISARMED, REFUSED_NOT_READY, REFUSED_UNKNOWN_COMMAND, SIDECAR,
                            STATE_NAMES)

#: ``set_gain``'s answer -> the refusal of the SET_GAIN command
_GAIN_REFUSALS = {NO_SUCH_GAIN: REFUSED_BAD_GAIN, BAD_VALUE: REFUSED_GAIN_VALUE,
                  NOT_HURWITZ: REFUSED_GAIN_UNSTABLE, DESIGN_FAILED: REFUSED_GAIN_DESIGN}


@dataclass(frozen=True, slots=True)
class LoopSettings:
    """What the loop reads of the configuration, built once by the caller before the run
    (``tdfh_rt.controllers.loop_settings`` from a validated config). Lifecycle side."""

    period: float              # s, the loop period (loop.period)
    u_min: float               # the clamp of the controller output (saturation.u_min, u_max)
    u_max: float
    theta_min: float           # the range a setpoint may ask for, rad (plant.theta_min, theta_max)
    theta_max: float
    failsafe_linger: float     # s the loop keeps writing zero in FAILSAFE before it ends (safety)
    stale_margin_us: float     # device-paced: the wait for a frame is one period plus this (realtime)
    setpoint_speed: float      # rad/s of a setpoint move, and its shortest duration in s (daemon)
    setpoint_min_time: float


class StopFlag:
    """Set from a signal handler or a control command; read by the loop each tick."""

    __slots__ = ("set", "why")

    def __init__(self) -> None:
        self.set = False
        self.why = ""


class Loop:
    """One run of the control loop. Build it on the lifecycle side, then call ``run()``."""

    def __init__(self, *, settings: LoopSettings, scenario, controller, backend, supervisor, servo, phi_of, clock,
                 ring=None, record=None, mailbox=None, notifier=None,
                 duration: float | None = None, mode: str = "scenario",
                 setpoint: tuple[float, float] | None = None, auto_arm: bool = False,
                 service: bool = False, stop: StopFlag | None = None, references=None,
                 case: int = 1, choices=None, watch=None) -> None:
        self.settings = settings
        self.T = settings.period
        self.period_ns = int(round(self.T * 1e9))
        self.scenario = scenario
        self.ctrl = controller
        self.backend = backend
        self.sup = supervisor
        self.servo = servo
        self.phi_of = phi_of
        self.clock = clock
        self.ring = ring
        self.rec = record
        self.mailbox = mailbox
        self.notifier = notifier
        dur = scenario.duration if duration is None else duration
        self.n_active = int(round(dur / self.T)) if dur is not None else None
        self.case = case
        #: what SELECT may choose while DISARMED: (scenario, ACTIVE duration or None), by index
        self.choices = list(choices) if choices else [(scenario, dur)]
        if mode not in MODE_NAMES:
            raise ValueError(f"mode must be one of {MODE_NAMES}")
        self.mode = MODE_NAMES.index(mode)
        self.setpoint = setpoint
        self.auto_arm = auto_arm
        self.service = service
        self.stop = stop or StopFlag()
        #: ``supervisor.SidecarWatch`` (or None): a lost sidecar latches FAILSAFE and ends the run
        self.watch = watch
        self.sidecar_lost = ""
        self.sidecar_lost_ns = 0      # perf_counter_ns of the tick that noticed the loss
        self.sidecar_zero_ns = 0      # perf_counter_ns when that tick's zero command was written
        self.linger_ticks = int(round(settings.failsafe_linger / self.T))
        self.stale_wait_ns = self.period_ns + int(settings.stale_margin_us * 1000)
        if references is None:
            references = scenario_references(scenario)
        # the scenario mode's references: the scenario's, or an excitation (identification runs)
        self.scn_th, self.scn_ps = references
        self.ref_th = self.scn_th
        self.ref_ps = self.scn_ps
        self.cmd = Command()
        # figures
        self.h_wake = LatencyHist()
        self.h_compute = LatencyHist()
        self.h_completion = LatencyHist()
        self.h_age = LatencyHist()
        self.overruns = 0
        self.frame_timeouts = 0   # device-paced: waits that ended without a frame (not in h_wake)
        self.ticks = 0
        self.active_ticks = 0
        self.sq_th = self.sq_ps = self.sq_th_true = self.sq_ps_true = 0.0
        self.saturated = 0
        self.active_periods = 0      # MCU sample periods spent ACTIVE (= active_ticks without loss)
        self.held_ticks = 0          # ACTIVE ticks without a new sample (the command was held)
        self.completed = False
        self.t_end = 0.0
        self.k_active = 0
        self.error: str = ""
        #: lockstep's compiled ticks (``tdfh_rt.sim.burst``), set by the caller; None: every tick
        #: is this loop's own
        self.burst = None

    # ------------------------------------------------------------------ lifecycle helpers (rare)
    def _activate(self, theta: float, psi: float) -> None:
        """First ACTIVE tick of an arm: reset the controller and set the references. Rare path."""
        self.ctrl.reset()
        self.k_active = 0
        self.sq_th = self.sq_ps = self.sq_th_true = self.sq_ps_true = 0.0
        self.saturated = 0
        self._set_mode(self.mode, theta, psi, self.setpoint, at_activation=True)

    def _set_mode(self, mode: int, theta: float, psi: float, target, at_activation: bool) -> None:
        """Build the references for a mode, bumpless from the current reference (or the measured
        attitude at activation). Rare path (allocates)."""
        t = self.k_active * self.T
        if at_activation:
            th0, ps0 = theta, psi
        else:
            th0 = self.ref_th.at(t)[0]
            ps0 = self.ref_ps.at(t)[0]
        if mode == MODE_SCENARIO:
            self.ref_th, self.ref_ps = self.scn_th, self.scn_ps
        elif mode == MODE_HOLD:
            self.ref_th, self.ref_ps = Reference(th0), Reference(ps0)
        else:
            tth, tps = target
            speed = self.settings.setpoint_speed
            dur = max(self.settings.setpoint_min_time, abs(tth - th0) / speed, abs(tps - ps0) / speed)
            self.ref_th = Reference(th0, [Move(t, t + dur, tth)])
            self.ref_ps = Reference(ps0, [Move(t, t + dur, tps)])
            self.setpoint = (tth, tps)
        self.mode = mode

    def _mode_command(self, code: int, a1: float, a2: float, theta: float, psi: float) -> int:
        """Apply a mode request; returns 0 or a REFUSED_* code. Rare path.

        While ACTIVE, hold and setpoint take over bumplessly from the current reference; the scenario
        mode restarts from t = 0 and so is refused while armed (ARMING or ACTIVE), even when it is
        already the mode.
        """
        if code not in (MODE_SCENARIO, MODE_HOLD, MODE_SETPOINT):
            return REFUSED_BAD_MODE
        if code == MODE_SETPOINT:
            lo, hi = self.settings.theta_min, self.settings.theta_max
            if not (a1 == a1 and a2 == a2 and lo <= a1 <= hi and abs(a2) < 1e3):
                return REFUSED_BAD_SETPOINT
        if code == MODE_SCENARIO and (self.sup.state == ACTIVE or self.sup.state == ARMING):
            return REFUSED_ARMED
        if self.sup.state == ACTIVE:
            self._set_mode(code, theta, psi, (a1, a2), at_activation=False)
        else:
            self.mode = code
            self.setpoint = (a1, a2)
        return 0

    # ------------------------------------------------------------------ the loop
    def run(self) -> dict:
        """Run until the scenario ends, a stop, or a failsafe outside service mode.

        Whatever happens inside, including an exception, the zero command goes out before this
        returns or raises. Real-time side.
        """
        try:
            return self._run()
        except BaseException:
            self.send_zero()
            raise

    def _run(self) -> dict:
        """The loop itself (see ``run``). Real-time side."""
        T = self.T
        period = self.period_ns
        clock = self.clock
        now = clock.now
        real_now = perf_counter_ns
        simulated = clock.simulated
        backend = self.backend
        paced = backend.paced
        read = backend.read
        write = backend.write
        sup = self.sup
        ctrl = self.ctrl
        step = ctrl.step
        servo = self.servo
        phi_of = self.phi_of
        cmd = self.cmd
        ring = self.ring
        rec = self.rec
        push = ring.push if ring is not None else None
        # lockstep has no deadline: there the loop may wait for the consumer instead of dropping
        backpressure = simulated and ring is not None
        if backpressure:
            sleep = time.sleep
            pending = ring.pending
            room = ring.capacity - 1
        mailbox = self.mailbox
        poll = mailbox.poll if mailbox is not None else None
        notifier = self.notifier if (self.notifier is not None and self.notifier.enabled) else None
        stop = self.stop
        h_wake, h_comp, h_done, h_age = self.h_wake, self.h_compute, self.h_completion, self.h_age
        lo = self.settings.u_min
        hi = self.settings.u_max
        n_active = self.n_active
        linger = self.linger_ticks
        service = self.service
        export = ctrl.export_states
        stale_wait = self.stale_wait_ns
        backend.bind_clock(clock)   # self-paced backends stamp samples with the loop's clock

        watch = self.watch
        watch_every = watch.every if watch is not None else 0
        watch_left = watch_every
        zero_mark = False     # the next write is the first zero command after a sidecar loss
        if self.auto_arm:
            sup.arm(0)
        last_state = -1
        failsafe_ticks = 0
        last_seq = None   # paced: the MCU sequence of the last sample (time follows the MCU)
        adv = 1           # MCU sample periods since the last tick's sample (0: no new sample)
        k = 0
        deadline = now() + period
        overran = False   # the next record carries FLAG_OVERRUN: the slots before it were skipped
        burst = self.burst
        while True:
            if burst is not None and sup.state == ACTIVE and not overran:
                # lockstep: plain ACTIVE ticks in C, then this tick is the loop's own (commands,
                # stop, the sidecar watch); the burst leaves every object as these ticks would
                n = burst.run(k, deadline)
                if n:
                    k += n
                    self.ticks = k
                    deadline += n * period
                    watch_left -= n
                    if notifier is not None:
                        notifier.progress(real_now())
            # ---- wake
            if paced:
                got = backend.wait(stale_wait)
                wake = now()
                lateness = (wake - backend.sample.arrival_ns) if got else stale_wait
            else:
                wake = clock.sleep_until(deadline)
                lateness = wake - deadline
            t_real0 = real_now() if simulated else wake
            if not paced and lateness > period:
                # overrun: the slot is gone; skip it and hold the outputs
                missed = lateness // period
                self.overruns += missed
                deadline += missed * period
                k += missed
                if sup.state == ACTIVE:
                    self.k_active += missed
                h_wake.add(lateness)
                sup.overrun(k, True)
                overran = True
                deadline += period
                continue
            sup.overrun(k, False)
            if paced and not got:
                # a timeout is not a lateness: the wait is the configured limit, so count it apart
                self.frame_timeouts += 1
            else:
                h_wake.add(lateness)

            # ---- commands (mailbox) and stop
            if poll is not None:
                code = poll()
                if code:
                    self._handle_command(code, k)
                    phi_of = self.phi_of      # SELECT may have changed them (rare path)
                    n_active = self.n_active
            if stop.set:
                if sup.state == ARMING or sup.state == ACTIVE:
                    sup.trip(k, OPERATOR, stop.why)   # this tick writes the zero command
                else:
                    break
            if watch is not None:
                watch_left -= 1
                if watch_left <= 0:
                    watch_left = watch_every
                    why = watch.check(real_now())
                    if why:
                        self._lose_sidecar(k, why)    # this tick writes the zero command
                        watch = None
                        zero_mark = True
            activating = sup.advance_arming(k)
            state = sup.state
            if state != last_state:
                backend.on_state(state)
                last_state = state

            # ---- read
            try:
                s = read()
            except BackendError as e:
                sup.trip(k, e.reason, str(e))
                self.error = str(e)
                s = backend.sample
            theta = s.theta
            psi = s.psi
            age = wake - s.arrival_ns
            if paced:
                sq = s.seq
                adv = 1 if last_seq is None else sq - last_seq
                last_seq = sq
                if adv < 0 or adv > 0x10000:
                    adv = 1          # the unwrapping restarted: an MCU reset, already latched
                if adv:
                    sup.check_link(k, adv)
            sup.check_sample(k, theta, psi, s.valid, age, s.estop, s.watchdog)
            if activating and sup.state == ACTIVE:
                self._activate(theta, psi)
                adv = 1

            # ---- control
            active = sup.state == ACTIVE
            held = active and adv == 0       # no new sample: hold (the controller does not step)
            if active and adv > 1:
                self.k_active += adv - 1     # the lost samples' periods passed on the MCU's clock
            t = self.k_active * T
            if held:
                self.held_ticks += 1
            elif active:
                r1, r1d, r1dd = self.ref_th.at(t)
                r2, r2d, r2dd = self.ref_ps.at(t)
                phi = servo.step(phi_of(t))
                step(theta, psi, r1, r1d, r1dd, r2, r2d, r2dd, phi)
                u1 = ctrl.u_theta
                u2 = ctrl.u_psi
                sup.check_output(k, u1, u2)
                active = sup.state == ACTIVE
            if active:
                cmd.pulse_mr = pulse_us(u1)
                cmd.pulse_tr = pulse_us(u2)
                cmd.u_theta = u1
                cmd.u_psi = u2
                cmd.armed = True
            else:
                r1 = r1d = r1dd = r2 = r2d = r2dd = 0.0
                u1 = u2 = 0.0
                if sup.state == FAILSAFE:
                    servo.reset()
                    phi = 0.0
                else:
                    phi = servo.step(0.0)
                cmd.pulse_mr = ESC_ZERO_US
                cmd.pulse_tr = ESC_ZERO_US
                cmd.u_theta = 0.0
                cmd.u_psi = 0.0
                cmd.armed = sup.state == ARMING
            cmd.active = active
            cmd.phi = phi
            cmd.pulse_servo = servo.pulse
            cmd.seq = k
            t_comp = real_now()

            # ---- write
            try:
                write(cmd)
            except BackendError as e:
                sup.trip(k, BACKEND, str(e))
                self.error = str(e)
            t_done = real_now()
            if zero_mark:
                self.sidecar_zero_ns = t_done
                zero_mark = False
            compute_ns = t_comp - t_real0
            completion_ns = t_done - t_real0 + lateness
            age_at_write = age + (t_done - t_real0)      # the sample's age when its command went out
            h_comp.add(compute_ns)
            h_done.add(completion_ns)
            h_age.add(age_at_write)

            # ---- figures of the run
            if held:
                e1 = theta - r1
                e2 = psi - r2
                self.active_ticks += 1
            elif active:
                e1 = theta - r1
                e2 = psi - r2
                # each sample stands for the periods since the last one (ISE over the MCU's time)
                self.sq_th += e1 * e1 * adv
                self.sq_ps += e2 * e2 * adv
                et1 = s.theta_true - r1
                et2 = s.psi_true - r2
                self.sq_th_true += et1 * et1 * adv
                self.sq_ps_true += et2 * et2 * adv
                ur1 = ctrl.u_theta_raw
                ur2 = ctrl.u_psi_raw
                # saturated: the unsaturated command is outside the limits (u1, u2 are what was
                # sent, which the output average of the controller may have changed)
                sat = (0 if lo < ur1 < hi else FLAG_SAT_THETA) | (0 if lo < ur2 < hi else FLAG_SAT_PSI)
                if sat:
                    self.saturated += 1
                self.k_active += 1
                self.active_ticks += 1
                self.active_periods += adv
            else:
                e1 = e2 = 0.0
                ur1 = ur2 = 0.0
                sat = 0

            # ---- record hand-off
            if rec is not None:
                rec.seq = k
                rec.t_loop = k * T
                rec.t = t
                rec.state = sup.state
                rec.mode = self.mode
                rec.theta = theta
                rec.psi = psi
                rec.theta_ref = r1
                rec.theta_ref_d = r1d
                rec.theta_ref_dd = r1dd
                rec.psi_ref = r2
                rec.psi_ref_d = r2d
                rec.psi_ref_dd = r2dd
                rec.e_theta = e1
                rec.e_psi = e2
                rec.u_theta = u1
                rec.u_psi = u2
                rec.u_theta_raw = ur1
                rec.u_psi_raw = ur2
                rec.pulse_mr = cmd.pulse_mr
                rec.pulse_tr = cmd.pulse_tr
                rec.pulse_servo = cmd.pulse_servo
                rec.phi = phi
                export(rec)
                rec.theta_true = s.theta_true
                rec.psi_true = s.psi_true
                rec.wake_ns = lateness
                rec.compute_ns = compute_ns
                rec.completion_ns = completion_ns
                rec.sample_age_ns = age_at_write
                rec.sample_seq = s.seq & 0xFFFFFFFF
                flags = sat
                if not s.valid:
                    flags |= FLAG_INVALID
                if s.estop:
                    flags |= FLAG_ESTOP
                if s.watchdog:
                    flags |= FLAG_WATCHDOG
                if not (theta - theta == 0.0 and psi - psi == 0.0):
                    flags |= FLAG_NONFINITE
                if overran:
                    flags |= FLAG_OVERRUN
                    overran = False
                if held:
                    flags |= FLAG_HELD
                if sup.state == FAILSAFE:
                    flags |= sup.reason_code << 10   # the reason travels with the record
                rec.flags = flags
                if backpressure:
                    while pending() >= room and watch is not None:
                        sleep(0.0005)
                        why = watch.check(real_now())
                        if why:     # nobody drains the ring any more: the next tick writes zero
                            self._lose_sidecar(k, why)
                            watch = None
                            zero_mark = True
                push(rec)

            # ---- progress, end conditions
            k += 1
            self.ticks = k
            if notifier is not None:
                notifier.progress(t_done)
            if active and n_active is not None and self.k_active >= n_active:
                self.completed = True
                self.t_end = self.k_active * T
                sup.note(k, "complete", f"run complete after {self.t_end:.3f} s")
                sup.disarm(k)
                if not service:
                    break
            if stop.set and sup.state != ARMING and sup.state != ACTIVE:
                # (a signal handler that set the flag after this tick's stop check: the next tick
                # latches the operator stop and writes the zero command, then ends)
                break
            if sup.state == FAILSAFE:
                failsafe_ticks += 1
                # without its sidecar no command can reach the daemon: even a service exits
                if (not service or self.sidecar_lost) and failsafe_ticks > linger:
                    break
            else:
                failsafe_ticks = 0
            deadline += period
        if burst is not None:
            burst.finish()
        self.send_zero()
        if rec is not None:
            self._final_record(k)
        return self.summary()

    def _lose_sidecar(self, k: int, why: str) -> None:
        """The sidecar is dead, stopped or stalled (rare path): latch FAILSAFE with its reason."""
        self.sidecar_lost = why
        self.sidecar_lost_ns = perf_counter_ns()
        self.sup.trip(k, SIDECAR, why)
        if self.sup.state != FAILSAFE or self.sup.reason != SIDECAR:
            self.sup.note(k, "sidecar", f"{SIDECAR}: {why}")

    def _final_record(self, k: int) -> None:
        """One last record after the loop: the final state and the zero command. Lifecycle side."""
        rec = self.rec
        rec.seq = k
        rec.t_loop = k * self.T
        rec.t = self.k_active * self.T
        rec.state = self.sup.state
        rec.mode = self.mode
        for name in ("theta_ref", "theta_ref_d", "theta_ref_dd", "psi_ref", "psi_ref_d", "psi_ref_dd",
                     "e_theta", "e_psi", "u_theta", "u_psi", "u_theta_raw", "u_psi_raw", "phi"):
            setattr(rec, name, 0.0)
        rec.pulse_mr = rec.pulse_tr = ESC_ZERO_US
        rec.pulse_servo = self.servo.pulse
        rec.wake_ns = rec.compute_ns = rec.completion_ns = rec.sample_age_ns = 0
        rec.flags = (self.sup.reason_code << 10) if self.sup.state == FAILSAFE else 0
        for _ in range(0 if self.sidecar_lost else 2000):  # lockstep may have filled the ring;
            # give the consumer 1 s (a lost sidecar drains nothing: the record is counted as lost)
            if self.ring.pending() < self.ring.capacity - 1:
                break
            time.sleep(0.0005)
        self.ring.push(rec)

    def _handle_command(self, code: int, k: int) -> None:
        """A mailbox command (rare path): apply it and acknowledge."""
        mb = self.mailbox
        sup = self.sup
        reason = detail = 0
        x1 = x2 = 0.0
        if code == ARM:
            s = self.backend.sample
            blocker = "" if sup.state != DISARMED or sup.arm_lock else \
                sup.arm_blocker(s.theta, s.psi, s.valid, s.estop, s.watchdog)
            why = "" if blocker else sup.arm(k)
            if blocker:
                reason, detail, x1, x2 = REFUSED_NOT_READY, FAILSAFE_CODE[blocker], s.theta, s.psi
                sup.note(k, "arm refused", f"{blocker}: theta {s.theta:.3f} rad, psi {s.psi:.3f} rad")
            elif why:
                reason = (REFUSED_MCU_RESET if sup.arm_lock else
                          REFUSED_FAILSAFE_LATCHED if sup.state == FAILSAFE else REFUSED_NOT_DISARMED)
        elif code == DISARM:
            sup.disarm(k)
        elif code == STOP:
            self.stop.set = True
            self.stop.why = "ctl stop"
        elif code == MODE:
            reason = self._mode_command(int(mb.mode), float(mb.arg1), float(mb.arg2),
                                        self.backend.sample.theta, self.backend.sample.psi)
        elif code == SELECT:
            reason = self._select(int(mb.mode), float(mb.arg1))
        elif code == SET_GAIN:
            reason = self._set_gain(int(mb.mode), float(mb.arg1))
            if not reason:
                detail = k      # the tick the new gain took effect on: the log's gain event has it
        else:
            reason = REFUSED_UNKNOWN_COMMAND
        mb.ack(1 if reason else 0, reason, detail, x1, x2)

    def _select(self, index: int, case: float) -> int:
        """SELECT: the scenario (an index into ``choices``) and disturbance case of the next arm.
        Only while DISARMED. Rare path (allocates the references); returns 0 or a REFUSED_* code."""
        if self.sup.state != DISARMED:
            return REFUSED_ARMED
        if not (0 <= index < len(self.choices)) or case not in (1.0, 2.0, 3.0, 4.0, 5.0):
            return REFUSED_BAD_SELECTION
        scen, dur = self.choices[index]
        self.scenario = scen
        self.scn_th, self.scn_ps = scenario_references(scen)
        self.case = int(case)
        self.phi_of = phi_case(self.case)
        self.n_active = int(round(dur / self.T)) if dur is not None else None
        self.backend.on_scenario(scen)
        return 0

    def _set_gain(self, index: int, value: float) -> int:
        """SET_GAIN: one controller gain (``tdfh_rt.control.gains``), only while DISARMED. Rare path: the
        FFC redesign runs numpy here, once, on a tick with nothing to control (numpy is imported
        before the first tick of a run with telemetry, the sender of SET_GAIN: daemon.run)."""
        if self.sup.state != DISARMED:
            return REFUSED_ARMED
        why = set_gain(self.ctrl, index, value)
        if why:
            return _GAIN_REFUSALS[why]
        if self.burst is not None:      # lockstep's compiled ticks hold a copy of the gains
            self.burst.controller_changed()
        return 0

    def send_zero(self) -> None:
        """Zero command on every channel, servo centred (every exit path). Lifecycle side."""
        cmd = self.cmd
        cmd.pulse_mr = cmd.pulse_tr = ESC_ZERO_US
        cmd.u_theta = cmd.u_psi = 0.0
        cmd.armed = cmd.active = False
        self.servo.reset()
        cmd.phi = 0.0
        cmd.pulse_servo = self.servo.pulse
        try:
            self.backend.write(cmd)
        except Exception:
            pass

    # ------------------------------------------------------------------ lifecycle side
    def summary(self) -> dict:
        T = self.T
        n = self.active_ticks
        ev = event_times(self.sup.events, T)

        def fin(x):
            return x if math.isfinite(x) else None
        final = STATE_NAMES[self.sup.state]
        return {
            "ise_theta": fin(T * self.sq_th),
            "ise_psi": fin(T * self.sq_ps),
            "ise_theta_true": fin(T * self.sq_th_true),
            "ise_psi_true": fin(T * self.sq_ps_true),
            "saturated_fraction": self.saturated / n if n else 0.0,
            "ticks": self.ticks,
            "active_ticks": n,
            "sim_seconds": self.active_periods * T,
            "held_ticks": self.held_ticks,
            "link": self.sup.link_summary(),
            "overruns": self.overruns,
            "completed": self.completed,
            "final_state": final,
            "failsafe_reason": self.sup.reason,
            "arming_locked": self.sup.arm_lock or None,
            "events": ev,
            "loop": self.loop_stats(),
        }

    def loop_stats(self) -> dict:
        return {
            "wake_lateness_us": _pct(self.h_wake),
            "compute_us": _pct(self.h_compute),
            "completion_us": _pct(self.h_completion),
            "sample_age_us": _pct(self.h_age),
            "overruns": self.overruns,
            "missed_gt_1ms": self.h_wake.over_1ms + self.frame_timeouts,
            "paced_by": "device" if self.backend.paced else "clock",
            "frame_timeouts": self.frame_timeouts,
            "realtime": {},
        }


def event_times(events, T: float) -> list[dict]:
    """The supervisor's (tick, kind, detail) events with both clocks: ``t`` is loop time (s since
    the loop's first tick), ``t_scenario`` scenario time (0 at the ACTIVE tick of the current arm;
    None outside it), and ``phase`` says where an event without scenario time fell (``arming`` with
    ``t_arming``, the seconds since the arm, or ``disarmed``). Lifecycle side."""
    out = []
    active_at = arm_at = None
    for tick, kind, detail in events:
        d = {"t": round(tick * T, 6), "kind": kind, "detail": detail, "t_scenario": None}
        if active_at is not None:
            d["t_scenario"] = round((tick - active_at) * T, 6)
        elif arm_at is not None:
            d.update(phase="arming", t_arming=round((tick - arm_at) * T, 6))
        else:
            d["phase"] = "disarmed"
        if kind == "state":
            if detail == "ARMING":
                arm_at, active_at = tick, None
            elif detail == "ACTIVE":
                active_at, arm_at = tick, None
                d["t_scenario"] = 0.0
                d.pop("phase", None)
                d.pop("t_arming", None)
            elif detail == "DISARMED":
                arm_at = active_at = None
        out.append(d)
    return out


def _pct(h: LatencyHist) -> dict:
    s = h.summary()
    return {"p50": s["p50"], "p99": s["p99"], "p999": s["p999"], "max": s["max"]}
