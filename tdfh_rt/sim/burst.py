"""The daemon's lockstep tick compiled: ``tdfh-rt run --lockstep`` over ``sim://`` runs its ACTIVE
ticks in bursts of ckernel.c's ``tdfh_burst``, which packs each tick's record into the record ring as
the Python tick would. Records, figures and final states are equal to the Python loop's, field for
field and bit for bit, but the four measured times (wake, compute, completion, sample age), which
are the C tick's own (tests/test_burst.py).

What a burst covers: the ACTIVE state on the ideal bench (no quantization, noise, input delay or
ESC hold; the rotor lag is covered), FFC or LQR without the output average, the scenario's, hold or
setpoint references and one of the five disturbance cases. Everything else, and every tick that is
not plain (the first ACTIVE tick, a command from the mailbox, a stop, the sidecar watch, a sensor or
output trigger, an injected fault, the run's last tick, a full ring), is the Python loop's: a burst
stops before such a tick with every state as it was, and between two bursts the loop runs one tick
of its own, so commands and stops are seen within a burst (``BURST_TICKS``). ``TDFH_SIM_KERNEL=python``
turns bursts off, as it does the compiled simulation kernel.

Offline only: a real-time run never builds or imports this (the 1 kHz daemon compiles nothing).
``for_loop`` is lifecycle side; ``Burst.run`` is called by the loop between its ticks, in lockstep
only, and allocates nothing but the floats of its write-back.
"""

from __future__ import annotations

import ctypes

from tdfh_rt import ipc
from tdfh_rt.backends.sim import SimBackend
from tdfh_rt.control.ffc import FFC
from tdfh_rt.control.lqr import LQR
from tdfh_rt.control.reference import Reference
from tdfh_rt.sim import ckernel
from tdfh_rt.states import ACTIVE

#: most ticks of one burst: the loop runs a tick of its own (commands, stop, the sidecar watch)
#: after each, within a millisecond of wall time
BURST_TICKS = 512
_B_N, _BS_N, _L_N = 10, 29, 7


