"""Offline closed-loop simulation of one run: ``simulate`` (scenario x case x controller x seed).

The reference path is the daemon's own ``Loop`` run in lockstep over the simulated bench, in this
process and without a sidecar, so ``tdfh-rt sim`` and ``tdfh-rt run --lockstep`` run the same per-tick
code; the fused kernel (``tdfh_rt.sim.kernel``) is its speed twin, equal bit for bit. ISE definitions:
SPEC §4; the design and its reasons: docs/simulation.md.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

from tdfh_rt.backends.base import BackendError
from tdfh_rt.backends.sim import SimBackend
from tdfh_rt.config import Config, ScenarioConfig
from tdfh_rt.control.actuation import servo_from_config
from tdfh_rt.control.disturbance import phi_case
from tdfh_rt.control.reference import scenario_references
from tdfh_rt.controllers import loop_settings, make_controller
from tdfh_rt.ipc import TickRecord
from tdfh_rt.rt.loop import Loop
from tdfh_rt.rt.supervisor import ACTIVE, FAILSAFE, Supervisor
from tdfh_rt.rt.timing import SimClock
from tdfh_rt.sim import ckernel
from tdfh_rt.sim import kernel as fused_kernel
from tdfh_rt.sim.plant import bench_from_config

KERNELS = ("fused", "python", "c", "reference")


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


class TraceSink:
    """Stands in for the record ring of an offline run: keeps every ``every``-th ACTIVE tick (and the
    tick that diverged) in a ``Trace``, with the loop's cumulative ISE (``loop`` is set once the loop
    is built). Offline only (it allocates)."""

    capacity = 1 << 30

    def __init__(self, every: int, T: float) -> None:
        self.trace = Trace(every)
        self.T = T
        self.n = 0
        self.loop = None
        self.tripped = False

    def pending(self) -> int:
        return 0

    def push(self, rec) -> bool:
        if rec.state != ACTIVE:
            # the tick whose write found the plant diverged is recorded as FAILSAFE: keep it once
            if rec.state != FAILSAFE or self.tripped:
                return True
            self.tripped = True
        n = self.n
        self.n = n + 1
        tr = self.trace
        if n % tr.every == 0:
            tr.t.append(rec.t)
            tr.theta.append(rec.theta_true)
            tr.psi.append(rec.psi_true)
            tr.theta_ref.append(rec.theta_ref)
            tr.psi_ref.append(rec.psi_ref)
            tr.u_theta.append(rec.u_theta)
            tr.u_psi.append(rec.u_psi)
            tr.phi.append(rec.phi)
            tr.ise_theta.append(self.T * self.loop.sq_th)
            tr.ise_psi.append(self.T * self.loop.sq_ps)
        return True


class OfflineSupervisor(Supervisor):
    """The supervisor of an offline run: ACTIVE from the first tick, and no sample or output
    trigger (the simulation studies the controller, not the bench's safety limits; a diverged plant
    ends the run through ``OfflineBackend``). Real-time side, as its base."""

    def __init__(self, T: float) -> None:
        super().__init__(T, arm_time=0.0)

    def check_sample(self, tick, theta, psi, valid, age_ns, estop, watchdog) -> None:
        """No sample trigger offline. Real-time side."""

    def check_output(self, tick, u1, u2) -> None:
        """No output trigger offline (a non-finite command diverges the plant). Real-time side."""


class OfflineBackend(SimBackend):
    """``sim://`` for an offline run: the plant advances on ACTIVE commands only (so it ends where the
    last ACTIVE tick left it), and a plant that left |theta| < 1e3, |psi| < 1e6 (or went non-finite)
    fails the write once, which ends the run."""

    diverged = False

    def __init__(self, cfg, scenario, seed: int = 0) -> None:
        """Lifecycle side. The bench comes from this module's ``bench_from_config`` (the one place a
        run is given another plant, as tests/test_batch.py does)."""
        super().__init__(cfg, scenario, seed=seed)
        self.bench = bench_from_config(cfg, scenario, seed=seed)

    def write(self, cmd) -> None:
        """Apply an ACTIVE command and advance the plant one period. Real-time side."""
        if cmd.active and not self.diverged:
            bench = self.bench
            bench.actuate(cmd.u_theta, cmd.u_psi, cmd.phi)
            bench.advance()
            plant = bench.plant
            if not (abs(plant.th) < 1e3 and abs(plant.ps) < 1e6):
                self.diverged = True
                raise BackendError("the simulated plant diverged")


def build_loop(cfg: Config, scenario: ScenarioConfig, case: int, controller, backend, *,
               supervisor, duration: float | None, ring=None, record=None) -> Loop:
    """The daemon's loop over a simulated backend in lockstep, auto-armed, without mailbox, sidecar
    or notifier: what ``simulate`` and ``sim --log`` run. Lifecycle side."""
    return Loop(settings=loop_settings(cfg), scenario=scenario, controller=controller, backend=backend,
                supervisor=supervisor, servo=servo_from_config(cfg), phi_of=phi_case(case),
                clock=SimClock(), ring=ring, record=record, duration=duration, auto_arm=True,
                references=scenario_references(scenario))


def simulate(cfg: Config, scenario: ScenarioConfig, case: int, controller: str, *,
             seed: int = 0, actuation: str = "custom", duration: float | None = None,
             trace_every: int = 0, kernel: str = "fused") -> dict:
    """Run one closed-loop simulation and return its summary (and a ``trace`` when asked).

    ``kernel="fused"`` runs the fused kernel when it covers the run (FFC or LQR without the output
    average; a trace too), equal bit for bit and many times faster: the compiled one
    (``tdfh_rt.sim.ckernel``, on the ideal bench) unless ``TDFH_SIM_KERNEL=python`` or no compiler,
    else ``tdfh_rt.sim.kernel``. ``kernel="python"`` or ``"c"`` asks for one of the two (``"c"``
    falls back to the Python kernel where it does not cover the run, and raises ``KernelError``
    without a compiler); ``kernel="reference"`` always runs the daemon's loop. The summary's
    ``kernel`` says which ran: ``c``, ``python`` or ``loop``. Lifecycle side (it builds the objects,
    then runs offline)."""
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {', '.join(KERNELS)}; got {kernel!r}")
    T = cfg.loop.period
    dur = scenario.duration if duration is None else duration
    n_ticks = int(round(dur / T))
    ctrl = make_controller(controller, cfg)
    ctrl.reset()
    backend = OfflineBackend(cfg, scenario, seed=seed)
    bench = backend.bench
    plant = bench.plant
    sink = TraceSink(trace_every, T) if trace_every else None
    ref_th, ref_ps = scenario_references(scenario)
    fused = kernel != "reference" and fused_kernel.supported(ctrl, bench, ref_th, ref_ps)
    phi_of = phi_case(case)
    lib = None
    if fused and kernel != "python" and ckernel.supported(bench, phi_of):
        lib = ckernel.choose("c" if kernel == "c" else None)
    used = "loop"
    wall0 = time.perf_counter()
    if n_ticks == 0:
        sq_th = sq_ps = sq_th_true = sq_ps_true = 0.0
        saturated = ticks = 0
        diverged = False
        used = "c" if lib is not None else ("python" if fused else "loop")
    elif fused:
        lo = cfg.saturation.u_min
        hi = cfg.saturation.u_max
        args = (ctrl, bench, servo_from_config(cfg), ref_th, ref_ps, phi_of, n_ticks, lo, hi)
        tr = sink.trace if sink is not None else None
        if lib is None:
            sq_th, sq_ps, sq_th_true, sq_ps_true, saturated, k, diverged = fused_kernel.run(
                *args, trace=tr)
        else:
            sq_th, sq_ps, sq_th_true, sq_ps_true, saturated, k, diverged = ckernel.run(
                lib, *args, trace=tr)
        ticks = k + 1
        used = "c" if lib is not None else "python"
    else:
        backend.url = f"sim://?seed={seed}"
        loop = build_loop(cfg, scenario, case, ctrl, backend, supervisor=OfflineSupervisor(T),
                          duration=dur, ring=sink, record=TickRecord() if sink else None)
        if sink is not None:
            sink.loop = loop
        loop.run()
        sq_th, sq_ps = loop.sq_th, loop.sq_ps
        sq_th_true, sq_ps_true = loop.sq_th_true, loop.sq_ps_true
        saturated = loop.saturated
        ticks = loop.active_ticks
        diverged = backend.diverged
    wall = time.perf_counter() - wall0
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
        "kernel": used,
    }
    for key in ("ise_theta", "ise_psi", "ise_theta_true", "ise_psi_true", "final_theta", "final_psi"):
        if not math.isfinite(out[key]):
            out[key] = None
            out["diverged"] = True
    if sink is not None:
        out["trace"] = sink.trace
    return out
