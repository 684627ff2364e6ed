"""Offline runs that write the same MCAP file as the daemon: ``tdfh-rt sim --log DIR``.

The run is the daemon's loop in lockstep (``tdfh_rt.sim.scalar.build_loop``, which reproduces
``tdfh-rt sim`` bit for bit) with the records handed straight to the MCAP writer in this process:
offline there is no real-time path to protect. See docs/simulation.md.
"""

from __future__ import annotations

import operator
import time
from pathlib import Path

from tdfh_rt.backends.sim import SimBackend
from tdfh_rt.controllers import make_controller
from tdfh_rt import ipc
from tdfh_rt.rt.supervisor import supervisor_from_config
from tdfh_rt.sidecar.mcaplog import McapLogger, logger_spec
from tdfh_rt.sim.scalar import build_loop


class DirectSink:
    """Stands in for the record ring offline: packs each record and feeds a consumer in batches."""

    capacity = 1 << 30

    def __init__(self, consumer, batch: int = 1024) -> None:
        self.consumer = consumer
        self.batch = batch
        self._buf: list[tuple] = []
        self._get = ipc.RECORD_STRUCT  # the ring's packing, so values round-trip identically
        self._attrs = operator.attrgetter(*ipc.FIELD_NAMES)
        self.written = 0

    def pending(self) -> int:
        return 0

    def push(self, rec) -> bool:
        self._buf.append(self._get.unpack(self._get.pack(*self._attrs(rec))))
        self.written += 1
        if len(self._buf) >= self.batch:
            self.flush()
        return True

    def flush(self) -> None:
        if self._buf:
            self.consumer.consume(self._buf)
            self._buf = []


def log_name(scenario: str, case: int, controller: str, actuation: str, seed: int) -> str:
    """The file name of one ``sim --log DIR`` run (``cmd_sim`` checks these before any run)."""
    return f"{scenario}_case{case}_{controller}_{actuation}_seed{seed}.mcap"


def simulate_logged(cfg, scen, case: int, controller: str, *, seed: int, actuation: str,
                    duration: float | None, log_dir: str, replace: bool = False) -> dict:
    """One run through the lockstep loop, logged to ``log_dir``; returns the ``sim --json`` run dict.
    An existing file is replaced only with ``replace`` (``sim --force``), else LogFileExists."""
    dur = scen.duration if duration is None else duration
    path = Path(log_dir) / log_name(scen.name, case, controller, actuation, seed)
    backend = SimBackend(cfg, scen, seed=seed)
    backend.url = f"sim://?seed={seed}"
    _, kw = logger_spec(path, cfg, scen, controller=controller, case=case, backend=backend.url,
                        seed=seed, lockstep=True, replace=replace)
    logger = McapLogger(**kw)
    sink = DirectSink(logger)
    loop = build_loop(cfg, scen, case, make_controller(controller, cfg), backend,
                      supervisor=supervisor_from_config(cfg), duration=dur, ring=sink,
                      record=ipc.TickRecord())
    t0 = time.perf_counter()
    s = loop.run()
    wall = time.perf_counter() - t0
    sink.flush()
    log = logger.close()
    return {"scenario": scen.name, "case": case, "controller": controller, "actuation": actuation,
            "seed": seed, "ise_theta": s["ise_theta"], "ise_psi": s["ise_psi"],
            "ise_theta_true": s["ise_theta_true"], "ise_psi_true": s["ise_psi_true"],
            "saturated_fraction": s["saturated_fraction"], "sim_seconds": s["sim_seconds"],
            "wall_seconds": wall, "ticks": s["active_ticks"], "diverged": s["final_state"] == "FAILSAFE",
            "final_state": s["final_state"], "log": str(path), "log_messages": log["messages"]}
