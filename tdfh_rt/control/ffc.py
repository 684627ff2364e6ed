"""Flat filtering controller (FFC), eqs. (16)-(38), as a discrete compensation network.

Per axis the compensation network (35) of extended-state order m, realized with the eta chain (36)
and the corrected output sign of (37), discretized by pole placement in the delta operator so that
the sampled nominal loop has its poles exactly at exp(s_i T). Design functions use numpy;
``FFCAxis.step`` and ``FFC.step`` are real-time side: scalar code on preallocated state. See
docs/control.md (section "Flat filtering controller").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from tdfh_rt.control.base import Controller
from tdfh_rt.control.model import K_matrix, PlantParams


# --------------------------------------------------------------------------------------------------
# design side
# --------------------------------------------------------------------------------------------------

def gains_from_poles(poles) -> np.ndarray:
    """k = [k0, ..., k_{n-1}] of the monic polynomial prod(s - p_i) = s^n + k_{n-1} s^{n-1} + ... + k0."""
    import numpy as np  # lazy: design only (a run's design comes from the cache: cached_design)
    poles = np.asarray(poles, dtype=complex)
    c = np.poly(poles)  # highest power first, c[0] == 1
    if np.max(np.abs(c.imag)) > 1e-9 * max(1.0, np.max(np.abs(c.real))):
        raise ValueError("poles do not come in complex-conjugate pairs")
    return c.real[::-1][:-1].copy()


def poles_from_gains(k) -> np.ndarray:
    """Roots of s^n + k_{n-1} s^{n-1} + ... + k0."""
    import numpy as np  # lazy: design only (a run's design comes from the cache: cached_design)
    k = np.asarray(k, dtype=float)
    return np.roots(np.concatenate(([1.0], k[::-1])))


def is_hurwitz(k) -> bool:
    return all(r.real < 0.0 for r in poles_from_gains(k))


def continuous_ss(k, m: int, sign_37: float = 1.0):
    """State space (A, B, C, D) of the continuous compensation network e -> e_v, states eta_1..eta_{m+1}.

    ``sign_37 = -1`` reproduces the sign printed in eq. (37), which is unstable (SPEC erratum).
    """
    import numpy as np  # lazy: design only (a run's design comes from the cache: cached_design)
    k = np.asarray(k, dtype=float)
    if k.shape != (m + 3,):
        raise ValueError(f"need m+3 = {m + 3} gains k0..k{m + 2}, got {k.shape[0]}")
    n = m + 1
    A = np.zeros((n, n))
    for j in range(m):
        A[j, j + 1] = 1.0
    A[m, m] = -k[m + 2]
    B = np.zeros((n, 1))
    B[m, 0] = 1.0
    C = np.zeros((1, n))
    for j in range(m):
        C[0, j] = -k[j]
    C[0, m] = sign_37 * (k[m + 1] * k[m + 2] - k[m])
    D = np.array([[-k[m + 1]]])
    return A, B, C, D


def discrete_coefficients(poles, T: float) -> tuple[np.ndarray, float]:
    """Delta-operator coefficients (c_0..c_{m+1}, alpha) placing the sampled loop's poles at exp(s_i T).

    The ZOH-sampled double integrator is G(delta) = (1 + T delta / 2) / delta^2, so the closed-loop
    characteristic polynomial is delta^{m+2} (delta + alpha) + (1 + T delta/2) N(delta), N = sum c_j delta^j.
    Matching it to prod(delta - (exp(s_i T) - 1)/T) coefficient by coefficient is a forward
    substitution.
    """
    import numpy as np  # lazy: design only (a run's design comes from the cache: cached_design)
    poles = np.asarray(poles, dtype=complex)
    n = poles.shape[0]          # m + 3
    m = n - 3
    if m < 1:
        raise ValueError("need at least 4 poles (m >= 1)")
    deltas = (np.exp(poles * T) - 1.0) / T
    d = gains_from_poles(deltas)  # d[0..n-1], monic of degree n
    c = np.zeros(m + 2)
    half = 0.5 * T
    for p in range(m + 2):
        c[p] = d[p] - (half * c[p - 1] if p >= 1 else 0.0)
    alpha = d[m + 2] - half * c[m + 1]
    return c, float(alpha)


def discrete_ss(c, alpha: float, T: float):
    """(Phi, Gamma, H, J) of the discrete compensator: eta[k+1] = Phi eta + Gamma e, e_v = H eta + J e."""
    import numpy as np  # lazy: design only (a run's design comes from the cache: cached_design)
    c = np.asarray(c, dtype=float)
    m = c.shape[0] - 2
    n = m + 1
    Phi = np.eye(n)
    for j in range(m):
        Phi[j, j + 1] = T
    Phi[m, m] = 1.0 - T * alpha
    Gamma = np.zeros((n, 1))
    Gamma[m, 0] = T
    H = np.zeros((1, n))
    for j in range(m):
        H[0, j] = -c[j]
    H[0, m] = c[m + 1] * alpha - c[m]
    J = np.array([[-c[m + 1]]])
    return Phi, Gamma, H, J


def nominal_closed_loop(c, alpha: float, T: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Discrete closed loop of the ZOH-sampled chain e'' = e_v + xi with the discrete compensator.

    State [e, e', eta_1..eta_{m+1}]; input xi (held like e_v); output e. Returns (Acl, Bcl, Ccl).
    """
    import numpy as np  # lazy: design only (a run's design comes from the cache: cached_design)
    Phi, Gamma, H, J = discrete_ss(c, alpha, T)
    n = Phi.shape[0]
    Ap = np.array([[1.0, T], [0.0, 1.0]])
    Bp = np.array([[0.5 * T * T], [T]])
    Cp = np.array([[1.0, 0.0]])
    Acl = np.zeros((2 + n, 2 + n))
    Acl[:2, :2] = Ap + Bp @ J @ Cp
    Acl[:2, 2:] = Bp @ H
    Acl[2:, :2] = Gamma @ Cp
    Acl[2:, 2:] = Phi
    Bcl = np.zeros((2 + n, 1))
    Bcl[:2] = Bp
    Ccl = np.zeros((1, 2 + n))
    Ccl[0, 0] = 1.0
    return Acl, Bcl, Ccl


