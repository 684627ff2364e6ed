"""The fused scalar kernel of the offline simulation: the daemon's loop arithmetic inlined on locals.

Equal bit for bit to the loop-based reference of ``tdfh_rt.sim.scalar.simulate`` with FFC or LQR
(``supported`` says when), and several times faster: on the ideal bench everything is inlined; with
the realistic actuation set the bench's own ``sense`` and ``actuate`` run, the rest inlined. The
arithmetic and the tests that hold it equal: docs/simulation.md. Offline only.
"""

from __future__ import annotations

import math

from tdfh_rt.control.ffc import FFC
from tdfh_rt.control.lqr import LQR
from tdfh_rt.control.reference import Reference

_NAN = float("nan")


def supported(ctrl, bench, ref_th, ref_ps) -> bool:
    """True when ``run`` reproduces the loop-based reference for these objects (lifecycle side)."""
    if type(ctrl) not in (FFC, LQR) or ctrl.output_average != 1:
        return False
    if type(ref_th) is not Reference or type(ref_ps) is not Reference:
        return False
    return True


def _ref_table(ref: Reference):
    """Per segment (t_i, t_f, g0, dg, inv), and the value held before each one and after the last."""
    segs = ref._segments
    holds = [ref.initial]
    for t_i, t_f, g0, dg, inv in segs:
        holds.append(g0 + dg)
    return segs, holds


