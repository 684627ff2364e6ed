"""Record consumers that run in the sidecar process (outside the real-time path)."""

from __future__ import annotations

import sys
import time

from tdfh_rt import ipc

_I = {n: i for i, n in enumerate(ipc.FIELD_NAMES)}


class StatusLine:
    """The one-line live status on stderr, about once per ``period`` seconds. Its time is scenario
    time (0 at the first ACTIVE tick, as in the summary); while ARMING it shows the seconds since the
    arm instead, and while DISARMED no time."""

    name = "status"

    def __init__(self, period: float = 1.0, stream=None) -> None:
        self.period = period
        self.stream = stream or sys.stderr
        self._next = time.monotonic()
        self.lines = 0
        self.worst_wake_us = 0.0
        self._state = -1
        self._armed_at = 0.0

    def consume(self, records) -> None:
        for r in records:
            w = r[_I["wake_ns"]] / 1000.0
            if w > self.worst_wake_us:
                self.worst_wake_us = w
            if r[_I["state"]] != self._state:
                self._state = r[_I["state"]]
                if self._state == ipc.STATE_ARMING:
                    self._armed_at = r[_I["t_loop"]]
        now = time.monotonic()
        if now < self._next:
            return
        self._next = now + self.period
        r = records[-1]
        s = r[_I["state"]]
        st = ipc.STATE_NAMES[s] if s < 4 else "?"
        if s == ipc.STATE_ARMING:
            when = f"arming {r[_I['t_loop']] - self._armed_at:5.2f}s"
        elif s == ipc.STATE_DISARMED:
            when = "t       -  "
        else:
            when = f"t {r[_I['t']]:7.2f}s"
        line = (f"{st:<8} {when}  theta {r[_I['theta']]:+.3f} psi {r[_I['psi']]:+.3f}  "
                f"e {r[_I['e_theta']]:+.4f} {r[_I['e_psi']]:+.4f}  "
                f"U {r[_I['u_theta']]:.2f} {r[_I['u_psi']]:.2f}  "
                f"late max {self.worst_wake_us:.1f}us")
        self.worst_wake_us = 0.0
        try:
            self.stream.write(line + "\n")
            self.stream.flush()
            self.lines += 1
        except (OSError, ValueError):
            pass

    def close(self) -> dict:
        return {"lines": self.lines}


class CountingConsumer:
    """Counts records and checks that ``seq`` goes up by exactly 1 within what it received.

    ``gaps`` counts the places where it does not, and ``missing`` the records those gaps skipped.
    A jump into a record flagged ``FLAG_OVERRUN`` is the loop skipping late slots (it did not tick,
    so there was no record to lose): it goes to ``skipped`` and ``skipped_ticks`` instead. The ring's
    ``dropped`` counter stays the authoritative count of records the loop could not hand off.
    """

    name = "counting"
    _FLAGS = ipc.FIELD_INDEX["flags"]

    def __init__(self) -> None:
        self.received = 0
        self.gaps = 0
        self.missing = 0
        self.skipped = 0
        self.skipped_ticks = 0
        self.first_seq: int | None = None
        self.last_seq: int | None = None

    def consume(self, records) -> None:
        if not records:
            return
        last = self.last_seq
        if last is None:
            self.first_seq = records[0][0]
            last = self.first_seq - 1
        fi = self._FLAGS
        for rec in records:
            s = rec[0]
            if s != last + 1:
                if s > last + 1 and len(rec) > fi and rec[fi] & ipc.FLAG_OVERRUN:
                    self.skipped += 1
                    self.skipped_ticks += s - last - 1
                else:
                    self.gaps += 1
                    if s > last + 1:
                        self.missing += s - last - 1
            last = s
        self.received += len(records)
        self.last_seq = last

    def close(self) -> dict:
        return {"received": self.received, "gaps": self.gaps, "missing": self.missing,
                "skipped": self.skipped, "skipped_ticks": self.skipped_ticks,
                "first_seq": self.first_seq, "last_seq": self.last_seq}
