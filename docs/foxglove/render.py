"""Draw the panels of the Foxglove layout (tdfh-rt.json) from a recorded run, as one PNG.

    python docs/foxglove/render.py RUN.mcap --out foxglove.png [--at T]

It reads the log's /tdfh/signals, /tdfh/log and /tdfh/tf with the mcap library and draws what the
layout's panels show: every plot panel with the same paths, the state panel, the log panel's lines,
and the 3D panel's bench (from the transforms at loop time T, default the tick of largest |phi|).
docs/img/foxglove-layout.png is its output on a recorded run (docs/foxglove.md).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
LAYOUT = HERE / "tdfh-rt.json"
LEVELS = {0: "?", 1: "DEBUG", 2: "INFO", 3: "WARN", 4: "ERROR", 5: "FATAL"}
STATE_COLORS = {"DISARMED": "#bbbbbb", "ARMING": "#f0c040", "ACTIVE": "#60b060", "FAILSAFE": "#d04040"}


def read(path: Path) -> dict:
    """{topic: [(log_time_ns, decoded message)]} of the layout's topics."""
    from mcap.reader import make_reader
    want = ("/tdfh/signals", "/tdfh/log", "/tdfh/tf")
    out = {t: [] for t in want}
    with open(path, "rb") as f:
        for _, channel, msg in make_reader(f).iter_messages(topics=list(want)):
            out[channel.topic].append((msg.log_time, json.loads(msg.data)))
    if not out["/tdfh/signals"]:
        raise ValueError(f"{path}: no /tdfh/signals messages (a log written before the Foxglove "
                         "topics, or not a tdfh-rt run log)")
    return out


def panels(layout: dict) -> list[tuple[str, dict]]:
    """The layout's panels in its mosaic order (left to right, top to bottom)."""
    order = []

    def walk(node):
        if isinstance(node, str):
            order.append(node)
        else:
            walk(node["first"])
            walk(node["second"])

    walk(layout["layout"])
    return [(pid, layout["configById"][pid]) for pid in order]


def _rot(q, v):
    """Rotate vector v by the unit quaternion q."""
    x, y, z, w = q["x"], q["y"], q["z"], q["w"]
    vx, vy, vz = v
    # v' = v + 2w (q x v) + 2 q x (q x v)
    cx, cy, cz = y * vz - z * vy, z * vx - x * vz, x * vy - y * vx
    ccx, ccy, ccz = y * cz - z * cy, z * cx - x * cz, x * cy - y * cx
    return (vx + 2 * (w * cx + ccx), vy + 2 * (w * cy + ccy), vz + 2 * (w * cz + ccz))


def to_world(tfs: list[dict], frame: str, p):
    """A point of ``frame`` in ``world``, through the transform chain of one /tdfh/tf message."""
    by_child = {t["child_frame_id"]: t for t in tfs}
    while frame != "world":
        t = by_child[frame]
        p = _rot(t["rotation"], p)
        tr = t["translation"]
        p = (p[0] + tr["x"], p[1] + tr["y"], p[2] + tr["z"])
        frame = t["parent_frame_id"]
    return p


def draw_bench(ax, tfs: list[dict]) -> None:
    from tdfh_rt.sidecar import foxglove as viz
    ax.plot([0, 0], [0, 0], [-viz.STAND, 0], color="grey", lw=3)
    a, b = to_world(tfs, "pitch", (viz.ARM, 0, 0)), to_world(tfs, "pitch", (-viz.ARM, 0, 0))
    ax.plot(*zip(a, b), color="grey", lw=4)
    for frame, centre, r, axes, color in (
            ("pitch", (viz.ARM, 0, 0.05), viz.MAIN_R, ((1, 0, 0), (0, 1, 0)), "tab:blue"),
            ("tail", (0, 0.04, 0), viz.TAIL_R, ((1, 0, 0), (0, 0, 1)), "tab:red")):
        pts = []
        for k in range(41):
            u = 2 * math.pi * k / 40
            e1, e2 = axes
            pts.append(to_world(tfs, frame, tuple(centre[i] + r * (math.cos(u) * e1[i] +
                                                                   math.sin(u) * e2[i])
                                                  for i in range(3))))
        ax.plot(*zip(*pts), color=color)
    lim = viz.ARM + 0.1
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_zlim(-viz.STAND, 2 * lim - viz.STAND)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=25, azim=-60)