def run(ctrl, bench, servo, ref_th, ref_ps, phi_of, n_ticks: int, lo: float, hi: float,
        trace=None) -> tuple:
    """Run ``n_ticks`` ticks; returns (sq_th, sq_ps, sq_th_true, sq_ps_true, saturated, k,
    diverged) as ``simulate``'s loop computes them, and leaves the objects' states where the reference
    path would. ``trace`` (a ``sim.scalar.Trace``) gets every ``trace.every``-th tick, the values the
    reference path's ``TraceSink`` takes from the loop's record."""
    sin = math.sin
    cos = math.cos
    T = bench.T
    plant = bench.plant
    # plant constants (model.Plant.step)
    mL2 = plant._mL2
    d11 = plant._d11
    mgL = plant._mgL
    Bt = plant._Bt
    Bp = plant._Bp
    Jp = plant._Jp
    ktt = plant._ktt
    kpt = plant._kpt
    kpp = plant._kpp
    ktp = plant._ktp
    stops = plant.stops
    th_min = plant.th_min
    th_max = plant.th_max
    th = plant.th
    ps = plant.ps
    thd = plant.thd
    psd = plant.psd
    hh = 0.5 * T
    h6 = T / 6.0
    # actuation (SimBench.actuate without delay or ESC hold)
    beta = bench.lag_beta
    thrust1 = bench.thrust1
    thrust2 = bench.thrust2
    # servo
    s_min = servo.phi_min
    s_max = servo.phi_max
    s_step = servo.max_step
    s_phi = servo.phi
    # references
    segs1, holds1 = _ref_table(ref_th)
    segs2, holds2 = _ref_table(ref_ps)
    n1 = len(segs1)
    n2 = len(segs2)
    ti1 = [sg[0] for sg in segs1]
    tf1 = [sg[1] for sg in segs1]
    ti2 = [sg[0] for sg in segs2]
    tf2 = [sg[1] for sg in segs2]
    i1 = i2 = 0
    # controller
    c_lo = ctrl.u_min
    c_hi = ctrl.u_max
    is_ffc = type(ctrl) is FFC
    if is_ffc:
        pa = ctrl.pitch
        ya = ctrl.yaw
        m1 = pa.m
        m2 = ya.m
        eta1 = pa.eta
        eta2 = ya.eta
        c1 = pa._c
        c2 = ya._c
        ct1 = pa._c_top
        ct2 = ya._c_top
        ht1 = pa._h_top
        ht2 = ya._h_top
        al1 = pa._alpha
        al2 = ya._alpha
        Ta1 = pa.T
        Ta2 = ya.T
        simple = m1 == 1 and m2 == 1
        p0 = eta1[0]
        p1 = eta1[1]
        y0 = eta2[0]
        y1 = eta2[1]
        f_d11 = ctrl._d11
        f_mgL = ctrl._mgL
        f_Jp = ctrl._Jp
        f_mL2 = ctrl._mL2
        phi_known = ctrl.phi_known
        f_ktt = ctrl._ktt
        f_kpt = ctrl._kpt
        f_kpp = ctrl._kpp
        f_ktp = ctrl._ktp
        i11 = ctrl._i11
        i12 = ctrl._i12
        i21 = ctrl._i21
        i22 = ctrl._i22
    else:
        la = ctrl._a
        lb = ctrl._b
        fresh = ctrl._fresh
        qd_th = ctrl.qd_th
        qd_ps = ctrl.qd_ps
        prev_th = ctrl.prev_th
        prev_ps = ctrl.prev_ps
        z_th = ctrl.z_th
        z_ps = ctrl.z_ps
        k10, k11, k12, k13, k14, k15 = ctrl.K[0]
        k20, k21, k22, k23, k24, k25 = ctrl.K[1]
        g1 = ctrl._g1
        g2 = ctrl._g2
        ff_measured = ctrl._ff_measured
        lT = ctrl.T
    u_th = ctrl.u_theta
    u_ps = ctrl.u_psi
    u1 = ctrl.u_theta_raw
    u2 = ctrl.u_psi_raw

    sq_th = sq_ps = sq_th_true = sq_ps_true = 0.0
    saturated = 0
    diverged = False
    k = 0
    phi = bench.phi
    th_m = bench.th_m
    ps_m = bench.ps_m
    tr_every = trace.every if trace is not None else 0
    tr_n = 0
    # the ideal bench is inlined; otherwise the bench senses (quantization, noise) and actuates
    # (delay, ESC hold, lag) itself, on the plant state this loop integrates
    ideal = not (bench.quantize or bench.noise > 0.0 or bench.delay or bench.esc_hold)
    sense = bench.sense
    actuate = bench.actuate
    for k in range(n_ticks):
        t = k * T
        if ideal:
            th_m = th
            ps_m = ps
        else:
            plant.th = th
            plant.ps = ps
            sense()
            th_m = bench.th_m
            ps_m = bench.ps_m
        # ---------------------------------------------------------------- references (Reference.at)
        while i1 < n1 and t >= tf1[i1]:
            i1 += 1
        if i1 == n1 or t < ti1[i1]:
            r1 = holds1[i1]
            r1dd = r1d = 0.0
        else:
            t_i, t_f, g0, dg, inv = segs1[i1]
            x = (t - t_i) * inv
            x2 = x * x
            x3 = x2 * x
            x4 = x2 * x2
            r1 = g0 + dg * (x4 * x * (252.0 + x * (-1050.0 + x * (1800.0 + x * (-1575.0 + x * (
                700.0 - 126.0 * x))))))
            r1d = dg * (x4 * (1260.0 + x * (-6300.0 + x * (12600.0 + x * (-12600.0 + x * (
                6300.0 - 1260.0 * x)))))) * inv
            r1dd = dg * (x3 * (5040.0 + x * (-31500.0 + x * (75600.0 + x * (-88200.0 + x * (
                50400.0 - 11340.0 * x)))))) * inv * inv
        while i2 < n2 and t >= tf2[i2]:
            i2 += 1
        if i2 == n2 or t < ti2[i2]:
            r2 = holds2[i2]
            r2dd = r2d = 0.0
        else:
            t_i, t_f, g0, dg, inv = segs2[i2]
            x = (t - t_i) * inv
            x2 = x * x
            x3 = x2 * x
            x4 = x2 * x2
            r2 = g0 + dg * (x4 * x * (252.0 + x * (-1050.0 + x * (1800.0 + x * (-1575.0 + x * (
                700.0 - 126.0 * x))))))
            r2d = dg * (x4 * (1260.0 + x * (-6300.0 + x * (12600.0 + x * (-12600.0 + x * (
                6300.0 - 1260.0 * x)))))) * inv
            r2dd = dg * (x3 * (5040.0 + x * (-31500.0 + x * (75600.0 + x * (-88200.0 + x * (
                50400.0 - 11340.0 * x)))))) * inv * inv
        # ---------------------------------------------------------------- servo (Servo.step)
        target = phi_of(t)
        if not target == target:
            target = 0.0
        if target < s_min:
            target = s_min
        elif target > s_max:
            target = s_max
        d = target - s_phi
        if d > s_step:
            d = s_step
        elif d < -s_step:
            d = -s_step
        phi = s_phi + d
        s_phi = phi
        # ---------------------------------------------------------------- controller
        e1 = th_m - r1
        e2 = ps_m - r2
        if is_ffc:
            if simple:
                ev = -ct1 * e1 + ht1 * p1
                ev -= c1[0] * p0
                p0 += Ta1 * p1
                p1 = p1 + Ta1 * (e1 - al1 * p1)
                v1 = r1dd + ev
                ev = -ct2 * e2 + ht2 * y1
                ev -= c2[0] * y0
                y0 += Ta2 * y1
                y1 = y1 + Ta2 * (e2 - al2 * y1)
                v2 = r2dd + ev
            else:
                top = eta1[m1]
                ev = -ct1 * e1 + ht1 * top
                for j in range(m1):
                    ev -= c1[j] * eta1[j]
                    eta1[j] += Ta1 * eta1[j + 1]
                eta1[m1] = top + Ta1 * (e1 - al1 * top)
                v1 = r1dd + ev
                top = eta2[m2]
                ev = -ct2 * e2 + ht2 * top
                for j in range(m2):
                    ev -= c2[j] * eta2[j]
                    eta2[j] += Ta2 * eta2[j + 1]
                eta2[m2] = top + Ta2 * (e2 - al2 * top)
                v2 = r2dd + ev
            c = cos(th_m)
            w1 = f_d11 * v1 + f_mgL * c
            w2 = (f_Jp + f_mL2 * c * c) * v2
            if phi_known:
                sp = sin(phi)
                cp = cos(phi)
                q12 = f_kpp * sp + f_ktp * cp
                q22 = f_kpp * cp + f_ktp * sp
                det = f_ktt * q22 - q12 * f_kpt
                u1 = (q22 * w1 - q12 * w2) / det
                u2 = (f_ktt * w2 - f_kpt * w1) / det
            else:
                u1 = i11 * w1 + i12 * w2
                u2 = i21 * w1 + i22 * w2
        else:
            if fresh:
                prev_th = th_m
                prev_ps = ps_m
                fresh = False
            qd1 = la * qd_th + lb * (th_m - prev_th)
            qd2 = la * qd_ps + lb * (ps_m - prev_ps)
            qd_th = qd1
            qd_ps = qd2
            prev_th = th_m
            prev_ps = ps_m
            ed1 = qd1 - r1d
            ed2 = qd2 - r2d
            c = cos(th_m) if ff_measured else 1.0
            u1 = g1 * c - (k10 * e1 + k11 * e2 + k12 * ed1 + k13 * ed2 + k14 * z_th + k15 * z_ps)
            u2 = g2 * c - (k20 * e1 + k21 * e2 + k22 * ed1 + k23 * ed2 + k24 * z_th + k25 * z_ps)
            z_th = z_th + lT * e1
            z_ps = z_ps + lT * e2
        # output stage (Controller._output, output_average 1)
        a = u1
        b = u2
        if a - a != 0.0:
            a = _NAN
        if b - b != 0.0:
            b = _NAN
        u_th = c_lo if a < c_lo else (c_hi if a > c_hi else a)
        u_ps = c_lo if b < c_lo else (c_hi if b > c_hi else b)
        # ---------------------------------------------------------------- bookkeeping (simulate)
        if not (lo < u1 < hi and lo < u2 < hi):
            saturated += 1
        q1 = e1 * e1
        q2 = e2 * e2
        sq_th += q1
        sq_ps += q2
        if not ideal:       # ideal sensing: the measured error is the true error
            q1 = th - r1
            q2 = ps - r2
            q1 *= q1
            q2 *= q2
        sq_th_true += q1
        sq_ps_true += q2
        if tr_every:
            if tr_n == 0:
                trace.t.append(t)
                trace.theta.append(th)
                trace.psi.append(ps)
                trace.theta_ref.append(r1)
                trace.psi_ref.append(r2)
                trace.u_theta.append(u_th)
                trace.u_psi.append(u_ps)
                trace.phi.append(phi)
                trace.ise_theta.append(T * sq_th)
                trace.ise_psi.append(T * sq_ps)
            tr_n += 1
            if tr_n == tr_every:
                tr_n = 0
        # ---------------------------------------------------------------- actuation and plant
        if ideal:
            thrust1 += beta * (u_th - thrust1)
            thrust2 += beta * (u_ps - thrust2)
        else:
            actuate(u_th, u_ps, phi)
            thrust1 = bench.thrust1
            thrust2 = bench.thrust2
            bench.k += 1
        sp = sin(phi)
        cp = cos(phi)
        t1 = ktt * thrust1 + (kpp * sp + ktp * cp) * thrust2
        t2 = kpt * thrust1 + (kpp * cp + ktp * sp) * thrust2
        c = cos(th)
        msc = mL2 * sin(th) * c
        a1 = (t1 - msc * psd * psd - Bt * thd - mgL * c) / d11
        b1 = (t2 + 2.0 * msc * thd * psd - Bp * psd) / (Jp + mL2 * c * c)
        th2 = th + hh * thd
        thd2 = thd + hh * a1
        psd2 = psd + hh * b1
        c = cos(th2)
        msc = mL2 * sin(th2) * c
        a2 = (t1 - msc * psd2 * psd2 - Bt * thd2 - mgL * c) / d11
        b2 = (t2 + 2.0 * msc * thd2 * psd2 - Bp * psd2) / (Jp + mL2 * c * c)
        th3 = th + hh * thd2
        thd3 = thd + hh * a2
        psd3 = psd + hh * b2
        c = cos(th3)
        msc = mL2 * sin(th3) * c
        a3 = (t1 - msc * psd3 * psd3 - Bt * thd3 - mgL * c) / d11
        b3 = (t2 + 2.0 * msc * thd3 * psd3 - Bp * psd3) / (Jp + mL2 * c * c)
        th4 = th + T * thd3
        thd4 = thd + T * a3
        psd4 = psd + T * b3
        c = cos(th4)
        msc = mL2 * sin(th4) * c
        a4 = (t1 - msc * psd4 * psd4 - Bt * thd4 - mgL * c) / d11
        b4 = (t2 + 2.0 * msc * thd4 * psd4 - Bp * psd4) / (Jp + mL2 * c * c)
        th = th + h6 * (thd + 2.0 * thd2 + 2.0 * thd3 + thd4)
        ps = ps + h6 * (psd + 2.0 * psd2 + 2.0 * psd3 + psd4)
        thd = thd + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        psd = psd + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
        if stops:
            if th <= th_min:
                th = th_min
                if thd < 0.0:
                    thd = 0.0
            elif th >= th_max:
                th = th_max
                if thd > 0.0:
                    thd = 0.0
        if not (abs(th) < 1e3 and abs(ps) < 1e6):
            diverged = True
            break
    ticks = k + 1 if n_ticks else 0
    # leave every object where the reference path would have left it
    plant.th = th
    plant.ps = ps
    plant.thd = thd
    plant.psd = psd
    if ideal:       # otherwise the bench kept its own sensing, actuation and tick count
        bench.k += ticks
        bench.thrust1 = thrust1
        bench.thrust2 = thrust2
        if ticks:
            bench.th_m = th_m           # the last sense(): the state before the last advance
            bench.ps_m = ps_m
            bench.cmd1 = bench.esc1 = u_th
            bench.cmd2 = bench.esc2 = u_ps
            bench.phi = phi
    if ticks:
        servo.phi = s_phi
        servo.pulse = int(round(servo.center_us + s_phi * servo.us_per_rad))
    if is_ffc:
        if simple:
            eta1[0] = p0
            eta1[1] = p1
            eta2[0] = y0
            eta2[1] = y1
    else:
        ctrl._fresh = fresh
        ctrl.qd_th = qd_th
        ctrl.qd_ps = qd_ps
        ctrl.prev_th = prev_th
        ctrl.prev_ps = prev_ps
        ctrl.z_th = z_th
        ctrl.z_ps = z_ps
    ctrl.u_theta = u_th
    ctrl.u_psi = u_ps
    ctrl.u_theta_raw = u1
    ctrl.u_psi_raw = u2
    return sq_th, sq_ps, sq_th_true, sq_ps_true, saturated, k, diverged
