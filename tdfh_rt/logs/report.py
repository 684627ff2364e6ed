"""The plots and the HTML summary of one run log (lifecycle side): ``report(path, out_dir)`` writes
angles.png, u.png, phi.png, ise.png (cumulative, restarting at every arm, like Fig. 10), timing.png
and index.html, with the panels of ``tdfh_rt.logs.plots``, and returns the summary. The command is
``tdfh-rt report`` (``tdfh_rt.cli.logs``); docs/logging.md."""

from __future__ import annotations

import html
import json
import math
import re
from pathlib import Path

import numpy as np

from tdfh_rt.fileio import write_output
from tdfh_rt.ipc.layout import FLAG_OVERRUN, FLAG_SAT_PSI, FLAG_SAT_THETA, STATE_NAMES
from tdfh_rt.logs.reader import load

ACTIVE = 2
_SELECT = re.compile(r"scenario (\S+) case (\d+)")
FIGURES = (("angles.png", "theta and psi against their references"), ("u.png", "U"),
           ("phi.png", "phi, the tail-rotor tilt"), ("ise.png", "cumulative ISE (Fig. 10)"),
           ("timing.png", "loop timing"))


def _f(v) -> float:
    return math.nan if v is None else float(v)


def series(log) -> dict:
    """Column arrays of the ticks (NaN for nulls), the ACTIVE segments and the cumulative ISE."""
    ticks = log.ticks
    cols = {}
    for key in ("t_loop", "t", "theta", "psi", "theta_ref", "psi_ref", "u_theta", "u_psi", "phi",
                "e_theta", "e_psi", "u_theta_raw", "u_psi_raw"):
        cols[key] = np.array([_f(d.get(key)) for d in ticks])
    for key in ("state", "flags", "wake_ns", "compute_ns", "completion_ns"):
        cols[key] = np.array([int(d.get(key) or 0) for d in ticks], dtype=np.int64)
    active = cols["state"] == ACTIVE
    cols["active"] = active
    T = _period(log)
    ise_th = np.full(len(ticks), np.nan)
    ise_ps = np.full(len(ticks), np.nan)
    segments = []
    start = None
    for k in range(len(ticks) + 1):
        on = k < len(ticks) and active[k]
        if on and start is None:
            start = k
        elif not on and start is not None:
            e1 = np.nan_to_num(cols["e_theta"][start:k])
            e2 = np.nan_to_num(cols["e_psi"][start:k])
            ise_th[start:k] = T * np.cumsum(e1 * e1)
            ise_ps[start:k] = T * np.cumsum(e2 * e2)
            after = int(cols["state"][k]) if k < len(ticks) else ACTIVE
            segments.append((start, k, after))
            start = None
    cols["ise_theta"] = ise_th
    cols["ise_psi"] = ise_ps
    cols["segments"] = segments
    cols["period"] = T
    return cols


def _period(log) -> float:
    try:
        return 1.0 / float(log.config["config"]["loop"]["rate_hz"])
    except (KeyError, TypeError, ValueError, ZeroDivisionError):
        return 0.001


def _masked(values, mask):
    out = np.array(values, dtype=float)
    out[~mask] = np.nan
    return out


