"""LQR baseline (eq. 41 and our own design), SPEC §3.

State x = [e_theta, e_psi, e_theta', e_psi', int e_theta, int e_psi], u = u_g(theta) - K x with the
gravity feed-forward, the velocities from a filtered difference, the command through the output
stage shared with the FFC (``Controller._output``). Design functions use numpy/scipy; ``LQR.step`` is
real-time side: scalar code. See docs/control.md (section "LQR baseline").
"""

from __future__ import annotations

import math

from tdfh_rt.control.base import Controller
from tdfh_rt.control.model import PlantParams, K_matrix, linearize

#: Eq. (41) as printed, except the last entry: the paper prints +0.5, which makes the linearized loop
#: unstable (real eigenvalue +0.052). The corrected sign is -0.5 (SPEC §3 erratum).
PAPER_K = ((0.95, 0.219, 0.62, 0.025, 0.9, 0.0),
           (2.9, -9.19, 1.412, -0.9, 1.1, -0.5))
PAPER_K_AS_PRINTED = ((0.95, 0.219, 0.62, 0.025, 0.9, 0.0),
                      (2.9, -9.19, 1.412, -0.9, 1.1, 0.5))


def augmented_linearization(p: PlantParams) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) at theta = 0 for x = [e_th, e_ps, e_th', e_ps', int e_th, int e_ps]. Design side."""
    import numpy as np  # lazy: design only; the run path imports no numpy (start-up)
    A4, B4 = linearize(p, 0.0)
    A = np.zeros((6, 6))
    A[:4, :4] = A4
    A[4, 0] = 1.0
    A[5, 1] = 1.0
    B = np.zeros((6, 2))
    B[:4] = B4
    return A, B


def design_lqr(p: PlantParams, Q_diag, R_diag) -> np.ndarray:
    """Continuous LQR gain K (2x6) from the ARE on the linearization at theta = 0. Design side."""
    import numpy as np  # lazy: design only; the run path imports no numpy (start-up)
    A, B = augmented_linearization(p)
    Q = np.diag(np.asarray(Q_diag, dtype=float))
    R = np.diag(np.asarray(R_diag, dtype=float))
    import scipy.linalg  # lazy: scipy, kept off the run path (an FFC run never imports it)
    P = scipy.linalg.solve_continuous_are(A, B, Q, R)
    return np.linalg.solve(R, B.T @ P)


def closed_loop_eigs(p: PlantParams, K) -> np.ndarray:
    """Eigenvalues of A - B K on the linearization (continuous, full state). Design side."""
    import numpy as np  # lazy: design only; the run path imports no numpy (start-up)
    A, B = augmented_linearization(p)
    return np.linalg.eigvals(A - B @ np.asarray(K, dtype=float))


def discrete_closed_loop(p: PlantParams, K, T: float, deriv_cutoff: float) -> np.ndarray:
    """Discrete linearized loop as implemented: ZOH plant, filtered-difference velocities, Euler integrals.

    State [x_plant(4), int(2), q_prev(2), qd_filt(2)] with references at zero. Returns the matrix.
    Design side.
    """
    import numpy as np  # lazy: design only; the run path imports no numpy (start-up)
    A4, B4 = linearize(p, 0.0)
    import scipy.linalg  # lazy: scipy, kept off the run path (an FFC run never imports it)
    Ad = scipy.linalg.expm(A4 * T)
    # ZOH input matrix by the augmented-exponential trick
    M = np.zeros((6, 6))
    M[:4, :4] = A4 * T
    M[:4, 4:] = B4 * T
    Bd = scipy.linalg.expm(M)[:4, 4:]
    K = np.asarray(K, dtype=float)
    a = math.exp(-deriv_cutoff * T)
    b = (1.0 - a) / T
    n = 10
    F = np.zeros((n, n))
    # measured angles y = x[0:2]; velocity estimate used at tick k:
    #   qd[k] = a qd[k-1] + b (y[k] - y_prev[k])
    # so the control at k is u = -K [y, qd_new, z]; express qd_new in terms of the state
    Sy = np.zeros((2, n)); Sy[:, 0:2] = np.eye(2)
    Sz = np.zeros((2, n)); Sz[:, 4:6] = np.eye(2)
    Sprev = np.zeros((2, n)); Sprev[:, 6:8] = np.eye(2)
    Sqd = np.zeros((2, n)); Sqd[:, 8:10] = np.eye(2)
    qd_new = a * Sqd + b * (Sy - Sprev)
    U = -(K[:, 0:2] @ Sy + K[:, 2:4] @ qd_new + K[:, 4:6] @ Sz)
    F[0:4, 0:4] = Ad
    F[0:4, :] += Bd @ U
    F[4:6, :] = Sz + T * Sy
    F[6:8, :] = Sy
    F[8:10, :] = qd_new
    return F


class LQR(Controller):
    """LQR with gravity feed-forward on the measured pitch, and the shared output stage (clamp, then
    ``output_average``). ``step`` is real-time side."""

    name = "lqr"

    def __init__(self, plant: PlantParams, K, T: float, deriv_cutoff: float = 100.0,
                 u_min: float = 0.0, u_max: float = 6.0, name: str = "lqr",
                 gravity_ff: str = "measured", output_average: int = 1) -> None:
        try:
            K = [[float(x) for x in row] for row in K]
        except TypeError:          # a row that is a number, not a sequence
            K = []
        if len(K) != 2 or len(K[0]) != 6 or len(K[1]) != 6:
            raise ValueError("LQR gain must be 2x6")
        self.name = name
        self.K = tuple(tuple(row) for row in K)
        (self._k10, self._k11, self._k12, self._k13, self._k14, self._k15) = self.K[0]
        (self._k20, self._k21, self._k22, self._k23, self._k24, self._k25) = self.K[1]
        self.T = T
        self._a = math.exp(-deriv_cutoff * T)
        self._b = (1.0 - self._a) / T
        k11, k12, k21, k22 = K_matrix(plant, 0.0)
        det = k11 * k22 - k12 * k21
        mgL = plant.mgL
        self._g1 = k22 * mgL / det      # u_g(theta) = (g1, g2) * cos(theta)
        self._g2 = -k21 * mgL / det
        if gravity_ff not in ("measured", "trim"):
            raise ValueError(f"gravity_ff must be 'measured' or 'trim', got {gravity_ff!r}")
        #: 'measured': u_g(theta) on the measured pitch; 'trim': the constant u_g(0) of the
        #: linearization point
        self._ff_measured = gravity_ff == "measured"
        self.u_min = u_min
        self.u_max = u_max
        self._init_output(output_average)
        self.reset()

    def reset(self) -> None:
        """Zero every state, the output average included (lifecycle side). The difference memory is
        seeded on the first step."""
        self.z_th = self.z_ps = 0.0
        self.qd_th = self.qd_ps = 0.0
        self.prev_th = self.prev_ps = 0.0
        self._fresh = True
        self.u_theta = self.u_psi = self.u_theta_raw = self.u_psi_raw = 0.0
        self._reset_output()

    def step(self, theta: float, psi: float, th_r: float, th_rd: float, th_rdd: float,
             ps_r: float, ps_rd: float, ps_rdd: float, phi: float) -> None:
        """One control tick. Real-time side: scalar code."""
        if self._fresh:
            self.prev_th = theta
            self.prev_ps = psi
            self._fresh = False
        a = self._a
        b = self._b
        qd1 = a * self.qd_th + b * (theta - self.prev_th)
        qd2 = a * self.qd_ps + b * (psi - self.prev_ps)
        self.qd_th = qd1
        self.qd_ps = qd2
        self.prev_th = theta
        self.prev_ps = psi
        e1 = theta - th_r
        e2 = psi - ps_r
        ed1 = qd1 - th_rd
        ed2 = qd2 - ps_rd
        z1 = self.z_th
        z2 = self.z_ps
        c = math.cos(theta) if self._ff_measured else 1.0
        u1 = self._g1 * c - (self._k10 * e1 + self._k11 * e2 + self._k12 * ed1 + self._k13 * ed2
                             + self._k14 * z1 + self._k15 * z2)
        u2 = self._g2 * c - (self._k20 * e1 + self._k21 * e2 + self._k22 * ed1 + self._k23 * ed2
                             + self._k24 * z1 + self._k25 * z2)
        T = self.T
        self.z_th = z1 + T * e1
        self.z_ps = z2 + T * e2
        self.u_theta_raw = u1
        self.u_psi_raw = u2
        self._output(u1, u2)

    def internal_states(self) -> tuple[float, ...]:
        return (self.z_th, self.z_ps, self.qd_th, self.qd_ps)

    def export_states(self, rec) -> None:
        """Integral and rate-estimate states into rec.x0..x3 (x4, x5 = 0). Real-time side."""
        rec.x0 = self.z_th
        rec.x1 = self.z_ps
        rec.x2 = self.qd_th
        rec.x3 = self.qd_ps
        rec.x4 = 0.0
        rec.x5 = 0.0

    def import_states(self, rec) -> None:
        """The states from a logged tick's x0..x3 and its measured angles (the difference memory),
        as after that tick's step (lifecycle side)."""
        self.z_th, self.z_ps, self.qd_th, self.qd_ps = rec["x0"], rec["x1"], rec["x2"], rec["x3"]
        self.prev_th = rec["theta"]
        self.prev_ps = rec["psi"]
        self._fresh = False