def attenuation(k, m: int, w, eps: float = 1.0) -> np.ndarray:
    """|e/xi|(jw) of (38); with eps != 1 the high-gain form (39): every k divided by eps."""
    import numpy as np  # lazy: design only (a run's design comes from the cache: cached_design)
    k = np.asarray(k, dtype=float) / eps
    s = 1j * np.asarray(w, dtype=float)
    num = s ** m * (s + k[m + 2])
    den = s ** (m + 3)
    for j in range(m + 3):
        den = den + k[j] * s ** j
    return num / den


@dataclass(frozen=True)
class AxisDesign:
    """One axis of the FFC: the continuous design (poles, gains) and its discrete realization."""

    m: int
    poles: tuple[complex, ...]
    k: tuple[float, ...]
    c: tuple[float, ...]
    alpha: float
    T: float

    @classmethod
    def from_poles(cls, poles, T: float) -> "AxisDesign":
        poles = tuple(complex(p) for p in poles)
        k = gains_from_poles(poles)
        c, alpha = discrete_coefficients(poles, T)
        return cls(m=len(poles) - 3, poles=poles, k=tuple(float(x) for x in k),
                   c=tuple(float(x) for x in c), alpha=alpha, T=T)

    @classmethod
    def from_gains(cls, k, T: float) -> "AxisDesign":
        return cls.from_poles(poles_from_gains(k), T)


# --------------------------------------------------------------------------------------------------
# real-time side
# --------------------------------------------------------------------------------------------------

class FFCAxis:
    """Discrete compensation network for one axis. ``step`` is real-time side: scalar, no allocation."""

    __slots__ = ("m", "T", "eta", "_c", "_c_top", "_h_top", "_alpha")

    def __init__(self, design: AxisDesign) -> None:
        self.m = design.m
        self.T = design.T
        self._c = list(design.c[: design.m])           # c_0..c_{m-1}
        self._c_top = design.c[design.m + 1]           # c_{m+1}
        self._h_top = design.c[design.m + 1] * design.alpha - design.c[design.m]
        self._alpha = design.alpha
        self.eta = [0.0] * (design.m + 1)

    def reset(self) -> None:
        """Zero the states (lifecycle side, also called on re-arm)."""
        eta = self.eta
        for j in range(len(eta)):
            eta[j] = 0.0

    def step(self, e: float) -> float:
        """Output e_v[k] from e[k], then advance the states to k+1. Real-time side."""
        eta = self.eta
        m = self.m
        T = self.T
        c = self._c
        top = eta[m]
        ev = -self._c_top * e + self._h_top * top
        for j in range(m):        # eta[j] is read before, eta[j + 1] after this j's update
            ev -= c[j] * eta[j]
            eta[j] += T * eta[j + 1]
        eta[m] = top + T * (e - self._alpha * top)
        return ev


