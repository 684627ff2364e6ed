"""``replay://FILE``: feed a logged run into the daemon loop, for pipeline tests.

Each ``read`` returns the next logged record's measurements (in ``seq`` order, arming ticks included),
so a run with the logged config and arm time sees exactly what the logged run saw. ``write`` compares
the loop's command with the logged one and counts the ticks that differ (``health()['mismatches']``).
The end of the log is a backend error: the supervisor trips, and the zero command goes out.
"""

from __future__ import annotations

from tdfh_rt.backends import BackendURLError
from tdfh_rt.backends.base import Backend, BackendError, Command, Sample


class ReplayBackend(Backend):
    paced = False

    def __init__(self, path: str, ticks: list[dict]) -> None:
        super().__init__()
        self.path = path
        n = len(ticks)
        # columns, preallocated: read() indexes lists (no dict lookups per tick)
        self._th = [d["theta"] if d["theta"] is not None else float("nan") for d in ticks]
        self._ps = [d["psi"] if d["psi"] is not None else float("nan") for d in ticks]
        self._tt = [d["theta_true"] if d["theta_true"] is not None else float("nan") for d in ticks]
        self._pt = [d["psi_true"] if d["psi_true"] is not None else float("nan") for d in ticks]
        self._u1 = [d["u_theta"] for d in ticks]
        self._u2 = [d["u_psi"] for d in ticks]
        self._active = [d["state"] == 2 for d in ticks]
        self.n = n
        self.i = -1
        self.clock = None
        self.compared = 0
        self.mismatches = 0
        self.first_mismatch: int | None = None

    def bind_clock(self, clock) -> None:
        """Stamp the samples' arrival with the loop's clock (unless one was bound already).
        Lifecycle side."""
        if self.clock is None:
            self.clock = clock

    @classmethod
    def from_url(cls, location: str, opts: dict, cfg, scenario, **kw):
        """Lifecycle side: load the whole log first (``replay://run.mcap``)."""
        from tdfh_rt.logs.reader import LogError, load  # lazy: mcap, kept off the run start-up path
        if opts:
            raise BackendURLError(f"--backend: replay:// takes no options, got {sorted(opts)}")
        if not location:
            raise BackendURLError("--backend: replay:// needs a file, e.g. replay://logs/run.mcap")
        try:
            log = load(location)
        except LogError as e:
            raise BackendURLError(f"--backend: {e}") from None
        return cls(location, log.ticks)

    def read(self) -> Sample:
        """The next logged sample. Real-time side."""
        i = self.i + 1
        if i >= self.n:
            raise BackendError(f"end of log after {self.n} ticks")
        self.i = i
        s = self.sample
        s.theta = self._th[i]
        s.psi = self._ps[i]
        s.theta_true = self._tt[i]
        s.psi_true = self._pt[i]
        s.valid = True
        s.seq = i
        s.arrival_ns = self.clock.now() if self.clock is not None else 0
        return s

    def write(self, cmd: Command) -> None:
        """Compare with the logged command of this tick. Real-time side."""
        i = self.i
        if 0 <= i < self.n and self._active[i] and cmd.active:
            self.compared += 1
            if cmd.u_theta != self._u1[i] or cmd.u_psi != self._u2[i]:
                self.mismatches += 1
                if self.first_mismatch is None:
                    self.first_mismatch = i

    def close(self) -> None:
        """Nothing to release."""

    def health(self) -> dict:
        return {"url": self.url, "ticks_fed": self.i + 1, "log_ticks": self.n,
                "compared": self.compared, "mismatches": self.mismatches,
                "first_mismatch": self.first_mismatch}
