"""Batched closed-loop simulation: the closed loop of ``tdfh-rt sim`` on N runs at once, with numpy,
or, with a C compiler, the same tick in C run after run (``tdfh_rt.sim.ckernel``, equal bit for bit).

Each run has its own true plant, disturbance case and scale, noise seed and controller gains; they
share the scenario, the period and the actuation set. The tick, the documented differences from the
scalar path (last-bit sin/cos, divergence seen at chunk ends) and the extra figures (effort, chatter,
tail metrics): docs/simulation.md; ``tests/test_batch.py`` holds it to the scalar path.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from tdfh_rt.control.actuation import ESC_US_PER_PCT, ESC_ZERO_US
from tdfh_rt.config import Config, ScenarioConfig
from tdfh_rt.control.disturbance import phi_case
from tdfh_rt.control.base import Controller
from tdfh_rt.control.ffc import FFC, AxisDesign
from tdfh_rt.control.lqr import LQR
from tdfh_rt.control.model import PlantParams, steady_input
from tdfh_rt.controllers import make_controller
from tdfh_rt.control.model import Plant
from tdfh_rt.sim import ckernel
from tdfh_rt.sim.plant import NOISE_BLOCK, TWO_PI
from tdfh_rt.control.reference import scenario_references as references

#: ticks recorded between reductions (and divergence checks)
CHUNK = 500


# --------------------------------------------------------------------------------------------------
# run descriptions
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ControllerSpec:
    """A controller given by its design numbers instead of a preset name.

    ``kind = "ffc"``: ``pitch`` and ``yaw`` are the continuous design poles (m = len - 3).
    ``kind = "lqr"``: ``K`` is the 2 x 6 gain and ``deriv_cutoff`` the velocity filter (None: the
    config's). ``output_average`` is the output stage's moving-average length in ticks (None: the
    config's ``[ffc]``/``[lqr]`` value). Everything else (saturation, the controller's model of the
    plant, ``phi_known``, ``gravity_ff``) comes from the config, as in ``controllers.make_controller``.
    """

    kind: str
    name: str = ""
    pitch: tuple[complex, ...] = ()
    yaw: tuple[complex, ...] = ()
    K: tuple[tuple[float, ...], ...] = ()
    deriv_cutoff: float | None = None
    output_average: int | None = None

    def build(self, cfg: Config) -> Controller:
        T = cfg.loop.period
        plant = cfg.plant.params()
        sat = cfg.saturation
        if self.kind == "ffc":
            na = cfg.ffc.output_average if self.output_average is None else self.output_average
            ctrl = FFC(plant, AxisDesign.from_poles(self.pitch, T), AxisDesign.from_poles(self.yaw, T),
                       u_min=sat.u_min, u_max=sat.u_max, phi_known=cfg.ffc.phi_known,
                       output_average=na)
            ctrl.name = self.name or "ffc"
            return ctrl
        if self.kind == "lqr":
            wc = cfg.lqr.deriv_cutoff if self.deriv_cutoff is None else self.deriv_cutoff
            na = cfg.lqr.output_average if self.output_average is None else self.output_average
            return LQR(plant, self.K, T, deriv_cutoff=wc, u_min=sat.u_min,
                       u_max=sat.u_max, name=self.name or "lqr", gravity_ff=cfg.lqr.gravity_ff,
                       output_average=na)
        raise ValueError(f"unknown controller kind {self.kind!r} (allowed: ffc, lqr)")

    @property
    def label(self) -> str:
        return self.name or self.kind


@dataclass(frozen=True)
class RunSpec:
    """One run of a batch: controller, disturbance, true plant and noise seed.

    ``phi`` is ``phi_scale * phi_case(case)(t)``; ``plant = None`` means the config's plant (the one the
    controller's model uses); otherwise the controller keeps the config's model and only the simulated
    plant changes.
    """

    controller: str | ControllerSpec
    case: int = 1
    phi_scale: float = 1.0
    plant: PlantParams | None = None
    seed: int = 0
    tag: dict = field(default_factory=dict, compare=False, hash=False)


def build_controller(ctrl: str | ControllerSpec, cfg: Config) -> Controller:
    if isinstance(ctrl, ControllerSpec):
        return ctrl.build(cfg)
    return make_controller(ctrl, cfg)


def _label(ctrl: str | ControllerSpec) -> str:
    return ctrl if isinstance(ctrl, str) else ctrl.label


# --------------------------------------------------------------------------------------------------
# shared per-tick signals
# --------------------------------------------------------------------------------------------------

def _scenario_signals(cfg: Config, scenario: ScenarioConfig, n: int, cases) -> dict:
    """References, phi shapes and the feed-forward reference command, evaluated with the scalar code."""
    T = cfg.loop.period
    ref_th, ref_ps = references(scenario)
    R = np.empty((n, 3, 2, 1))
    for k in range(n):
        t = k * T
        a = ref_th.at(t)
        b = ref_ps.at(t)
        R[k, 0, 0, 0], R[k, 1, 0, 0], R[k, 2, 0, 0] = a
        R[k, 0, 1, 0], R[k, 1, 1, 0], R[k, 2, 1, 0] = b
    cases = sorted(set(cases))
    shapes = np.empty((n, len(cases)))
    for j, c in enumerate(cases):
        f = phi_case(c)
        shapes[:, j] = [f(k * T) for k in range(n)]
    nominal = cfg.plant.params()
    # u_ff(theta*) = K(0)^-1 [m g L cos(theta*), 0]: linear in cos(theta*)
    g1, g2 = steady_input(nominal, 0.0)
    cth = np.cos(R[:, 0, 0, 0])
    uff = np.stack([g1 * cth, g2 * cth], axis=1)[:, :, None]     # (n, 2, 1)
    return {"R": R, "shapes": shapes, "case_index": {c: j for j, c in enumerate(cases)}, "uff": uff}


#: the last few ``_scenario_signals`` results, by everything they depend on: ``tune`` calls
#: ``simulate_batch`` some 16 times a generation on one scenario, and the signals (a Python loop over
#: the ticks) cost more than the runs in C (docs/tuning.md, "Budget and time")
_SIGNALS: dict = {}


def _signals(cfg: Config, scenario: ScenarioConfig, n: int, cases) -> dict:
    """``_scenario_signals``, cached per process (read-only arrays; the same values)."""
    dump = getattr(scenario, "model_dump_json", None)
    if dump is None:
        return _scenario_signals(cfg, scenario, n, cases)
    key = (cfg.loop.period, cfg.plant.model_dump_json(), dump(), n, tuple(sorted(set(cases))))
    sig = _SIGNALS.get(key)
    if sig is None:
        sig = _scenario_signals(cfg, scenario, n, cases)
        for k in ("R", "shapes", "uff"):
            sig[k].setflags(write=False)
        if len(_SIGNALS) >= 4:
            _SIGNALS.pop(next(iter(_SIGNALS)))
        _SIGNALS[key] = sig
    return sig


def _noise_block(rngs, nb: int) -> np.ndarray:
    """(2 nb, N): column i is the next 2 nb standard normals of run i's generator."""
    out = np.empty((2 * nb, len(rngs)))
    for i, r in enumerate(rngs):
        out[:, i] = r.standard_normal(2 * nb)
    return out


# --------------------------------------------------------------------------------------------------
# the batched loop
# --------------------------------------------------------------------------------------------------

def _plant_arrays(plants: list[PlantParams]) -> dict:
    def col(f):
        return np.array([f(p) for p in plants], dtype=float)
    mL2 = col(lambda p: p.m * p.L * p.L)
    return {
        "mL2": mL2,
        "d11": col(lambda p: p.J_theta) + mL2,
        "mgL": col(lambda p: p.m * p.g * p.L),
        "Bt": col(lambda p: p.B_theta), "Bp": col(lambda p: p.B_psi), "Jp": col(lambda p: p.J_psi),
        "ktt": col(lambda p: p.k_tt), "kpt": col(lambda p: p.k_pt),
        "kpp": col(lambda p: p.k_pp), "ktp": col(lambda p: p.k_tp),
    }


def _group_key(ctrl: Controller) -> tuple:
    """(kind, ..., output_average): the runs of one group share the loop's structure."""
    if isinstance(ctrl, FFC):
        return ("ffc", ctrl.pitch.m, ctrl.yaw.m, bool(ctrl.phi_known), ctrl.output_average)
    if isinstance(ctrl, LQR):
        return ("lqr", ctrl.output_average)
    raise TypeError(f"the batch simulation supports FFC and LQR controllers, not {type(ctrl).__name__}")


def simulate_batch(cfg: Config, scenario: ScenarioConfig, runs: list[RunSpec], *,
                   duration: float | None = None, tail: float = 30.0, kernel: str = "auto") -> list[dict]:
    """Simulate every run of ``runs``; results keep their order. Runs are grouped by controller type
    for numpy; with the C kernel (``kernel="auto"``: when ``ckernel.choose()`` gives it; ``"c"``;
    ``"python"``: numpy) each run runs the same tick in C, one after the other, equal bit for bit."""
    if kernel not in ("auto", "c", "python"):
        raise ValueError(f"kernel must be auto, c or python; got {kernel!r}")
    if not runs:
        return []
    T = cfg.loop.period
    dur = scenario.duration if duration is None else duration
    n = int(round(dur / T))
    ctrls = []
    cache: dict = {}
    for r in runs:
        key = r.controller
        if key not in cache:
            cache[key] = build_controller(key, cfg)
        ctrls.append(cache[key])
    sig = _signals(cfg, scenario, n, [r.case for r in runs])
    groups: dict[tuple, list[int]] = {}
    for i, c in enumerate(ctrls):
        groups.setdefault(_group_key(c), []).append(i)
    lib = ckernel.choose() if kernel == "auto" else ckernel.choose(kernel)
    if lib is not None:
        return [_run_c(lib, cfg, scenario, r, c, n, sig, tail) for r, c in zip(runs, ctrls)]
    out: list[dict | None] = [None] * len(runs)
    for key, idx in groups.items():
        res = _simulate_group(cfg, scenario, [runs[i] for i in idx], [ctrls[i] for i in idx], key,
                              n, sig, tail)
        for i, r in zip(idx, res):
            out[i] = r
    return out  # type: ignore[return-value]


def _run_c(lib, cfg, scenario, run, ctrl, n_ticks, sig, tail) -> dict:
    """One run of ``_simulate_group``'s tick in C (tdfh_rt/sim/ckernel.c, ``tdfh_batch_run``)."""
    T = cfg.loop.period
    act = cfg.actuation
    pl = cfg.plant
    key = _group_key(ctrl)
    if key[0] == "ffc" and key[2] != key[1]:
        raise ValueError("the batch FFC needs the same order m on both axes")
    plant = Plant(run.plant if run.plant is not None else cfg.plant.params(), scenario.theta0,
                  scenario.psi0, stops=pl.stops, theta_min=pl.theta_min, theta_max=pl.theta_max)
    beta = (1.0 - math.exp(-T / act.rotor_lag)) if act.rotor_lag > 0.0 else 1.0
    servo = getattr(cfg, "servo", None)
    if servo is not None:
        sv = (servo.phi_min, servo.phi_max, servo.slew * T if servo.slew > 0.0 else math.inf)
    else:
        sv = (0.0, 0.0, math.inf)
    p = ckernel.params(T, plant, beta, *sv, ctrl, cfg.saturation.u_min, cfg.saturation.u_max)
    res = TWO_PI / (act.counts_per_rev if act.counts_per_rev > 0 else 4096)
    navg = key[-1]
    q = [1.0 if pl.stops else 0.0, scenario.theta0, scenario.psi0,
         pl.theta_min if pl.stops else scenario.theta0, scenario.psi0,
         1.0 if act.counts_per_rev > 0 else 0.0, res, act.noise_counts, act.input_delay,
         1.0 if act.esc_hold else 0.0, act.esc_period_ticks, 1.0 if servo is not None else 0.0,
         float(run.phi_scale), navg, max(0, n_ticks - int(round(tail / T))),
         min(CHUNK, max(n_ticks, 1)), 1.0 if key[0] == "ffc" and key[3] else 0.0,
         1.0 if key[0] == "lqr" and ctrl._ff_measured else 0.0]
    noise = None
    if act.noise_counts > 0.0:
        rng = np.random.default_rng(run.seed)
        blocks = -(-n_ticks // NOISE_BLOCK)
        noise = np.concatenate([rng.standard_normal(2 * NOISE_BLOCK) for _ in range(blocks)])
        noise *= act.noise_counts
    shape = np.ascontiguousarray(sig["shapes"][:, sig["case_index"][run.case]])
    R = np.ascontiguousarray(sig["R"].reshape(n_ticks, 6))
    uff = np.ascontiguousarray(sig["uff"].reshape(n_ticks, 2))
    wall0 = time.perf_counter()
    v = ckernel.batch_run(lib, p, q, ctrl, R, shape, uff, noise, n_ticks, act.input_delay, navg)
    wall = time.perf_counter() - wall0
    return _summary(scenario, run, T, v, n_ticks - int(q[14]), wall)


def _simulate_group(cfg, scenario, runs, ctrls, key, n_ticks, sig, tail) -> list[dict]:
    T = cfg.loop.period
    N = len(runs)
    nominal = cfg.plant.params()
    P = _plant_arrays([r.plant if r.plant is not None else nominal for r in runs])
    mL2, d11, mgL = P["mL2"], P["d11"], P["mgL"]
    Bt, Bp, Jp = P["Bt"], P["Bp"], P["Jp"]
    ktt, kpt, kpp, ktp = P["ktt"], P["kpt"], P["kpp"], P["ktp"]
    act = cfg.actuation
    pl = cfg.plant
    stops = pl.stops
    th_min, th_max = pl.theta_min, pl.theta_max
    esc_hold = act.esc_hold
    esc_period = act.esc_period_ticks
    beta = (1.0 - math.exp(-T / act.rotor_lag)) if act.rotor_lag > 0.0 else 1.0
    quantize = act.counts_per_rev > 0
    res = TWO_PI / (act.counts_per_rev if act.counts_per_rev > 0 else 4096)
    noise = act.noise_counts
    delay = act.input_delay
    zero = np.array([[th_min if stops else scenario.theta0], [scenario.psi0]])

    # the phi tilt servo of ``actuation.Servo`` (clamp to its limits, slew limit), when the config has one
    servo = getattr(cfg, "servo", None)
    if servo is not None:
        sv_lo, sv_hi = servo.phi_min, servo.phi_max
        sv_step = servo.slew * T if servo.slew > 0.0 else math.inf
        sv_phi = np.zeros(N)
        sv_d = np.empty(N)

    lo = np.array([c.u_min for c in ctrls])
    hi = np.array([c.u_max for c in ctrls])
    lo_sat, hi_sat = cfg.saturation.u_min, cfg.saturation.u_max

    R = sig["R"]
    shapes = sig["shapes"]
    case_idx = np.array([sig["case_index"][r.case] for r in runs])
    scale = np.array([float(r.phi_scale) for r in runs])
    uff = sig["uff"]

    # plant state X = [theta, psi, theta', psi'] and its RK4 stage buffers
    X = np.zeros((4, N))
    X[0] = scenario.theta0
    X[1] = scenario.psi0
    if stops:
        _stops(X, th_min, th_max)
    S = np.empty((4, N))
    F = [np.empty((4, N)) for _ in range(4)]
    thrust = np.zeros((2, N))
    esc = np.zeros((2, N))
    ring = np.zeros((delay + 1, 2, N))
    ri = 0
    qm = np.empty((2, N))
    tmp = np.empty((2, N))
    b_fin = np.empty((2, N))        # the raw command with infinities made NaN

    kind = key[0]
    # the output stage: clamp, then the moving average of ``Controller._output`` (same operations)
    navg = key[-1]
    if navg > 1:
        a_ring = np.zeros((navg, 2, N))
        a_sum = np.zeros((2, N))
        a_sat = np.empty((2, N))
        a_i = 0
        a_nf = float(navg)
    if kind == "ffc":
        m = key[1]
        if key[2] != m:
            raise ValueError("the batch FFC needs the same order m on both axes")
        phi_known = key[3]
        neg_ctop = -np.array([[c.pitch._c_top for c in ctrls], [c.yaw._c_top for c in ctrls]])
        h_top = np.array([[c.pitch._h_top for c in ctrls], [c.yaw._h_top for c in ctrls]])
        alpha = np.array([[c.pitch._alpha for c in ctrls], [c.yaw._alpha for c in ctrls]])
        cj = [np.array([[c.pitch._c[j] for c in ctrls], [c.yaw._c[j] for c in ctrls]]) for j in range(m)]
        eta = np.zeros((m + 1, 2, N))
        c_d11 = np.array([c._d11 for c in ctrls])
        c_mgL = np.array([c._mgL for c in ctrls])
        c_Jp = np.array([c._Jp for c in ctrls])
        c_mL2 = np.array([c._mL2 for c in ctrls])
        i11 = np.array([c._i11 for c in ctrls]); i12 = np.array([c._i12 for c in ctrls])
        i21 = np.array([c._i21 for c in ctrls]); i22 = np.array([c._i22 for c in ctrls])
        c_kpp = np.array([c._kpp for c in ctrls]); c_ktp = np.array([c._ktp for c in ctrls])
        c_ktt = np.array([c._ktt for c in ctrls]); c_kpt = np.array([c._kpt for c in ctrls])
    else:
        Kc = [np.array([[c.K[0][j] for c in ctrls], [c.K[1][j] for c in ctrls]]) for j in range(6)]
        la = np.array([c._a for c in ctrls])
        lb = np.array([c._b for c in ctrls])
        gff = np.array([[c._g1 for c in ctrls], [c._g2 for c in ctrls]])
        ff_measured = np.array([c._ff_measured for c in ctrls])
        all_measured = bool(ff_measured.all())
        z = np.zeros((2, N))
        qd = np.zeros((2, N))
        prev = np.zeros((2, N))

    # recording buffers, reduced every CHUNK ticks
    ch = min(CHUNK, max(n_ticks, 1))
    b_em = np.empty((ch, 2, N))     # measured error
    b_et = np.empty((ch, 2, N))     # true error
    b_raw = np.empty((ch, 2, N))    # unsaturated command
    b_u = np.empty((ch, 2, N))      # saturated command
    sq_m = np.zeros((2, N))
    sq_t = np.zeros((2, N))
    effort = np.zeros(N)
    chatter = np.zeros(N)
    n_sat = np.zeros(N)
    u_last = np.zeros((2, N))
    tail_start = max(0, n_ticks - int(round(tail / T)))
    tail_err = np.zeros((2, N))
    tail_sat = np.zeros(N)
    alive = np.ones(N, dtype=bool)
    diverged = np.zeros(N, dtype=bool)
    ticks_run = np.full(N, n_ticks)

    rngs = [np.random.default_rng(r.seed) for r in runs] if noise > 0.0 else None
    nblk = None
    h = T
    hh = 0.5 * h
    h6 = h / 6.0
    wall0 = time.perf_counter()
    sin, cos, mul, add, sub, div = np.sin, np.cos, np.multiply, np.add, np.subtract, np.divide

    with np.errstate(all="ignore"):
        j = 0
        for k in range(n_ticks):
            # ------------------------------------------------------------ sense
            if noise > 0.0:
                kb = k % NOISE_BLOCK
                if kb == 0:
                    nblk = _noise_block(rngs, NOISE_BLOCK) * noise
                nk = nblk[2 * kb:2 * kb + 2]
                if quantize:
                    sub(X[0:2], zero, out=qm)
                    div(qm, res, out=qm)
                    add(qm, nk, out=qm)
                    np.rint(qm, out=qm)
                    mul(qm, res, out=qm)
                    add(zero, qm, out=qm)
                else:
                    mul(nk, res, out=qm)
                    add(X[0:2], qm, out=qm)
            elif quantize:
                sub(X[0:2], zero, out=qm)
                div(qm, res, out=qm)
                np.rint(qm, out=qm)
                mul(qm, res, out=qm)
                add(zero, qm, out=qm)
            else:
                qm[...] = X[0:2]
            r = R[k, 0]
            rd = R[k, 1]
            rdd = R[k, 2]
            phi = shapes[k][case_idx]
            mul(scale, phi, out=phi)
            if servo is not None:
                # Servo.step: NaN -> 0, clamp, then phi += clamp(target - phi, +-max_step)
                np.copyto(phi, 0.0, where=np.isnan(phi))
                np.clip(phi, sv_lo, sv_hi, out=phi)
                sub(phi, sv_phi, out=sv_d)
                if sv_step != math.inf:
                    np.clip(sv_d, -sv_step, sv_step, out=sv_d)
                sv_phi += sv_d
                phi = sv_phi.copy()
            em = b_em[j]
            sub(qm, r, out=em)
            raw = b_raw[j]
            # ------------------------------------------------------------ controller
            if kind == "ffc":
                top = eta[m]
                ev = neg_ctop * em
                ev += h_top * top
                for jj in range(m):
                    ev -= cj[jj] * eta[jj]
                for jj in range(m):
                    eta[jj] += T * eta[jj + 1]
                eta[m] = top + T * (em - alpha * top)
                v = rdd + ev
                c = cos(qm[0])
                w1 = c_d11 * v[0] + c_mgL * c
                w2 = (c_Jp + c_mL2 * c * c) * v[1]
                if phi_known:
                    sp = sin(phi)
                    cp = cos(phi)
                    k12 = c_kpp * sp + c_ktp * cp
                    k22 = c_kpp * cp + c_ktp * sp
                    det = c_ktt * k22 - k12 * c_kpt
                    div(k22 * w1 - k12 * w2, det, out=raw[0])
                    div(c_ktt * w2 - c_kpt * w1, det, out=raw[1])
                else:
                    add(i11 * w1, i12 * w2, out=raw[0])
                    add(i21 * w1, i22 * w2, out=raw[1])
            else:
                if k == 0:
                    prev[...] = qm
                qd *= la
                sub(qm, prev, out=tmp)
                tmp *= lb
                qd += tmp
                prev[...] = qm
                ed = qd - rd
                acc = Kc[0] * em[0]
                acc += Kc[1] * em[1]
                acc += Kc[2] * ed[0]
                acc += Kc[3] * ed[1]
                acc += Kc[4] * z[0]
                acc += Kc[5] * z[1]
                if all_measured:
                    c = cos(qm[0])
                else:
                    c = np.where(ff_measured, cos(qm[0]), 1.0)
                sub(gff * c, acc, out=raw)
                z += T * em
            u = b_u[j]
            # as the scalar output stage: an infinite raw command becomes NaN (raw + 0 raw), and
            # maximum/minimum propagate NaN, as the scalar clamp does
            fin = b_fin
            np.multiply(raw, 0.0, out=fin)
            fin += raw
            if navg == 1:
                np.minimum(np.maximum(fin, lo), hi, out=u)
            else:
                np.minimum(np.maximum(fin, lo), hi, out=a_sat)
                sub(a_sat, a_ring[a_i], out=tmp)
                a_sum += tmp
                a_ring[a_i] = a_sat
                a_i += 1
                if a_i == navg:
                    # exact recompute in ring order, as the scalar path does
                    a_i = 0
                    a_sum[...] = 0.0
                    for jj in range(navg):
                        a_sum += a_ring[jj]
                div(a_sum, a_nf, out=u)
                np.minimum(np.maximum(u, lo), hi, out=u)
            et = b_et[j]
            sub(X[0:2], r, out=et)
            # ------------------------------------------------------------ actuate
            if delay:
                ring[ri] = u
                ri += 1
                if ri > delay:
                    ri = 0
                cmd = ring[ri]
            else:
                cmd = u
            if esc_hold:
                if k % esc_period == 0:
                    pw = np.where(cmd > 0.0, np.minimum(cmd, 6.0), 0.0)
                    pw *= ESC_US_PER_PCT
                    pw += ESC_ZERO_US
                    np.rint(pw, out=pw)
                    pw -= ESC_ZERO_US
                    div(pw, ESC_US_PER_PCT, out=esc)
            else:
                esc[...] = cmd
            sub(esc, thrust, out=tmp)
            tmp *= beta
            thrust += tmp
            # ------------------------------------------------------------ plant, RK4 with u and phi held
            sp = sin(phi)
            cp = cos(phi)
            u1 = thrust[0]
            u2 = thrust[1]
            t1 = ktt * u1 + (kpp * sp + ktp * cp) * u2
            t2 = kpt * u1 + (kpp * cp + ktp * sp) * u2
            _deriv(X, F[0], t1, t2, mL2, d11, mgL, Bt, Bp, Jp)
            mul(F[0], hh, out=S); S += X
            _deriv(S, F[1], t1, t2, mL2, d11, mgL, Bt, Bp, Jp)
            mul(F[1], hh, out=S); S += X
            _deriv(S, F[2], t1, t2, mL2, d11, mgL, Bt, Bp, Jp)
            mul(F[2], h, out=S); S += X
            _deriv(S, F[3], t1, t2, mL2, d11, mgL, Bt, Bp, Jp)
            # X + h6 (F1 + 2 F2 + 2 F3 + F4), in the scalar code's order
            mul(F[1], 2.0, out=S)
            add(F[0], S, out=S)
            F[2] *= 2.0
            S += F[2]
            S += F[3]
            S *= h6
            X += S
            if stops:
                _stops(X, th_min, th_max)
            # ------------------------------------------------------------ reductions
            j += 1
            if j == ch or k == n_ticks - 1:
                k0 = k + 1 - j
                _reduce(j, k0, b_em, b_et, b_raw, b_u, uff, sq_m, sq_t, effort, chatter, n_sat,
                        u_last, lo_sat, hi_sat, tail_start, tail_err, tail_sat, alive, T)
                bad = alive & ~((np.abs(X[0]) < 1e3) & (np.abs(X[1]) < 1e6))
                if bad.any():
                    # freeze: keep the totals up to the previous chunk, park the state
                    diverged |= bad
                    ticks_run[bad] = k + 1
                    alive &= ~bad
                    X[:, bad] = 0.0
                    X[0, bad] = scenario.theta0
                    thrust[:, bad] = 0.0
                    esc[:, bad] = 0.0
                    ring[:, :, bad] = 0.0
                    if navg > 1:
                        a_ring[:, :, bad] = 0.0
                        a_sum[:, bad] = 0.0
                    if kind == "ffc":
                        eta[:, :, bad] = 0.0
                    else:
                        z[:, bad] = 0.0
                        qd[:, bad] = 0.0
                j = 0
    wall = time.perf_counter() - wall0

    tail_ticks = n_ticks - tail_start
    return [_summary(scenario, run, T, [float(sq_m[0, i]), float(sq_m[1, i]), float(sq_t[0, i]),
                                        float(sq_t[1, i]), float(effort[i]), float(chatter[i]),
                                        float(n_sat[i]), float(tail_err[0, i]), float(tail_err[1, i]),
                                        float(tail_sat[i]), int(ticks_run[i]), bool(diverged[i]),
                                        float(X[0, i]), float(X[1, i])], tail_ticks, wall / N)
            for i, run in enumerate(runs)]


def _summary(scenario, run: RunSpec, T: float, v: list, tail_ticks: int, wall: float) -> dict:
    """A run's result from its totals ``v``: (sum e_th^2, sum e_ps^2 measured, the same true, effort,
    chatter, saturated ticks, tail max errors theta and psi, tail saturated ticks, ticks, diverged,
    final theta, final psi), the layout of ckernel.c's ``tdfh_batch_run``."""
    ticks = int(v[10])
    diverged = bool(v[11])
    d = {
        "scenario": scenario.name,
        "case": run.case,
        "phi_scale": run.phi_scale,
        "controller": _label(run.controller),
        "seed": run.seed,
        "ise_theta": T * v[0],
        "ise_psi": T * v[1],
        "ise_theta_true": T * v[2],
        "ise_psi_true": T * v[3],
        "saturated_fraction": v[6] / ticks if ticks else 0.0,
        "effort": T * v[4],
        "chatter": T * v[5],
        "tail_max_err_theta": v[7],
        "tail_max_err_psi": v[8],
        "tail_saturated_fraction": v[9] / tail_ticks if tail_ticks else 0.0,
        "sim_seconds": ticks * T,
        "wall_seconds": wall,
        "ticks": ticks,
        "diverged": diverged,
        "final_theta": None if diverged else v[12],
        "final_psi": None if diverged else v[13],
    }
    for key_ in ("ise_theta", "ise_psi", "ise_theta_true", "ise_psi_true", "effort", "chatter"):
        if not math.isfinite(d[key_]):
            d[key_] = None
            d["diverged"] = True
    if run.tag:
        d["tag"] = dict(run.tag)
    return d


def _deriv(Y, Fo, t1, t2, mL2, d11, mgL, Bt, Bp, Jp) -> None:
    """Fo = [theta', psi', theta'', psi''] at Y = [theta, psi, theta', psi'] (eq. 10, model.Plant.step)."""
    th = Y[0]
    thd = Y[2]
    psd = Y[3]
    s = np.sin(th)
    c = np.cos(th)
    msc = mL2 * s
    msc *= c
    a = msc * psd
    a *= psd
    np.subtract(t1, a, out=a)
    a -= Bt * thd
    a -= mgL * c
    np.divide(a, d11, out=Fo[2])
    b = msc * 2.0
    b *= thd
    b *= psd
    b += t2
    b -= Bp * psd
    den = mL2 * c
    den *= c
    np.add(Jp, den, out=den)
    np.divide(b, den, out=Fo[3])
    Fo[0] = thd
    Fo[1] = psd


def _stops(X, th_min, th_max) -> None:
    """Inelastic pitch stops, as model.Plant._apply_stops."""
    th = X[0]
    low = th <= th_min
    high = th >= th_max
    if low.any() or high.any():
        thd = X[2]
        np.copyto(thd, 0.0, where=low & (thd < 0.0))
        np.copyto(thd, 0.0, where=high & (thd > 0.0))
        np.copyto(th, th_min, where=low)
        np.copyto(th, th_max, where=high)


def _reduce(j, k0, b_em, b_et, b_raw, b_u, uff, sq_m, sq_t, effort, chatter, n_sat, u_last,
            lo, hi, tail_start, tail_err, tail_sat, alive, T) -> None:
    """Fold ``j`` recorded ticks starting at tick ``k0`` into the running totals (alive runs only)."""
    em = b_em[:j]
    et = b_et[:j]
    raw = b_raw[:j]
    u = b_u[:j]
    w = alive.astype(float)
    # sums over the tick axis (the outer one) run in tick order, element by element, so a run's
    # totals do not depend on which other runs share its batch
    sq_m += (em * em).sum(axis=0) * w
    sq_t += (et * et).sum(axis=0) * w
    dev = u - uff[k0:k0 + j]
    e2 = (dev * dev).sum(axis=0)
    effort += (e2[0] + e2[1]) * w
    du = np.empty_like(u)
    du[0] = u[0] - (u_last if k0 > 0 else u[0])
    du[1:] = u[1:] - u[:-1]
    du /= T
    c2 = (du * du).sum(axis=0)
    chatter += (c2[0] + c2[1]) * w
    u_last[...] = u[-1]
    ok = (lo < raw) & (raw < hi)
    sat = ~(ok[:, 0] & ok[:, 1])
    n_sat += sat.sum(axis=0) * w
    if k0 + j > tail_start:
        s = max(0, tail_start - k0)
        err = np.abs(et[s:]).max(axis=0)
        np.copyto(tail_err, np.maximum(tail_err, err), where=alive[None, :])
        tail_sat += sat[s:].sum(axis=0) * w
