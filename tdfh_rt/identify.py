"""Plant identification from logged runs: least squares on eq. (10) (design side, numpy/scipy).

Eq. (10) is linear in the unknown constants once the angles, their derivatives, U and phi are known:

    (J_t + mL^2) th'' + mL^2 s c ps'^2 + B_t th' + m g L c     = k_tt u1 + (k_pp sin(phi) + k_tp cos(phi)) u2
    (J_p + mL^2 c^2) ps'' - 2 mL^2 s c th' ps' + B_p ps'        = k_pt u1 + (k_pp cos(phi) + k_tp sin(phi)) u2

(s = sin th, c = cos th). It is unchanged when every term is multiplied by the same factor, so the scale
must come from outside: m and L (a scale and a balance point) are measured inputs, and the gravity
term m g L cos(th) then fixes it. The unknowns are p = [J_t, J_p, B_t, B_p, k_tt, k_pt, k_pp, k_tp].

Method: one zero-phase low-pass filter is applied to every term of both equations over the ACTIVE
stretches of each log (derivatives are finite differences of the filtered angles: the filter and
d/dt commute), the ends are trimmed, the samples decimated to 100 Hz, both equations stacked and
weighted by their residual spread, and solved by least squares. The 95 % confidence intervals come from sigma^2 (A^T A)^-1 on the decimated samples.
The filtered samples are still correlated, so the intervals are indicative rather than exact.

A fit the data cannot support is refused, naming the missing signal: for example, without a phi that
moves (disturbance case 1) k_pp and k_tp cannot be told apart.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np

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


def _segments(ticks: list[dict], min_len: int):
    """Contiguous ACTIVE stretches as column arrays."""
    seg: list[dict] = []
    prev = None
    for d in ticks:
        ok = (d["state"] == 2 and d["theta"] is not None and d["psi"] is not None
              and d["u_theta"] is not None and d["u_psi"] is not None and d["phi"] is not None)
        if ok and (prev is None or d["seq"] == prev + 1) and seg:
            seg.append(d)
        elif ok:
            if len(seg) >= min_len:
                yield seg
            seg = [d]
        else:
            if len(seg) >= min_len:
                yield seg
            seg = []
        prev = d["seq"]
    if len(seg) >= min_len:
        yield seg


def _half_back(x: np.ndarray) -> np.ndarray:
    """(x[k-1] + x[k]) / 2: a held sample sequence re-centred on the sampling instants."""
    out = x.copy()
    out[1:] = 0.5 * (x[1:] + x[:-1])
    return out


def actuator(u: np.ndarray, T: float, delay: int = 0, hold: int = 0, lag: float = 0.0) -> np.ndarray:
    """What the rotors produced for the logged commands of one ACTIVE stretch (tick 0 = its start):
    ``delay`` ticks of transport, an ESC that latches the pulse (rounded to whole us) every ``hold``
    ticks, and a first-order thrust lag ``lag`` s. The same discrete model as the simulated bench."""
    from tdfh_rt.actuation import pulse_to_u, pulse_us
    x = np.asarray(u, dtype=float)
    if delay:
        x = np.concatenate([np.zeros(delay), x[:-delay]])
    if hold:
        held = np.empty_like(x)
        v = 0.0
        for k in range(len(x)):
            if k % hold == 0:
                v = pulse_to_u(pulse_us(x[k]))
            held[k] = v
        x = held
    if lag > 0:
        from scipy.signal import lfilter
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
    from scipy.signal import butter, sosfiltfilt
    sos = butter(4, cutoff_hz, fs=1.0 / T, output="sos")
    trim = int(round(trim_s / T))

    def F(x):
        return sosfiltfilt(sos, x)

    rows_t, rhs_t, rows_p, rhs_p = [], [], [], []
    nseg = 0
    mL2 = m * L * L
    for seg in _segments(ticks, 2 * trim + 10 * decimate):
        nseg += 1
        col = {k: np.array([d[k] for d in seg], dtype=float) for k in ("theta", "psi", "u_theta", "u_psi", "phi")}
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
    if bad:
        raise IdentifyError("the data do not fit eq. (10): " + ", ".join(f"{p} = {values[p]:.4g}" for p in bad)
                            + " would be negative. The rotors probably lag the command: give the "
                            "actuator model (--lag S, --esc-hold-ticks N, --delay-ticks N)")
    res = (float(np.sqrt(np.mean((bt - At @ x) ** 2))), float(np.sqrt(np.mean((bp - Ap @ x) ** 2))))
    return Fit(values, cis, len(b), res, nseg)


def plant_toml(f: Fit, m: float, L: float, g: float) -> str:
    lines = ["# identified by tdfh-rt identify (least squares on eq. 10); m and L measured", "[plant]",
             f"m = {m!r}", f"L = {L!r}", f"g = {g!r}"]
    for p in PARAMS:
        v = f.values[p]
        if p.startswith("B_") and v < 0:
            v = 0.0
        lines.append(f"{p} = {v!r}   # +- {f.ci95[p]:.3g} (95 %)")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------- CLI

def register(sub) -> None:
    p = sub.add_parser("identify", help="identify J, B and k of eq. (10) from logged runs")
    p.add_argument("files", nargs="+", metavar="FILE.mcap", help="excitation runs (run --excitation)")
    p.add_argument("--mass", type=float, required=True, metavar="KG", help="m, measured on a scale")
    p.add_argument("--length", type=float, required=True, metavar="M",
                   help="L_cm, distance from the pitch axis to the centre of mass (balance point)")
    p.add_argument("--g", type=float, default=9.81, metavar="M/S2",
                   help="gravitational acceleration (default 9.81)")
    p.add_argument("--lag", type=float, default=0.0, metavar="S",
                   help="first-order rotor thrust lag to model (s; 0 = none)")
    p.add_argument("--esc-hold-ticks", type=int, default=0, metavar="N",
                   help="the ESC latches a new pulse every N ticks (20 at 50 Hz; 0 = none)")
    p.add_argument("--delay-ticks", type=int, default=0, metavar="N", help="ticks of input delay")
    p.add_argument("--out", metavar="FILE", help="write the [plant] section as TOML")
    p.add_argument("--json", action="store_true", help="the fit as one JSON document")
    p.set_defaults(func=cmd_identify)


def cmd_identify(args) -> int:
    from tdfh_rt.cli import UsageError, _writable_file
    from tdfh_rt.replay import LogError, load
    if not (0 < args.mass <= 50):
        raise UsageError(f"--mass: {args.mass} kg (allowed: 0 < m <= 50)")
    if not (0 < args.length <= 2):
        raise UsageError(f"--length: {args.length} m (allowed: 0 < L <= 2)")
    if not (0 < args.g <= 20):
        raise UsageError(f"--g: {args.g} (allowed: 0 < g <= 20)")
    if not (0 <= args.lag <= 2):
        raise UsageError(f"--lag: {args.lag} s (allowed: 0 <= S <= 2)")
    if not (0 <= args.esc_hold_ticks <= 1000):
        raise UsageError(f"--esc-hold-ticks: {args.esc_hold_ticks} (allowed: 0-1000)")
    if not (0 <= args.delay_ticks <= 100):
        raise UsageError(f"--delay-ticks: {args.delay_ticks} (allowed: 0-100)")
    out = _writable_file(args.out, "--out") if args.out else None
    try:
        logs = [load(f) for f in args.files]
    except LogError as e:
        raise UsageError(str(e)) from None
    try:
        f = fit(logs, args.mass, args.length, args.g, delay=args.delay_ticks,
                hold=args.esc_hold_ticks, lag=args.lag)
    except IdentifyError as e:
        raise UsageError(f"identify: {e}") from None
    if out is not None:
        from tdfh_rt.fileio import write_atomic
        write_atomic(out, plant_toml(f, args.mass, args.length, args.g))
    if args.json:
        print(json.dumps({"values": f.values, "ci95": f.ci95, "samples": f.samples,
                          "segments": f.segments, "residual_rms": f.residual_rms}))
        return 0
    print(f"identified from {len(logs)} log(s), {f.segments} ACTIVE stretch(es), {f.samples} equations "
          f"(m = {args.mass} kg, L = {args.length} m given)")
    for p in PARAMS:
        print(f"  {p:<8} {f.values[p]:>10.5g}  +- {f.ci95[p]:.2g}")
    if out is not None:
        print(f"wrote {out}")
    return 0
