"""Loop analysis of the sampled closed loop with the 50 Hz ESC hold, the rotor lag and the input delay.

Design side (numpy). Takes a controller and the plant linearized at a frozen operating point (theta0,
phi0); gives the frame (monodromy) map's spectral radius, the gain and phase margins at each ESC input
broken one at a time, and the parameter-robustness check. The model, the exact treatment of the hold
and the limits are in docs/tuning.md (section "Margins with the hold, the lag and the delay").
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from tdfh_rt.control.base import Controller
from tdfh_rt.control.ffc import FFC
from tdfh_rt.control.lqr import LQR
from tdfh_rt.control.model import PlantParams

#: parameters varied by the robustness check: J, B and the k constants (SPEC §1 names)
ROBUST_PARAMS = ("J_theta", "J_psi", "B_theta", "B_psi", "k_tt", "k_pt", "k_pp", "k_tp")
#: the operating pitches of the paper scenario (set points -0.8 and 0.2, and between)
THETAS = (-0.8, -0.3, 0.2)
GM_SPAN_DB = 40.0


@dataclass(frozen=True)
class Timing:
    """Loop period T, ESC frame P (ticks; 1 without the hold), rotor-lag factor beta, delay d (ticks)."""

    T: float
    period: int = 1
    beta: float = 1.0
    delay: int = 0

    @classmethod
    def from_config(cls, cfg) -> "Timing":
        a = cfg.actuation
        T = cfg.loop.period
        return cls(T=T, period=a.esc_period_ticks if a.esc_hold else 1,
                   beta=(1.0 - math.exp(-T / a.rotor_lag)) if a.rotor_lag > 0.0 else 1.0,
                   delay=a.input_delay)

    @property
    def frame(self) -> float:
        return self.period * self.T


# --------------------------------------------------------------------------------------------------
# linear pieces, batched over S samples (arrays of shape (S, ...))
# --------------------------------------------------------------------------------------------------

def _params(plants) -> dict:
    """Arrays (S,) of the plant constants."""
    if isinstance(plants, PlantParams):
        plants = [plants]
    names = ("L", "m", "J_theta", "J_psi", "B_theta", "B_psi", "k_tt", "k_pt", "k_pp", "k_tp", "g")
    return {n: np.array([getattr(p, n) for p in plants], dtype=float) for n in names}


def _kmat(P: dict, phi) -> np.ndarray:
    """K(phi) as (S, 2, 2)."""
    phi = np.broadcast_to(np.asarray(phi, dtype=float), P["k_tt"].shape)
    s, c = np.sin(phi), np.cos(phi)
    K = np.empty(phi.shape + (2, 2))
    K[:, 0, 0] = P["k_tt"]
    K[:, 0, 1] = P["k_pp"] * s + P["k_tp"] * c
    K[:, 1, 0] = P["k_pt"]
    K[:, 1, 1] = P["k_pp"] * c + P["k_tp"] * s
    return K


def plant_linear(P: dict, theta0, phi0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, u0) of eq. (10) at rest at theta0 with the holding input u0 of the same plant at phi0.

    Batched form of ``model.linearize``: A (S, 4, 4), B (S, 4, 2), u0 (S, 2).
    """
    S = P["k_tt"].shape[0]
    th = np.broadcast_to(np.asarray(theta0, dtype=float), (S,))
    mL2 = P["m"] * P["L"] ** 2
    mgL = P["m"] * P["g"] * P["L"]
    d11 = P["J_theta"] + mL2
    d22 = P["J_psi"] + mL2 * np.cos(th) ** 2
    K = _kmat(P, phi0)
    A = np.zeros((S, 4, 4))
    A[:, 0, 2] = 1.0
    A[:, 1, 3] = 1.0
    A[:, 2, 0] = mgL * np.sin(th) / d11
    A[:, 2, 2] = -P["B_theta"] / d11
    A[:, 3, 3] = -P["B_psi"] / d22
    B = np.zeros((S, 4, 2))
    B[:, 2, :] = K[:, 0, :] / d11[:, None]
    B[:, 3, :] = K[:, 1, :] / d22[:, None]
    rhs = np.stack([mgL * np.cos(th), np.zeros(S)], axis=1)
    u0 = np.linalg.solve(K, rhs[..., None])[..., 0]
    return A, B, u0