def _decimate(n: int, limit: int = 20000) -> slice:
    return slice(None, None, max(1, n // limit))


def tail_bins(v):
    """Log-spaced bin edges (us) from the least to the largest value of ``v``: the tail is on the
    axis and every outlier is counted in a bin, none clipped or cut."""
    lo = max(float(v.min()), 0.01)
    return np.geomspace(lo * 0.9999, max(float(v.max()), lo * 2) * 1.0001, 80)


def write_figures(s: dict, out: Path, title: str) -> None:
    from tdfh_rt.logs.plots import finish_axes, panel_angle, panel_ise, panel_phi, panel_u, plt, _save  # lazy: matplotlib, only to draw
    d = _decimate(len(s["t_loop"]))
    t = s["t_loop"][d]
    act = s["active"][d]
    xlabel = "loop time [s]"

    def time_figure(name: str, height: float, *panels) -> None:
        """One PNG of stacked panels over loop time, the ACTIVE spans shaded."""
        fig, ax = plt.subplots(len(panels), 1, figsize=(9, height), sharex=True, squeeze=False)
        ax = ax[:, 0]
        fig.suptitle(title, fontsize=10)
        for a, draw in zip(ax, panels):
            draw(a)
        _shade(ax, s)
        finish_axes(ax, xlabel)
        fig.tight_layout()
        _save(fig, out / name)

    time_figure("angles.png", 6,
                lambda a: panel_angle(a, t, s["theta"][d], _masked(s["theta_ref"][d], act), "pitch", r"\theta"),
                lambda a: panel_angle(a, t, s["psi"][d], _masked(s["psi_ref"][d], act), "yaw", r"\psi"))
    time_figure("u.png", 3.5, lambda a: panel_u(a, t, s["u_theta"][d], s["u_psi"][d]))
    time_figure("phi.png", 3.5, lambda a: panel_phi(a, t, s["phi"][d]))
    time_figure("ise.png", 4, lambda a: panel_ise(a, t, s["ise_theta"][d], s["ise_psi"][d]))

    fig, ax = plt.subplots(1, 3, figsize=(12, 3.8))
    fig.suptitle(title, fontsize=10)
    for a, (key, name) in zip(ax, (("wake_ns", "wake lateness"), ("compute_ns", "compute time"),
                                   ("completion_ns", "tick completion"))):
        v = s[key][s[key] > 0] / 1000.0
        if v.size:
            edges = tail_bins(v)
            hi = float(v.max())
            a.hist(v, bins=edges, color="tab:blue", log=True)
            a.set_xscale("log")
            a.axvline(float(np.percentile(v, 99)), color="k", ls="--", lw=1, label="p99")
            a.axvline(hi, color="tab:red", ls=":", lw=1.2, label=f"max {hi:.4g} us")
            a.legend(fontsize=8)
        a.set_title(name, fontsize=10)
        a.set_xlabel("us")
        a.grid(True, alpha=0.3)
    ax[0].set_ylabel("ticks")
    fig.tight_layout()
    _save(fig, out / "timing.png")


def _shade(ax, s) -> None:
    """Mark the ACTIVE spans on every panel."""
    tl = s["t_loop"]
    for a0, a1, _ in s["segments"]:
        for a in ax:
            a.axvspan(tl[a0], tl[a1 - 1], color="tab:green", alpha=0.06, lw=0)


def _pcts(values_ns) -> dict:
    v = values_ns[values_ns > 0] / 1000.0
    if not v.size:
        return {"p50": None, "p99": None, "p999": None, "max": None}
    return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)),
            "p999": float(np.percentile(v, 99.9)), "max": float(v.max())}


def summarize(log, s: dict) -> dict:
    """The run's summary: what ran, each arm's ISE, the loop timing, the drops and the events."""
    cfg = log.config
    meta = log.meta.get("tdfh-rt", {})
    T = s["period"]
    scen0 = cfg.get("scenario", {}).get("name") if isinstance(cfg.get("scenario"), dict) else None
    selections = []   # (t_loop, scenario, case): a selection while DISARMED applies to the next arm
    for ev in log.events:
        m = _SELECT.fullmatch(str(ev.get("detail", ""))) if ev.get("kind") == "select" else None
        if m:
            selections.append((float(ev.get("t", 0.0)), m.group(1), int(m.group(2))))
    selections.sort()
    runs = []
    for a0, a1, after in s["segments"]:
        t0 = float(s["t_loop"][a0])
        scen_now, case_now = scen0, cfg.get("case")
        for t_sel, sc, ca in selections:
            if t_sel <= t0:
                scen_now, case_now = sc, ca
        e1 = np.nan_to_num(s["e_theta"][a0:a1])
        e2 = np.nan_to_num(s["e_psi"][a0:a1])
        # the loop's saturation flags (16: U_theta, 32: U_psi): the unsaturated command was outside
        # the limits; comparing raw with the sent command would count the output average's ticks
        sat = np.mean((s["flags"][a0:a1] & (FLAG_SAT_THETA | FLAG_SAT_PSI)) != 0) if a1 > a0 else 0.0
        runs.append({"start_s": t0, "active_s": (a1 - a0) * T, "scenario": scen_now, "case": case_now,
                     "ise_theta": float(T * np.sum(e1 * e1)), "ise_psi": float(T * np.sum(e2 * e2)),
                     "max_abs_e_theta": float(np.max(np.abs(e1))) if a1 > a0 else 0.0,
                     "max_abs_e_psi": float(np.max(np.abs(e2))) if a1 > a0 else 0.0,
                     "saturated_fraction": float(sat),
                     "then": STATE_NAMES[after] if after < len(STATE_NAMES) else str(after)})
    seqs = [d["seq"] for d in log.ticks]
    gaps = sum(1 for a, b in zip(seqs, seqs[1:]) if b != a + 1 and b > a + 1)
    end = log.meta.get("tdfh-rt-summary", {})
    return {
        "file": str(log.path),
        "scenario": runs[-1]["scenario"] if runs else scen0,
        "case": runs[-1]["case"] if runs else cfg.get("case"), "controller": cfg.get("controller"), "backend": cfg.get("backend"),
        "seed": cfg.get("seed"), "lockstep": cfg.get("lockstep"),
        "version": meta.get("version"), "git": meta.get("git"), "host": meta.get("host"),
        "started": meta.get("started"),
        "ticks": len(log.ticks), "duration_s": float(s["t_loop"][-1] - s["t_loop"][0]) if log.ticks else 0.0,
        "active_ticks": int(np.sum(s["active"])),
        "overrun_flags": int(np.sum((s["flags"] & FLAG_OVERRUN) != 0)),
        "gaps": gaps, "finished": bool(end),
        "runs": runs,
        "loop_us": {"wake_lateness": _pcts(s["wake_ns"]), "compute": _pcts(s["compute_ns"]),
                    "completion": _pcts(s["completion_ns"])},
        "events": [e for e in log.events if e.get("kind") not in ("log",)],
    }


