"""Controller presets by name, built from a validated config (lifecycle side).

Takes a preset name (``ffc``, ``ffc-paper``, ``lqr``, ``lqr-paper``, ``ffc-tuned``, ``lqr-tuned``) and a
config; gives the controller with its output average (from ``[ffc]``/``[lqr]``, or from the preset
file for the tuned two). ``loop_settings`` turns the config into the loop's ``LoopSettings``. The
presets are in README.md ("Controllers") and docs/control.md; the tuned ones in docs/tuning.md.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import TYPE_CHECKING

from tdfh_rt.configbase import PITCH_POLES, YAW_POLES
from tdfh_rt.control import ffc as _ffc
from tdfh_rt.control.base import Controller
from tdfh_rt.control.ffc import FFC, AxisDesign
from tdfh_rt.fileio import cache_dir, code_stamp, json_digest, write_atomic
from tdfh_rt.control.lqr import LQR, PAPER_K, design_lqr
from tdfh_rt.rt.loop import LoopSettings

if TYPE_CHECKING:
    from tdfh_rt.config import Config

#: names accepted by --controller; ``all`` expands to the first three
NAMES = ("ffc", "lqr-paper", "lqr")
ALIASES = {"ffc-paper": "ffc-paper"}
#: shipped results of ``tdfh-rt tune`` (not part of ``all``)
TUNED = ("ffc-tuned", "lqr-tuned")
ALL_NAMES = NAMES + tuple(ALIASES) + TUNED

PRESET_DIR = Path(__file__).parent / "presets"
TUNED_FILE = PRESET_DIR / "tuned.toml"


@functools.lru_cache(maxsize=1)
def tuned_preset() -> Config:
    """The shipped tuned gains, a config file written by ``tdfh-rt tune`` (lifecycle side)."""
    from tdfh_rt.config import read_toml, validate_config  # lazy: pydantic (a run may not need it)
    return validate_config(read_toml(TUNED_FILE), source=str(TUNED_FILE.name))


#: the FFC designs of past runs, in ``fileio.cache_dir()``; at most ``DESIGN_CACHE_MAX`` of them
DESIGN_CACHE = "ffc-designs.json"
DESIGN_CACHE_MAX = 64
_designs: dict[str, AxisDesign] = {}


def _design_stamp() -> str:
    """What a design depends on besides its poles and period: the design code (``control/ffc.py``)
    and the installed numpy (its package file's size and time, found without importing it)."""
    return code_stamp([_ffc.__file__], ["numpy"])[:20]


def axis_design(poles, T: float) -> AxisDesign:
    """``AxisDesign.from_poles(poles, T)``, the same numbers, through a per-user cache of past runs'
    designs: the design needs numpy, whose import is a quarter of the daemon's start-up, and a run's
    config seldom changes (docs/daemon.md, "Start-up"). A missing, unreadable or damaged cache, or
    one made by other design code or another numpy, is recomputed; a cache that cannot be written
    is only slower. Lifecycle side."""
    poles = tuple(complex(p) for p in poles)
    key = f"{T!r}:" + ";".join(f"{p.real!r},{p.imag!r}" for p in poles)
    d = _designs.get(key)
    if d is not None:
        return d
    path = cache_dir() / DESIGN_CACHE
    stamp = _design_stamp()
    entries: dict = {}
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        if data["stamp"] == stamp and data["sha"] == json_digest(stamp, data["designs"]):
            entries = data["designs"]
            e = entries.get(key)
            if e is not None:
                d = AxisDesign(m=len(poles) - 3, poles=poles, k=tuple(float(x) for x in e["k"]),
                               c=tuple(float(x) for x in e["c"]), alpha=float(e["alpha"]), T=T)
                if len(d.k) != len(poles) or len(d.c) != len(poles) - 1:
                    d = None
    except (OSError, ValueError, TypeError, KeyError, AttributeError):
        entries, d = {}, None
    if d is None:
        d = AxisDesign.from_poles(poles, T)
        entries = {k: v for k, v in entries.items() if k != key}
        entries[key] = {"k": list(d.k), "c": list(d.c), "alpha": d.alpha}
        entries = dict(list(entries.items())[-DESIGN_CACHE_MAX:])     # the newest last
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            write_atomic(path, json.dumps({"stamp": stamp, "sha": json_digest(stamp, entries),
                                           "designs": entries}))
        except OSError:
            pass
    _designs[key] = d
    return d


def _poles(pairs) -> list[complex]:
    return [complex(re, im) for re, im in pairs]


def make_controller(name: str, cfg: Config) -> Controller:
    T = cfg.loop.period
    plant = cfg.plant.params()
    sat = cfg.saturation
    if name in ("ffc", "ffc-paper"):
        if name == "ffc":
            pitch = axis_design(cfg.ffc.pitch.pole_list(), T)
            yaw = axis_design(cfg.ffc.yaw.pole_list(), T)
        else:
            pitch = axis_design(_poles(PITCH_POLES), T)
            yaw = axis_design(_poles(YAW_POLES), T)
        ctrl = FFC(plant, pitch, yaw, u_min=sat.u_min, u_max=sat.u_max,
                   phi_known=cfg.ffc.phi_known, output_average=cfg.ffc.output_average)
        ctrl.name = name
        return ctrl
    if name == "ffc-tuned":
        pre = tuned_preset().ffc
        ctrl = FFC(plant, axis_design(pre.pitch.pole_list(), T),
                   axis_design(pre.yaw.pole_list(), T), u_min=sat.u_min, u_max=sat.u_max,
                   phi_known=cfg.ffc.phi_known, output_average=pre.output_average)
        ctrl.name = name
        return ctrl
    if name == "lqr-tuned":
        pre = tuned_preset().lqr
        K = design_lqr(plant, pre.Q, pre.R)
        return LQR(plant, K, T, deriv_cutoff=pre.deriv_cutoff, u_min=sat.u_min, u_max=sat.u_max,
                   name=name, gravity_ff=cfg.lqr.gravity_ff, output_average=pre.output_average)
    if name == "lqr-paper":
        return LQR(plant, PAPER_K, T, deriv_cutoff=cfg.lqr.deriv_cutoff, u_min=sat.u_min,
                   u_max=sat.u_max, name=name, gravity_ff=cfg.lqr.gravity_ff,
                   output_average=cfg.lqr.output_average)
    if name == "lqr":
        K = design_lqr(plant, cfg.lqr.Q, cfg.lqr.R)
        return LQR(plant, K, T, deriv_cutoff=cfg.lqr.deriv_cutoff, u_min=sat.u_min,
                   u_max=sat.u_max, name=name, gravity_ff=cfg.lqr.gravity_ff,
                   output_average=cfg.lqr.output_average)
    raise ValueError(f"unknown controller '{name}' (allowed: {', '.join(ALL_NAMES)}, all)")


def loop_settings(cfg: Config) -> LoopSettings:
    """What the loop reads of a validated config, once, before the run (lifecycle side)."""
    return LoopSettings(period=cfg.loop.period, u_min=cfg.saturation.u_min, u_max=cfg.saturation.u_max,
                        theta_min=cfg.plant.theta_min, theta_max=cfg.plant.theta_max,
                        failsafe_linger=cfg.safety.failsafe_linger,
                        stale_margin_us=cfg.realtime.stale_margin_us,
                        setpoint_speed=cfg.daemon.setpoint_speed,
                        setpoint_min_time=cfg.daemon.setpoint_min_time)


def expand(spec: str) -> list[str]:
    """Parse ``--controller NAME[,NAME...]|all``; raises ValueError naming the bad entry."""
    if spec == "all":
        return list(NAMES)
    names = [s.strip() for s in spec.split(",") if s.strip()]
    if not names:
        raise ValueError("--controller: empty list")
    for n in names:
        if n not in ALL_NAMES:
            raise ValueError(f"--controller: unknown controller '{n}' "
                             f"(allowed: {', '.join(ALL_NAMES)}, all)")
        if names.count(n) > 1:
            raise ValueError(f"--controller: '{n}' is given twice (each controller runs once)")
    return names
