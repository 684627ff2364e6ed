"""Rest-to-rest reference trajectories (SPEC §4).

The paper calls it a Bezier polynomial; it is the 10th-order polynomial

    p(tau) = tau^5 (252 - 1050 tau + 1800 tau^2 - 1575 tau^3 + 700 tau^4 - 126 tau^5)

with tau = (t - t_i)/(t_f - t_i) clipped to [0, 1], and q* = gamma_i + (gamma_f - gamma_i) p(tau).
Derivatives are analytic. A reference is a starting value followed by non-overlapping moves; a move
with t_f == t_i is a step.

``Reference.at`` is real-time side: scalar Horner evaluation, no allocation beyond the returned tuple.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


def poly(tau: float) -> tuple[float, float, float]:
    """p(tau), p'(tau), p''(tau) for tau already in [0, 1]. Real-time side."""
    # p = 252 t^5 - 1050 t^6 + 1800 t^7 - 1575 t^8 + 700 t^9 - 126 t^10
    t = tau
    t2 = t * t
    t3 = t2 * t
    t4 = t2 * t2
    inner = 252.0 + t * (-1050.0 + t * (1800.0 + t * (-1575.0 + t * (700.0 - 126.0 * t))))
    d_inner = 1260.0 + t * (-6300.0 + t * (12600.0 + t * (-12600.0 + t * (6300.0 - 1260.0 * t))))
    dd_inner = 5040.0 + t * (-31500.0 + t * (75600.0 + t * (-88200.0 + t * (50400.0 - 11340.0 * t))))
    return t4 * t * inner, t4 * d_inner, t3 * dd_inner


@dataclass(frozen=True, slots=True)
class Move:
    t_i: float
    t_f: float
    to: float


class Reference:
    """Piecewise rest-to-rest reference: ``initial`` then each move in time order."""

    __slots__ = ("initial", "moves", "_segments")

    def __init__(self, initial: float, moves: list[Move] | tuple[Move, ...] = ()) -> None:
        self.initial = float(initial)
        self.moves = tuple(sorted(moves, key=lambda mv: mv.t_i))
        segs = []
        start = self.initial
        prev_end = float("-inf")
        for mv in self.moves:
            if mv.t_f < mv.t_i:
                raise ValueError(f"move ends before it starts ({mv.t_i} > {mv.t_f})")
            if mv.t_i < prev_end:
                raise ValueError(f"moves overlap at t = {mv.t_i}")
            segs.append((mv.t_i, mv.t_f, start, mv.to - start,
                         1.0 / (mv.t_f - mv.t_i) if mv.t_f > mv.t_i else 0.0))
            start = mv.to
            prev_end = mv.t_f
        self._segments = tuple(segs)

    def at(self, t: float) -> tuple[float, float, float]:
        """(q*, q*', q*'') at time t. Real-time side."""
        value = self.initial
        for t_i, t_f, g0, dg, inv in self._segments:
            if t < t_i:
                return value, 0.0, 0.0
            if t >= t_f:
                value = g0 + dg
                continue
            p, dp, ddp = poly((t - t_i) * inv)
            return g0 + dg * p, dg * dp * inv, dg * ddp * inv * inv
        return value, 0.0, 0.0


def hold(value: float) -> Reference:
    return Reference(value)


def axis_reference(initial: float, moves) -> Reference:
    """The reference of one axis from plain data: its initial value and its moves, each with
    ``t_i``, ``t_f`` and ``to`` (a scenario's ``[theta]``/``[psi]`` section). Lifecycle side."""
    return Reference(initial, [Move(mv.t_i, mv.t_f, mv.to) for mv in moves])


def scenario_references(scenario) -> tuple[Reference, Reference]:
    """The (theta, psi) references of a scenario: any object whose ``theta`` and ``psi`` have an
    ``initial`` value and ``moves`` (``tdfh_rt.config.ScenarioConfig``). Lifecycle side."""
    return (axis_reference(scenario.theta.initial, scenario.theta.moves),
            axis_reference(scenario.psi.initial, scenario.psi.moves))


