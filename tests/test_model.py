"""Plant model against eq. (10) and the SPEC §1 checks."""

import math

import numpy as np
import pytest

from tdfh_rt.control.model import (Plant, PlantParams, accel, admissible_phi, det_K, linearize,
                           steady_input)

P = PlantParams()


def test_det_k_formula_and_admissible_interval():
    for phi in np.linspace(-1.7, 1.3, 13):
        assert det_K(P, phi) == pytest.approx(-0.40590 * math.cos(phi) + 0.09841 * math.sin(phi),
                                              abs=1e-4)
    lo, hi = admissible_phi(P)
    # the paper's (-1.808, 1.333), truncated in print
    assert lo == pytest.approx(-1.80865, abs=1e-3)
    assert hi == pytest.approx(1.33295, abs=1e-3)
    assert abs(det_K(P, lo)) < 1e-12 and abs(det_K(P, hi)) < 1e-12
    # K is invertible strictly inside
    assert all(det_K(P, phi) < 0 for phi in np.linspace(lo + 1e-3, hi - 1e-3, 200))


def test_steady_state_at_theta_zero():
    u1, u2 = steady_input(P, 0.0)
    assert u1 == pytest.approx(2.0731, abs=1e-4)
    assert u2 == pytest.approx(0.5822, abs=1e-4)
    # both rotors positive: the tail rotor balances the main rotor's reaction torque
    assert u1 > 0 and u2 > 0
    thdd, psdd = accel(P, 0.0, 0.0, 0.0, u1, u2, 0.0)
    assert abs(thdd) < 1e-12 and abs(psdd) < 1e-12


def test_accel_matches_matrix_form_of_eq10():
    rng = np.random.default_rng(3)
    for _ in range(50):
        th, thd, psd, u1, u2, phi = rng.uniform(-1, 1, 6) * [1.2, 3, 3, 6, 6, 1]
        mL2 = P.m * P.L ** 2
        D = np.diag([P.J_theta + mL2, P.J_psi + mL2 * math.cos(th) ** 2])
        Cqd = mL2 * math.sin(th) * math.cos(th) * np.array([psd ** 2, -2 * thd * psd])
        Bqd = np.array([P.B_theta * thd, P.B_psi * psd])
        g = np.array([P.m * P.g * P.L * math.cos(th), 0.0])
        K = np.array([[P.k_tt, P.k_pp * math.sin(phi) + P.k_tp * math.cos(phi)],
                      [P.k_pt, P.k_pp * math.cos(phi) + P.k_tp * math.sin(phi)]])
        qdd = np.linalg.solve(D, K @ [u1, u2] - Cqd - Bqd - g)
        assert np.allclose(accel(P, th, thd, psd, u1, u2, phi), qdd, rtol=1e-12, atol=1e-12)


def test_rk4_is_fourth_order_and_holds_equilibrium():
    u1, u2 = steady_input(P, 0.3)
    pl = Plant(P, 0.3, 0.1)
    for _ in range(1000):
        pl.step(u1, u2, 0.0, 1e-3)
    assert pl.th == pytest.approx(0.3, abs=1e-12) and pl.ps == pytest.approx(0.1, abs=1e-12)

    def run(h, t_end=0.5):
        pl = Plant(P, -0.2, 0.0)
        for _ in range(int(round(t_end / h))):
            pl.step(2.5, 0.9, 0.2, h)
        return np.array([pl.th, pl.ps, pl.thd, pl.psd])
    ref = run(1e-4)
    err1 = np.max(np.abs(run(1e-2) - ref))
    err2 = np.max(np.abs(run(5e-3) - ref))
    assert 12 < err1 / err2 < 20  # 2^4 = 16


def test_inelastic_stops():
    pl = Plant(P, -0.9, 0.0, stops=True)
    for _ in range(2000):  # zero command: gravity pushes nose down onto the stop
        pl.step(0.0, 0.0, 0.0, 1e-3)
    assert pl.th == -0.9 and pl.thd == 0.0
    pl.reset(0.85, 0.0)
    for _ in range(2000):  # full throttle pushes it up into the upper stop
        pl.step(6.0, 0.0, 0.0, 1e-3)
    assert pl.th == 0.9 and pl.thd == 0.0
    free = Plant(P, -0.9, 0.0, stops=False)
    for _ in range(100):
        free.step(0.0, 0.0, 0.0, 1e-3)
    assert free.th < -0.9


def test_linearization_matches_finite_differences():
    for th0 in (0.0, 0.4):
        A, B = linearize(P, th0)
        u0 = steady_input(P, th0)
        x0 = np.array([th0, 0.0, 0.0, 0.0])

        def f(x, u):
            a = accel(P, x[0], x[2], x[3], u[0], u[1], 0.0)
            return np.array([x[2], x[3], a[0], a[1]])
        h = 1e-6
        Afd = np.column_stack([(f(x0 + h * e, u0) - f(x0 - h * e, u0)) / (2 * h) for e in np.eye(4)])
        Bfd = np.column_stack([(f(x0, np.add(u0, h * e)) - f(x0, np.subtract(u0, h * e))) / (2 * h)
                               for e in np.eye(2)])
        assert np.allclose(A, Afd, atol=1e-6) and np.allclose(B, Bfd, atol=1e-6)