def zoh(A: np.ndarray, B: np.ndarray, T: float, order: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretization of stacks (S, n, n), (S, n, m) by the series of the augmented
    exponential (||A T|| is about 1e-2 here, so 12 terms are exact to rounding)."""
    S, n, _ = A.shape
    m = B.shape[2]
    Mt = np.zeros((S, n + m, n + m))
    Mt[:, :n, :n] = A * T
    Mt[:, :n, n:] = B * T
    E = np.broadcast_to(np.eye(n + m), Mt.shape).copy()
    term = E.copy()
    for i in range(1, order + 1):
        term = term @ Mt / i
        E += term
    return E[:, :n, :n], E[:, :n, n:]


def controller_linear(ctrl: Controller, theta0, u0: np.ndarray, phi0=0.0):
    """The controller linearized at rest at theta0, (Ac, Bc, Cc, Dc) with y = [theta, psi] deviations.

    ``u0`` (S, 2) is the equilibrium command (the true plant's holding input): for the FFC it fixes the
    equilibrium value of v, which enters through the derivative of D(theta) v. References are constant.
    Ac, Bc are shared (nc, nc), (nc, 2); Cc (S, 2, nc) and Dc (S, 2, 2) depend on the sample.
    """
    S = u0.shape[0]
    th = np.broadcast_to(np.asarray(theta0, dtype=float), (S,))
    if isinstance(ctrl, FFC):
        blocks = []
        for ax in (ctrl.pitch, ctrl.yaw):
            m, T = ax.m, ax.T
            Phi = np.eye(m + 1)
            for j in range(m):
                Phi[j, j + 1] = T
            Phi[m, m] = 1.0 - T * ax._alpha
            Gam = np.zeros(m + 1)
            Gam[m] = T
            H = np.zeros(m + 1)
            H[:m] = [-x for x in ax._c]
            H[m] = ax._h_top
            blocks.append((Phi, Gam, H, -ax._c_top))
        n1 = blocks[0][0].shape[0]
        n2 = blocks[1][0].shape[0]
        nc = n1 + n2
        Ac = np.zeros((nc, nc))
        Ac[:n1, :n1] = blocks[0][0]
        Ac[n1:, n1:] = blocks[1][0]
        Bc = np.zeros((nc, 2))
        Bc[:n1, 0] = blocks[0][1]
        Bc[n1:, 1] = blocks[1][1]
        Hc = np.zeros((2, nc))
        Hc[0, :n1] = blocks[0][2]
        Hc[1, n1:] = blocks[1][2]
        Jc = np.diag([blocks[0][3], blocks[1][3]])
        c, s = np.cos(th), np.sin(th)
        d22 = ctrl._Jp + ctrl._mL2 * c * c
        if ctrl.phi_known:
            phi = np.broadcast_to(np.asarray(phi0, dtype=float), (S,))
            Kc = np.empty((S, 2, 2))
            Kc[:, 0, 0] = ctrl._ktt
            Kc[:, 0, 1] = ctrl._kpp * np.sin(phi) + ctrl._ktp * np.cos(phi)
            Kc[:, 1, 0] = ctrl._kpt
            Kc[:, 1, 1] = ctrl._kpp * np.cos(phi) + ctrl._ktp * np.sin(phi)
            Kinv = np.linalg.inv(Kc)
        else:
            # the controller's own inverse of K(0), the numbers FFC.step uses
            Kc = np.broadcast_to(np.array([[ctrl._ktt, ctrl._ktp], [ctrl._kpt, ctrl._kpp]]), (S, 2, 2))
            Kinv = np.broadcast_to(np.array([[ctrl._i11, ctrl._i12], [ctrl._i21, ctrl._i22]]), (S, 2, 2))
        # equilibrium v of the yaw channel: w = Kc u0 = D v + g  =>  v_psi = (Kc u0)_2 / d22
        w0 = np.einsum("sij,sj->si", Kc, u0)
        v2 = w0[:, 1] / d22
        Dg = np.zeros((S, 2, 2))
        Dg[:, 0, 0] = ctrl._d11
        Dg[:, 1, 1] = d22
        G = np.zeros((S, 2, 2))
        G[:, 0, 0] = -ctrl._mgL * s
        G[:, 1, 0] = -2.0 * ctrl._mL2 * c * s * v2
        Cc = Kinv @ Dg @ Hc
        Dc = Kinv @ (Dg @ Jc + G)
        return Ac, Bc, Cc, Dc
    if isinstance(ctrl, LQR):
        K = np.asarray(ctrl.K, dtype=float)
        a, b, T = ctrl._a, ctrl._b, ctrl.T
        I2 = np.eye(2)
        # c = [z (2), prev (2), qd (2)]
        Ac = np.zeros((6, 6))
        Ac[0:2, 0:2] = I2
        Ac[4:6, 2:4] = -b * I2
        Ac[4:6, 4:6] = a * I2
        Bc = np.zeros((6, 2))
        Bc[0:2] = T * I2
        Bc[2:4] = I2
        Bc[4:6] = b * I2
        Cc0 = np.zeros((2, 6))
        Cc0[:, 0:2] = -K[:, 4:6]
        Cc0[:, 2:4] = b * K[:, 2:4]
        Cc0[:, 4:6] = -a * K[:, 2:4]
        Cc = np.broadcast_to(Cc0, (S, 2, 6))
        Dc = np.broadcast_to(-K[:, 0:2] - b * K[:, 2:4], (S, 2, 2)).copy()
        if ctrl._ff_measured:
            s = np.sin(th)
            Dc[:, 0, 0] += -ctrl._g1 * s
            Dc[:, 1, 0] += -ctrl._g2 * s
        return Ac, Bc, Cc, Dc
    raise TypeError(f"no linear model for {type(ctrl).__name__}")


@dataclass
class TickModel:
    """The two one-tick maps of the loop (S stacked samples) and the index layout of the state."""

    A_latch: np.ndarray      # (S, n, n)
    A_hold: np.ndarray       # (S, n, n)
    E: np.ndarray            # (S, n, 2): effect of the latched value of each ESC channel
    Ccmd: np.ndarray         # (S, 2, n): the delayed command the ESC would latch
    timing: Timing
    n_ctrl: int

    @property
    def n(self) -> int:
        return self.A_latch.shape[1]

    def hold_power(self) -> np.ndarray:
        return np.linalg.matrix_power(self.A_hold, self.timing.period - 1)

    def monodromy(self) -> np.ndarray:
        """One ESC frame of the closed loop: stable iff its spectral radius is below 1."""
        return self.hold_power() @ self.A_latch

    def broken(self, channel: int, Hp: np.ndarray | None = None):
        """(Phi, Gamma, C) at the frame rate with ESC input ``channel`` open, the other closed."""
        if Hp is None:
            Hp = self.hold_power()
        Ei = self.E[:, :, channel:channel + 1]
        Ci = self.Ccmd[:, channel:channel + 1, :]
        A_open = self.A_latch - Ei @ Ci
        return Hp @ A_open, Hp @ Ei, Ci


def tick_model(ctrl: Controller, plants, timing: Timing, theta0, phi0=0.0) -> TickModel:
    """Assemble the tick maps for S plant samples (``plants``: PlantParams or a list of them).

    State layout: [x (4) | thrust (2) | controller (nc) | output average u[k-1..k-N+1] (2(N-1)) |
    delay buffer (2d) | esc (2)]. The output average of ``Controller._output`` (N =
    ``ctrl.output_average`` ticks) is the FIR ``(u[k] + u[k-1] + ... + u[k-N+1]) / N`` of the
    controller's command, the N - 1 past commands of each channel its states; its output is what the
    delay line and the ESC receive. ``theta0`` and ``phi0`` are scalars or arrays (S,).
    """
    P = _params(plants)
    S = P["k_tt"].shape[0]
    A, B, u0 = plant_linear(P, theta0, phi0)
    Ad, Bd = zoh(A, B, timing.T)
    Ac, Bc, Cc, Dc = controller_linear(ctrl, theta0, u0, phi0)
    nc = Ac.shape[0]
    na = int(getattr(ctrl, "output_average", 1)) - 1      # FIR states per channel
    d = timing.delay
    beta = timing.beta
    n = 4 + 2 + nc + 2 * na + 2 * d + 2
    ix, ith = slice(0, 4), slice(4, 6)
    ic = slice(6, 6 + nc)
    ia0 = 6 + nc
    ib0 = ia0 + 2 * na
    ie = slice(ib0 + 2 * d, n)

    def sel(sl) -> np.ndarray:
        rows = sl.stop - sl.start
        M = np.zeros((rows, n))
        M[:, sl] = np.eye(rows)
        return M

    U = np.zeros((S, 2, n))
    U[:, :, ic] = Cc
    U[:, :, 0:2] += Dc
    # the output average: UF = (U + sum of the N - 1 stored commands) / N; the store shifts by one
    fir = []
    if na:
        UF = U.copy()
        UF[:, :, ia0:ib0] += np.tile(np.eye(2), na)[None]
        UF /= na + 1
        fir = [U] + [np.broadcast_to(sel(slice(ia0 + 2 * j, ia0 + 2 * j + 2)), (S, 2, n))
                     for j in range(na - 1)]
    else:
        UF = U
    CMD = UF if d == 0 else np.broadcast_to(sel(slice(ib0 + 2 * (d - 1), ib0 + 2 * d)), (S, 2, n))
    CN = np.broadcast_to(Ac @ sel(ic) + Bc @ sel(slice(0, 2)), (S, nc, n))
    bufs = [UF] + [np.broadcast_to(sel(slice(ib0 + 2 * j, ib0 + 2 * j + 2)), (S, 2, n)) for j in range(d - 1)]

    def assemble(ESC) -> np.ndarray:
        TH = (1.0 - beta) * sel(ith)[None] + beta * ESC
        XP = Ad @ sel(ix)[None] + Bd @ TH
        rows = [XP, TH, CN] + fir + (bufs if d else []) + [ESC]
        return np.concatenate(rows, axis=1)

    A_latch = assemble(CMD)
    A_hold = assemble(np.broadcast_to(sel(ie), (S, 2, n)))
    E = np.zeros((S, n, 2))
    E[:, ie, :] = np.eye(2)
    E[:, ith, :] = beta * np.eye(2)
    E[:, ix, :] = beta * Bd
    return TickModel(A_latch=A_latch, A_hold=A_hold, E=E, Ccmd=np.ascontiguousarray(CMD),
                     timing=timing, n_ctrl=nc)


def _nonzero_columns(M: np.ndarray) -> np.ndarray | None:
    """Indices of the columns of the stack M (S, n, n) that are nonzero in some sample, or None if
    there is no all-zero column. Repeated on the kept block until none is left."""
    keep = np.arange(M.shape[-1])
    while True:
        sub = M[..., keep[:, None], keep[None, :]]
        nz = np.any(sub != 0.0, axis=tuple(range(sub.ndim - 2)) + (sub.ndim - 2,))
        if nz.all():
            return None if keep.size == M.shape[-1] else keep
        keep = keep[nz]


def spectral_radius(M: np.ndarray) -> np.ndarray:
    """Largest |eigenvalue| of each matrix of the stack M (..., n, n).

    States whose column is exactly zero in every matrix (values overwritten within the frame: the
    ESC latch, the delay line, the output average when it spans at most a frame) are dropped first:
    with the zero columns last, M = [[M_kk, 0], [M_zk, 0]] is block triangular, so its eigenvalues are
    those of M_kk and zeros. The exact zeros come from the structure of the tick maps.
    """
    M = np.asarray(M)
    if M.ndim >= 2 and M.shape[-1] > 0:
        keep = _nonzero_columns(M.reshape((-1,) + M.shape[-2:]))
        if keep is not None:
            if keep.size == 0:
                return np.zeros(M.shape[:-2])
            M = M[..., keep[:, None], keep[None, :]]
    return np.abs(np.linalg.eigvals(M)).max(axis=-1)


# --------------------------------------------------------------------------------------------------
# margins of a SISO sampled loop
# --------------------------------------------------------------------------------------------------

def _rho_kappa(Phi, Gam, C, kappas) -> np.ndarray:
    GC = Gam @ C
    M = Phi[None] + np.asarray(kappas)[:, None, None] * GC[None]
    return spectral_radius(M)


def gain_margins(Phi, Gam, C, span_db: float = GM_SPAN_DB, step_db: float = 0.25,
                 iters: int = 14) -> tuple[float, float]:
    """(upper, lower) gain margins in dB of the loop w = kappa C x around kappa = 1.

    The loop is stable at kappa iff rho(Phi + kappa Gam C) < 1. Returns the distance in dB from
    kappa = 1 to the first instability above and below (inf beyond ``span_db``), or (-inf, -inf) if the
    loop is unstable at kappa = 1.
    """
    if _rho_kappa(Phi, Gam, C, [1.0])[0] >= 1.0:
        return -math.inf, -math.inf
    grid = np.arange(step_db, span_db + step_db / 2, step_db)
    out = []
    for sign in (1.0, -1.0):
        db = sign * grid
        rho = _rho_kappa(Phi, Gam, C, 10.0 ** (db / 20.0))
        bad = np.nonzero(rho >= 1.0)[0]
        if bad.size == 0:
            out.append(math.inf)
            continue
        i = bad[0]
        a = 0.0 if i == 0 else db[i - 1]
        b = db[i]
        for _ in range(iters):
            mid = 0.5 * (a + b)
            if _rho_kappa(Phi, Gam, C, [10.0 ** (mid / 20.0)])[0] >= 1.0:
                b = mid
            else:
                a = mid
        out.append(abs(0.5 * (a + b)))
    return out[0], out[1]


def loop_response(Phi, Gam, C, w, Tf) -> np.ndarray:
    """L(e^{j w Tf}) = -C (zI - Phi)^-1 Gam for the frequencies w (rad/s)."""
    z = np.exp(1j * np.asarray(w, dtype=float) * Tf)
    n = Phi.shape[0]
    Mz = z[:, None, None] * np.eye(n)[None] - Phi[None]
    X = np.linalg.solve(Mz, np.broadcast_to(Gam.astype(complex), (len(z),) + Gam.shape))
    return -(C[None] @ X)[:, 0, 0]


#: |log |L|| above which the reduced loop response decides the sign of log |L| alone (see
#: ``_log_gain_reduced``); the two evaluations agree to about 1e-10 on the shipped designs
SIGN_TOL = 1e-6


def _log_gain_reduced(Phi, Gam, C, Tf):
    """log |L(e^{j w Tf})| on the states the frame map keeps, or None when it keeps them all.

    The columns of Phi that are exactly zero (states the frame overwrites: the ESC value, the delay
    line, the output average) split (zI - Phi) x = Gam into (zI - Phi_kk) x_k = Gam_k and
    x_z = (Gam_z + Phi_zk x_k) / z: the same L, algebraically, from a system of about a fifth of the
    size (11 of 52 states for the FFC with the 20-tick average). Its rounding differs from
    ``loop_response``'s, so ``phase_margin`` uses it only for the sign of log |L| where |log |L||
    exceeds ``SIGN_TOL``, and ``loop_response`` everywhere else: the margins are the same bits.
    """
    zero = ~np.any(Phi != 0.0, axis=0)
    if not zero.any():
        return None
    keep = ~zero
    Pkk = Phi[np.ix_(keep, keep)]
    Pzk = Phi[np.ix_(zero, keep)]
    Gk = Gam[keep].astype(complex)
    Gz = Gam[zero]
    Ck, Cz = C[:, keep], C[:, zero]
    eye = np.eye(Pkk.shape[0])

    def log_gain(w) -> np.ndarray:
        z = np.exp(1j * np.asarray(w, dtype=float) * Tf)[:, None, None]
        xk = np.linalg.solve(z * eye - Pkk, np.broadcast_to(Gk, (z.shape[0],) + Gk.shape))
        xz = (Gz + Pzk @ xk) / z
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.log(np.abs((Ck @ xk + Cz @ xz)[:, 0, 0]))

    return log_gain


def phase_margin(Phi, Gam, C, Tf, w_min: float = 1e-2, n_w: int = 800) -> tuple[float, float | None]:
    """(phase margin in degrees, crossover frequency in rad/s) of L = -C (zI - Phi)^-1 Gam.

    Smallest pi - |arg L| over the frequencies up to pi/Tf where |L| crosses 1; (inf, None) without a
    crossover. The sweep and the bisection need only the sign of log |L|; where the reduced response
    (``_log_gain_reduced``) is clear of 0 by ``SIGN_TOL`` it gives that sign, elsewhere and at the
    crossover ``loop_response`` does, so the result is the one of ``loop_response`` alone.
    """
    w_max = math.pi / Tf * (1.0 - 1e-6)
    w = np.geomspace(w_min, w_max, n_w)

    def exact_sweep() -> np.ndarray:
        return np.log(np.abs(loop_response(Phi, Gam, C, w, Tf)))

    def exact_at(x: float) -> float:
        return math.log(abs(loop_response(Phi, Gam, C, [math.exp(x)], Tf)[0]))

    fast = _log_gain_reduced(Phi, Gam, C, Tf)
    g = None
    if fast is not None:
        try:
            g = fast(w)
        except np.linalg.LinAlgError:
            fast = None
    if g is None:
        g = exact_sweep()
    else:
        unsure = ~(np.abs(g) > SIGN_TOL)
        if unsure.any():
            g[unsure] = exact_sweep()[unsure]

    def sign_at(x: float) -> bool:
        """log |L| > 0 at w = exp(x), as ``exact_at`` says it."""
        if fast is not None:
            try:
                v = float(fast([math.exp(x)])[0])
            except np.linalg.LinAlgError:
                v = math.nan
            if abs(v) > SIGN_TOL:
                return v > 0
        return exact_at(x) > 0

    idx = np.nonzero(np.sign(g[:-1]) != np.sign(g[1:]))[0]
    best = (math.inf, None)
    for i in idx:
        a, b = math.log(w[i]), math.log(w[i + 1])
        pa = bool(g[i] > 0)
        for _ in range(30):
            mid = 0.5 * (a + b)
            pm_ = sign_at(mid)
            if pm_ == pa:
                a = mid
            else:
                b = mid
        wc = math.exp(0.5 * (a + b))
        Lc = loop_response(Phi, Gam, C, [wc], Tf)[0]
        pm = math.degrees(math.pi - abs(math.atan2(Lc.imag, Lc.real)))
        if pm < best[0]:
            best = (pm, wc)
    return best


# --------------------------------------------------------------------------------------------------
# the bench loop
# --------------------------------------------------------------------------------------------------

def loop_margins(ctrl: Controller, plant: PlantParams, timing: Timing, thetas=THETAS,
                 phi0: float = 0.0, *, stop: tuple[float, float] | None = None,
                 span_db: float = GM_SPAN_DB, n_w: int = 800) -> dict:
    """Loop-at-a-time margins at each ESC input for each operating pitch, and their worst values.

    With ``stop = (gm_db, pm_deg)`` the search ends at the first operating point and channel that
    misses either requirement (``complete`` is then false): the quick check of the tuning loop.
    Gain margins beyond ``span_db`` are reported as inf.
    """
    per = []
    worst = {"gm_upper_db": math.inf, "gm_lower_db": math.inf, "pm_deg": math.inf, "stable": True,
             "rho": 0.0, "complete": True}
    models = []
    for th in thetas:
        tm = tick_model(ctrl, plant, timing, th, phi0)
        Hp = tm.hold_power()
        rho = float(spectral_radius(Hp @ tm.A_latch)[0])
        models.append((th, tm, Hp, rho))
        worst["stable"] = worst["stable"] and rho < 1.0
        worst["rho"] = max(worst["rho"], rho)
    if stop is not None and not worst["stable"]:
        worst.update(gm_upper_db=-math.inf, gm_lower_db=-math.inf, pm_deg=-math.inf, complete=False,
                     points=[{"theta0": th, "rho": rho, "channels": []} for th, _, _, rho in models])
        return worst
    for th, tm, Hp, rho in models:
        entry = {"theta0": th, "rho": rho, "channels": []}
        per.append(entry)
        for ch in (0, 1):
            Phi, Gam, C = tm.broken(ch, Hp)
            up, low = gain_margins(Phi[0], Gam[0], C[0], span_db=span_db)
            if up > -math.inf and (stop is None or min(up, low) >= stop[0]):
                pm, wc = phase_margin(Phi[0], Gam[0], C[0], timing.frame, n_w=n_w)
            else:
                pm, wc = (-math.inf if up == -math.inf else math.nan), None
            entry["channels"].append({"channel": ("U_theta", "U_psi")[ch], "gm_upper_db": up,
                                      "gm_lower_db": low, "pm_deg": pm, "w_c": wc})
            worst["gm_upper_db"] = min(worst["gm_upper_db"], up)
            worst["gm_lower_db"] = min(worst["gm_lower_db"], low)
            if not math.isnan(pm):
                worst["pm_deg"] = min(worst["pm_deg"], pm)
            if stop is not None and (min(up, low) < stop[0] or not pm >= stop[1]):
                worst["complete"] = False
                worst["points"] = per
                return worst
    worst["points"] = per
    return worst


def robust_samples(nominal: PlantParams, spread: float = 0.3, n_interior: int = 64,
                   seed: int = 0) -> list[PlantParams]:
    """All 2^8 corners of +-spread on J, B and the k constants, the centre, and seeded interior points."""
    from scipy.stats import qmc  # lazy: scipy, kept off --help and the run start-up
    out = [nominal]
    for signs in itertools.product((-1.0, 1.0), repeat=len(ROBUST_PARAMS)):
        out.append(nominal.scaled(**{n: 1.0 + s * spread for n, s in zip(ROBUST_PARAMS, signs)}))
    if n_interior:
        u = qmc.LatinHypercube(d=len(ROBUST_PARAMS), rng=np.random.default_rng(seed)).random(n_interior)
        for row in u:
            out.append(nominal.scaled(**{n: 1.0 + spread * (2.0 * x - 1.0) for n, x in zip(ROBUST_PARAMS, row)}))
    return out


def robust_stability(ctrl: Controller, nominal: PlantParams, timing: Timing, spread: float = 0.3,
                     phis=(-0.6, 0.0, 0.6), thetas=(-0.8, 0.2), n_interior: int = 64,
                     seed: int = 0) -> dict:
    """Largest monodromy spectral radius over the plant samples x phi x theta (stable iff < 1)."""
    samples = robust_samples(nominal, spread, n_interior, seed)
    worst = 0.0
    arg = None
    n = 0
    for th in thetas:
        for phi in phis:
            tm = tick_model(ctrl, samples, timing, th, phi)
            rho = spectral_radius(tm.monodromy())
            i = int(np.argmax(rho))
            n += len(samples)
            if rho[i] > worst:
                worst = float(rho[i])
                arg = {"theta0": th, "phi0": phi,
                       "factors": {p: getattr(samples[i], p) / getattr(nominal, p) for p in ROBUST_PARAMS}}
    return {"max_rho": worst, "stable": worst < 1.0, "worst": arg, "checked": n}