def render(path: Path, out: Path, at: float | None = None) -> dict:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = read(path)
    layout = json.loads(LAYOUT.read_text())
    sig = data["/tdfh/signals"]
    t0 = sig[0][0]
    ts = [(ns - t0) / 1e9 for ns, _ in sig]
    if at is None:
        k = max(range(len(sig)), key=lambda i: abs(sig[i][1]["phi"] or 0.0))
    else:
        k = min(range(len(sig)), key=lambda i: abs(ts[i] - at))
    tf_at = min(data["/tdfh/tf"], key=lambda m: abs(m[0] - sig[k][0]))[1]["transforms"]

    fig = plt.figure(figsize=(16, 10))
    grid = fig.add_gridspec(4, 4)
    slots = [grid[0, 0], grid[1, 0], grid[2, 0], grid[3, 0], grid[0, 1], grid[1, 1]]
    drawn = {"plots": 0}
    for pid, cfg in panels(layout):
        kind = pid.split("!")[0]
        title = cfg.get("foxglovePanelTitle", pid)
        if kind == "Plot":
            ax = fig.add_subplot(slots[drawn["plots"]])
            drawn["plots"] += 1
            for p in cfg["paths"]:
                field = p["value"].split(".", 1)[1]
                ax.plot(ts, [float("nan") if m[field] is None else m[field] for _, m in sig],
                        lw=0.9, label=p.get("label", field))
            ax.set_title(title, fontsize=9)
            ax.legend(fontsize=7, loc="upper right")
            ax.axvline(ts[k], color="k", lw=0.5, ls=":")
            ax.tick_params(labelsize=7)
        elif kind == "StateTransitions":
            ax = fig.add_subplot(grid[2, 1])
            field = cfg["paths"][0]["value"].split(".", 1)[1]
            start = 0
            for i in range(1, len(sig) + 1):
                if i == len(sig) or sig[i][1][field] != sig[start][1][field]:
                    name = sig[start][1][field]
                    end = ts[i] if i < len(sig) else ts[-1]
                    ax.barh(0, end - ts[start], left=ts[start], color=STATE_COLORS.get(name, "c"))
                    ax.text((ts[start] + end) / 2, 0, name, ha="center", va="center", fontsize=7)
                    start = i
            ax.set_yticks([])
            ax.set_title(title, fontsize=9)
            ax.set_xlabel("s", fontsize=7)
            ax.tick_params(labelsize=7)
        elif kind == "RosOut":
            ax = fig.add_subplot(grid[3, 1])
            ax.axis("off")
            lines = [f"{(ns - t0) / 1e9:7.3f}  {LEVELS.get(m['level'], '?'):5}  {m['message']}"
                     for ns, m in data[cfg["topicToRender"]]][-12:]
            ax.text(0, 1, "\n".join(lines), va="top", family="monospace", fontsize=7)
            ax.set_title(title, fontsize=9)
        elif kind == "3D":
            ax = fig.add_subplot(grid[:, 2:], projection="3d")
            draw_bench(ax, tf_at)
            m = sig[k][1]
            ax.set_title(f"{title}: t_loop {m['t_loop']:.2f} s, theta {m['theta']:+.3f}, "
                         f"psi {m['psi']:+.3f}, phi {m['phi']:+.3f} rad", fontsize=9)
    fig.suptitle(f"{path.name}: the panels of docs/foxglove/tdfh-rt.json "
                 f"({len(sig)} /tdfh/signals messages)", fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return {"out": str(out), "signals": len(sig), "at": ts[k]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("log", help="a tdfh-rt run log (.mcap)")
    ap.add_argument("--out", required=True, help="the PNG to write")
    ap.add_argument("--at", type=float, help="loop time of the 3D view, s (default: largest |phi|)")
    a = ap.parse_args(argv)
    p = Path(a.log)
    if not p.is_file():
        print(f"error: {a.log}: no such file", file=sys.stderr)
        return 2
    try:
        r = render(p, Path(a.out), a.at)
    except (ValueError, KeyError, OSError, EOFError) as e:
        print(f"error: {a.log}: cannot draw it: {e}", file=sys.stderr)
        return 2
    except Exception as e:   # the mcap library's own errors (not MCAP, cut, unfinished)
        print(f"error: {a.log}: not a readable run log ({type(e).__name__}: {e})", file=sys.stderr)
        return 2
    print(f"wrote {r['out']}: {r['signals']} signal messages, 3D view at {r['at']:.2f} s")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(HERE.parents[1]))
    sys.exit(main())
