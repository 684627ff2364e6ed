"""Disturbance-attenuation analysis of the FFC design, eqs. (38) and (39) (design side)."""

from __future__ import annotations

import numpy as np

from tdfh_rt.control.ffc import attenuation, gains_from_poles

EPSILONS = (1.0, 0.5, 0.1, 0.05, 0.01)


def attenuation_report(cfg, w=None, epsilons=EPSILONS) -> dict:
    """|e/xi| per axis and epsilon over frequency, with the peak and the value at 1 rad/s."""
    if w is None:
        w = np.logspace(-3, 3, 400)
    w = np.asarray(w, dtype=float)
    axes = {}
    for name, axis in (("pitch", cfg.ffc.pitch), ("yaw", cfg.ffc.yaw)):
        poles = axis.pole_list()
        k = gains_from_poles(poles)
        m = axis.m
        curves = []
        for eps in epsilons:
            mag = np.abs(attenuation(k, m, w, eps))
            at1 = float(np.abs(attenuation(k, m, [1.0], eps))[0])
            kk = k / eps
            roots = np.roots(np.concatenate(([1.0], kk[::-1])))
            i = int(np.argmax(mag))
            curves.append({"eps": eps, "mag_db": (20 * np.log10(mag)).tolist(),
                           "peak": float(mag[i]), "peak_w": float(w[i]), "at_1rad": at1,
                           "stable": bool(np.all(roots.real < 0))})
        axes[name] = {"m": m, "k": k.tolist(),
                      "poles": [[float(p.real), float(p.imag)] for p in poles], "curves": curves}
    return {"w": w.tolist(), "axes": axes}
