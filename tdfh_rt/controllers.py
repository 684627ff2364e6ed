"""Controller presets by name, built from a validated config (lifecycle side).

Takes a preset name (``ffc``, ``ffc-paper``, ``lqr``, ``lqr-paper``, ``ffc-tuned``, ``lqr-tuned``) and a
config; gives the controller with its output average (from ``[ffc]``/``[lqr]``, or from the preset
file for the tuned two). ``loop_settings`` turns the config into the loop's ``LoopSettings``. The
presets are in README.md ("Controllers") and docs/control.md; the tuned ones in docs/tuning.md.
"""

from __future__ import annotations

import functools
from pathlib import Path

from tdfh_rt.config import PITCH_POLES, YAW_POLES, Config, read_toml, validate_config
from tdfh_rt.control.base import Controller
from tdfh_rt.control.ffc import FFC, AxisDesign
from tdfh_rt.control.lqr import LQR, PAPER_K, design_lqr
from tdfh_rt.rt.loop import LoopSettings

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
    return validate_config(read_toml(TUNED_FILE), source=str(TUNED_FILE.name))


def _poles(pairs) -> list[complex]:
    return [complex(re, im) for re, im in pairs]


def make_controller(name: str, cfg: Config) -> Controller:
    T = cfg.loop.period
    plant = cfg.plant.params()
    sat = cfg.saturation
    if name in ("ffc", "ffc-paper"):
        if name == "ffc":
            pitch = AxisDesign.from_poles(cfg.ffc.pitch.pole_list(), T)
            yaw = AxisDesign.from_poles(cfg.ffc.yaw.pole_list(), T)
        else:
            pitch = AxisDesign.from_poles(_poles(PITCH_POLES), T)
            yaw = AxisDesign.from_poles(_poles(YAW_POLES), T)
        ctrl = FFC(plant, pitch, yaw, u_min=sat.u_min, u_max=sat.u_max,
                   phi_known=cfg.ffc.phi_known, output_average=cfg.ffc.output_average)
        ctrl.name = name
        return ctrl
    if name == "ffc-tuned":
        pre = tuned_preset().ffc
        ctrl = FFC(plant, AxisDesign.from_poles(pre.pitch.pole_list(), T),
                   AxisDesign.from_poles(pre.yaw.pole_list(), T), u_min=sat.u_min, u_max=sat.u_max,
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
    return names
