"""Figures for simulation runs and the attenuation analysis (matplotlib, Agg; design/report side)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from tdfh_rt.fileio import atomic_path, keep_previous  # noqa: E402


def _save(fig, path: Path) -> Path | None:
    """Write atomically: a temporary file in the same folder, then rename. A new file gets the
    permissions of any new file (0666 less the umask), as the HTML and the logs do. A file already
    there is kept first (``fileio.keep_previous``); returns that backup's path, or None."""
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        bak = keep_previous(path)
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110, format="png")
    finally:
        plt.close(fig)
    return bak


# ---- panels shared by ``tdfh-rt sim --plot`` (one figure per run) and ``tdfh-rt report`` (one
# figure per quantity); each takes plain sequences, NaN where there is nothing to draw

def panel_angle(ax, t, value, ref, name: str, sym: str) -> None:
    """One angle against its reference (Figs. 5 and 6 style)."""
    ax.plot(t, ref, "k--", lw=1, label=rf"${sym}^*$")
    ax.plot(t, value, lw=1.2, label=rf"${sym}$")
    ax.set_ylabel(f"{name} [rad]")


def panel_u(ax, t, u_theta, u_psi) -> None:
    ax.plot(t, u_theta, lw=1, label=r"$U_\theta$")
    ax.plot(t, u_psi, lw=1, label=r"$U_\psi$")
    ax.set_ylabel("U [% PWM]")


def panel_phi(ax, t, phi) -> None:
    ax.plot(t, phi, lw=1, color="tab:red", label=r"$\phi$")
    ax.set_ylabel(r"$\phi$ [rad]")


def panel_ise(ax, t, ise_theta, ise_psi) -> None:
    """Cumulative ISE against time (Fig. 10 style)."""
    ax.plot(t, ise_theta, lw=1.2, label=r"ISE $\theta$")
    ax.plot(t, ise_psi, lw=1.2, label=r"ISE $\psi$")
    ax.set_ylabel(r"cumulative ISE [rad$^2$ s]")


def finish_axes(ax, xlabel: str = "t [s]") -> None:
    for a in ax:
        a.grid(True, alpha=0.3)
        handles, _ = a.get_legend_handles_labels()
        if handles:
            a.legend(loc="upper right", fontsize=8)
    ax[-1].set_xlabel(xlabel)


def run_figure(run: dict, path: Path) -> Path | None:
    """theta, psi against their references, U and phi for one run (Figs. 5, 6 and 9 style)."""
    tr = run["trace"]
    fig, ax = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    title = (f"{run['scenario']}  case {run['case']}  {run['controller']}  ({run['actuation']})  "
             f"ISE theta {run['ise_theta']:.4g}  psi {run['ise_psi']:.4g}"
             if run["ise_theta"] is not None else f"{run['controller']} case {run['case']} (diverged)")
    fig.suptitle(title, fontsize=10)
    panel_angle(ax[0], tr.t, tr.theta, tr.theta_ref, "pitch", r"\theta")
    panel_angle(ax[1], tr.t, tr.psi, tr.psi_ref, "yaw", r"\psi")
    panel_u(ax[2], tr.t, tr.u_theta, tr.u_psi)
    panel_phi(ax[3], tr.t, tr.phi)
    finish_axes(ax)
    fig.tight_layout()
    return _save(fig, path)


def overlay_figure(runs: list[dict], path: Path) -> Path | None:
    """One case, several controllers on shared axes: theta, psi (with the reference), U_theta and
    U_psi of each (the comparison figure of the paper)."""
    first = runs[0]
    fig, ax = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    fig.suptitle(f"{first['scenario']}  case {first['case']}  ({first['actuation']}): "
                 + ", ".join(r["controller"] for r in runs), fontsize=10)
    tr = first["trace"]
    ax[0].plot(tr.t, tr.theta_ref, "k--", lw=1, label=r"$\theta^*$")
    ax[1].plot(tr.t, tr.psi_ref, "k--", lw=1, label=r"$\psi^*$")
    for r in runs:
        t, name = r["trace"].t, r["controller"]
        ax[0].plot(t, r["trace"].theta, lw=1.1, label=name)
        ax[1].plot(t, r["trace"].psi, lw=1.1, label=name)
        ax[2].plot(t, r["trace"].u_theta, lw=1, label=name)
        ax[3].plot(t, r["trace"].u_psi, lw=1, label=name)
    for a, label in zip(ax, (r"$\theta$ [rad]", r"$\psi$ [rad]", r"$U_\theta$ [% PWM]", r"$U_\psi$ [% PWM]")):
        a.set_ylabel(label)
    finish_axes(ax)
    fig.tight_layout()
    return _save(fig, path)


def bode_figure(data: dict, path: Path) -> Path | None:
    """|e/xi| of (38)/(39) for each axis and epsilon (Fig. 3 style)."""
    axes = data["axes"]
    fig, ax = plt.subplots(1, len(axes), figsize=(11, 4.2), squeeze=False)
    for a, (name, axis) in zip(ax[0], axes.items()):
        for curve in axis["curves"]:
            a.semilogx(data["w"], curve["mag_db"], lw=1.2, label=f"eps = {curve['eps']:g}")
        a.set_title(f"{name}: e/xi, eq. (38)/(39)")
        a.set_xlabel("w [rad/s]")
        a.set_ylabel("|e/xi| [dB]")
        a.grid(True, which="both", alpha=0.3)
        a.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)
