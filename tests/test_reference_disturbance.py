"""Rest-to-rest references and the phi disturbance cases (SPEC §4-§5)."""

import math

import numpy as np
import pytest

from tdfh_rt.control.disturbance import case5_frequency, phi_case
from tdfh_rt.control.reference import Move, Reference, poly


def test_polynomial_is_rest_to_rest_and_derivatives_are_exact():
    p0, d0, dd0 = poly(0.0)
    p1, d1, dd1 = poly(1.0)
    assert (p0, d0, dd0) == (0.0, 0.0, 0.0)
    assert p1 == pytest.approx(1.0, abs=1e-12) and abs(d1) < 1e-9 and abs(dd1) < 1e-9
    # p'(tau) = 1260 tau^4 (1 - tau)^5 >= 0: monotonic, but not symmetric (p(1/2) = 0.623)
    for tau in np.linspace(0, 1, 11):
        assert poly(tau)[1] == pytest.approx(1260 * tau ** 4 * (1 - tau) ** 5, abs=1e-12)
    assert poly(0.5)[0] == pytest.approx(0.623046875, abs=1e-12)
    h = 1e-6
    for tau in np.linspace(0.05, 0.95, 19):
        assert poly(tau)[1] == pytest.approx((poly(tau + h)[0] - poly(tau - h)[0]) / (2 * h), rel=1e-6, abs=1e-7)
        assert poly(tau)[2] == pytest.approx((poly(tau + h)[1] - poly(tau - h)[1]) / (2 * h), rel=1e-5, abs=1e-6)  # FD roundoff
    # same as the printed coefficients
    tau = 0.3
    printed = tau ** 5 * (252 - 1050 * tau + 1800 * tau ** 2 - 1575 * tau ** 3 + 700 * tau ** 4 - 126 * tau ** 5)
    assert poly(tau)[0] == pytest.approx(printed, rel=1e-12)


def test_paper_theta_reference():
    r = Reference(-0.8, [Move(46.0, 66.0, 0.2)])
    assert r.at(0.0) == (-0.8, 0.0, 0.0)
    assert r.at(45.999)[0] == -0.8
    assert r.at(56.0)[0] == pytest.approx(-0.8 + 0.623046875, abs=1e-12)
    assert r.at(66.0) == (pytest.approx(0.2), 0.0, 0.0)
    assert r.at(150.0)[0] == pytest.approx(0.2)
    assert r.at(56.0)[1] == pytest.approx(1.0 / 20.0 * poly(0.5)[1])


def test_steps_and_multiple_moves():
    r = Reference(0.0, [Move(10.0, 10.0, 1.0), Move(20.0, 30.0, -1.0)])
    assert r.at(9.99)[0] == 0.0 and r.at(10.0)[0] == 1.0
    assert r.at(25.0)[0] == pytest.approx(1.0 - 2.0 * 0.623046875, abs=1e-12)
    assert r.at(31.0)[0] == pytest.approx(-1.0)
    with pytest.raises(ValueError):
        Reference(0.0, [Move(0.0, 10.0, 1.0), Move(5.0, 12.0, 2.0)])


def test_cases():
    assert all(phi_case(1)(t) == 0.0 for t in (0, 50, 149))
    c2 = phi_case(2)
    assert [c2(t) for t in (0, 29.9, 30, 49.9, 50, 70, 90, 110, 149)] == [0, 0, 0.3, 0.3, -0.3, 0.5, -0.5, 0, 0]
    assert phi_case(3)(math.pi / 2) == pytest.approx(0.6)
    assert phi_case(4)(math.pi / 2) == pytest.approx(0.2)
    c5 = phi_case(5)
    assert c5(10.0) == pytest.approx(0.6 * math.sin(0.2 * 16 * math.sin(0.05 * 16)))
    t = np.linspace(0, 150, 15001)
    f = np.array([case5_frequency(x) for x in t])
    # passes through zero near 30 s and 90 s; 1.26 rad/s at 120 s, and its maximum, 1.317 rad/s,
    # comes a little later, at 125.6 s (docs/control.md)
    assert 25 < t[np.argmin(f[t < 60])] < 35
    assert 85 < t[60 * 100 + np.argmin(f[(t >= 60) & (t < 110)])] < 95
    assert case5_frequency(120.0) == pytest.approx(1.26, abs=0.01)
    assert f.max() == pytest.approx(1.317, abs=0.002) and 124 < t[np.argmax(f)] < 127
    # the instantaneous frequency is the derivative of the phase
    u = t + 6
    phase = 0.2 * u * np.sin(0.05 * u)
    assert np.allclose(np.abs(np.gradient(phase, t))[1:-1], f[1:-1], atol=1e-6)
    with pytest.raises(ValueError):
        phi_case(6)
