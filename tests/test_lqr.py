"""LQR baseline: the eq. (41) erratum, our ARE design, and the discrete loop as implemented."""

import numpy as np
import pytest
import scipy.linalg

from tdfh_rt.config import LQR_Q, LQR_R
from tdfh_rt.control.lqr import (LQR, PAPER_K, PAPER_K_AS_PRINTED, augmented_linearization, closed_loop_eigs,
                         design_lqr, discrete_closed_loop)
from tdfh_rt.control.model import PlantParams, steady_input

P = PlantParams()


def test_printed_41_is_unstable_and_corrected_is_stable():
    eig = closed_loop_eigs(P, PAPER_K_AS_PRINTED)
    assert np.max(eig.real) == pytest.approx(0.0519, abs=1e-3)
    eig = closed_loop_eigs(P, PAPER_K)
    assert np.max(eig.real) <= -0.054 + 1e-3


def test_our_lqr_solves_the_are_and_is_stable():
    K = design_lqr(P, LQR_Q, LQR_R)
    A, B = augmented_linearization(P)
    Q, R = np.diag(LQR_Q), np.diag(LQR_R)
    Pm = scipy.linalg.solve_continuous_are(A, B, Q, R)
    # the ARE residual and the gain definition
    assert np.allclose(A.T @ Pm + Pm @ A - Pm @ B @ np.linalg.solve(R, B.T) @ Pm + Q, 0, atol=1e-7)
    assert np.allclose(K, np.linalg.solve(R, B.T @ Pm))
    assert np.max(closed_loop_eigs(P, K).real) < 0


@pytest.mark.parametrize("K", [PAPER_K, "ours"])
def test_discrete_loop_with_velocity_filter_is_stable(K):
    if K == "ours":
        K = design_lqr(P, LQR_Q, LQR_R)
    F = discrete_closed_loop(P, K, 1e-3, 100.0)
    assert np.max(np.abs(np.linalg.eigvals(F))) < 1.0


def test_implementation_matches_discrete_linear_model():
    """LQR.step on the linearized sampled plant reproduces discrete_closed_loop's trajectory."""
    K = np.asarray(PAPER_K)
    T = 1e-3
    F = discrete_closed_loop(P, K, T, 100.0)
    from tdfh_rt.control.model import linearize
    A4, B4 = linearize(P, 0.0)
    Ad = scipy.linalg.expm(A4 * T)
    M = np.zeros((6, 6)); M[:4, :4] = A4 * T; M[:4, 4:] = B4 * T
    Bd = scipy.linalg.expm(M)[:4, 4:]
    ctrl = LQR(P, K, T, deriv_cutoff=100.0, u_min=-1e9, u_max=1e9)
    x = np.array([0.01, -0.02, 0.0, 0.0])
    xs = np.concatenate([x, [0, 0], x[:2], [0, 0]])
    ug = np.array(steady_input(P, 0.0))
    for _ in range(300):
        # the linear model has no gravity: feed theta = 0 to the feed-forward, deviations elsewhere
        ctrl._g1 = ctrl._g2 = 0.0
        ctrl.step(x[0], x[1], 0, 0, 0, 0, 0, 0, 0)
        x = Ad @ x + Bd @ np.array([ctrl.u_theta, ctrl.u_psi])
        xs = F @ xs
    assert np.allclose(x, xs[:4], atol=1e-12)
    assert ug.shape == (2,)


def test_lqr_reset_and_gravity_feedforward():
    ctrl = LQR(P, PAPER_K, 1e-3)
    ctrl.step(0.0, 0.0, 0, 0, 0, 0, 0, 0, 0)
    assert (ctrl.u_theta, ctrl.u_psi) == pytest.approx(steady_input(P, 0.0), rel=1e-12)
    ctrl.step(0.2, 0.1, 0, 0, 0, 0, 0, 0, 0)
    assert any(s != 0 for s in ctrl.internal_states())
    ctrl.reset()
    assert all(s == 0 for s in ctrl.internal_states())
