"""Plant model of the two-degrees-of-freedom helicopter, eq. (10) of the paper.

    D(q) q'' + C(q, q') q' + B q' + g(q) = K(phi) u

with q = (theta, psi), u = (U_theta, U_psi) in % PWM above the ESC zero and phi the tail-rotor tilt.
Everything here is pure: no I/O, no clock, no config reads. ``PlantParams`` is built from the config by
the caller.

The scalar functions (``accel``, ``Plant.step``) are used on the real-time side of the in-process
simulated plant; ``linearize`` (numpy, imported when called) is for design and analysis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

GRAVITY = 9.81


@dataclass(frozen=True, slots=True)
class PlantParams:
    """Physical constants of the bench (Table 1 defaults)."""

    L: float = 0.164
    m: float = 1.03
    J_theta: float = 0.09359
    J_psi: float = 0.0947
    B_theta: float = 0.01
    B_psi: float = 1.0
    k_tt: float = 0.7901
    k_pt: float = 0.1426
    k_pp: float = -0.5078
    k_tp: float = 0.0329
    g: float = GRAVITY

    @property
    def mL2(self) -> float:
        return self.m * self.L * self.L

    @property
    def mgL(self) -> float:
        return self.m * self.g * self.L

    def scaled(self, **factors: float) -> "PlantParams":
        """Return a copy with the named parameters multiplied by the given factors."""
        values = {f: getattr(self, f) * factors.get(f, 1.0) for f in self.__dataclass_fields__}
        return PlantParams(**values)


def K_matrix(p: PlantParams, phi: float) -> tuple[float, float, float, float]:
    """K(phi) as (k11, k12, k21, k22), row-major. Real-time side: scalar, no allocation beyond the tuple."""
    s = math.sin(phi)
    c = math.cos(phi)
    return (p.k_tt, p.k_pp * s + p.k_tp * c, p.k_pt, p.k_pp * c + p.k_tp * s)


def det_K(p: PlantParams, phi: float) -> float:
    k11, k12, k21, k22 = K_matrix(p, phi)
    return k11 * k22 - k12 * k21


def admissible_phi(p: PlantParams) -> tuple[float, float]:
    """The open interval of phi around 0 on which K(phi) is invertible.

    det K(phi) = a cos(phi) + b sin(phi) with a = k_tt k_pp - k_pt k_tp and b = k_tt k_tp - k_pt k_pp.
    Its zeros are phi = atan2(-a, b) + n pi; we return the two that bracket phi = 0.
    """
    a = p.k_tt * p.k_pp - p.k_pt * p.k_tp
    b = p.k_tt * p.k_tp - p.k_pt * p.k_pp
    if a == 0.0:
        raise ValueError("det K(0) = 0: the plant is not flat at phi = 0")
    root = math.atan(-a / b) if b != 0.0 else math.pi / 2
    # roots are root + n*pi; pick the smallest positive and the largest negative
    hi = root % math.pi
    if hi == 0.0:
        hi = math.pi
    lo = hi - math.pi
    return (lo, hi)


def steady_input(p: PlantParams, theta: float, phi: float = 0.0) -> tuple[float, float]:
    """The rotor command that holds the plant at rest at pitch ``theta``: u = K(phi)^-1 [mgL cos theta, 0]."""
    k11, k12, k21, k22 = K_matrix(p, phi)
    det = k11 * k22 - k12 * k21
    w1 = p.mgL * math.cos(theta)
    return (k22 * w1 / det, -k21 * w1 / det)


def accel(p: PlantParams, th: float, thd: float, psd: float, u1: float, u2: float,
          phi: float) -> tuple[float, float]:
    """(theta'', psi'') from eq. (10). Real-time side (in-process plant): scalar code."""
    s = math.sin(th)
    c = math.cos(th)
    mL2 = p.m * p.L * p.L
    sp = math.sin(phi)
    cp = math.cos(phi)
    t1 = p.k_tt * u1 + (p.k_pp * sp + p.k_tp * cp) * u2
    t2 = p.k_pt * u1 + (p.k_pp * cp + p.k_tp * sp) * u2
    d11 = p.J_theta + mL2
    d22 = p.J_psi + mL2 * c * c
    thdd = (t1 - mL2 * s * c * psd * psd - p.B_theta * thd - p.m * p.g * p.L * c) / d11
    psdd = (t2 + 2.0 * mL2 * s * c * thd * psd - p.B_psi * psd) / d22
    return thdd, psdd


class Plant:
    """The simulated plant state with a fixed-step RK4 integrator and optional inelastic pitch stops.

    ``step`` is on the real-time side of the in-process simulation: scalar code, inputs held over the
    step (zero-order hold), no allocation beyond Python floats.
    """

    __slots__ = ("p", "th", "ps", "thd", "psd", "stops", "th_min", "th_max",
                 "_mL2", "_d11", "_mgL", "_Bt", "_Bp", "_ktt", "_kpt", "_kpp", "_ktp", "_Jp")

    def __init__(self, p: PlantParams, theta0: float = 0.0, psi0: float = 0.0,
                 stops: bool = False, theta_min: float = -0.9, theta_max: float = 0.9) -> None:
        self.p = p
        self.th = theta0
        self.ps = psi0
        self.thd = 0.0
        self.psd = 0.0
        self.stops = stops
        self.th_min = theta_min
        self.th_max = theta_max
        self._mL2 = p.m * p.L * p.L
        self._d11 = p.J_theta + self._mL2
        self._mgL = p.m * p.g * p.L
        self._Bt = p.B_theta
        self._Bp = p.B_psi
        self._ktt = p.k_tt
        self._kpt = p.k_pt
        self._kpp = p.k_pp
        self._ktp = p.k_tp
        self._Jp = p.J_psi
        if stops:
            self._apply_stops()

    def reset(self, theta0: float, psi0: float) -> None:
        """Put the plant at rest at the given angles (lifecycle side)."""
        self.th = theta0
        self.ps = psi0
        self.thd = 0.0
        self.psd = 0.0
        if self.stops:
            self._apply_stops()

    def _apply_stops(self) -> None:
        """Inelastic end stops: clamp theta and zero the velocity into the stop. Real-time side."""
        if self.th <= self.th_min:
            self.th = self.th_min
            if self.thd < 0.0:
                self.thd = 0.0
        elif self.th >= self.th_max:
            self.th = self.th_max
            if self.thd > 0.0:
                self.thd = 0.0

    def step(self, u1: float, u2: float, phi: float, h: float) -> None:
        """Advance by ``h`` seconds with u and phi held. Real-time side: scalar RK4, inlined dynamics."""
        sp = math.sin(phi)
        cp = math.cos(phi)
        mL2 = self._mL2
        d11 = self._d11
        mgL = self._mgL
        Bt = self._Bt
        Bp = self._Bp
        Jp = self._Jp
        # generalized torques are constant over the step
        t1 = self._ktt * u1 + (self._kpp * sp + self._ktp * cp) * u2
        t2 = self._kpt * u1 + (self._kpp * cp + self._ktp * sp) * u2
        th = self.th
        thd = self.thd
        psd = self.psd

        # stage 1
        s = math.sin(th)
        c = math.cos(th)
        a1 = (t1 - mL2 * s * c * psd * psd - Bt * thd - mgL * c) / d11
        b1 = (t2 + 2.0 * mL2 * s * c * thd * psd - Bp * psd) / (Jp + mL2 * c * c)
        # stage 2
        hh = 0.5 * h
        th2 = th + hh * thd
        thd2 = thd + hh * a1
        psd2 = psd + hh * b1
        s = math.sin(th2)
        c = math.cos(th2)
        a2 = (t1 - mL2 * s * c * psd2 * psd2 - Bt * thd2 - mgL * c) / d11
        b2 = (t2 + 2.0 * mL2 * s * c * thd2 * psd2 - Bp * psd2) / (Jp + mL2 * c * c)
        # stage 3
        th3 = th + hh * thd2
        thd3 = thd + hh * a2
        psd3 = psd + hh * b2
        s = math.sin(th3)
        c = math.cos(th3)
        a3 = (t1 - mL2 * s * c * psd3 * psd3 - Bt * thd3 - mgL * c) / d11
        b3 = (t2 + 2.0 * mL2 * s * c * thd3 * psd3 - Bp * psd3) / (Jp + mL2 * c * c)
        # stage 4
        th4 = th + h * thd3
        thd4 = thd + h * a3
        psd4 = psd + h * b3
        s = math.sin(th4)
        c = math.cos(th4)
        a4 = (t1 - mL2 * s * c * psd4 * psd4 - Bt * thd4 - mgL * c) / d11
        b4 = (t2 + 2.0 * mL2 * s * c * thd4 * psd4 - Bp * psd4) / (Jp + mL2 * c * c)

        h6 = h / 6.0
        self.th = th + h6 * (thd + 2.0 * thd2 + 2.0 * thd3 + thd4)
        self.ps = self.ps + h6 * (psd + 2.0 * psd2 + 2.0 * psd3 + psd4)
        self.thd = thd + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        self.psd = psd + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
        if self.stops:
            self._apply_stops()


def linearize(p: PlantParams, theta0: float = 0.0, phi0: float = 0.0,
              u0: tuple[float, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Linearize eq. (10) at rest at pitch ``theta0`` (velocities zero) with the holding input.

    State x = [theta, psi, theta', psi'], input u = [U_theta, U_psi]. Returns (A, B). Design side.
    """
    import numpy as np  # lazy: design only; the run path imports no numpy (start-up)
    if u0 is None:
        u0 = steady_input(p, theta0, phi0)
    mL2 = p.mL2
    d11 = p.J_theta + mL2
    d22 = p.J_psi + mL2 * math.cos(theta0) ** 2
    k11, k12, k21, k22 = K_matrix(p, phi0)
    A = np.zeros((4, 4))
    A[0, 2] = 1.0
    A[1, 3] = 1.0
    # d/dtheta of -mgL cos(theta)/d11 = mgL sin(theta)/d11 ; Coriolis terms vanish at zero velocity
    A[2, 0] = p.mgL * math.sin(theta0) / d11
    A[2, 2] = -p.B_theta / d11
    # psi'' = (k21 u1 + k22 u2 - B psi')/d22(theta); at rest the torque balance is zero, so d22' drops out
    A[3, 3] = -p.B_psi / d22
    B = np.array([[0.0, 0.0], [0.0, 0.0], [k11 / d11, k12 / d11], [k21 / d22, k22 / d22]])
    return A, B
