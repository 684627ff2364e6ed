"""The controller interface the loop calls (``Controller``) and the output stage every controller
shares: the clamp to [u_min, u_max], the NaN rule for a broken output, and the output average (the
ESC anti-alias filter). ``step``, ``export_states`` and the output stage are real-time side; the
rest is lifecycle side. Why the output average: docs/control.md.
"""

from __future__ import annotations

_NAN = float("nan")


#: largest ``output_average`` (ticks) a controller accepts
OUTPUT_AVERAGE_MAX = 100


class Controller:
    """Common surface of the controllers the loop calls.

    ``step`` is real-time side. It reads the measured angles, the references (value, first and second
    derivative) and phi, and leaves the command to send in ``u_theta``/``u_psi`` and the unsaturated
    one in ``u_theta_raw``/``u_psi_raw``. ``reset`` zeroes all states (on arm and re-arm).

    **Output stage** (``_output``), the same for every controller: the command is clamped to
    [u_min, u_max], then, with ``output_average = N > 1``, replaced by the moving average of the last N
    clamped commands (a boxcar FIR, the host-side anti-alias filter for the ESC's sample-and-hold:
    with N equal to the ESC frame, 20 ticks at 1 kHz, its zeros sit at every multiple of 50 Hz, so
    what the ESC latches is the frame's mean command whatever the latch phase; docs/control.md). The
    average of clamped values is in range; a final clamp removes a last-bit excursion of the running
    sum. N = 1 is the plain clamp. The ring starts at 0 (the zero command the ESCs receive while
    arming). ``u_theta_raw``/``u_psi_raw`` stay the unsaturated inversion output: a tick is
    saturated when one of them is at or beyond u_min or u_max.
    """

    name = "controller"
    u_theta: float
    u_psi: float
    u_theta_raw: float
    u_psi_raw: float
    u_min: float
    u_max: float
    output_average: int = 1

    def _init_output(self, output_average: int) -> None:
        """Preallocate the output average (lifecycle side). ValueError for a bad length."""
        n = output_average
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= OUTPUT_AVERAGE_MAX:
            raise ValueError(f"output_average must be an integer number of ticks in "
                             f"1..{OUTPUT_AVERAGE_MAX} (1 = off), got {output_average!r}")
        self.output_average = n
        self._avg_nf = float(n)
        self._avg_b1 = [0.0] * n
        self._avg_b2 = [0.0] * n
        self._avg_i = 0
        self._avg_s1 = self._avg_s2 = 0.0

    def _reset_output(self) -> None:
        """Clear the output average: ring, running sums and index (lifecycle side, on reset)."""
        b1 = self._avg_b1
        b2 = self._avg_b2
        for j in range(len(b1)):
            b1[j] = 0.0
            b2[j] = 0.0
        self._avg_i = 0
        self._avg_s1 = self._avg_s2 = 0.0

    def _output(self, u1: float, u2: float) -> None:
        """Clamp, then average over the last ``output_average`` ticks, into ``u_theta``/``u_psi``.

        Real-time side: scalar code on the preallocated ring. The running sum is recomputed exactly,
        in ring order, each time the index wraps, so it cannot drift, and the result depends only on
        the command sequence since the last reset (a replay is bit-exact).
        """
        lo = self.u_min
        hi = self.u_max
        # An infinite raw output is a broken controller, not a saturated one: it becomes NaN. NaN
        # falls through both comparisons and stays NaN: the supervisor trips on it.
        if u1 - u1 != 0.0:
            u1 = _NAN
        if u2 - u2 != 0.0:
            u2 = _NAN
        u1 = lo if u1 < lo else (hi if u1 > hi else u1)
        u2 = lo if u2 < lo else (hi if u2 > hi else u2)
        n = self.output_average
        if n == 1:
            self.u_theta = u1
            self.u_psi = u2
            return
        b1 = self._avg_b1
        b2 = self._avg_b2
        i = self._avg_i
        s1 = self._avg_s1 + (u1 - b1[i])
        s2 = self._avg_s2 + (u2 - b2[i])
        b1[i] = u1
        b2[i] = u2
        i += 1
        if i == n:
            i = 0
            s1 = 0.0
            s2 = 0.0
            for j in range(n):
                s1 += b1[j]
                s2 += b2[j]
        self._avg_i = i
        self._avg_s1 = s1
        self._avg_s2 = s2
        y1 = s1 / self._avg_nf
        y2 = s2 / self._avg_nf
        self.u_theta = lo if y1 < lo else (hi if y1 > hi else y1)
        self.u_psi = lo if y2 < lo else (hi if y2 > hi else y2)

    def resume(self, rec, raws) -> None:
        """Take up a logged run after a lost record (lifecycle side; ``replay --verify``).

        The controller's own states come from ``rec``, a logged tick as a mapping: its ``x0..x5``
        hold them as ``export_states`` wrote them after that tick's step, and its commands. The
        output average is set as just after a wrap of its ring: the ring holds the clamped raw
        commands ``raws`` [(u_theta_raw, u_psi_raw), ...] of the last ``output_average`` steps,
        oldest first (None for a NaN that the log wrote as null), the index is 0 and the running sum
        is the exact sum in ring order. Whether that tick was a wrap is for the caller to find out.
        """
        self.import_states(rec)
        n = self.output_average
        if n > 1:
            if len(raws) < n:
                raise ValueError(f"resume needs the raw commands of the last {n} steps, got {len(raws)}")
            # the output stage itself, fed the N commands from a cleared ring, ends as just after a
            # wrap: the ring in order, the index 0, the sum recomputed exactly
            self._reset_output()
            for a, b in raws[-n:]:
                self._output(_NAN if a is None else a, _NAN if b is None else b)
        self.u_theta, self.u_psi = rec["u_theta"], rec["u_psi"]
        self.u_theta_raw, self.u_psi_raw = rec["u_theta_raw"], rec["u_psi_raw"]

    def export_states(self, rec) -> None:
        """Write the controller's internal states into the record's ``x0..x5`` after a step, zero-
        padded. The default, for a controller without internal states, writes zeros. Real-time side:
        six attribute stores, no allocation."""
        rec.x0 = rec.x1 = rec.x2 = rec.x3 = rec.x4 = rec.x5 = 0.0

    def import_states(self, rec) -> None:
        """The inverse of ``export_states``: the states from a logged tick, a mapping with ``x0..x5``
        (lifecycle side; ``replay --verify``). The default, for a controller without internal
        states, reads nothing."""

    def reset(self) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def step(self, theta: float, psi: float, th_r: float, th_rd: float, th_rdd: float,
             ps_r: float, ps_rd: float, ps_rdd: float, phi: float) -> None:  # pragma: no cover
        raise NotImplementedError

    def internal_states(self) -> tuple[float, ...]:
        """Controller internal states for the per-tick record (not real-time: allocates a tuple)."""
        return ()
