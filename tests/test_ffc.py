"""FFC against (35), (38), the erratum on (37) and the discrete pole mapping (SPEC §2)."""

import numpy as np
import pytest
import scipy.signal

from tdfh_rt.config import PITCH_POLES, YAW_POLES
from tdfh_rt.control.ffc import (FFC, AxisDesign, FFCAxis, attenuation, continuous_ss, discrete_coefficients,
                         gains_from_poles, nominal_closed_loop, poles_from_gains)
from tdfh_rt.control.model import PlantParams, steady_input

T = 1e-3
PITCH = [complex(a, b) for a, b in PITCH_POLES]
YAW = [complex(a, b) for a, b in YAW_POLES]
DESIGNS = {
    1: [-43.28, -0.74, -0.48 + 2.17j, -0.48 - 2.17j],
    2: [-20.0, -3.0, -1.0 + 2.0j, -1.0 - 2.0j, -5.0],
    3: [-30.0, -2.0 + 1.0j, -2.0 - 1.0j, -4.0, -6.0 + 3.0j, -6.0 - 3.0j],
}


def test_gains_of_table2():
    k = gains_from_poles(PITCH)
    assert k == pytest.approx([158.19194896, 248.174098, 79.2257, 44.98], rel=1e-9)
    assert np.sort_complex(poles_from_gains(k)) == pytest.approx(np.sort_complex(PITCH), rel=1e-9)
    with pytest.raises(ValueError):
        gains_from_poles([-1, -2, -1 + 1j, -3])  # unpaired complex pole


@pytest.mark.parametrize("m", [1, 2, 3])
def test_a_realization_transfer_function_equals_35(m):
    k = gains_from_poles(DESIGNS[m])
    A, B, C, D = continuous_ss(k, m)
    w = np.logspace(-2, 3, 60)
    _, h_ss = scipy.signal.freqresp(scipy.signal.StateSpace(A, B, C, D), w)
    s = 1j * w
    num = sum(k[j] * s ** j for j in range(m + 2))
    h_35 = -num / (s ** m * (s + k[m + 2]))
    assert np.allclose(h_ss, h_35, rtol=1e-9)


@pytest.mark.parametrize("m", [1, 2, 3])
def test_continuous_closed_loop_has_design_poles(m):
    """The realization in the loop e'' = e_v gives the characteristic polynomial (28)."""
    k = gains_from_poles(DESIGNS[m])
    A, B, C, D = continuous_ss(k, m)
    n = m + 1
    Acl = np.zeros((2 + n, 2 + n))
    Acl[0, 1] = 1
    Acl[1, 0] = D[0, 0]
    Acl[1, 2:] = C[0]
    Acl[2:, 0] = B[:, 0]
    Acl[2:, 2:] = A
    assert np.sort_complex(np.linalg.eigvals(Acl)) == pytest.approx(np.sort_complex(DESIGNS[m]), rel=1e-6)


@pytest.mark.parametrize("poles", [PITCH, YAW, DESIGNS[2], DESIGNS[3]])
def test_b_discrete_loop_poles_are_exp_sT(poles):
    c, alpha = discrete_coefficients(poles, T)
    Acl, _, _ = nominal_closed_loop(c, alpha, T)
    z = np.linalg.eigvals(Acl)
    target = np.exp(np.asarray(poles) * T)
    for zt in target:
        assert np.min(np.abs(z - zt)) / abs(zt) < 1e-4
    # the realization used in the loop (FFCAxis.step) is the same system: simulate it
    axis = FFCAxis(AxisDesign.from_poles(poles, T))
    x = np.zeros(Acl.shape[0]); x[0] = 0.01
    e, ed = 0.01, 0.0
    for _ in range(500):
        ev = axis.step(e)
        e, ed = e + T * ed + 0.5 * T * T * ev, ed + T * ev
        x = Acl @ x
    assert e == pytest.approx(x[0], rel=1e-9, abs=1e-15)


def test_discrete_coefficients_tend_to_continuous_gains():
    k = gains_from_poles(PITCH)
    c, alpha = discrete_coefficients(PITCH, 1e-6)
    assert c == pytest.approx(k[:3], rel=1e-3)
    assert alpha == pytest.approx(k[3], rel=1e-3)


