"""``sim://``: the in-process simulated plant as a backend.

Takes the query options ``actuation=ideal|realistic``, ``seed=N`` and ``fault=KIND@SECONDS``
(repeatable, seconds of ACTIVE time); gives the backend interface over the simulated bench, its plant
held at the scenario's initial state until the first ACTIVE tick, so a lockstep run and ``tdfh-rt
sim`` start identically. Outside ACTIVE (motors at zero: disarmed, arming, failsafe) the plant has
its pitch end stops even where the scenario flies without them (the paper's idealization), so a
body disarmed in the air comes to rest on its lower stop, as on the bench, and can be armed again.
The fault kinds are in docs/daemon.md (section "Failsafe triggers").
"""

from __future__ import annotations

from tdfh_rt.backends import BackendURLError
from tdfh_rt.backends.base import Backend, BackendError, Command, Sample
from tdfh_rt.sim.plant import bench_from_config
from tdfh_rt.states import ACTIVE


FAULTS = ("stale", "nan", "invalid", "estop", "watchdog", "error", "jump", "range")
_NEVER = 1 << 62


class SimBackend(Backend):
    paced = False

    def __init__(self, cfg, scenario, seed: int = 0, faults: dict[str, float] | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.bench = bench_from_config(cfg, scenario, seed=seed)
        self.seed = seed
        self.started = False
        self.ticks = 0
        self.active_ticks = 0
        self.clock = None  # bound by the loop (bind_clock): arrival times come from its clock
        T = cfg.loop.period
        self.faults = dict(faults or {})
        self._f = {kind: (int(round(self.faults[kind] / T)) if kind in self.faults else _NEVER)
                   for kind in FAULTS}
        s = self.sample
        s.valid = True

    @classmethod
    def from_url(cls, location: str, opts: dict, cfg, scenario, **kw):
        """Lifecycle side: build from ``sim://?actuation=...&seed=...``."""
        if location not in ("", "/"):
            raise BackendURLError(f"--backend: sim:// takes no path, got '{location}'")
        unknown = set(opts) - {"actuation", "seed", "fault"}
        if unknown:
            raise BackendURLError(f"--backend: unknown sim:// option(s) {sorted(unknown)} "
                                  "(allowed: actuation, seed, fault)")
        faults = kw.get("faults") or {}
        for item in (opts.get("fault") or "").split(","):
            if not item:
                continue
            kind, _, at = item.partition("@")
            try:
                when = float(at)
            except ValueError:
                when = -1.0
            if kind not in FAULTS or not (0.0 <= when < 1e6):
                raise BackendURLError(f"--backend: fault '{item}' (allowed: KIND@SECONDS with KIND one "
                                      f"of {', '.join(FAULTS)}, e.g. fault=estop@2.5)")
            faults[kind] = when
        seed = kw.get("seed", 0)
        if "seed" in opts:
            if not opts["seed"].isdigit():
                raise BackendURLError(f"--backend: seed must be an integer >= 0, got '{opts['seed']}'")
            seed = int(opts["seed"])
        if "actuation" in opts:
            mode = opts["actuation"]
            if mode not in ("ideal", "realistic"):
                raise BackendURLError(f"--backend: actuation must be ideal or realistic, got '{mode}'")
            from tdfh_rt.config import IDEAL, REALISTIC, deep_merge, validate_config  # lazy: pydantic
            over = ({"actuation": dict(REALISTIC), "plant": {"stops": True}} if mode == "realistic"
                    else {"actuation": dict(IDEAL)})
            cfg = validate_config(deep_merge(cfg.model_dump(), over))
        return cls(cfg, scenario, seed=seed, faults=faults)

    def on_state(self, state: int) -> None:
        """Start the plant on the first ACTIVE tick; the end stops as the config says while ACTIVE,
        always outside it. Lifecycle side (rare)."""
        self.bench.plant.stops = self.cfg.plant.stops or state != ACTIVE
        if state == ACTIVE and not self.started:
            self.bench.reset()
            self.started = True

    def bind_clock(self, clock) -> None:
        """Stamp the samples' arrival with the loop's clock (unless one was bound already).
        Lifecycle side."""
        if self.clock is None:
            self.clock = clock

    def on_scenario(self, scenario) -> None:
        """Another scenario was selected while DISARMED (rare path). Before the first run the plant is
        held at the new scenario's initial state; after it, the plant stays where it is."""
        if not self.started:
            self.bench = bench_from_config(self.cfg, scenario, seed=self.seed)

    def read(self) -> Sample:
        """Sense the plant (the held initial state, without noise, until started). Real-time side."""
        s = self.sample
        b = self.bench
        f = self._f
        n = self.active_ticks
        if n >= f["error"]:
            # once, as a real backend reports a failure; after it the device sends nothing new
            f["error"] = _NEVER
            if f["stale"] > n:
                f["stale"] = n
            raise BackendError("injected backend fault")
        if n >= f["stale"]:
            return s  # nothing new: the sample keeps its old arrival time
        if self.started:
            b.sense()
            s.theta = b.th_m
            s.psi = b.ps_m
        else:
            s.theta = b.plant.th
            s.psi = b.plant.ps
        if n >= f["nan"]:
            s.theta = s.psi = float("nan")
        if n >= f["jump"]:
            s.theta += 0.5
        if n >= f["range"]:
            s.theta = 1.5
        s.valid = n < f["invalid"]
        s.estop = n >= f["estop"]
        s.watchdog = n >= f["watchdog"]
        s.theta_true = b.plant.th
        s.psi_true = b.plant.ps
        s.seq = self.ticks
        s.arrival_ns = self.clock.now() if self.clock is not None else 0
        self.ticks += 1
        return s

    def write(self, cmd: Command) -> None:
        """Apply the command and advance the plant one period (held until started). Real-time side."""
        if self.started:
            if cmd.active:
                self.bench.actuate(cmd.u_theta, cmd.u_psi, cmd.phi)
                self.active_ticks += 1
            else:
                self.bench.actuate(0.0, 0.0, cmd.phi)
            self.bench.advance()

    def close(self) -> None:
        """Nothing to release; the zero command is implicit."""

    def health(self) -> dict:
        return {"url": self.url, "started": self.started, "ticks": self.ticks}
