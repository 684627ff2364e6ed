"""Record consumers that run in the sidecar process (outside the real-time path)."""

from __future__ import annotations

import sys
import time

from tdfh_rt import ipc as R

_I = {n: i for i, n in enumerate(R.FIELD_NAMES)}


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
                if self._state == R.STATE_ARMING:
                    self._armed_at = r[_I["t_loop"]]
        now = time.monotonic()
        if now < self._next:
            return
        self._next = now + self.period
        r = records[-1]
        s = r[_I["state"]]
        st = R.STATE_NAMES[s] if s < 4 else "?"
        if s == R.STATE_ARMING:
            when = f"arming {r[_I['t_loop']] - self._armed_at:5.2f}s"
        elif s == R.STATE_DISARMED:
            when = "t       -  "
        else:
            when = f"t {r[_I['t']]:7.2f}s"
        line = (f"{st:<8} {when}  theta {r[_I['theta']]:+.3f} psi {r[_I['psi']]:+.3f}  "
                f"e {r[_I['e_theta']]:+.4f} {r[_I['e_psi']]:+.4f}  "
                f"U {r[_I['u_theta']]:.2f} {r[_I['u_psi']]:.2f}  "
                f"late max {self.worst_wake_us:.1f}us")
        self.worst_wake_us = 0.0
        try:
            print(line, file=self.stream, flush=True)
            self.lines += 1
        except (OSError, ValueError):
            pass

    def close(self) -> dict:
        return {"lines": self.lines}