def _fmt(v, digits: int = 4) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


def write_html(summary: dict, out: Path) -> Path:
    e = html.escape
    rows = "".join(f"<tr><th>{e(k)}</th><td>{e(_fmt(summary.get(k)))}</td></tr>" for k in (
        "file", "scenario", "case", "controller", "backend", "seed", "lockstep", "version", "git",
        "host", "started", "ticks", "duration_s", "active_ticks", "overrun_flags", "gaps", "finished"))
    run_head = ("<tr><th>arm</th><th>scenario</th><th>case</th><th>start [s]</th><th>ACTIVE [s]</th><th>ISE theta</th><th>ISE psi</th>"
                "<th>max |e theta|</th><th>max |e psi|</th><th>saturated</th><th>then</th></tr>")
    run_rows = "".join(
        f"<tr><td>{i + 1}</td><td>{e(str(r['scenario']))}</td><td>{r['case']}</td><td>{r['start_s']:.3f}</td><td>{r['active_s']:.3f}</td>"
        f"<td>{r['ise_theta']:.6g}</td><td>{r['ise_psi']:.6g}</td><td>{r['max_abs_e_theta']:.4g}</td>"
        f"<td>{r['max_abs_e_psi']:.4g}</td><td>{100 * r['saturated_fraction']:.1f} %</td>"
        f"<td>{e(r['then'])}</td></tr>" for i, r in enumerate(summary["runs"])) or \
        "<tr><td colspan=11>never ACTIVE</td></tr>"
    lp = summary["loop_us"]
    loop_rows = "".join(f"<tr><th>{e(k)}</th>" + "".join(f"<td>{_fmt(v[q])}</td>" for q in ("p50", "p99", "p999", "max"))
                        + "</tr>" for k, v in lp.items())
    ev_rows = "".join(f"<tr><td>{_fmt(float(ev.get('t', 0.0)), 6)}</td><td>{e(str(ev.get('kind')))}</td>"
                      f"<td>{e(str(ev.get('detail')))}</td></tr>" for ev in summary["events"][:500])
    figs = "".join(f'<figure><img src="{e(name)}" alt="{e(alt)}"><figcaption>{e(alt)}</figcaption></figure>'
                   for name, alt in FIGURES)
    title = f"tdfh-rt run: {summary.get('scenario')} case {summary.get('case')} {summary.get('controller')}"
    doc = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{e(title)}</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1200px}} table{{border-collapse:collapse;margin:1em 0}}
th,td{{border:1px solid #ccc;padding:3px 8px;text-align:left;font-size:90%}} img{{max-width:100%}}
figure{{margin:1em 0}}</style></head><body>
<h1>{e(title)}</h1>
<h2>Run</h2><table>{rows}</table>
<h2>Each arm</h2><table>{run_head}{run_rows}</table>
<h2>Loop timing [us]</h2><table><tr><th></th><th>p50</th><th>p99</th><th>p99.9</th><th>max</th></tr>{loop_rows}</table>
{figs}
<h2>Events</h2><table><tr><th>t [s]</th><th>kind</th><th>detail</th></tr>{ev_rows}</table>
</body></html>
"""
    path = out / "index.html"
    write_output(path, doc)
    return path


def report(path, out_dir, log=None) -> dict:
    """Write the figures and index.html for one log (``log``: it already loaded); returns the
    summary. Raises LogError."""
    log = log if log is not None else load(path)
    out = Path(out_dir)
    s = series(log)
    summary = summarize(log, s)
    title = f"{summary['scenario']}  case {summary['case']}  {summary['controller']}  ({Path(path).name})"
    write_figures(s, out, title)
    write_html(summary, out)
    summary["out"] = str(out)
    return summary