class FFC(Controller):
    """Two-axis FFC with the input inversion u = K^-1 [D(q) v + g(q)] (SPEC §2, sign corrected).

    The nominal K(0) is used unless ``phi_known`` is set, in which case K(phi) is inverted with the phi
    passed to ``step``. D(q) and g(q) use the measured theta. U is clamped after the inversion, then
    averaged over ``output_average`` ticks (the output stage of ``Controller``; 1 = off).
    """

    name = "ffc"

    def __init__(self, plant: PlantParams, pitch: AxisDesign, yaw: AxisDesign,
                 u_min: float = 0.0, u_max: float = 6.0, phi_known: bool = False,
                 output_average: int = 1) -> None:
        if pitch.T != yaw.T:
            raise ValueError("pitch and yaw must share the loop period")
        self.pitch = FFCAxis(pitch)
        self.yaw = FFCAxis(yaw)
        #: the designs in use, [pitch, yaw] (``tdfh_rt.control.gains`` reads and replaces them)
        self.designs = [pitch, yaw]
        self.plant = plant
        self.phi_known = phi_known
        self.u_min = u_min
        self.u_max = u_max
        self._mL2 = plant.mL2
        self._d11 = plant.J_theta + plant.mL2
        self._Jp = plant.J_psi
        self._mgL = plant.mgL
        k11, k12, k21, k22 = K_matrix(plant, 0.0)
        det = k11 * k22 - k12 * k21
        self._i11 = k22 / det
        self._i12 = -k12 / det
        self._i21 = -k21 / det
        self._i22 = k11 / det
        self._kpp = plant.k_pp
        self._ktp = plant.k_tp
        self._ktt = plant.k_tt
        self._kpt = plant.k_pt
        self.u_theta = self.u_psi = self.u_theta_raw = self.u_psi_raw = 0.0
        self._init_output(output_average)

    def reset(self) -> None:
        """Zero every state, the output average included (lifecycle side)."""
        self.pitch.reset()
        self.yaw.reset()
        self.u_theta = self.u_psi = self.u_theta_raw = self.u_psi_raw = 0.0
        self._reset_output()

    def step(self, theta: float, psi: float, th_r: float, th_rd: float, th_rdd: float,
             ps_r: float, ps_rd: float, ps_rdd: float, phi: float) -> None:
        """One control tick. Real-time side: scalar code, no allocation beyond floats."""
        v1 = th_rdd + self.pitch.step(theta - th_r)
        v2 = ps_rdd + self.yaw.step(psi - ps_r)
        c = math.cos(theta)
        w1 = self._d11 * v1 + self._mgL * c
        w2 = (self._Jp + self._mL2 * c * c) * v2
        if self.phi_known:
            sp = math.sin(phi)
            cp = math.cos(phi)
            k12 = self._kpp * sp + self._ktp * cp
            k22 = self._kpp * cp + self._ktp * sp
            det = self._ktt * k22 - k12 * self._kpt
            u1 = (k22 * w1 - k12 * w2) / det
            u2 = (self._ktt * w2 - self._kpt * w1) / det
        else:
            u1 = self._i11 * w1 + self._i12 * w2
            u2 = self._i21 * w1 + self._i22 * w2
        self.u_theta_raw = u1
        self.u_psi_raw = u2
        self._output(u1, u2)

    def internal_states(self) -> tuple[float, ...]:
        return tuple(self.pitch.eta) + tuple(self.yaw.eta)

    def export_states(self, rec) -> None:
        """Write eta_1..eta_3 of each axis into rec.x0..x2 (pitch) and x3..x5 (yaw), zero-padded.
        Real-time side."""
        pe = self.pitch.eta
        ye = self.yaw.eta
        rec.x0 = pe[0]
        rec.x1 = pe[1]
        rec.x2 = pe[2] if self.pitch.m > 1 else 0.0
        rec.x3 = ye[0]
        rec.x4 = ye[1]
        rec.x5 = ye[2] if self.yaw.m > 1 else 0.0

    def import_states(self, rec) -> None:
        """eta of each axis from a logged tick's x0..x5, as ``export_states`` wrote them (lifecycle
        side)."""
        for axis, base in ((self.pitch, 0), (self.yaw, 3)):
            if axis.m > 2:
                raise ValueError(f"an axis of order m = {axis.m} has more states than a record holds")
            for j in range(axis.m + 1):
                axis.eta[j] = rec[f"x{base + j}"]
