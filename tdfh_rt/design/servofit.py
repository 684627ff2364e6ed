"""The tilt servo's pulse-to-phi map: a least-squares fit with 95 % intervals (``calibrate servo``).

phi = a + b * pulse is fitted over measured (pulse_us, phi_rad) points and inverted into the config's
``servo.center_us`` and ``servo.us_per_rad``. The procedure: docs/operator-guide.md.
"""

from __future__ import annotations

import math

import numpy as np

SERVO_FIT_MAX_RMS_DEG = 2.0  # a servo map worse than this is refused (a typo, or a binding linkage)


def fit_servo(points: list[tuple[float, float]]) -> dict:
    """Least squares of phi = a + b * pulse over (pulse_us, phi_rad) points, inverted to the config's
    pulse = center_us + phi * us_per_rad. The pulse is the exact variable, the measured angle the noisy
    one, so the regression is of phi on the pulse. 95 % intervals by the t distribution and the delta
    method. Raises ValueError with the reason when the points cannot support a fit."""
    from scipy import stats  # lazy: scipy, only when a fit is made (kept off --help)

    if len(points) < 3:
        raise ValueError(f"{len(points)} point(s): at least 3 are needed for a fit with an error estimate")
    p = np.array([q[0] for q in points], float)
    phi = np.array([q[1] for q in points], float)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(phi))):
        raise ValueError("a point is not a finite number")
    if len(set(p.tolist())) < 3:
        raise ValueError("at least 3 different pulses are needed")
    if p.max() - p.min() < 200.0:
        raise ValueError(f"the pulses span {p.max() - p.min():g} us: spread them over at least 200 us")
    n = len(p)
    A = np.column_stack([np.ones(n), p])
    coef, *_ = np.linalg.lstsq(A, phi, rcond=None)
    a, b = float(coef[0]), float(coef[1])
    res = phi - A @ coef
    dof = n - 2
    s2 = float(res @ res) / dof if dof > 0 else 0.0
    cov = s2 * np.linalg.inv(A.T @ A)
    rms_deg = math.degrees(math.sqrt(float(res @ res) / n))
    if abs(math.degrees(b) * 100.0) < 1.0:
        raise ValueError(f"phi hardly changes with the pulse ({math.degrees(b) * 100:.3g} deg per 100 us): "
                         "is the servo connected and powered?")
    if rms_deg > SERVO_FIT_MAX_RMS_DEG:
        raise ValueError(f"the points do not lie on a line: residual {rms_deg:.2f} deg RMS (allowed: "
                         f"{SERVO_FIT_MAX_RMS_DEG:g}); check the entries, and that the linkage does not bind")
    us_per_rad = 1.0 / b
    center = -a / b
    # delta method: d(center)/d(a, b) = (-1/b, a/b^2); d(us_per_rad)/d(a, b) = (0, -1/b^2)
    gc = np.array([-1.0 / b, a / b ** 2])
    gs = np.array([0.0, -1.0 / b ** 2])
    t = float(stats.t.ppf(0.975, dof)) if dof > 0 else float("inf")
    return {"center_us": center, "us_per_rad": us_per_rad,
            "center_us_ci95": t * math.sqrt(max(0.0, float(gc @ cov @ gc))),
            "us_per_rad_ci95": t * math.sqrt(max(0.0, float(gs @ cov @ gs))),
            "residual_rms_deg": rms_deg, "points": n,
            "residuals_deg": [math.degrees(float(r)) for r in res]}
