"""The speed baseline: a bare scalar RK4 closed loop, written as plainly as possible.

Same work as one ``tdfh-rt sim`` run of the ``paper`` scenario with the ``ffc`` controller: the plant
of eq. (10) integrated with fixed-step RK4 (inputs held over the step), the FFC compensation network
per axis (delta-operator eta chain) with the input inversion u = K(0)^-1 [D(q) v + g(q)], the
rest-to-rest reference, the disturbance phi(t) of the chosen case, the clamp to [u_min, u_max] and
the ISE sums. No classes, no end stops, no ESC model: the ideal paper scenario needs none.

Every speed benchmark runs this first, in the same process run, and prints each of its figures
also as a ratio to it, so that figures from different machines (or a loaded machine) compare.
The design numbers (plant constants, discrete FFC coefficients) come from the project before the
clock starts; only the loop is timed. Not a test: nothing here asserts.

Usage: python benchmarks/baseline.py [--case N] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time


def design(case: int = 5):
    """Everything the loop needs, from the project's default config and the paper scenario."""
    from tdfh_rt import config
    from tdfh_rt.control.disturbance import phi_case
    from tdfh_rt.control.ffc import AxisDesign
    cfg, scen = config.load(None, "paper")
    T = cfg.loop.period
    pitch = AxisDesign.from_poles(cfg.ffc.pitch.pole_list(), T)
    yaw = AxisDesign.from_poles(cfg.ffc.yaw.pole_list(), T)
    return {"p": cfg.plant.params(), "T": T, "duration": scen.duration, "pitch": pitch, "yaw": yaw,
            "theta0": scen.theta0, "psi0": scen.psi0, "u_min": cfg.saturation.u_min,
            "u_max": cfg.saturation.u_max, "phi": phi_case(case),
            "ref_theta": (scen.theta.initial, [(m.t_i, m.t_f, m.to) for m in scen.theta.moves]),
            "ref_psi": (scen.psi.initial, [(m.t_i, m.t_f, m.to) for m in scen.psi.moves])}


def reference(ref, t):
    """Value and two derivatives of the rest-to-rest reference at t (10th-order polynomial)."""
    value, moves = ref
    for t_i, t_f, to in moves:
        if t < t_i:
            return value, 0.0, 0.0
        if t >= t_f:
            value = to
            continue
        d = to - value
        x = (t - t_i) / (t_f - t_i)
        p = x**5 * (252 + x * (-1050 + x * (1800 + x * (-1575 + x * (700 - 126 * x)))))
        dp = x**4 * (1260 + x * (-6300 + x * (12600 + x * (-12600 + x * (6300 - 1260 * x)))))
        ddp = x**3 * (5040 + x * (-31500 + x * (75600 + x * (-88200 + x * (50400 - 11340 * x)))))
        return value + d * p, d * dp / (t_f - t_i), d * ddp / (t_f - t_i) ** 2
    return value, 0.0, 0.0


def ffc_axis(ax, eta, e):
    """One tick of the compensation network: output e_v, then advance the eta chain."""
    m = ax.m
    c = ax.c
    ev = -c[m + 1] * e + (c[m + 1] * ax.alpha - c[m]) * eta[m]
    for j in range(m):
        ev -= c[j] * eta[j]
    top = eta[m]
    for j in range(m):
        eta[j] += ax.T * eta[j + 1]
    eta[m] = top + ax.T * (e - ax.alpha * top)
    return ev