class Burst:
    """The compiled ticks of one loop (built by ``for_loop``)."""

    def __init__(self, lib, loop) -> None:
        self.lib = lib
        self.loop = loop
        sizes = (ctypes.c_long * 5)()
        lib.tdfh_burst_sizes(sizes)
        self.hist_len = sizes[3]
        self.eta_max = sizes[4]
        ring = loop.ring
        slots, wcount = ring.addresses()
        self._slots = ctypes.c_void_p(slots)
        self._wcount = ctypes.c_void_p(wcount)
        self._mask = ring.capacity - 1
        self._room = ring.capacity - 2          # and one slot for the loop's own tick after it
        self.p = (ctypes.c_double * ckernel.N_PARAMS)()
        self.b = (ctypes.c_double * _B_N)()
        self.st = (ctypes.c_double * _BS_N)()
        self.ls = (ctypes.c_long * _L_N)()
        self.eta1 = (ctypes.c_double * self.eta_max)()
        self.eta2 = (ctypes.c_double * self.eta_max)()
        self.hist = (ctypes.c_longlong * (3 * self.hist_len))()
        self.steps = ckernel._arr(ckernel._CASE2)
        self.ticks = 0             # ticks the bursts ran
        self._refs = None
        self._phi_of = None
        self._setup_constants()

    # ------------------------------------------------------------------ lifecycle side
    def controller_changed(self) -> None:
        """The loop's controller took new gains (SET_GAIN, only while DISARMED): copy them again,
        so the next bursts run what the loop's own ticks run. Rare path."""
        self._setup_constants()

    def _setup_constants(self) -> None:
        lp = self.loop
        bench = lp.backend.bench
        ctrl = lp.ctrl
        servo = lp.servo
        sup = lp.sup
        s = lp.settings
        p = ckernel.params(lp.T, bench.plant, bench.lag_beta, servo.phi_min, servo.phi_max,
                           servo.max_step, ctrl, s.u_min, s.u_max)
        for i, v in enumerate(p):
            self.p[i] = v
        b = self.b
        b[0:8] = [servo.center_us, servo.us_per_rad, sup.theta_min, sup.theta_max,
                  sup.theta_rate_max, sup.psi_rate_max, sup._a, sup._b]
        b[8] = ACTIVE
        self.is_ffc = type(ctrl) is FFC
        if self.is_ffc:
            self.m1, self.m2 = ctrl.pitch.m, ctrl.yaw.m
            self.c1, self.c2 = ckernel._arr(ctrl.pitch._c), ckernel._arr(ctrl.yaw._c)
            self.flags = ckernel.F_FFC | (ckernel.F_PHI_KNOWN if ctrl.phi_known else 0)
        else:
            self.m1 = self.m2 = 0
            self.c1 = self.c2 = ckernel._arr(())
            self.flags = ckernel.F_FF_MEASURED if ctrl._ff_measured else 0

    def _references(self) -> bool:
        """Pack the loop's references when they changed (a mode command); False when a burst
        cannot evaluate them (an excitation)."""
        lp = self.loop
        refs = (lp.ref_th, lp.ref_ps)
        if self._refs is not None and refs[0] is self._refs[0] and refs[1] is self._refs[1]:
            return self._packed is not None
        self._refs = refs
        if type(refs[0]) is not Reference or type(refs[1]) is not Reference:
            self._packed = None
            return False
        packed = []
        for r in refs:
            segs = r._segments
            packed += [ckernel._arr([x for sg in segs for x in sg]),
                       ckernel._arr([r.initial] + [g0 + dg for _, _, g0, dg, _ in segs]), len(segs)]
        self._packed = packed
        self.ls[5] = self.ls[6] = 0        # the segment indices start again
        return True

    def finish(self) -> None:
        """Add the bursts' compute, completion and sample-age counts to the loop's histograms (the
        wake lateness was added burst by burst). Lifecycle side, after the loop."""
        lp = self.loop
        hist = self.hist
        n = self.hist_len
        bins_n = n - 3
        for j, h in enumerate((lp.h_compute, lp.h_completion, lp.h_age)):
            base = j * n
            row = hist[base:base + n]
            if not row[bins_n + 2]:
                continue
            bins = h.bins
            for i in range(bins_n):
                c = row[i]
                if c:
                    bins[i] += c
            if row[bins_n] > h.max:
                h.max = row[bins_n]
            h.over_1ms += row[bins_n + 1]
            h.count += row[bins_n + 2]
            for i in range(base, base + n):
                hist[i] = 0

    # ------------------------------------------------------------------ between the loop's ticks
    def run(self, k: int, deadline: int) -> int:
        """Run up to ``BURST_TICKS`` plain ACTIVE ticks from tick ``k``; returns how many ran (0:
        the next tick is the loop's); ``deadline`` is tick ``k``'s. The loop calls it in lockstep, at the top of a tick, when
        ACTIVE; the write-back leaves every object as the Python ticks would have."""
        lp = self.loop
        be = lp.backend
        n = BURST_TICKS
        left = lp.n_active - lp.k_active - 1 if lp.n_active is not None else n   # the last: the loop's
        if left < n:
            n = left
        f = be._f
        left = min(f.values()) - be.active_ticks          # an injected fault is the loop's
        if left < n:
            n = left
        ring = lp.ring
        left = self._room - ring.pending()
        if left < n:
            n = left
        if n <= 0 or not be.started or lp.phi_of not in ckernel._CASES or not self._references():
            return 0
        bench = be.bench
        plant = bench.plant
        ctrl = lp.ctrl
        servo = lp.servo
        sup = lp.sup
        st = self.st
        st[0:12] = [plant.th, plant.ps, plant.thd, plant.psd, bench.thrust1, bench.thrust2,
                    servo.phi, ctrl.u_theta, ctrl.u_psi, ctrl.u_theta_raw, ctrl.u_psi_raw, bench.phi]
        is_ffc = self.is_ffc
        if not is_ffc:
            st[14:21] = [ctrl.qd_th, ctrl.qd_ps, ctrl.prev_th, ctrl.prev_ps, ctrl.z_th, ctrl.z_ps,
                         1.0 if ctrl._fresh else 0.0]
        else:
            self.eta1[:self.m1 + 1] = ctrl.pitch.eta
            self.eta2[:self.m2 + 1] = ctrl.yaw.eta
        st[21:29] = [sup.rate_th, sup.rate_ps, sup._prev_th, sup._prev_ps, lp.sq_th, lp.sq_ps,
                     lp.sq_th_true, lp.sq_ps_true]
        ls = self.ls
        ls[0], ls[1], ls[2], ls[3], ls[4] = k, lp.k_active, be.ticks, lp.saturated, ring._w
        self.b[9] = lp.mode
        flags = self.flags | (ckernel.F_STOPS if plant.stops else 0)
        s1, h1, n1, s2, h2, n2 = self._packed
        done = self.lib.tdfh_burst(self.p, self.b, st, ls, self.eta1, self.eta2, self.m1, self.m2,
                                   self.c1, self.c2, s1, h1, n1, s2, h2, n2,
                                   ckernel._CASES[lp.phi_of], self.steps, len(ckernel._CASE2) // 2,
                                   flags, self._slots, self._mask, self._wcount, self.hist, n)
        if not done:
            return 0
        self.ticks += done
        # ---- write-back: the objects as the Python ticks leave them
        plant.th, plant.ps, plant.thd, plant.psd = st[0], st[1], st[2], st[3]
        bench.thrust1, bench.thrust2 = st[4], st[5]
        u_th, u_ps = st[7], st[8]
        bench.cmd1 = bench.esc1 = u_th
        bench.cmd2 = bench.esc2 = u_ps
        bench.phi = st[11]
        bench.k += done
        servo.phi = st[6]
        ctrl.u_theta, ctrl.u_psi, ctrl.u_theta_raw, ctrl.u_psi_raw = u_th, u_ps, st[9], st[10]
        if is_ffc:
            ctrl.pitch.eta[:] = self.eta1[:self.m1 + 1]
            ctrl.yaw.eta[:] = self.eta2[:self.m2 + 1]
        else:
            (ctrl.qd_th, ctrl.qd_ps, ctrl.prev_th, ctrl.prev_ps, ctrl.z_th, ctrl.z_ps) = st[14:20]
            ctrl._fresh = st[20] != 0.0
        sup.rate_th, sup.rate_ps, sup._prev_th, sup._prev_ps = st[21], st[22], st[23], st[24]
        sup._streak = 0
        lp.sq_th, lp.sq_ps, lp.sq_th_true, lp.sq_ps_true = st[25], st[26], st[27], st[28]
        lp.k_active = ls[1]
        lp.saturated = ls[3]
        lp.active_ticks += done
        lp.active_periods += done
        be.ticks = ls[2]
        be.active_ticks += done
        ring._w = ls[4]
        h = lp.h_wake
        h.bins[0] += done
        h.count += done
        # the last tick's record, sample and command, as the loop's own objects hold them
        last = ipc.RECORD_STRUCT.unpack_from(ring._buf, ring.slot_offset(ls[4] - 1))
        rec = lp.rec
        for name, v in zip(ipc.FIELD_NAMES, last):
            setattr(rec, name, v)
        servo.pulse = rec.pulse_servo
        smp = be.sample
        smp.theta, smp.psi = rec.theta, rec.psi
        smp.theta_true, smp.psi_true = rec.theta_true, rec.psi_true
        smp.seq = ls[2] - 1
        t_last = deadline + (done - 1) * lp.period_ns     # the last tick's deadline
        smp.arrival_ns = t_last
        lp.clock.t = t_last
        cmd = lp.cmd
        cmd.pulse_mr, cmd.pulse_tr, cmd.pulse_servo = rec.pulse_mr, rec.pulse_tr, rec.pulse_servo
        cmd.u_theta, cmd.u_psi, cmd.phi = u_th, u_ps, rec.phi
        cmd.armed = cmd.active = True
        cmd.seq = ls[0] - 1
        return done


def for_loop(loop) -> tuple[Burst | None, str]:
    """The loop's bursts, or None and why the Python ticks run them all. Lifecycle side: builds (or
    loads the cached build of) the C kernel before the loop starts."""
    be = loop.backend
    ctrl = loop.ctrl
    if not loop.clock.simulated:
        return None, "python: a real-time run"
    if loop.ring is None or loop.rec is None:
        return None, "python: no record ring"
    if type(be) is not SimBackend:
        return None, "python: not the sim:// backend"
    if not ckernel.supported(be.bench, loop.phi_of):
        return None, "python: the realistic actuation (the C tick covers the ideal bench)"
    if type(ctrl) not in (FFC, LQR) or ctrl.output_average != 1:
        return None, "python: a controller with the output average"
    if type(ctrl) is FFC and max(ctrl.pitch.m, ctrl.yaw.m) > 8:
        return None, "python: an FFC of order above 8"
    if ckernel.wanted() == "python":
        return None, f"python ({ckernel.ENV}=python)"
    lib = ckernel.choose()
    if lib is None:
        return None, ckernel.status()
    if lib.tdfh_record_format().decode() != ipc.RECORD_FORMAT:
        return None, "python: the C tick was built for another record layout"
    return Burst(lib, loop), "c"