@pytest.mark.parametrize("poles,unstable", [(PITCH, 0.75 + 12.1j), (YAW, 0.61 + 5.38j)])
def test_c_printed_sign_of_37_is_unstable(poles, unstable):
    k = gains_from_poles(poles)
    A, B, C, D = continuous_ss(k, 1, sign_37=-1.0)
    Acl = np.zeros((4, 4))
    Acl[0, 1] = 1
    Acl[1, 0] = D[0, 0]
    Acl[1, 2:] = C[0]
    Acl[2:, 0] = B[:, 0]
    Acl[2:, 2:] = A
    eig = np.linalg.eigvals(Acl)
    assert np.max(eig.real) > 0  # unstable as printed
    assert np.min(np.abs(eig - unstable)) < 0.05  # the SPEC quotes them to 2-3 digits


@pytest.mark.parametrize("poles", [PITCH, YAW])
def test_d_xi_to_e_follows_38(poles):
    c, alpha = discrete_coefficients(poles, T)
    Acl, Bcl, Ccl = nominal_closed_loop(c, alpha, T)
    k = gains_from_poles(poles)
    w = np.logspace(-2, 2, 40)  # well below Nyquist (3142 rad/s)
    z = np.exp(1j * w * T)
    n = Acl.shape[0]
    h_d = np.array([(Ccl @ np.linalg.solve(zi * np.eye(n) - Acl, Bcl))[0, 0] for zi in z])
    h_38 = attenuation(k, 1, w)
    assert np.allclose(np.abs(h_d), np.abs(h_38), rtol=2e-2)
    # attenuation at both ends, as the paper says of Fig. 3
    assert abs(h_38[0]) < 1e-2 and abs(h_38[-1]) < 1e-2
    assert np.max(np.abs(h_38)) > 10 * max(abs(h_38[0]), abs(h_38[-1]))


def test_high_gain_form_39():
    k = gains_from_poles(PITCH)
    w = np.array([1.0])
    assert attenuation(k, 1, w, eps=1.0) == pytest.approx(attenuation(k, 1, w))
    s = 1j
    eps = 0.1
    expect = s * (s + k[3] / eps) / (s ** 4 + (k[3] * s ** 3 + k[2] * s ** 2 + k[1] * s + k[0]) / eps)
    assert attenuation(k, 1, w, eps=eps)[0] == pytest.approx(expect)


def test_ffc_two_axis_inversion_holds_equilibrium_and_resets():
    p = PlantParams()
    ffc = FFC(p, AxisDesign.from_poles(PITCH, T), AxisDesign.from_poles(YAW, T))
    # at the reference with zero states the command is the exact holding input u = K0^-1 g
    ffc.step(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert (ffc.u_theta, ffc.u_psi) == pytest.approx(steady_input(p, 0.0), rel=1e-12)
    ffc.step(0.1, -0.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert any(x != 0.0 for x in ffc.internal_states())
    ffc.reset()
    assert all(x == 0.0 for x in ffc.internal_states())
    ffc.step(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert (ffc.u_theta, ffc.u_psi) == pytest.approx(steady_input(p, 0.0), rel=1e-12)


def test_ffc_saturation_and_phi_known():
    p = PlantParams()
    ffc = FFC(p, AxisDesign.from_poles(PITCH, T), AxisDesign.from_poles(YAW, T), u_max=3.0)
    ffc.step(-0.5, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert ffc.u_theta == 3.0 and ffc.u_theta_raw > 3.0
    known = FFC(p, AxisDesign.from_poles(PITCH, T), AxisDesign.from_poles(YAW, T), phi_known=True)
    known.step(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.4)
    assert (known.u_theta, known.u_psi) == pytest.approx(steady_input(p, 0.0, 0.4), rel=1e-12)
    nan = FFC(p, AxisDesign.from_poles(PITCH, T), AxisDesign.from_poles(YAW, T))
    nan.step(float("nan"), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert nan.u_theta != nan.u_theta  # NaN propagates for the supervisor to catch