def _smoothstep(x: float) -> tuple[float, float, float]:
    """The rest-to-rest polynomial as an envelope on [0, 1] with its derivatives. Real-time side."""
    if x <= 0.0:
        return 0.0, 0.0, 0.0
    if x >= 1.0:
        return 1.0, 0.0, 0.0
    return poly(x)


class Chirp:
    """Identification excitation: move at rest from ``start`` to ``center``, then a linear chirp
    from ``f0`` to ``f1`` Hz of amplitude ``amp`` that fades in and out at rest. Same ``at`` as
    ``Reference`` (value and two analytic derivatives). Real-time side."""

    __slots__ = ("start", "center", "amp", "f0", "f1", "t_move", "t_end", "fade", "_move", "_Tc")

    def __init__(self, start: float, center: float, amp: float, f0: float, f1: float, duration: float,
                 t_move: float = 5.0, fade: float = 3.0) -> None:
        if duration <= t_move + 2 * fade:
            raise ValueError(f"chirp needs more than {t_move + 2 * fade} s")
        self.start, self.center, self.amp = start, center, amp
        self.f0, self.f1 = f0, f1
        self.t_move = t_move
        self.t_end = duration
        self.fade = fade
        self._move = Reference(start, [Move(0.0, t_move, center)])
        self._Tc = duration - t_move

    def at(self, t: float) -> tuple[float, float, float]:
        if t < self.t_move:
            return self._move.at(t)
        tau = t - self.t_move
        Tc = self._Tc
        if tau >= Tc:
            return self.center, 0.0, 0.0
        two_pi = 6.283185307179586
        k = (self.f1 - self.f0) / Tc
        ph = two_pi * (self.f0 * tau + 0.5 * k * tau * tau)
        w = two_pi * (self.f0 + k * tau)
        wd = two_pi * k
        # envelope: fade in over [0, fade], out over [Tc - fade, Tc]
        fi, fid, fidd = _smoothstep(tau / self.fade)
        fo, fod, fodd = _smoothstep((Tc - tau) / self.fade)
        inv = 1.0 / self.fade
        e = fi * fo
        ed = fid * inv * fo - fi * fod * inv
        edd = fidd * inv * inv * fo - 2.0 * fid * fod * inv * inv + fi * fodd * inv * inv
        s = math.sin(ph)
        c = math.cos(ph)
        a = self.amp
        return (self.center + a * e * s,
                a * (ed * s + e * c * w),
                a * (edd * s + 2.0 * ed * c * w - e * s * w * w + e * c * wd))


def steps(start: float, center: float, amp: float, duration: float, dwell: float = 5.0,
          rise: float = 1.5, t_move: float = 5.0) -> Reference:
    """Identification excitation: rest-to-rest moves between levels around ``center``."""
    levels = (1.0, -1.0, 0.5, -0.5, 0.0, 1.0, 0.0, -1.0)
    moves = [Move(0.0, t_move, center)]
    t = t_move + dwell
    i = 0
    while t + rise < duration:
        moves.append(Move(t, t + rise, center + amp * levels[i % len(levels)]))
        t += rise + dwell
        i += 1
    return Reference(start, moves)


def excitation(kind: str, theta0: float, psi0: float, duration: float):
    """(theta*, psi*) for ``--excitation chirp|steps``: pitch +-0.25 rad around 0, yaw +-0.5 rad
    around its start, well inside the stops and the rate limits."""
    if kind == "chirp":
        return (Chirp(theta0, 0.0, 0.25, 0.05, 1.0, duration),
                Chirp(psi0, psi0, 0.5, 0.03, 0.6, duration))
    if kind == "steps":
        return steps(theta0, 0.0, 0.25, duration), steps(psi0, psi0, 0.5, duration, dwell=7.0)
    raise ValueError(f"excitation must be chirp or steps, got {kind!r}")
