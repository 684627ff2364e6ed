"""Clocks (a dependency of the loop) and the per-tick latency histograms.

- ``RealClock``: ``perf_counter_ns``, absolute deadlines, sleep until ``margin`` before the deadline
  and then spin. Serves the bench, HIL and ``sim://`` in real time.
- ``SimClock``: simulated time for ``--lockstep``; sleeping jumps to the deadline at once, and time
  never goes backwards.
- ``LatencyHist``: fixed bins (0.1 us up to 100 us, then 1 us up to 10 ms, then an overflow bin with
  the exact maximum), so percentiles cost nothing per tick and nothing is stored per tick.

``now``, ``sleep_until`` and ``LatencyHist.add`` are real-time side.
"""

from __future__ import annotations

import time

_FINE_NS = 100          # bin width below 100 us
_FINE_LIMIT = 100_000
_COARSE_NS = 1000       # bin width from 100 us to 10 ms
_COARSE_LIMIT = 10_000_000
_N_FINE = _FINE_LIMIT // _FINE_NS
_N_BINS = _N_FINE + (_COARSE_LIMIT - _FINE_LIMIT) // _COARSE_NS + 1


class RealClock:
    simulated = False

    def __init__(self, margin_ns: int = 200_000) -> None:
        self.margin_ns = margin_ns
        self.now = time.perf_counter_ns

    def sleep_until(self, deadline_ns: int) -> int:
        """Sleep, then spin, until ``deadline_ns``; returns the wake time. Real-time side."""
        now = time.perf_counter_ns
        t = now()
        remaining = deadline_ns - t - self.margin_ns
        if remaining > 0:
            time.sleep(remaining * 1e-9)
        t = now()
        while t < deadline_ns:
            t = now()
        return t


class SimClock:
    """Lockstep time: the loop's deadlines are the clock."""

    simulated = True

    def __init__(self) -> None:
        self.t = 0

    def now(self) -> int:
        """Real-time side."""
        return self.t

    def sleep_until(self, deadline_ns: int) -> int:
        """Jump to the deadline (never backwards). Real-time side."""
        if deadline_ns > self.t:
            self.t = deadline_ns
        return self.t


class LatencyHist:
    """Histogram of nanosecond durations with percentile read-out."""

    __slots__ = ("bins", "count", "max", "over_1ms")

    def __init__(self) -> None:
        self.bins = [0] * _N_BINS
        self.count = 0
        self.max = 0
        self.over_1ms = 0

    def add(self, v: int) -> None:
        """Record one duration in ns (negative values count as 0). Real-time side."""
        if v < 0:
            v = 0
        if v < _FINE_LIMIT:
            self.bins[v // _FINE_NS] += 1
        elif v < _COARSE_LIMIT:
            self.bins[_N_FINE + (v - _FINE_LIMIT) // _COARSE_NS] += 1
        else:
            self.bins[_N_BINS - 1] += 1
        if v > self.max:
            self.max = v
        if v > 1_000_000:
            self.over_1ms += 1
        self.count += 1

    def _upper_us(self, i: int) -> float:
        if i < _N_FINE:
            return (i + 1) * _FINE_NS / 1000.0
        if i < _N_BINS - 1:
            return (_FINE_LIMIT + (i - _N_FINE + 1) * _COARSE_NS) / 1000.0
        return self.max / 1000.0

    def percentile(self, q: float) -> float:
        """Upper edge of the bin holding quantile q, in us (never above the exact max)."""
        if self.count == 0:
            return 0.0
        target = q * self.count
        acc = 0
        for i, n in enumerate(self.bins):
            acc += n
            if acc >= target and n:
                return min(self._upper_us(i), self.max / 1000.0)
        return self.max / 1000.0

    def summary(self) -> dict:
        return {"p50": self.percentile(0.50), "p99": self.percentile(0.99),
                "p999": self.percentile(0.999), "max": self.max / 1000.0, "count": self.count}

    def merge(self, other: "LatencyHist") -> None:
        for i, n in enumerate(other.bins):
            self.bins[i] += n
        self.count += other.count
        self.max = max(self.max, other.max)
        self.over_1ms += other.over_1ms
