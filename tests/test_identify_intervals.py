"""The output-error intervals of ``identify`` on the fast path: their coverage over many encoder-noise
draws on fixed inputs (docs/identification.md, "Why the first study missed: measured").

In process and seeded, seconds: synthetic 1 s windows through the realistic actuator model and eq. (10),
measured as the simulated bench measures (4096 counts per turn, one count of dither). The end-to-end
study through ``tdfh-rt run`` is ``tests/test_identify.py::test_study_small_coverage_claim``.
"""

import numpy as np
import pytest

from tdfh_rt.control.model import PlantParams
from tdfh_rt.design import identify as I

T = 1e-3
RES = 2 * np.pi / 4096          # the bench's encoder step (counts_per_rev = 4096)


@pytest.fixture(scope="module")
def bench():
    """16 windows of 1 s: held, lagged, delayed commands near hover, phi moving in 4 windows only
    (as the chirp's tilt disturbance carries k_tp and k_pp), the true angles and the Jacobian there."""
    rng = np.random.default_rng(2024)
    b = PlantParams()
    truth = np.array([getattr(b, k) for k in I.PARAMS], dtype=float)
    n, W = 16, int(1.0 / T)
    hover = b.m * b.g * b.L / truth[4]
    steps = np.repeat(rng.standard_normal((n, 2, W // 200)), 200, axis=2)
    r1 = np.array([I.actuator(hover + 0.05 * s, T, 1, 20, 0.05) for s in steps[:, 0]])
    r2 = np.array([I.actuator(0.1 * s, T, 1, 20, 0.05) for s in steps[:, 1]])
    t = np.arange(W) * T
    phi = np.zeros((n, W))
    phi[:4] = 0.5 * np.sin(2 * np.pi * rng.uniform(0.5, 2.0, (4, 1)) * t)
    x0 = np.vstack([rng.uniform(-0.3, 0.3, n), np.zeros(n), 0.05 * rng.standard_normal((2, n))])
    w = I.Windows(np.zeros((n, W)), np.zeros((n, W)), r1, r2, np.sin(phi), np.cos(phi), x0,
                  np.zeros(n, dtype=int))
    y, Jp, Jx = I._jac_sim(truth, x0, w, b.m, b.L, b.g, T, True)
    return b, truth, w, y, Jp, Jx


def measure(y, rng):
    """The bench's encoder: round to whole counts after one count of Gaussian dither."""
    return np.round(y / RES + rng.standard_normal(y.shape)) * RES


def first_order(eps, Jp, Jx):
    """The fit's error to first order in the noise (start states profiled out), and its jackknife
    half-widths and model-based standard errors."""
    nW = eps.shape[0] // 2
    sig = (np.sqrt(np.mean(eps[:nW] ** 2)), np.sqrt(np.mean(eps[nW:] ** 2)))
    Hw, sw = I._blocks(eps, Jp, Jx, sig)
    H = Hw.sum(axis=0)
    e = np.linalg.solve(H, sw.sum(axis=0))
    ci = I.jackknife_ci(Hw, sw - np.einsum("nij,j->ni", Hw, e))   # the scores at the estimate
    return e, ci, np.sqrt(np.diag(np.linalg.inv(H)))


def test_the_fit_error_is_the_first_order_projection_of_the_noise(bench):
    """The Gauss-Newton fit from the truth lands where the first-order formula says (within 5 % of a
    standard error): the Monte Carlo below is about the real fitter."""
    b, truth, w, y, Jp, Jx = bench
    rng = np.random.default_rng(5)
    Y = measure(y, rng)
    nW = y.shape[0] // 2
    wm = I.Windows(Y[:nW].T.copy(), Y[nW:].T.copy(), w.r1, w.r2, w.sphi, w.cphi, w.x0, w.log)
    fit = I.oe_fit(wm, truth, b.m, b.L, b.g, T)
    e, ci, se = first_order(Y - y, Jp, Jx)
    assert fit.converged
    assert np.all(np.abs((fit.values - truth) - e) < 0.05 * se), ((fit.values - truth) / se, e / se)
    assert np.allclose(fit.ci95, ci, rtol=0.05)


def test_intervals_cover_at_their_level_over_noise_draws(bench):
    """Seeded, 300 draws of the encoder noise: the model-based standard error is the spread of the
    error (within 12 %), and the 95 % jackknife intervals cover every constant in 92-99.5 % of the
    draws: not too narrow (the claim) and not so wide they say nothing."""
    b, truth, w, y, Jp, Jx = bench
    rng = np.random.default_rng(11)
    errs, cis, ses = [], [], []
    for _ in range(300):
        e, ci, se = first_order(measure(y, rng) - y, Jp, Jx)
        errs.append(e), cis.append(ci), ses.append(se)
    errs, cis, ses = map(np.array, (errs, cis, ses))
    spread = np.std(errs / ses, axis=0)
    covered = np.mean(np.abs(errs) <= cis, axis=0)
    assert np.all(np.abs(spread - 1) < 0.12), dict(zip(I.PARAMS, spread.round(3)))
    assert np.all((covered >= 0.92) & (covered <= 0.995)), dict(zip(I.PARAMS, covered))
