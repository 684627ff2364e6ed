"""The emulator's plant: eq. (10) of the paper, with the hardware's imperfections, in MCU terms
(pulse widths in, encoder counts out).

- ESC input sampling: each ESC takes the latest pulse once per frame (50 Hz: every 20 ticks);
  U = (pulse - 800) / 200.
- Rotor lag: first-order thrust lag (``rotor_lag`` s).
- Servo: takes the latest pulse once per frame too, phi = (pulse - center_us) / us_per_rad, and moves
  there at most ``servo_slew`` rad/s (0 = instantly). A stuck servo stays where it is.
- Encoders: counts = round(sign (angle - zero_angle) cpr / 2 pi + noise), the noise Gaussian in
  counts; free-running int32 on the wire. A frozen encoder repeats its last counts; an
  out-of-envelope fault makes the pitch encoder read a fixed angle outside the stops.
- The pitch end stops are always on (SPEC section 1: on for the sim backend and the HIL).

``sense``, ``actuate`` and ``advance`` run once per 1 ms tick of the emulator: scalar code.
"""

from __future__ import annotations

import math
import random

from tdfh_rt.control.model import Plant

TWO_PI = 2.0 * math.pi


class HilPlant:
    def __init__(self, cfg, scenario, *, T: float = 1e-3, rotor_lag: float = 0.05, esc_period_ticks: int = 20,
                 servo_period_ticks: int = 20, servo_slew: float = 5.0, noise_counts: float = 1.0,
                 pitch_cpr: int | None = None, yaw_cpr: int | None = None, seed: int = 0) -> None:
        pl = cfg.plant
        self.T = T
        self.plant = Plant(pl.params(), scenario.theta0, scenario.psi0, stops=True,
                           theta_min=pl.theta_min, theta_max=pl.theta_max)
        self.lag_beta = (1.0 - math.exp(-T / rotor_lag)) if rotor_lag > 0.0 else 1.0
        self.esc_period = max(1, esc_period_ticks)
        self.servo_period = max(1, servo_period_ticks)
        self.servo_step = servo_slew * T if servo_slew > 0.0 else math.inf
        self.noise = noise_counts
        enc = cfg.encoder
        self.pitch_cpr = pitch_cpr or enc.pitch.counts_per_rev
        self.yaw_cpr = yaw_cpr or enc.yaw.counts_per_rev
        self._kp = enc.pitch.sign * self.pitch_cpr / TWO_PI
        self._ky = enc.yaw.sign * self.yaw_cpr / TWO_PI
        self._zp = enc.pitch.zero_angle
        self._zy = enc.yaw.zero_angle
        self.center_us = cfg.servo.center_us
        self.us_per_rad = cfg.servo.us_per_rad
        self.rng = random.Random(seed)
        self.k = 0
        self.esc1 = self.esc2 = 0.0
        self.thrust1 = self.thrust2 = 0.0
        self.servo_target = 0.0
        self.phi = 0.0
        self.frozen = False
        self.servo_stuck = False
        self.envelope: float | None = None
        self.pc = self.yc = 0

    def counts_of(self, theta: float, psi: float) -> tuple[int, int]:
        return (int(round(self._kp * (theta - self._zp))), int(round(self._ky * (psi - self._zy))))

    def sense(self) -> tuple[int, int]:
        """The encoder counts now. Real-time side of the emulator."""
        if self.frozen:
            return self.pc, self.yc
        p = self.plant
        n1 = self.rng.gauss(0.0, self.noise) if self.noise > 0.0 else 0.0
        n2 = self.rng.gauss(0.0, self.noise) if self.noise > 0.0 else 0.0
        th = p.th if self.envelope is None else self.envelope
        self.pc = int(round(self._kp * (th - self._zp) + n1))
        self.yc = int(round(self._ky * (p.ps - self._zy) + n2))
        return self.pc, self.yc

    def actuate(self, mr_us: int, tr_us: int, servo_us: int) -> None:
        """The MCU's outputs for this tick; the ESCs and the servo sample them once per frame."""
        k = self.k
        if k % self.esc_period == 0:
            self.esc1 = (mr_us - 800) / 200.0
            self.esc2 = (tr_us - 800) / 200.0
        if k % self.servo_period == 0:
            self.servo_target = (servo_us - self.center_us) / self.us_per_rad
        b = self.lag_beta
        self.thrust1 += b * (self.esc1 - self.thrust1)
        self.thrust2 += b * (self.esc2 - self.thrust2)
        if not self.servo_stuck:
            d = self.servo_target - self.phi
            m = self.servo_step
            if d > m:
                d = m
            elif d < -m:
                d = -m
            self.phi += d

    def advance(self) -> None:
        self.plant.step(self.thrust1, self.thrust2, self.phi, self.T)
        self.k += 1