def closed_loop(d) -> dict:
    """Run the whole case; returns the ISE values and the wall time of the loop."""
    p = d["p"]
    T = d["T"]
    n = int(round(d["duration"] / T))
    pitch, yaw, phi_of = d["pitch"], d["yaw"], d["phi"]
    ref_th, ref_ps = d["ref_theta"], d["ref_psi"]
    u_min, u_max = d["u_min"], d["u_max"]
    mL2 = p.m * p.L * p.L
    mgL = p.m * p.g * p.L
    d11 = p.J_theta + mL2
    J_psi, B_theta, B_psi = p.J_psi, p.B_theta, p.B_psi
    k_tt, k_pt, k_pp, k_tp = p.k_tt, p.k_pt, p.k_pp, p.k_tp
    det = k_tt * k_pp - k_tp * k_pt         # K(0): the FFC inverts the nominal K
    sin, cos = math.sin, math.cos

    def accel(th, thd, psd, t1, t2):
        """theta'' and psi'' of eq. (10) for the generalized torques t1, t2."""
        s = sin(th)
        c = cos(th)
        return ((t1 - mL2 * s * c * psd * psd - B_theta * thd - mgL * c) / d11,
                (t2 + 2 * mL2 * s * c * thd * psd - B_psi * psd) / (J_psi + mL2 * c * c))

    th, ps, thd, psd = d["theta0"], d["psi0"], 0.0, 0.0
    eta1 = [0.0] * (pitch.m + 1)
    eta2 = [0.0] * (yaw.m + 1)
    ise1 = ise2 = 0.0
    t0 = time.perf_counter()
    for k in range(n):
        t = k * T
        r1, r1d, r1dd = reference(ref_th, t)
        r2, r2d, r2dd = reference(ref_ps, t)
        phi = phi_of(t)
        e1 = th - r1
        e2 = ps - r2
        ise1 += e1 * e1
        ise2 += e2 * e2
        # FFC: v = q*'' + e_v, then u = K(0)^-1 [D(q) v + g(q)], clamped
        v1 = r1dd + ffc_axis(pitch, eta1, e1)
        v2 = r2dd + ffc_axis(yaw, eta2, e2)
        c = cos(th)
        w1 = d11 * v1 + mgL * c
        w2 = (J_psi + mL2 * c * c) * v2
        u1 = (k_pp * w1 - k_tp * w2) / det
        u2 = (k_tt * w2 - k_pt * w1) / det
        u1 = min(max(u1, u_min), u_max)
        u2 = min(max(u2, u_min), u_max)
        # plant: RK4 on (theta, psi, theta', psi') with u and phi held over the step
        t1 = k_tt * u1 + (k_pp * sin(phi) + k_tp * cos(phi)) * u2
        t2 = k_pt * u1 + (k_pp * cos(phi) + k_tp * sin(phi)) * u2
        h = T / 2
        a1, b1 = accel(th, thd, psd, t1, t2)
        a2, b2 = accel(th + h * thd, thd + h * a1, psd + h * b1, t1, t2)
        a3, b3 = accel(th + h * (thd + h * a1), thd + h * a2, psd + h * b2, t1, t2)
        a4, b4 = accel(th + T * (thd + h * a2), thd + T * a3, psd + T * b3, t1, t2)
        th = th + T / 6 * (thd + 2 * (thd + h * a1) + 2 * (thd + h * a2) + (thd + T * a3))
        ps = ps + T / 6 * (psd + 2 * (psd + h * b1) + 2 * (psd + h * b2) + (psd + T * b3))
        thd = thd + T / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
        psd = psd + T / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
    wall = time.perf_counter() - t0
    return {"ise_theta": T * ise1, "ise_psi": T * ise2, "wall_s": wall, "sim_seconds": n * T,
            "realtime_factor": n * T / wall}


def measure(case: int = 5, repeat: int = 3) -> dict:
    """The baseline figure every speed benchmark divides by: median wall of ``repeat`` runs."""
    d = design(case)
    runs = [closed_loop(d) for _ in range(repeat)]
    wall = statistics.median(r["wall_s"] for r in runs)
    return {"case": case, "sim_seconds": runs[0]["sim_seconds"], "wall_median_s": wall,
            "wall_all_s": [r["wall_s"] for r in runs],
            "realtime_factor": runs[0]["sim_seconds"] / wall,
            "ise_theta": runs[0]["ise_theta"], "ise_psi": runs[0]["ise_psi"]}


def machine() -> dict:
    """Load averages and core count: whether the machine was quiet while measuring."""
    import os
    la = os.getloadavg()
    n = os.cpu_count() or 1
    return {"cores": n, "loadavg_1_5_15": [round(x, 2) for x in la], "quiet": la[0] < 0.5 * n}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--case", type=int, default=5)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    out = {"machine_before": machine(), "baseline": measure(args.case, args.repeat),
           "machine_after": machine()}
    json.dump(out, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
