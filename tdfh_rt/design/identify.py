"""Plant identification from logged runs: least squares, then output error, on eq. (10) (design side,
numpy/scipy).

Takes logged runs, the measured m and L and the actuator model; gives the eight constants
[J_t, J_p, B_t, B_p, k_tt, k_pt, k_pp, k_tp] with 95 % intervals (jackknife over windows), the held-out
validation and the warnings (``fit``: least squares, the start and the hard refusals; ``oe_fit``:
output error over 2 s windows; ``identify``: both and the checks). See docs/identification.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tdfh_rt.control.actuation import pulse_to_u, pulse_us

PARAMS = ("J_theta", "J_psi", "B_theta", "B_psi", "k_tt", "k_pt", "k_pp", "k_tp")
#: which signal each parameter's column is made of (for the "not enough excitation" message)
SIGNAL = {
    "J_theta": "pitch acceleration (theta'')",
    "J_psi": "yaw acceleration (psi'')",
    "B_theta": "pitch velocity (theta')",
    "B_psi": "yaw velocity (psi')",
    "k_tt": "main-rotor command U_theta",
    "k_pt": "main-rotor command U_theta (in the yaw equation)",
    "k_pp": "tail-rotor command U_psi (in the yaw equation at phi = 0)",
    "k_tp": "tail-rotor command U_psi (in the pitch equation at phi = 0)",
}


class IdentifyError(Exception):
    """Not enough data or excitation; the message names the missing signal."""


@dataclass
class Fit:
    values: dict[str, float]
    ci95: dict[str, float]
    samples: int
    residual_rms: tuple[float, float]
    segments: int


COLUMNS = ("theta", "psi", "u_theta", "u_psi", "phi")
#: the stretches of the last few tick lists split (identify splits each log for three fits)
_SPLIT: list[tuple[list, list]] = []


def _segments(ticks: list[dict], min_len: int) -> list[dict[str, np.ndarray]]:
    """Contiguous ACTIVE stretches (consecutive seq, every column present) of at least ``min_len``
    ticks, each as column arrays."""
    return [c for c in _stretches(ticks) if len(c["theta"]) >= min_len]


def _stretches(ticks: list[dict]) -> list[dict[str, np.ndarray]]:
    for t, out in _SPLIT:
        if t is ticks:
            return out
    n = len(ticks)
    col = {k: np.array([d[k] for d in ticks], dtype=float) for k in COLUMNS}   # None -> nan
    seq = np.array([d["seq"] for d in ticks], dtype=np.int64)
    ok = np.array([d["state"] == 2 for d in ticks], dtype=bool)
    for v in col.values():
        ok &= ~np.isnan(v)
    cont = np.zeros(n, dtype=bool)
    cont[1:] = ok[1:] & ok[:-1] & (seq[1:] == seq[:-1] + 1)
    starts = np.flatnonzero(ok & ~cont)
    last = np.flatnonzero(~np.append(cont[1:], False))      # i: tick i + 1 does not continue i
    ends = last[np.searchsorted(last, starts)] + 1
    out = [{k: v[a:b] for k, v in col.items()} for a, b in zip(starts, ends)]
    _SPLIT.insert(0, (ticks, out))
    del _SPLIT[4:]
    return out


def _half_back(x: np.ndarray) -> np.ndarray:
    """(x[k-1] + x[k]) / 2: a held sample sequence re-centred on the sampling instants."""
    out = x.copy()
    out[1:] = 0.5 * (x[1:] + x[:-1])
    return out


def actuator(u: np.ndarray, T: float, delay: int = 0, hold: int = 0, lag: float = 0.0) -> np.ndarray:
    """What the rotors produced for the logged commands of one ACTIVE stretch (tick 0 = its start):
    ``delay`` ticks of transport, an ESC that latches the pulse (rounded to whole us) every ``hold``
    ticks, and a first-order thrust lag ``lag`` s. The same discrete model as the simulated bench."""
    x = np.asarray(u, dtype=float)
    if delay:
        x = np.concatenate([np.zeros(delay), x[:-delay]])
    if hold:
        latched = np.array([pulse_to_u(pulse_us(v)) for v in x[::hold].tolist()])
        x = np.repeat(latched, hold)[:len(x)]
    if lag > 0:
        from scipy.signal import lfilter  # lazy: scipy, kept off --help and the run start-up
        beta = 1.0 - math.exp(-T / lag)
        x = lfilter([beta], [1.0, -(1.0 - beta)], x)   # y[k] = y[k-1] + beta (x[k] - y[k-1])
    return x


def regressors(ticks: list[dict], m: float, L: float, g: float, T: float, cutoff_hz: float = 4.0,
               trim_s: float = 2.0, decimate: int = 10, delay: int = 0, hold: int = 0,
               lag: float = 0.0):
    """(A_theta, b_theta, A_psi, b_psi, n_segments) built from the ACTIVE stretches of one log.

    One zero-phase low-pass F (4th-order Butterworth, forward and backward) is applied to every term
    of eq. (10). F is linear and time-invariant, so F(th'') = (F th)'': the derivatives are finite
    differences of the filtered angles, and the filtered equation holds exactly for the linear terms.
    Only inside the small nonlinear terms (Coriolis, D(q)'s cos^2) are smoothed angles used.
    """
    from scipy.signal import butter, sosfiltfilt  # lazy: scipy, kept off --help and the run start-up
    sos = butter(4, cutoff_hz, fs=1.0 / T, output="sos")
    trim = int(round(trim_s / T))

    def F(x):
        return sosfiltfilt(sos, x)

    rows_t, rhs_t, rows_p, rhs_p = [], [], [], []
    nseg = 0
    mL2 = m * L * L
    for col in _segments(ticks, 2 * trim + 10 * decimate):
        nseg += 1
        seg = col["theta"]
        th_raw, ps_raw = col["theta"], col["psi"]
        # U and phi are held over [t_k, t_k+1): as samples they sit half a period after the angles,
        # so the value that belongs to t_k is the mean of the two held values around it
        r1 = actuator(col["u_theta"], T, delay, hold, lag)
        r2 = actuator(col["u_psi"], T, delay, hold, lag)
        u1 = _half_back(r1)
        su2 = _half_back(np.sin(col["phi"]) * r2)
        cu2 = _half_back(np.cos(col["phi"]) * r2)
        th = F(th_raw)
        ps = F(ps_raw)
        thd = np.gradient(th, T)
        thdd = np.gradient(thd, T)
        psd = np.gradient(ps, T)
        psdd = np.gradient(psd, T)
        s, c = np.sin(th), np.cos(th)
        cols_t = [thdd, None, thd, None, -F(u1), None, -F(su2), -F(cu2)]
        b_t = -mL2 * thdd - F(mL2 * s * c * psd ** 2) - F(m * g * L * np.cos(th_raw))
        cols_p = [None, psdd, None, psd, None, -F(u1), -F(cu2), -F(su2)]
        b_p = -F(mL2 * c * c * psdd) + F(2 * mL2 * s * c * thd * psd)
        sl = slice(trim, len(seg) - trim, decimate)
        z = np.zeros(len(range(*sl.indices(len(seg)))))
        rows_t.append(np.column_stack([z if v is None else v[sl] for v in cols_t]))
        rhs_t.append(b_t[sl])
        rows_p.append(np.column_stack([z if v is None else v[sl] for v in cols_p]))
        rhs_p.append(b_p[sl])
    if not nseg:
        raise IdentifyError("no ACTIVE stretch long enough to identify from (need a few seconds of an "
                            "armed run; record one with tdfh-rt run --excitation chirp --case 3)")
    return (np.vstack(rows_t), np.concatenate(rhs_t), np.vstack(rows_p), np.concatenate(rhs_p), nseg)


def fit(logs, m: float, L: float, g: float = 9.81, rel_ci_max: float = 0.25, *, delay: int = 0,
        hold: int = 0, lag: float = 0.0) -> Fit:
    """Least squares over every log; raises IdentifyError when a parameter is not supported."""
    At, bt, Ap, bp, nseg = [], [], [], [], 0
    T = None
    for log in logs:
        T_log = 1.0 / float(log.config["config"]["loop"]["rate_hz"])
        T = T or T_log
        a_t, b_t, a_p, b_p, n = regressors(log.ticks, m, L, g, T_log, delay=delay, hold=hold, lag=lag)
        At.append(a_t); bt.append(b_t); Ap.append(a_p); bp.append(b_p)
        nseg += n
    At, bt, Ap, bp = np.vstack(At), np.concatenate(bt), np.vstack(Ap), np.concatenate(bp)
    # weighted LS: a first pass for each equation's residual spread
    A = np.vstack([At, Ap])
    b = np.concatenate([bt, bp])
    scale = np.linalg.norm(A, axis=0)
    if np.any(scale == 0):
        missing = [PARAMS[i] for i in np.where(scale == 0)[0]]
        raise IdentifyError("not enough excitation: " + "; ".join(f"{p} needs {SIGNAL[p]}" for p in missing))
    x0, *_ = np.linalg.lstsq(A / scale, b, rcond=None)
    x0 = x0 / scale
    st = np.std(bt - At @ x0) or 1.0
    sp_ = np.std(bp - Ap @ x0) or 1.0
    W = np.concatenate([np.full(len(bt), 1 / st), np.full(len(bp), 1 / sp_)])
    Aw = A * W[:, None]
    bw = b * W
    scale = np.linalg.norm(Aw, axis=0)
    xs, *_ = np.linalg.lstsq(Aw / scale, bw, rcond=None)
    x = xs / scale
    r = bw - Aw @ x
    dof = max(1, len(bw) - len(PARAMS))
    sigma2 = float(r @ r) / dof
    M = (Aw / scale).T @ (Aw / scale)
    cond = np.linalg.cond(M)
    cov = sigma2 * np.linalg.pinv(M) / np.outer(scale, scale)
    ci = 1.96 * np.sqrt(np.clip(np.diag(cov), 0, None))
    values = dict(zip(PARAMS, map(float, x)))
    cis = dict(zip(PARAMS, map(float, ci)))
    weak = [p for p in PARAMS if not (abs(values[p]) > 0 and cis[p] <= rel_ci_max * abs(values[p]))]
    if weak or not math.isfinite(cond) or cond > 1e12:
        raise IdentifyError("not enough excitation to support a fit: " + "; ".join(
            f"{p} = {values[p]:.4g} +- {cis[p]:.2g} needs {SIGNAL[p]}" for p in weak or PARAMS))
    bad = [p for p in ("J_theta", "J_psi", "B_theta", "B_psi") if values[p] + cis[p] < 0]
    if bad and not (delay or hold or lag):
        raise IdentifyError("the data do not fit eq. (10): " + ", ".join(f"{p} = {values[p]:.4g}" for p in bad)
                            + " would be negative. The rotors probably lag the command: give the "
                            "actuator model (--lag S, --esc-hold-ticks N, --delay-ticks N)")
    res = (float(np.sqrt(np.mean((bt - At @ x) ** 2))), float(np.sqrt(np.mean((bp - Ap @ x) ** 2))))
    return Fit(values, cis, len(b), res, nseg)


# ------------------------------------------------------------------ output-error refinement

#: one window of the output-error fit, in ticks (2 s at 1 kHz): long enough for the damping terms to
#: show, short enough that an open-loop simulation from a wrong start stays near the data
WINDOW_S = 2.0
#: the first stage of the fit: windows short enough that a start 50 % off still tracks the data
SHORT_WINDOW_S = 0.25
#: windows that come this close (rad) to a pitch end stop are left out: the model has no stops
STOP_MARGIN = 0.05
#: every HOLD_OUT-th window is held out of the validation fit
HOLD_OUT = 5
#: a 95 % interval wider than this fraction of the value: the parameter is not determined
REL_CI_WARN = 0.05
#: a validation fit below this (%) on an axis is poor
FIT_WARN = 90.0


@dataclass
class Windows:
    """Equal-length stretches of logged data for the output-error fit (arrays are (n, W))."""
    th: np.ndarray
    ps: np.ndarray
    r1: np.ndarray
    r2: np.ndarray
    sphi: np.ndarray
    cphi: np.ndarray
    x0: np.ndarray        # (4, n) start state from the smoothed data: theta, psi, theta', psi'
    log: np.ndarray       # (n,) index of the log each window came from

    def __len__(self) -> int:
        return len(self.log)

    def take(self, idx) -> "Windows":
        idx = np.asarray(idx, dtype=int)
        return Windows(self.th[idx], self.ps[idx], self.r1[idx], self.r2[idx], self.sphi[idx],
                       self.cphi[idx], self.x0[:, idx], self.log[idx])


def windows(logs, *, delay: int = 0, hold: int = 0, lag: float = 0.0, window_s: float = WINDOW_S) -> Windows:
    """Cut the ACTIVE stretches of every log into windows, with the rotor outputs of the actuator
    model computed over each whole stretch (so the ESC phase and the lag state are right)."""
    from scipy.signal import butter, sosfiltfilt  # lazy: scipy, kept off --help and the run start-up
    parts = {k: [] for k in ("th", "ps", "r1", "r2", "sphi", "cphi", "x0", "log")}
    for li, log in enumerate(logs):
        cfg = log.config["config"]
        T = 1.0 / float(cfg["loop"]["rate_hz"])
        plant = cfg.get("plant", {})
        lo = float(plant.get("theta_min", -0.9)) + STOP_MARGIN
        hi = float(plant.get("theta_max", 0.9)) - STOP_MARGIN
        W = int(round(window_s / T))
        sos = butter(4, 4.0, fs=1.0 / T, output="sos")
        for col in _segments(log.ticks, W):
            seg = col["theta"]
            r1 = actuator(col["u_theta"], T, delay, hold, lag)
            r2 = actuator(col["u_psi"], T, delay, hold, lag)
            thf = sosfiltfilt(sos, col["theta"]) if len(seg) > 30 else col["theta"]
            psf = sosfiltfilt(sos, col["psi"]) if len(seg) > 30 else col["psi"]
            thd = np.gradient(thf, T)
            psd = np.gradient(psf, T)
            for a in range(0, len(seg) - W + 1, W):
                sl = slice(a, a + W)
                th = col["theta"][sl]
                if th.min() < lo or th.max() > hi:
                    continue
                parts["th"].append(th)
                parts["ps"].append(col["psi"][sl])
                parts["r1"].append(r1[sl])
                parts["r2"].append(r2[sl])
                parts["sphi"].append(np.sin(col["phi"][sl]))
                parts["cphi"].append(np.cos(col["phi"][sl]))
                parts["x0"].append([thf[a], psf[a], thd[a], psd[a]])
                parts["log"].append(li)
    if not parts["log"]:
        raise IdentifyError(f"no {window_s:g} s stretch of ACTIVE data away from the pitch stops "
                            "(record one with tdfh-rt run --excitation chirp --case 3)")
    if len({len(x) for x in parts["th"]}) != 1:
        raise IdentifyError("the logs have different loop rates: identify them separately")
    return Windows(*(np.array(parts[k], dtype=float) for k in ("th", "ps", "r1", "r2", "sphi", "cphi")),
                   np.array(parts["x0"], dtype=float).T, np.array(parts["log"], dtype=int))


def simulate(P: np.ndarray, X0: np.ndarray, w: Windows, rep: int, m: float, L: float, g: float,
             T: float, exact: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (10) from X0 under the windows' rotor outputs and phi: the same RK4 step with the inputs
    held over each tick as the simulated bench (``model.Plant.step``), vectorised over trajectories.
    ``exact=False``: one semi-implicit Euler step per tick instead, five times cheaper, for the
    Jacobian only (the residuals always come from the RK4 step).

    ``P`` is (8, B) and ``X0`` (4, B) with B = rep * len(w): trajectory j uses window j % len(w).
    Returns theta and psi at the W sample instants, each (W, B). Design side."""
    with np.errstate(all="ignore"):     # a trial step far off may overflow: its cost is then rejected
        return _simulate(P, X0, w, rep, m, L, g, T, exact)


def _simulate(P, X0, w, rep, m, L, g, T, exact):
    Jt, Jp, Bt, Bp, ktt, kpt, kpp, ktp = P
    R1 = np.tile(w.r1, (rep, 1)).T
    R2 = np.tile(w.r2, (rep, 1)).T
    SP = np.tile(w.sphi, (rep, 1)).T
    CP = np.tile(w.cphi, (rep, 1)).T
    t1 = ktt * R1 + (kpp * SP + ktp * CP) * R2          # (W, B)
    t2 = kpt * R1 + (kpp * CP + ktp * SP) * R2
    mL2 = m * L * L
    mgL = m * g * L
    inv11 = 1.0 / (Jt + mL2)
    nW = R1.shape[0]
    out_th = np.empty_like(R1)
    out_ps = np.empty_like(R1)
    th, ps, thd, psd = (np.array(x, dtype=float) for x in X0)
    h = T
    hh = 0.5 * h
    h6 = h / 6.0
    sin, cos = np.sin, np.cos

    def f(th_, thd_, psd_, a, b):
        s = sin(th_)
        c = cos(th_)
        sc = mL2 * s * c
        return ((a - sc * psd_ * psd_ - Bt * thd_ - mgL * c) * inv11,
                (b + 2.0 * sc * thd_ * psd_ - Bp * psd_) / (Jp + mL2 * c * c))

    if not exact:
        for k in range(nW):
            out_th[k] = th
            out_ps[k] = ps
            a1, b1 = f(th, thd, psd, t1[k], t2[k])
            thd = thd + h * a1
            psd = psd + h * b1
            th = th + h * thd
            ps = ps + h * psd
        return out_th, out_ps
    for k in range(nW):
        out_th[k] = th
        out_ps[k] = ps
        if k == nW - 1:
            break
        a = t1[k]
        b = t2[k]
        a1, b1 = f(th, thd, psd, a, b)
        thd2 = thd + hh * a1
        psd2 = psd + hh * b1
        a2, b2 = f(th + hh * thd, thd2, psd2, a, b)
        thd3 = thd + hh * a2
        psd3 = psd + hh * b2
        a3, b3 = f(th + hh * thd2, thd3, psd3, a, b)
        thd4 = thd + h * a3
        psd4 = psd + h * b3
        a4, b4 = f(th + h * thd3, thd4, psd4, a, b)
        th = th + h6 * (thd + 2.0 * thd2 + 2.0 * thd3 + thd4)
        ps = ps + h6 * (psd + 2.0 * psd2 + 2.0 * psd3 + psd4)
        thd = thd + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        psd = psd + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
    return out_th, out_ps


@dataclass
class OEFit:
    values: np.ndarray       # (8,)
    ci95: np.ndarray         # (8,) half-widths, jackknife over windows
    x0: np.ndarray           # (4, n) fitted start states
    sigma: tuple[float, float]
    windows: int
    iterations: int
    converged: bool
    Hw: np.ndarray | None = None   # (n, 8, 8) each window's information, start states profiled out
    sw: np.ndarray | None = None   # (n, 8) each window's score at the solution

    def subset(self, idx) -> tuple[np.ndarray, np.ndarray]:
        """The estimate and 95 % intervals from the windows ``idx`` alone: one Gauss-Newton step
        from this solution on their information and scores (their own optimum to second order)."""
        H = self.Hw[idx].sum(axis=0)
        g = self.sw[idx].sum(axis=0)
        v = self.values + np.linalg.lstsq(H, g, rcond=None)[0]
        return v, jackknife_ci(self.Hw[idx], self.sw[idx])


def _jac_sim(p, X, w, m, L, g, T, free_p: bool):
    """Outputs and forward-difference Jacobians: (y (2W, n), Jp (2W, n, 8) or None, Jx (2W, n, 4)).
    The outputs come from the RK4 step, the Jacobians from the semi-implicit Euler copy."""
    n = len(w)
    dp = 1e-6 * np.maximum(np.abs(p), 1e-3)
    dx = np.array([1e-6, 1e-6, 1e-5, 1e-5])
    cols = []
    Pn = np.broadcast_to(p if p.ndim == 2 else p[:, None], (8, n))   # p: (8,) or one column per window
    P = [Pn]
    Xs = [X]
    if free_p:
        for i in range(8):
            q = Pn.copy()
            q[i] += dp[i]
            P.append(q)
            Xs.append(X)
    for i in range(4):
        P.append(Pn)
        Xi = X.copy()
        Xi[i] += dx[i]
        Xs.append(Xi)
    rep = len(P)
    th, ps = simulate(P[0], X, w, 1, m, L, g, T)
    exact = np.concatenate([th, ps])                     # (2W, n): the residuals' simulation
    th, ps = simulate(np.hstack(P), np.hstack(Xs), w, rep, m, L, g, T, exact=False)
    y = np.concatenate([th, ps])                         # (2W, rep*n)
    y = y.reshape(y.shape[0], rep, n)
    base = y[:, 0]
    k = 1
    Jp = None
    if free_p:
        Jp = (y[:, 1:9] - base[:, None]) / dp[None, :, None]
        Jp = np.transpose(Jp, (0, 2, 1))                 # (2W, n, 8)
        k = 9
    Jx = np.transpose((y[:, k:k + 4] - base[:, None]) / dx[None, :, None], (0, 2, 1))
    return exact, Jp, Jx


def _blocks(r, Jp, Jx, sig):
    """Per window: the information H_w and the score s_w of the eight constants with the window's
    start state profiled out (residuals weighted by each axis' spread)."""
    nW = r.shape[0] // 2
    Wv = np.concatenate([np.full(nW, 1 / max(sig[0], 1e-300)), np.full(nW, 1 / max(sig[1], 1e-300))])[:, None]
    rw = r * Wv
    Jxw = Jx * Wv[:, :, None]
    Jpw = Jp * Wv[:, :, None]
    Hxx_inv = np.linalg.inv(np.einsum("kni,knj->nij", Jxw, Jxw) + 1e-12 * np.eye(4))
    Hxp = np.einsum("kni,knj->nij", Jxw, Jpw)
    HxiHxp = Hxx_inv @ Hxp
    Hw = np.einsum("kni,knj->nij", Jpw, Jpw) - np.einsum("nxi,nxj->nij", Hxp, HxiHxp)
    sw = np.einsum("kni,kn->ni", Jpw, rw) - np.einsum("nxi,nx->ni", HxiHxp, np.einsum("kni,kn->ni", Jxw, rw))
    return Hw, sw


def jackknife_ci(Hw: np.ndarray, sw: np.ndarray) -> np.ndarray:
    """95 % half-widths from the delete-one-window jackknife: each window's deletion moves the
    estimate by d_w = (H - H_w)^-1 (g - s_w) (one Gauss-Newton step from the solution on the other
    windows' information H - H_w and score g - s_w); the variance is (n-1)/n times the spread of
    those moves. Unlike the plain sandwich it is not biased low where a few windows carry most of a
    parameter's information. The quantile is Student's t on the effective number of windows of each
    parameter, (sum d_w^2)^2 / sum d_w^4 (Satterthwaite): when a few windows make the variance, its
    estimate is itself uncertain, and n - 1 degrees of freedom would overstate what is known.
    Design side."""
    from scipy.special import stdtrit  # lazy: scipy, kept off --help and the run start-up
    n = len(sw)
    H = Hw.sum(axis=0)
    d = np.sqrt(np.clip(np.diag(H), 1e-300, None))
    A = (H[None] - Hw) / np.outer(d, d)                  # scaled: the constants differ by decades
    b = (sw.sum(axis=0)[None] - sw) / d
    moves = np.einsum("nij,nj->ni", np.linalg.pinv(A), b) / d
    dev2 = (moves - moves.mean(axis=0)) ** 2
    ss = np.sum(dev2, axis=0)
    q4 = np.sum(dev2 * dev2, axis=0)
    dof = np.where(q4 > 0, ss * ss / np.where(q4 > 0, q4, 1.0), max(n - 1, 1))
    return stdtrit(np.maximum(dof, 1.0), 0.975) * np.sqrt((n - 1) / max(n, 1) * ss)


def oe_fit(w: Windows, p0, m: float, L: float, g: float, T: float, *, free_p: bool = True,
           max_iter: int = 20, tol: float = 0.02, groups=None) -> OEFit:
    """Output error: simulate every window from its own start state through the model and fit the
    eight constants and the start states to the measured angles (Gauss-Newton, Levenberg damping).

    The constants' intervals are the delete-one-window jackknife (``jackknife_ci``) on each window's
    information H_w and score s_w after the start states are profiled out: correlation inside a
    window is allowed, windows are taken as independent. ``p0`` is (8,) or, with ``free_p=False``,
    one column per window (8, n); ``groups`` (n,) weights each group of windows by its own residual
    spread. Design side."""
    p = np.array(p0, dtype=float)
    X = w.x0.copy()
    Y = np.concatenate([w.th.T, w.ps.T])                  # (2W, n)
    nW = w.th.shape[1]
    n = len(w)
    lam = 1e-3
    it = 0
    converged = False
    y, Jp, Jx = _jac_sim(p, X, w, m, L, g, T, free_p)
    for it in range(1, max_iter + 1):
        r = Y - y
        if groups is None:
            sig = np.array([np.sqrt(np.mean(r[:nW] ** 2)), np.sqrt(np.mean(r[nW:] ** 2))])
            sig = np.where(sig > 0, sig, 1.0)
            Wv = np.concatenate([np.full(nW, 1.0 / sig[0]), np.full(nW, 1.0 / sig[1])])[:, None]
        else:       # each group of windows weighted by its own residual spread per axis
            Wv = np.empty_like(r)
            for gi in np.unique(groups):
                sel = groups == gi
                for ax in (slice(0, nW), slice(nW, 2 * nW)):
                    sg = np.sqrt(np.mean(r[ax][:, sel] ** 2))
                    Wv[ax, sel] = 1.0 / sg if sg > 0 else 1.0
        cost = float(np.sum((r * Wv) ** 2))
        rw = r * Wv
        Jxw = Jx * Wv[:, :, None]
        Hxx = np.einsum("kni,knj->nij", Jxw, Jxw)
        gx = np.einsum("kni,kn->ni", Jxw, rw)
        Hxx_inv = np.linalg.inv(Hxx + 1e-12 * np.eye(4))
        if free_p:
            Jpw = Jp * Wv[:, :, None]
            Hxp = np.einsum("kni,knj->nij", Jxw, Jpw)      # (n, 4, 8)
            gp = np.einsum("kni,kn->ni", Jpw, rw)
            Hpp = np.einsum("kni,knj->ij", Jpw, Jpw)
            HxiHxp = Hxx_inv @ Hxp                          # (n, 4, 8)
            H = Hpp - np.einsum("nxi,nxj->ij", Hxp, HxiHxp)
            score = gp - np.einsum("nxi,nx->ni", HxiHxp, gx)   # (n, 8)
            gsum = score.sum(axis=0)
            D = np.diag(np.diag(H))
        while True:
            if free_p:
                dp = np.linalg.solve(H + lam * D, gsum)
                dX = np.einsum("nij,nj->ni", Hxx_inv, gx - np.einsum("nij,j->ni", Hxp, dp))
            else:
                dp = 0.0
                dX = np.einsum("nij,nj->ni", Hxx_inv, gx)
            p_new = p + dp
            X_new = X + dX.T
            y_new, Jp_new, Jx_new = _jac_sim(p_new, X_new, w, m, L, g, T, free_p)
            r_new = (Y - y_new) * Wv
            c_new = float(np.sum(r_new ** 2))
            if np.isfinite(c_new) and c_new <= cost * (1 + 1e-12):
                lam = max(lam / 10, 1e-9)
                break
            lam *= 10
            if lam > 1e6:
                p_new, X_new = p, X
                y_new, Jp_new, Jx_new = y, Jp, Jx
                break
        if free_p:
            # the step against the parameters' own standard errors: below a few % of one, it
            # moves nothing the intervals can see
            # (or below 1e-8 of the value, for logs without noise)
            se = np.sqrt(np.clip(np.diag(np.linalg.pinv(H)), 1e-300, None))
            step = float(np.max(np.abs(dp) / np.maximum(se, 2.0 / tol * 1e-8 * np.abs(p))))
        else:
            step = float(np.max(np.abs(dX) / np.array([1e-4, 1e-4, 1e-3, 1e-3])))
        p, X, y, Jp, Jx = p_new, X_new, y_new, Jp_new, Jx_new
        if step < tol or lam > 1e6:
            converged = step < tol
            break
    # intervals at the solution
    r = Y - y
    sig = (float(np.sqrt(np.mean(r[:nW] ** 2))), float(np.sqrt(np.mean(r[nW:] ** 2))))
    ci = np.full(8, np.nan)
    Hw = sw = None
    if free_p:
        Hw, sw = _blocks(r, Jp, Jx, sig)
        ci = jackknife_ci(Hw, sw)
    return OEFit(p, ci, X, sig, n, it, converged, Hw, sw)


def fit_per_axis(w: Windows, sim_th: np.ndarray, sim_ps: np.ndarray) -> tuple[float, float]:
    """Fit % per axis, 100 (1 - |y - y_sim| / |y - mean of y in each window|), over all windows."""
    out = []
    for y, ys in ((w.th.T, sim_th), (w.ps.T, sim_ps)):
        den = np.linalg.norm(y - y.mean(axis=0))
        out.append(float(100.0 * (1.0 - np.linalg.norm(y - ys) / den)) if den > 0 else float("nan"))
    return out[0], out[1]


#: what to record when a parameter is not determined (the runs of the operator guide)
RUN_STEPS = "a steps run (tdfh-rt run --excitation steps --log steps.mcap)"
RUN_CHIRP = "a chirp run with the tilt disturbance (tdfh-rt run --excitation chirp --case 3 --log chirp.mcap)"
WEAK_SIGNAL = {
    "J_theta": "pitch accelerations (theta'') too small",
    "J_psi": "yaw accelerations (psi'') too small",
    "B_theta": "pitch velocities (theta') too small or too collinear with the accelerations",
    "B_psi": "yaw velocities (psi') too small or too collinear with the accelerations",
    "k_tt": "too little main-rotor command (U_theta) variation",
    "k_pt": "main-rotor command (U_theta) too collinear with the tail-rotor command in yaw",
    "k_pp": "the tail-rotor tilt phi moves too little to tell k_pp from k_tp",
    "k_tp": "the tail-rotor tilt phi moves too little to tell k_tp from k_pp",
}


@dataclass
class Identified:
    """Everything ``identify`` found: the estimate, its intervals, the validation and the warnings."""
    values: dict[str, float]
    ci95: dict[str, float]
    ls_values: dict[str, float]
    windows: int
    held_out: int
    per_log: list[dict]
    validation: dict[str, tuple[float, float]]
    undetermined: list[str]
    warnings: list[str]
    residual_rms: tuple[float, float]


def identify(logs, m: float, L: float, g: float = 9.81, *, delay: int = 0, hold: int = 0,
             lag: float = 0.0, compare: dict | None = None, names: list[str] | None = None,
             per_log: bool = True) -> Identified:
    """Least squares on eq. (10) for a start, then the output-error refinement over all windows,
    the validation on held-out windows, a fit of each log alone, and the warnings. Design side.

    ``compare`` is the plant (a dict with the eight constants) to validate next to the estimate;
    default: the first log's config."""
    names = names or [str(getattr(lg, "path", f"log {i + 1}")) for i, lg in enumerate(logs)]
    T = 1.0 / float(logs[0].config["config"]["loop"]["rate_hz"])
    ls = fit(logs, m, L, g, delay=delay, hold=hold, lag=lag)
    p0 = np.array([ls.values[k] for k in PARAMS])
    # with the actuator model given, a negative inertia or damping from the biased least squares is
    # only a bad start: start it at a positive scale and let the output-error fit decide
    mL2 = m * L * L
    for i, k in enumerate(PARAMS[:4]):
        if not p0[i] > 0:
            p0[i] = mL2 if k.startswith("J_") else 0.01 * mL2
    w = windows(logs, delay=delay, hold=hold, lag=lag)
    if len(w) < 2 * HOLD_OUT:
        raise IdentifyError(f"only {len(w)} window(s) of {WINDOW_S:g} s away from the pitch stops (need "
                            f"{2 * HOLD_OUT}): record longer runs (60 s, tdfh-rt run --excitation chirp|steps)")
    # continuation: short windows first, where a simulation from a far start cannot run away (the
    # open-loop pitch is nearly a double integrator), then the full windows from that estimate
    short = oe_fit(windows(logs, delay=delay, hold=hold, lag=lag, window_s=SHORT_WINDOW_S), p0, m, L, g, T,
                   max_iter=12)
    p1 = short.values if np.all(np.isfinite(short.values)) else p0
    full = oe_fit(w, p1, m, L, g, T)
    vals = dict(zip(PARAMS, map(float, full.values)))
    cis = dict(zip(PARAMS, map(float, full.ci95)))
    warnings: list[str] = []
    if not full.converged:
        warnings.append(f"the output-error fit did not converge in {full.iterations} iterations: "
                        "the model does not explain the data (check --lag, --esc-hold-ticks, --delay-ticks)")
    # validation: refit without every HOLD_OUT-th window, then simulate the held-out ones
    idx = np.arange(len(w))
    held = idx[idx % HOLD_OUT == HOLD_OUT - 1]
    train = idx[idx % HOLD_OUT != HOLD_OUT - 1]
    cv_values, _ = full.subset(train)
    wh = w.take(held)
    if compare is None:
        compare = logs[0].config["config"].get("plant", {})
    pc = np.array([float(compare.get(k, float("nan"))) for k in PARAMS])
    validation = {}
    # the start states of the held-out windows under each model, fitted in one batch (each model's
    # windows weighted by their own residual spread): the simulations cost per tick, not per window
    models = [(label, p) for label, p in (("identified", cv_values), ("config", pc)) if np.all(np.isfinite(p))]
    nh = len(wh)
    if models:
        both = wh.take(np.tile(np.arange(nh), len(models)))
        P = np.hstack([np.repeat(p[:, None], nh, axis=1) for _, p in models])
        st = oe_fit(both, P, m, L, g, T, free_p=False, max_iter=4, groups=np.repeat(np.arange(len(models)), nh))
        th, ps = simulate(P, st.x0, both, 1, m, L, g, T)
        for i, (label, _) in enumerate(models):
            sl = slice(i * nh, (i + 1) * nh)
            validation[label] = fit_per_axis(wh, th[:, sl], ps[:, sl])
    for ax, v in zip(("pitch", "yaw"), validation.get("identified", (float("nan"),) * 2)):
        if not v >= FIT_WARN:
            warnings.append(f"poor fit: the identified model explains only {v:.1f} % of the held-out "
                            f"{ax} motion (below {FIT_WARN:g} %): check the actuator model "
                            "(--lag, --esc-hold-ticks, --delay-ticks) and that the bench was free to move")
    # what the data cannot determine
    phi_moves = any(np.ptp(w.sphi[w.log == i]) > 0.05 for i in range(len(logs)))
    undetermined = [k for k in PARAMS if not (abs(vals[k]) > 0 and cis[k] <= REL_CI_WARN * abs(vals[k]))]
    if undetermined:
        have = {lg.config.get("excitation") for lg in logs}
        runs = ([RUN_STEPS] if "steps" not in have else []) + (
            [RUN_CHIRP] if "chirp" not in have or not phi_moves else [])
        runs = runs or ["longer runs of both kinds (--duration 120)"]
        warnings.append("the data cannot determine " + ", ".join(undetermined) + " (95 % intervals wider "
                        f"than +-{100 * REL_CI_WARN:g} %): " + "; ".join(
                            f"{k} +- {100 * cis[k] / abs(vals[k]) if vals[k] else float('inf'):.0f} %, "
                            f"{WEAK_SIGNAL[k]}" for k in undetermined)
                        + ". Add " + " and ".join(runs) + " and identify from all the runs")
    # the runs alone: estimates that disagree beyond their intervals
    logs_fit = []
    if per_log and len(logs) > 1:
        for i in range(len(logs)):
            sel = idx[w.log == i]
            if len(sel) < 4:
                continue
            v_i, ci_i = full.subset(sel)
            logs_fit.append({"log": names[i], "windows": len(sel),
                             "values": dict(zip(PARAMS, map(float, v_i))),
                             "ci95": dict(zip(PARAMS, map(float, ci_i)))})
        for a in range(len(logs_fit)):
            for b in range(a + 1, len(logs_fit)):
                A, B = logs_fit[a], logs_fit[b]
                bad = [k for k in PARAMS
                       if abs(A["values"][k] - B["values"][k]) > A["ci95"][k] + B["ci95"][k]]
                if bad:
                    warnings.append(f"{A['log']} and {B['log']} disagree beyond their intervals on "
                                    + ", ".join(f"{k} ({A['values'][k]:.4g} +- {A['ci95'][k]:.2g} vs "
                                                f"{B['values'][k]:.4g} +- {B['ci95'][k]:.2g})" for k in bad)
                                    + ": the bench changed between the runs, or the actuator model "
                                    "(--lag, --esc-hold-ticks, --delay-ticks) is wrong")
    return Identified(vals, cis, dict(ls.values), len(w), len(held), logs_fit, validation,
                      undetermined, warnings, full.sigma)


def plant_toml(r: Identified, m: float, L: float, g: float) -> str:
    """The [plant] section, each value with its interval; undetermined values are commented out
    (a config that merges this file keeps its own value for them)."""
    v = r.validation
    lines = ["# identified by tdfh-rt identify (output error on eq. 10, least-squares start); "
             "m and L measured",
             f"# {r.windows} windows of {WINDOW_S:g} s; 95 % intervals: jackknife over the windows"]
    for label in ("identified", "config"):
        if label in v:
            lines.append(f"# validation on {r.held_out} held-out windows, fit % pitch / yaw: "
                         f"{label} {v[label][0]:.1f} / {v[label][1]:.1f}")
    for wmsg in r.warnings:
        lines.append(f"# WARNING: {wmsg}")
    lines += ["[plant]", f"m = {m!r}", f"L = {L!r}", f"g = {g!r}"]
    for p in PARAMS:
        x = r.values[p]
        rel = 100 * r.ci95[p] / abs(x) if x else float("inf")
        note = f"# +- {r.ci95[p]:.3g} (95 %, +- {rel:.2g} %)"
        if p in r.undetermined:
            lines.append(f"# {p} = {x!r}   {note}: NOT DETERMINED by these runs")
            continue
        if p.startswith("B_") and x < 0:
            x = 0.0
        lines.append(f"{p} = {x!r}   {note}")
    return "\n".join(lines) + "\n"


def format_report(r: Identified, n_logs: int, m: float, L: float) -> str:
    out = [f"identified from {n_logs} log(s), {r.windows} windows of {WINDOW_S:g} s "
           f"(m = {m} kg, L = {L} m given)",
           f"  {'':<8} {'value':>11}  {'95 % interval':>14}  {'least squares':>13}"]
    for p in PARAMS:
        x, c = r.values[p], r.ci95[p]
        rel = 100 * c / abs(x) if x else float("inf")
        flag = "  NOT DETERMINED" if p in r.undetermined else ""
        out.append(f"  {p:<8} {x:>11.5g}  +- {c:<8.2g}({rel:.2g} %){'':<1} {r.ls_values[p]:>11.5g}{flag}")
    if r.validation:
        out.append(f"validation: {r.held_out} held-out windows simulated from the logged commands "
                   f"(model fitted without them), fit %")
        out.append(f"  {'':<18} {'pitch':>7} {'yaw':>7}")
        names = {"identified": "identified model", "config": "config's plant"}
        for k, (a, b) in r.validation.items():
            out.append(f"  {names[k]:<18} {a:>7.1f} {b:>7.1f}")
    if r.per_log:
        out.append("each log alone (95 % intervals):")
        for d in r.per_log:
            out.append(f"  {d['log']}: " + ", ".join(
                f"{k} {d['values'][k]:.4g} +- {d['ci95'][k]:.2g}" for k in PARAMS))
    for wmsg in r.warnings:
        out.append(f"warning: {wmsg}")
    if not r.warnings:
        out.append("no warnings: every parameter determined, the fit is good and the runs agree")
    return "\n".join(out)
