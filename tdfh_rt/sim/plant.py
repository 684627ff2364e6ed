"""The simulated bench: the plant of eq. (10) plus the switchable realistic-actuation effects.

Takes the plant parameters and the ``[actuation]`` effects (``esc_hold``, ``rotor_lag``,
``counts_per_rev``, ``noise_counts``, ``input_delay``; each off by default and in ``paper``); gives the
measured sample and the true state tick by tick, the tick counter starting at the first ACTIVE tick.
``sense``, ``actuate`` and ``advance`` are real-time side (the in-process plant runs inside the loop):
scalar code on preallocated state. See docs/control.md (section "Simulated bench").
"""

from __future__ import annotations

import math

from tdfh_rt.control.actuation import ESC_ZERO_US, pulse_to_u, pulse_us
from tdfh_rt.control.model import Plant, PlantParams

NOISE_BLOCK = 8192
TWO_PI = 2.0 * math.pi
__all__ = ["SimBench", "bench_from_config", "pulse_us"]


class SimBench:
    """Plant + actuation + sensing, advanced one loop period at a time."""

    def __init__(self, params: PlantParams, T: float, theta0: float, psi0: float, *,
                 stops: bool, theta_min: float = -0.9, theta_max: float = 0.9,
                 esc_hold: bool = False, esc_period_ticks: int = 20, rotor_lag: float = 0.0,
                 counts_per_rev: int = 0, noise_counts: float = 0.0, input_delay: int = 0,
                 seed: int = 0) -> None:
        self.params = params
        self.T = T
        self.theta0 = theta0
        self.psi0 = psi0
        self.plant = Plant(params, theta0, psi0, stops=stops, theta_min=theta_min,
                           theta_max=theta_max)
        self.esc_hold = esc_hold
        self.esc_period = esc_period_ticks
        self.lag_beta = (1.0 - math.exp(-T / rotor_lag)) if rotor_lag > 0.0 else 1.0
        self.counts_per_rev = counts_per_rev
        res_rev = counts_per_rev if counts_per_rev > 0 else 4096
        self.res = TWO_PI / res_rev
        self.quantize = counts_per_rev > 0
        self.noise = noise_counts
        self.delay = input_delay
        self.seed = seed
        # encoder zeros: pitch powers up on its rest stop, yaw at its start angle
        self.zero_th = theta_min if stops else theta0
        self.zero_ps = psi0
        self.reset()

    def reset(self) -> None:
        """Back to the initial state at rest, tick counter 0 (lifecycle side)."""
        self.plant.reset(self.theta0, self.psi0)
        self.k = 0
        if self.noise > 0.0:
            import numpy as np  # lazy: only encoder noise needs it; imported here, before any tick
            self._rng = np.random.default_rng(self.seed)
        else:
            self._rng = None
        self._noise_buf: list[float] = []
        self._noise_i = 0
        self._queue1 = [0.0] * (self.delay + 1)
        self._queue2 = [0.0] * (self.delay + 1)
        self._qi = 0
        self.cmd1 = self.cmd2 = 0.0       # command after the delay
        self.esc1 = self.esc2 = 0.0       # what the ESC holds (% PWM)
        self.pulse1 = self.pulse2 = ESC_ZERO_US
        self.thrust1 = self.thrust2 = 0.0  # what the rotors produce (% PWM equivalent)
        self.phi = 0.0
        self.th_m = self.ps_m = 0.0

    # ------------------------------------------------------------------ real-time side
    def _refill(self) -> None:
        """Draw the next block of noise (runs once per NOISE_BLOCK ticks)."""
        self._noise_buf = self._rng.standard_normal(2 * NOISE_BLOCK).tolist()
        self._noise_i = 0

    def sense(self) -> None:
        """Measure the current state into ``th_m``/``ps_m``. Real-time side."""
        th = self.plant.th
        ps = self.plant.ps
        if self.noise > 0.0:
            i = self._noise_i
            if i >= len(self._noise_buf):
                self._refill()
                i = 0
            n1 = self._noise_buf[i] * self.noise
            n2 = self._noise_buf[i + 1] * self.noise
            self._noise_i = i + 2
        else:
            n1 = n2 = 0.0
        res = self.res
        if self.quantize:
            self.th_m = self.zero_th + round((th - self.zero_th) / res + n1) * res
            self.ps_m = self.zero_ps + round((ps - self.zero_ps) / res + n2) * res
        elif self.noise > 0.0:
            self.th_m = th + n1 * res
            self.ps_m = ps + n2 * res
        else:
            self.th_m = th
            self.ps_m = ps

    def actuate(self, u1: float, u2: float, phi: float) -> None:
        """Hand the tick's command and tilt to the actuators (delay, ESC hold, lag). Real-time side."""
        if self.delay:
            q1 = self._queue1
            q2 = self._queue2
            i = self._qi
            q1[i] = u1
            q2[i] = u2
            i += 1
            if i > self.delay:
                i = 0
            self._qi = i
            u1 = q1[i]
            u2 = q2[i]
        self.cmd1 = u1
        self.cmd2 = u2
        if self.esc_hold:
            if self.k % self.esc_period == 0:
                p1 = pulse_us(u1)
                p2 = pulse_us(u2)
                self.pulse1 = p1
                self.pulse2 = p2
                self.esc1 = pulse_to_u(p1)
                self.esc2 = pulse_to_u(p2)
        else:
            self.esc1 = u1
            self.esc2 = u2
        b = self.lag_beta
        self.thrust1 += b * (self.esc1 - self.thrust1)
        self.thrust2 += b * (self.esc2 - self.thrust2)
        self.phi = phi

    def advance(self) -> None:
        """Integrate the plant over one period with the actuator outputs held. Real-time side."""
        self.plant.step(self.thrust1, self.thrust2, self.phi, self.T)
        self.k += 1


def bench_from_config(cfg, scenario, seed: int = 0) -> SimBench:
    """Build the simulated bench from a validated Config and ScenarioConfig (lifecycle side)."""
    a = cfg.actuation
    pl = cfg.plant
    return SimBench(pl.params(), cfg.loop.period, scenario.theta0, scenario.psi0,
                    stops=pl.stops, theta_min=pl.theta_min, theta_max=pl.theta_max,
                    esc_hold=a.esc_hold, esc_period_ticks=a.esc_period_ticks,
                    rotor_lag=a.rotor_lag, counts_per_rev=a.counts_per_rev,
                    noise_counts=a.noise_counts, input_delay=a.input_delay, seed=seed)
