"""Offline closed-loop simulation: the production controller ``step()`` against the simulated bench.

One run is one scenario x disturbance case x controller x actuation x seed. The loop body is the same
sequence the daemon runs (sense -> reference -> controller -> actuate -> advance) on the same objects,
so ``tdfh-rt run --lockstep`` reproduces these ISE values bit for bit.

ISE_i = T sum_{k=0}^{N-1} e_i[k]^2 with e the measured error the controller sees; ``ise_*_true`` uses
the true plant state (SPEC §4).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

from tdfh_rt.sim import kernel as simkernel
from tdfh_rt.control.actuation import servo_from_config
from tdfh_rt.config import Config, ScenarioConfig
from tdfh_rt.controllers import make_controller
from tdfh_rt.control.disturbance import phi_case
from tdfh_rt.control.reference import scenario_references
from tdfh_rt.sim.plant import bench_from_config


#: the (theta, psi) references of a scenario (moved to ``tdfh_rt.control.reference``)
references = scenario_references


@dataclass
class Trace:
    """Decimated time series for plots."""

    every: int
    t: list = field(default_factory=list)
    theta: list = field(default_factory=list)
    psi: list = field(default_factory=list)
    theta_ref: list = field(default_factory=list)
    psi_ref: list = field(default_factory=list)
    u_theta: list = field(default_factory=list)
    u_psi: list = field(default_factory=list)
    phi: list = field(default_factory=list)
    ise_theta: list = field(default_factory=list)
    ise_psi: list = field(default_factory=list)


def simulate(cfg: Config, scenario: ScenarioConfig, case: int, controller: str, *,
             seed: int = 0, actuation: str = "custom", duration: float | None = None,
             trace_every: int = 0, kernel: str = "fused") -> dict:
    """Run one closed-loop simulation and return its summary (and a ``trace`` when asked).

    ``kernel="fused"`` runs the loop in ``tdfh_rt.sim.kernel`` when it covers the run (the ideal bench,
    FFC or LQR, no trace): the same arithmetic in the same order, equal bit for bit, about twice as
    fast. ``kernel="reference"`` always runs the object loop below, the daemon's sequence."""
    if kernel not in ("fused", "reference"):
        raise ValueError(f"kernel must be 'fused' or 'reference', got {kernel!r}")
    T = cfg.loop.period
    dur = scenario.duration if duration is None else duration
    n_ticks = int(round(dur / T))
    ctrl = make_controller(controller, cfg)
    ctrl.reset()
    bench = bench_from_config(cfg, scenario, seed=seed)
    ref_th, ref_ps = references(scenario)
    phi_of = phi_case(case)
    servo = servo_from_config(cfg)
    servo_step = servo.step
    trace = Trace(trace_every) if trace_every else None

    sq_th = sq_ps = sq_th_true = sq_ps_true = 0.0
    saturated = 0
    lo = cfg.saturation.u_min
    hi = cfg.saturation.u_max
    plant = bench.plant
    step = ctrl.step
    sense = bench.sense
    actuate = bench.actuate
    advance = bench.advance
    at_th = ref_th.at
    at_ps = ref_ps.at
    diverged = False
    wall0 = time.perf_counter()
    k = 0
    if kernel == "fused" and trace is None and simkernel.supported(ctrl, bench, ref_th, ref_ps):
        sq_th, sq_ps, sq_th_true, sq_ps_true, saturated, k, diverged = simkernel.run(
            ctrl, bench, servo, ref_th, ref_ps, phi_of, n_ticks, lo, hi)
        loop_ticks = range(0)
    else:
        loop_ticks = range(n_ticks)
    for k in loop_ticks:
        t = k * T
        sense()
        th_m = bench.th_m
        ps_m = bench.ps_m
        r1, r1d, r1dd = at_th(t)
        r2, r2d, r2dd = at_ps(t)
        phi = servo_step(phi_of(t))
        step(th_m, ps_m, r1, r1d, r1dd, r2, r2d, r2dd, phi)
        u1 = ctrl.u_theta_raw
        u2 = ctrl.u_psi_raw
        if not (lo < u1 < hi and lo < u2 < hi):
            saturated += 1
        e1 = th_m - r1
        e2 = ps_m - r2
        sq_th += e1 * e1
        sq_ps += e2 * e2
        et1 = plant.th - r1
        et2 = plant.ps - r2
        sq_th_true += et1 * et1
        sq_ps_true += et2 * et2
        if trace is not None and k % trace.every == 0:
            trace.t.append(t)
            trace.theta.append(plant.th)
            trace.psi.append(plant.ps)
            trace.theta_ref.append(r1)
            trace.psi_ref.append(r2)
            trace.u_theta.append(ctrl.u_theta)
            trace.u_psi.append(ctrl.u_psi)
            trace.phi.append(phi)
            trace.ise_theta.append(T * sq_th)
            trace.ise_psi.append(T * sq_ps)
        actuate(ctrl.u_theta, ctrl.u_psi, phi)
        advance()
        if not (abs(plant.th) < 1e3 and abs(plant.ps) < 1e6):
            diverged = True
            break
    wall = time.perf_counter() - wall0
    ticks = k + 1 if n_ticks else 0
    out = {
        "scenario": scenario.name,
        "case": case,
        "controller": controller,
        "actuation": actuation,
        "seed": seed,
        "ise_theta": T * sq_th,
        "ise_psi": T * sq_ps,
        "ise_theta_true": T * sq_th_true,
        "ise_psi_true": T * sq_ps_true,
        "saturated_fraction": saturated / ticks if ticks else 0.0,
        "sim_seconds": ticks * T,
        "wall_seconds": wall,
        "ticks": ticks,
        "diverged": diverged,
        "final_theta": plant.th,
        "final_psi": plant.ps,
    }
    for key in ("ise_theta", "ise_psi", "ise_theta_true", "ise_psi_true", "final_theta", "final_psi"):
        if not math.isfinite(out[key]):
            out[key] = None
            out["diverged"] = True
    if trace is not None:
        out["trace"] = trace
    return out
