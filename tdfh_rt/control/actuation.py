"""Actuation mapping (SPEC §6): rotor command U -> ESC pulse, and the phi tilt servo.

- ESC: 50 Hz frames, duty 4-10 % (800-2000 us); ``pulse_us = round(800 + 200 clamp(U, 0, 6))``.
  800 us is the zero command, the only value sent while disarmed, arming or in failsafe; the signal is
  never switched off.
- Servo: ``pulse = center_us + phi * us_per_rad`` after clamping phi to the configured limits (well
  inside the admissible interval of det K) and limiting its slew rate.

All functions here are pure and real-time side unless marked otherwise.
"""

from __future__ import annotations

import math

ESC_ZERO_US = 800
ESC_MAX_US = 2000
ESC_US_PER_PCT = 200.0
U_MAX = 6.0


def pulse_us(u: float) -> int:
    """ESC pulse width for command U (% PWM above the zero). NaN and U <= 0 give 800. Real-time side."""
    if not u > 0.0:          # also catches NaN
        return ESC_ZERO_US
    if u > U_MAX:
        u = U_MAX
    return int(round(ESC_ZERO_US + ESC_US_PER_PCT * u))


def pulse_to_u(pulse: int) -> float:
    """The command an ESC pulse carries: (pulse - 800) / 200. Real-time side."""
    return (pulse - ESC_ZERO_US) / ESC_US_PER_PCT


class Servo:
    """The phi tilt servo: clamp, slew limit, and pulse. ``step`` is real-time side.

    ``slew`` is in rad/s; 0 means no slew limit. The slew limiter starts at phi = 0 (servo centred),
    which is also where the MCU puts it on watchdog or e-stop.
    """

    __slots__ = ("center_us", "us_per_rad", "phi_min", "phi_max", "max_step", "phi", "pulse")

    def __init__(self, center_us: float = 1500.0, us_per_rad: float = 636.6, phi_min: float = -0.8,
                 phi_max: float = 0.8, slew: float = 0.0, T: float = 1e-3) -> None:
        if not phi_min < 0.0 < phi_max:
            raise ValueError("servo limits must bracket phi = 0")
        self.center_us = center_us
        self.us_per_rad = us_per_rad
        self.phi_min = phi_min
        self.phi_max = phi_max
        self.max_step = slew * T if slew > 0.0 else math.inf
        self.reset()

    def reset(self) -> None:
        """Centre the servo (lifecycle side, and the failsafe value)."""
        self.phi = 0.0
        self.pulse = int(round(self.center_us))

    def step(self, target: float) -> float:
        """Move towards ``target`` within limits and slew; returns the commanded phi. Real-time side."""
        if not target == target:  # NaN: hold centre
            target = 0.0
        if target < self.phi_min:
            target = self.phi_min
        elif target > self.phi_max:
            target = self.phi_max
        d = target - self.phi
        m = self.max_step
        if d > m:
            d = m
        elif d < -m:
            d = -m
        phi = self.phi + d
        self.phi = phi
        self.pulse = int(round(self.center_us + phi * self.us_per_rad))
        return phi


def servo_from_config(cfg) -> Servo:
    """Lifecycle side."""
    s = cfg.servo
    return Servo(center_us=s.center_us, us_per_rad=s.us_per_rad, phi_min=s.phi_min, phi_max=s.phi_max,
                 slew=s.slew, T=cfg.loop.period)
