"""Configuration: pydantic v2 models loaded from TOML.

Every model is strict, frozen and forbids unknown keys; no float accepts inf or nan (TOML allows both).
The defaults are Table 1 (plant) and Table 2 (FFC poles) of the paper.

Precedence, lowest to highest: defaults < config file < scenario file < command line. A scenario file
holds a ``[scenario]`` table and may override any other section of the config.

Config is read on the lifecycle side only; nothing on the real-time path reads it.
"""

# (no ``from __future__ import annotations``: pydantic would evaluate each field's annotation from
# its text when it builds the models, at every first start of a config; docs/daemon.md, "Start-up")

import copy
import difflib
import math
import os
import sys
import tomllib
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Literal

# pydantic reads the entry points of every installed distribution for plugins when it builds the
# first model, at each start of the daemon (docs/daemon.md, "Start-up"); these models use none
os.environ.setdefault("PYDANTIC_DISABLE_PLUGINS", "__all__")


def _skip_plugin_loader() -> None:
    """With every plugin disabled, pydantic's plugin loader only returns ``()``, but importing it
    imports ``importlib.metadata`` (and the ``email`` package with it): 25 ms of the first start
    of a config. Its place in ``sys.modules`` is taken by a module whose ``get_plugins`` returns
    that ``()`` while they stay disabled; any other name of it, or a ``get_plugins`` once they are
    no longer all disabled, imports the real loader, which then replaces it. When the plugins are
    not all disabled at the import (``PYDANTIC_DISABLE_PLUGINS`` set to something else), nothing is
    done. Lifecycle side (the config's import)."""
    name, all_off = "pydantic.plugin._loader", ("__all__", "1", "true")
    if os.environ.get("PYDANTIC_DISABLE_PLUGINS") not in all_off or name in sys.modules:
        return
    import importlib.machinery  # lazy: only for the stand-in (part of the import system, loaded)
    stand_in = types.ModuleType(name, "tdfh_rt.config: pydantic's plugin loader with every plugin disabled")
    stand_in.__spec__ = importlib.machinery.ModuleSpec(name, None)

    def get_plugins():
        if os.environ.get("PYDANTIC_DISABLE_PLUGINS") in all_off:   # read at each call, as pydantic does
            return ()
        return real("get_plugins")()

    def real(attr):
        if attr.startswith("__"):        # what the import system asks of a module (__path__...)
            raise AttributeError(attr)
        if sys.modules.get(name) is stand_in:
            del sys.modules[name]
        import importlib  # lazy: only when a name other than get_plugins is asked for
        return getattr(importlib.import_module(name), attr)

    stand_in.get_plugins = get_plugins
    stand_in.__getattr__ = real
    sys.modules[name] = stand_in


_skip_plugin_loader()
from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model, field_validator, model_validator

from tdfh_rt.configbase import (PITCH_POLES, YAW_POLES, SCENARIO_DIR, AxisDesignMethods,  # noqa: F401
                                 LoopMethods, PlantMethods, parse_endpoint, scenario_names, scenario_path)
from tdfh_rt.control import model as _model
from tdfh_rt.errors import ConfigError  # noqa: F401  (re-exported: tdfh_rt.config.ConfigError)
from tdfh_rt.control.base import OUTPUT_AVERAGE_MAX

_STRICT = ConfigDict(strict=True, frozen=True, extra="forbid", defer_build=True)

Pos = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]


class _Model(BaseModel):
    model_config = _STRICT


# ----------------------------------------------------------------------------------------- plant

class PlantConfig(PlantMethods, _Model):
    """Table 1 of the paper. Units: m, kg, kg m^2, N m s, N m / %PWM."""

    L: float = Field(0.164, gt=0.0, le=2.0, allow_inf_nan=False, description="m (L_cm)")
    m: float = Field(1.03, gt=0.0, le=50.0, allow_inf_nan=False, description="kg (m_h)")
    J_theta: float = Field(0.09359, gt=0.0, le=10.0, allow_inf_nan=False)
    J_psi: float = Field(0.0947, gt=0.0, le=10.0, allow_inf_nan=False)
    B_theta: float = Field(0.01, ge=0.0, le=100.0, allow_inf_nan=False)
    B_psi: float = Field(1.0, ge=0.0, le=100.0, allow_inf_nan=False)
    k_tt: float = Field(0.7901, ge=-100.0, le=100.0, allow_inf_nan=False)
    k_pt: float = Field(0.1426, ge=-100.0, le=100.0, allow_inf_nan=False)
    k_pp: float = Field(-0.5078, ge=-100.0, le=100.0, allow_inf_nan=False)
    k_tp: float = Field(0.0329, ge=-100.0, le=100.0, allow_inf_nan=False)
    g: float = Field(_model.GRAVITY, gt=0.0, le=20.0, allow_inf_nan=False)
    stops: bool = Field(True, description="inelastic pitch end stops in the simulated plant")
    theta_min: float = Field(-0.9, ge=-math.pi / 2, le=0.0, allow_inf_nan=False)
    theta_max: float = Field(0.9, ge=0.0, le=math.pi / 2, allow_inf_nan=False)

    @model_validator(mode="after")
    def _flat(self) -> "PlantConfig":
        if abs(self.k_tt * self.k_pp - self.k_pt * self.k_tp) < 1e-9:
            raise ValueError("det K(0) = k_tt k_pp - k_pt k_tp is zero: the plant is not flat at phi = 0")
        return self


# ------------------------------------------------------------------------------------------- FFC


class AxisDesignConfig(AxisDesignMethods, _Model):
    """One FFC axis: ``poles`` as [[re, im], ...] (both members of a pair) or ``k = [k0, ..., k_{m+2}]``.

    The extended-state order is m = len - 3 (m >= 1).
    """

    poles: list[list[Finite]] | None = None
    k: list[Finite] | None = None

    @model_validator(mode="after")
    def _check(self) -> "AxisDesignConfig":
        if (self.poles is None) == (self.k is None):
            raise ValueError("give exactly one of 'poles' or 'k'")
        if self.poles is not None:
            if len(self.poles) < 4:
                raise ValueError(f"need at least 4 poles (m >= 1), got {len(self.poles)}")
            for i, p in enumerate(self.poles):
                if len(p) != 2:
                    raise ValueError(f"pole {i} must be [re, im], got {len(p)} numbers")
            zs = [complex(re, im) for re, im in self.poles]
            for z in zs:
                if z.imag != 0.0 and not any(abs(w - z.conjugate()) < 1e-9 for w in zs):
                    raise ValueError(f"pole {z.real}{z.imag:+}i has no conjugate {z.real}{-z.imag:+}i")
                if z.real >= 0.0:
                    raise ValueError(f"pole {z.real}{z.imag:+}i is not in the open left half-plane "
                                     "(allowed: re < 0, a Hurwitz polynomial)")
        else:
            if len(self.k) < 4:
                raise ValueError(f"need at least 4 gains k0..k_(m+2) (m >= 1), got {len(self.k)}")
            import numpy as np  # lazy: only a design given by its gains needs it (start-up)
            roots = np.roots(np.concatenate(([1.0], np.asarray(self.k[::-1], dtype=float))))
            if not np.all(roots.real < 0.0):
                raise ValueError("gains k do not give a Hurwitz polynomial s^(m+3) + k_(m+2) s^(m+2) + "
                                 f"... + k0 (roots {np.round(roots, 4).tolist()})")
        return self


#: ``output_average``: ticks of the controller's output moving average (the host-side anti-alias
#: filter for the ESC's sample-and-hold, docs/control.md); 1 = off, the paper's controllers.
#: The largest length is the controllers' own limit (``control.base.OUTPUT_AVERAGE_MAX``).
_OUTPUT_AVERAGE_DOC = ("ticks: send the ESC the mean of the last N clamped commands (anti-alias "
                       "filter for its 50 Hz latch; N = esc_period_ticks puts the zeros at every "
                       "multiple of the ESC rate); 1 = off")


class FFCConfig(_Model):
    pitch: AxisDesignConfig = AxisDesignConfig(poles=PITCH_POLES)
    yaw: AxisDesignConfig = AxisDesignConfig(poles=YAW_POLES)
    phi_known: bool = Field(False, description="invert K(phi) with the known phi (off in the paper)")
    output_average: int = Field(1, ge=1, le=OUTPUT_AVERAGE_MAX, description=_OUTPUT_AVERAGE_DOC)


# ------------------------------------------------------------------------------------------- LQR

#: Our documented default weights: Bryson's rule with 0.05 rad of angle error, 0.5 rad/s of
#: velocity error, 0.1 rad s of integral error and 1 % PWM of command per axis.
LQR_Q = [400.0, 400.0, 4.0, 4.0, 100.0, 100.0]
LQR_R = [1.0, 1.0]


class LQRConfig(_Model):
    Q: list[Annotated[float, Field(ge=0.0, allow_inf_nan=False)]] = Field(
        default_factory=lambda: list(LQR_Q), min_length=6, max_length=6,
        description="diag Q for [e_th, e_ps, e_th', e_ps', int e_th, int e_ps]")
    R: list[Annotated[float, Field(gt=0.0, allow_inf_nan=False)]] = Field(
        default_factory=lambda: list(LQR_R), min_length=2, max_length=2, description="diag R")
    deriv_cutoff: float = Field(100.0, gt=0.0, le=3000.0, allow_inf_nan=False,
                                description="rad/s, velocity-estimate filter")
    gravity_ff: Literal["measured", "trim"] = Field(
        "measured", description="u_g on the measured theta, or the constant u_g(0) of the trim point")
    output_average: int = Field(1, ge=1, le=OUTPUT_AVERAGE_MAX, description=_OUTPUT_AVERAGE_DOC)


# ------------------------------------------------------------------------------- limits and loop

class SaturationConfig(_Model):
    u_min: float = Field(0.0, ge=0.0, le=6.0, allow_inf_nan=False)
    u_max: float = Field(6.0, ge=0.0, le=6.0, allow_inf_nan=False)

    @model_validator(mode="after")
    def _order(self) -> "SaturationConfig":
        if not self.u_min < self.u_max:
            raise ValueError(f"need 0 <= u_min < u_max <= 6, got u_min = {self.u_min}, "
                             f"u_max = {self.u_max}")
        return self


class LoopConfig(LoopMethods, _Model):
    rate_hz: float = Field(1000.0, ge=50.0, le=10000.0, allow_inf_nan=False)


class ActuationConfig(_Model):
    """Realistic actuation effects of the simulated plant; each one switchable (0 or false = off)."""

    esc_hold: bool = Field(False, description="50 Hz ESC update with whole-microsecond pulse rounding")
    esc_period_ticks: int = Field(20, ge=1, le=1000, description="ticks per ESC frame")
    rotor_lag: float = Field(0.0, ge=0.0, le=2.0, allow_inf_nan=False,
                             description="s, first-order rotor thrust time constant")
    counts_per_rev: int = Field(0, ge=0, le=1 << 24, description="encoder quantization, 0 = off")
    noise_counts: float = Field(0.0, ge=0.0, le=100.0, allow_inf_nan=False,
                                description="measurement noise RMS in counts (or 1/4096 rev if no quantization)")
    input_delay: int = Field(0, ge=0, le=100, description="ticks of input delay")


#: ``--actuation realistic``: 50 Hz hold with rounding, 50 ms lag, 4096 counts/rev, 1 count RMS, 1 ms delay
REALISTIC = dict(esc_hold=True, rotor_lag=0.05, counts_per_rev=4096, noise_counts=1.0, input_delay=1)
IDEAL = dict(esc_hold=False, rotor_lag=0.0, counts_per_rev=0, noise_counts=0.0, input_delay=0)


class ServoConfig(_Model):
    """The phi tilt servo: pulse = center_us + phi * us_per_rad, within limits, slew limited."""

    center_us: float = Field(1500.0, ge=500.0, le=2500.0, allow_inf_nan=False)
    us_per_rad: float = Field(636.6, ge=-3000.0, le=3000.0, allow_inf_nan=False,
                              description="negative for a mirrored servo")
    phi_min: float = Field(-0.8, ge=-1.8, lt=0.0, allow_inf_nan=False)
    phi_max: float = Field(0.8, gt=0.0, le=1.33, allow_inf_nan=False)
    slew: float = Field(8.0, ge=0.0, le=100.0, allow_inf_nan=False, description="rad/s, 0 = no limit")

    @model_validator(mode="after")
    def _pulse_nonzero(self) -> "ServoConfig":
        if self.us_per_rad == 0.0:
            raise ValueError("us_per_rad must not be 0")
        return self


class EscConfig(_Model):
    arm_time: float = Field(2.0, ge=0.0, le=30.0, allow_inf_nan=False,
                            description="s of 800 us (zero command) before any other value")


class SafetyConfig(_Model):
    """Failsafe triggers (each latches FAILSAFE until an explicit disarm)."""

    stale_ms: float = Field(20.0, gt=0.0, le=1000.0, allow_inf_nan=False,
                            description="no fresh sample for this long")
    theta_min: float = Field(-1.2, ge=-math.pi, le=0.0, allow_inf_nan=False)
    theta_max: float = Field(1.2, ge=0.0, le=math.pi, allow_inf_nan=False)
    theta_rate_max: float = Field(5.0, gt=0.0, le=100.0, allow_inf_nan=False, description="rad/s")
    psi_rate_max: float = Field(10.0, gt=0.0, le=100.0, allow_inf_nan=False, description="rad/s")
    rate_filter: float = Field(30.0, gt=0.0, le=1000.0, allow_inf_nan=False,
                               description="rad/s cut-off of the rate estimate the checks use")
    overrun_streak: int = Field(10, ge=1, le=10000, description="consecutive overruns")
    failsafe_linger: float = Field(0.5, ge=0.0, le=60.0, allow_inf_nan=False,
                                   description="s of zero command before a non-service run exits")
    sidecar_stall_ms: float = Field(5000.0, ge=20.0, le=60000.0, allow_inf_nan=False,
                                    description="a sidecar that drains no record for this long is "
                                    "lost (dead or stopped: within 5 ms)")


class RealtimeConfig(_Model):
    sched_fifo: bool = Field(True, description="ask for SCHED_FIFO (false: stay SCHED_OTHER)")
    fifo_priority: int = Field(80, ge=1, le=99)
    cpus: list[Annotated[int, Field(ge=0, le=4095)]] = Field([],
                                                            description="CPU affinity, [] = leave")
    lock_memory: bool = True
    require_realtime: bool = False
    spin_margin_us: float = Field(800.0, ge=0.0, le=20000.0, allow_inf_nan=False,
                                  description="sim:// in real time: sleep until this long before "
                                  "the deadline, then spin (docs/daemon.md)")
    stale_margin_us: float = Field(500.0, ge=0.0, le=100000.0, allow_inf_nan=False,
                                   description="frame wait timeout beyond one period (hardware)")


class DaemonConfig(_Model):
    ctl_socket: str = Field("", max_length=200, description="'' = /run/tdfh-rt/ctl.sock or a per-user path")
    log_dir: str = Field("logs", min_length=1, max_length=400, description="one MCAP file per run")
    log_keep_files: int = Field(200, ge=1, le=100000, description="rotation: newest files kept")
    log_max_mb: float = Field(5000.0, gt=0.0, le=1e7, allow_inf_nan=False,
                              description="rotation: total size of the log folder")
    log_chunk_kib: int = Field(256, ge=16, le=65536, description="MCAP chunk size (uncompressed)")
    status_period: float = Field(1.0, gt=0.0, le=60.0, allow_inf_nan=False)
    setpoint_speed: float = Field(0.1, gt=0.0, le=5.0, allow_inf_nan=False,
                                  description="rad/s mean speed of a setpoint move")
    setpoint_min_time: float = Field(2.0, gt=0.0, le=600.0, allow_inf_nan=False,
                                     description="s, shortest setpoint move")


class AxisEncoderConfig(_Model):
    counts_per_rev: int = Field(4096, ge=16, le=1 << 24)
    sign: Literal[1, -1] = 1
    zero_angle: float = Field(0.0, ge=-math.pi, le=math.pi, allow_inf_nan=False,
                              description="rad at zero counts")


class EncoderConfig(_Model):
    pitch: AxisEncoderConfig = AxisEncoderConfig(zero_angle=-0.9)
    yaw: AxisEncoderConfig = AxisEncoderConfig()


class BridgeConfig(_Model):
    """The serial and CAN backends (firmware_bridge/PROTOCOL.md); lifecycle side."""

    baud: int = Field(921600, ge=460800, le=12_000_000,
                      description="serial rate; 1 kHz needs >= 460800 (USB CDC ignores it)")
    can_bitrate: int = Field(1_000_000, ge=500_000, le=1_000_000,
                             description="for CAN interfaces that take one (socketcan: ip link)")
    hello_timeout: float = Field(1.0, gt=0.0, le=30.0, allow_inf_nan=False,
                                 description="s to wait for the MCU's HELLO at open")
    watchdog_max_ms: int = Field(100, ge=1, le=255,
                                 description="refuse an MCU whose command watchdog is longer")
    rx_queue: int = Field(8, ge=1, le=1024, description="samples queued for the loop; older ones "
                          "are dropped and counted")
    bad_frame_limit: int = Field(50, ge=1, le=100000,
                                 description="refused frames in a row that make a backend error")
    tx_fail_limit: int = Field(50, ge=1, le=100000,
                               description="failed writes in a row that make a backend error")
    reconnect_s: float = Field(0.25, ge=0.01, le=10.0, allow_inf_nan=False,
                               description="s between attempts to reopen a lost serial device")
    link_loss_max: float = Field(0.2, gt=0.0, le=1.0, allow_inf_nan=False,
                                 description="share of the MCU's samples lost over the window that "
                                 "trips 'link degraded' (1 = never)")
    link_window_ms: int = Field(1000, ge=10, le=60000,
                                description="sliding window of the loss check, in MCU samples (ms)")


class TelemetryConfig(_Model):
    """MAVLink 2 telemetry and the signed command channel (docs/telemetry.md); sidecar side."""

    enabled: bool = Field(False, description="run telemetry (also turned on by run --mavlink)")
    endpoint: str = Field("udpout:127.0.0.1:14550", max_length=80,
                          description="udpout:HOST:PORT or udpin:HOST:PORT; localhost by default")
    system_id: int = Field(1, ge=1, le=255, description="MAVLink system id (component id is 1)")
    key_file: str = Field("", max_length=400, description="signing key (tdfh-rt keygen); '' = no "
                          "command channel")
    timestamp_file: str = Field("", max_length=400, description="keeps the signing timestamp across "
                                "restarts (a bench computer without a clock); '' = wall clock only")
    allow_param_write: bool = Field(False, description="signed PARAM_SET may change the gains "
                                    "(while DISARMED)")
    unsigned_reads: bool = Field(True, description="answer unsigned heartbeats and parameter reads")
    attitude_hz: float = Field(50.0, ge=1.0, le=200.0, allow_inf_nan=False)
    named_value_hz: float = Field(10.0, ge=0.0, le=100.0, allow_inf_nan=False,
                                  description="NAMED_VALUE_FLOAT rate, 0 = off")
    sys_status_hz: float = Field(1.0, ge=0.1, le=10.0, allow_inf_nan=False)

    @field_validator("endpoint")
    @classmethod
    def _endpoint(cls, v: str) -> str:
        parse_endpoint(v)
        return v


class Config(_Model):
    plant: PlantConfig = PlantConfig()
    ffc: FFCConfig = FFCConfig()
    lqr: LQRConfig = LQRConfig()
    saturation: SaturationConfig = SaturationConfig()
    loop: LoopConfig = LoopConfig()
    actuation: ActuationConfig = ActuationConfig()
    servo: ServoConfig = ServoConfig()
    esc: EscConfig = EscConfig()
    safety: SafetyConfig = SafetyConfig()
    realtime: RealtimeConfig = RealtimeConfig()
    daemon: DaemonConfig = DaemonConfig()
    encoder: EncoderConfig = EncoderConfig()
    bridge: BridgeConfig = BridgeConfig()
    telemetry: TelemetryConfig = TelemetryConfig()

    @model_validator(mode="after")
    def _spin_below_period(self) -> "Config":
        period_us = 1e6 / self.loop.rate_hz
        if not self.realtime.spin_margin_us < 0.95 * period_us:
            raise ValueError(f"realtime.spin_margin_us = {self.realtime.spin_margin_us} must be below "
                             f"95 % of the loop period (allowed: < {0.95 * period_us:g} us), or the "
                             "kernel's real-time throttling stalls the loop")
        return self

    @model_validator(mode="after")
    def _servo_inside_admissible(self) -> "Config":
        lo, hi = _model.admissible_phi(self.plant.params())
        margin = 0.2
        if not (self.servo.phi_min >= lo + margin and self.servo.phi_max <= hi - margin):
            raise ValueError(f"servo limits [{self.servo.phi_min}, {self.servo.phi_max}] must stay "
                             f"{margin} rad inside the admissible phi interval ({lo:.3f}, {hi:.3f}) "
                             f"(allowed: phi_min >= {lo + margin:.3f}, phi_max <= {hi - margin:.3f})")
        return self


# -------------------------------------------------------------------------------------- scenario

class MoveConfig(_Model):
    t_i: float = Field(ge=0.0, le=1e6, allow_inf_nan=False)
    t_f: float = Field(ge=0.0, le=1e6, allow_inf_nan=False)
    to: float = Field(ge=-1e3, le=1e3, allow_inf_nan=False)

    @model_validator(mode="after")
    def _order(self) -> "MoveConfig":
        if self.t_f < self.t_i:
            raise ValueError(f"t_f ({self.t_f}) must be >= t_i ({self.t_i})")
        return self


class ReferenceConfig(_Model):
    initial: float = Field(ge=-1e3, le=1e3, allow_inf_nan=False)
    moves: list[MoveConfig] = []

    @model_validator(mode="after")
    def _no_overlap(self) -> "ReferenceConfig":
        end = -math.inf
        for i, mv in enumerate(sorted(self.moves, key=lambda mv: mv.t_i)):
            if mv.t_i < end:
                raise ValueError(f"move {i} starts at {mv.t_i} before the previous one ends at {end}")
            end = mv.t_f
        return self


class ScenarioConfig(_Model):
    name: str = Field(min_length=1, max_length=64)
    description: str = ""
    duration: float = Field(gt=0.0, le=86400.0, allow_inf_nan=False, description="s")
    theta0: float = Field(-0.9, ge=-math.pi / 2, le=math.pi / 2, allow_inf_nan=False)
    psi0: float = Field(0.0, ge=-1e3, le=1e3, allow_inf_nan=False)
    theta: ReferenceConfig
    psi: ReferenceConfig


#: the config sections, from the model (never a hand list): a scenario file may override any of them
SECTIONS = tuple(Config.model_fields)

#: a scenario file: the ``[scenario]`` table plus optional overrides of any config section
ScenarioFile = create_model("ScenarioFile", __base__=_Model, scenario=(ScenarioConfig, ...),
                            **{name: (dict[str, Any] | None, None) for name in SECTIONS})


# ------------------------------------------------------------------------------------ formatting

def _loc(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "(top level)"


def _allowed(err: dict) -> str:
    ctx = err.get("ctx") or {}
    bits = []
    for key, sym in (("ge", ">="), ("gt", ">"), ("le", "<="), ("lt", "<")):
        if key in ctx:
            bits.append(f"{sym} {ctx[key]}")
    if "min_length" in ctx and "max_length" in ctx and ctx["min_length"] == ctx["max_length"]:
        bits.append(f"exactly {ctx['min_length']} items")
    else:
        if "min_length" in ctx:
            bits.append(f"at least {ctx['min_length']} items")
        if "max_length" in ctx:
            bits.append(f"at most {ctx['max_length']} items")
    if err.get("type") == "finite_number":
        bits.append("a finite number")
    return f" (allowed: {', '.join(bits)})" if bits else ""


def _model_at(model, loc) -> type | None:
    """The model class that holds the key at ``loc`` (``loc[:-1]`` walked through the fields)."""
    for part in loc[:-1]:
        if isinstance(part, int):
            continue
        field = model.model_fields.get(part)
        if field is None:
            return None
        todo, found = [field.annotation], None
        while todo and found is None:        # unwrap Optional, list[...] and unions
            t = todo.pop()
            if isinstance(t, type) and issubclass(t, BaseModel):
                found = t
            else:
                todo.extend(typing.get_args(t))
        if found is None:
            return None
        model = found
    return model


def _did_you_mean(title: str, loc) -> str:
    """'; did you mean m?' for an unknown key: the nearest key of the same table (difflib), or a key
    the unknown one starts with (``mass`` -> ``m``); else the allowed keys."""
    root = next((c for c in _all_models() if c.__name__ == title), None)
    model = _model_at(root, loc) if root is not None and loc else None
    if model is None or not isinstance(loc[-1], str):
        return ""
    key, names = loc[-1], list(model.model_fields)
    near = difflib.get_close_matches(key, names, n=1, cutoff=0.6)
    if not near:
        by_lower = {n.lower(): n for n in names}
        near = difflib.get_close_matches(key.lower(), list(by_lower), n=1, cutoff=0.6)
        near = [by_lower[n] for n in near]
    if not near:
        near = sorted((n for n in names if key.lower().startswith(n.lower())), key=len)[-1:]
    if near:
        return f"; did you mean {near[0]}?"
    return f" (allowed keys: {', '.join(names)})"


def _all_models() -> list[type]:
    out, todo = [], [_Model]
    while todo:
        c = todo.pop()
        out.append(c)
        todo.extend(c.__subclasses__())
    return out


def format_errors(exc: ValidationError, prefix: str = "") -> list[str]:
    """One line per error: the TOML path, what is wrong and the allowed range."""
    lines = []
    for err in exc.errors(include_url=False):
        loc = err["loc"]
        # drop pydantic's internal union/function tags from the location
        loc = tuple(p for p in loc if not (isinstance(p, str) and ("[" in p or p.startswith("function"))))
        path = _loc(loc)
        if prefix:
            path = f"{prefix}.{path}" if path != "(top level)" else prefix
        msg = err["msg"]
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        if err.get("type") == "extra_forbidden":
            msg = "unknown key" + _did_you_mean(exc.title, loc)
        lines.append(f"{path}: {msg}{_allowed(err)}")
    return lines


# --------------------------------------------------------------------------------------- loading

#: deepest nesting of arrays and tables a config or scenario file may have (the schema needs 4)
MAX_TOML_DEPTH = 16


def _too_deep(data: dict) -> str | None:
    """The key path of the first value nested deeper than MAX_TOML_DEPTH, else None (iterative)."""
    todo = [(data, "", 1)]
    while todo:
        obj, where, depth = todo.pop()
        if depth > MAX_TOML_DEPTH:
            return where or "(top level)"
        items = obj.items() if isinstance(obj, dict) else enumerate(obj)
        for k, v in items:
            if isinstance(v, (dict, list)):
                key = f"{where}.{k}" if isinstance(k, str) and where else (k if isinstance(k, str)
                                                                           else f"{where}[{k}]")
                todo.append((v, key, depth + 1))
    return None


def _deep_line(text: str) -> str:
    """Where a file too deep for the parser first nests past MAX_TOML_DEPTH: 'line N (key)'."""
    table = ""
    for n, line in enumerate(text.splitlines(), 1):
        stripped = line.strip()
        if stripped.startswith("[") and "=" not in stripped and stripped.count("[") <= 2:
            table = stripped.strip("[]").strip()
            continue
        key, eq, value = line.partition("=")
        depth = 0
        for ch in value if eq else "":
            depth += ch in "[{"
            depth -= ch in "]}"
            if depth > MAX_TOML_DEPTH:
                key = key.strip()
                return f"line {n} ({table + '.' + key if table else key})"
    return "somewhere"


def read_toml(path: str | Path) -> dict:
    p = Path(path)
    try:
        with open(p, "rb") as f:
            data = tomllib.load(f)
    except RecursionError:
        try:
            where = _deep_line(p.read_text(errors="replace"))
        except OSError:
            where = "somewhere"
        raise ConfigError([f"{p}: {where}: arrays or inline tables nested too deeply "
                           f"(allowed: {MAX_TOML_DEPTH} levels)"]) from None
    except FileNotFoundError:
        raise ConfigError([f"{p}: no such file"]) from None
    except IsADirectoryError:
        raise ConfigError([f"{p}: is a directory, not a TOML file"]) from None
    except PermissionError:
        raise ConfigError([f"{p}: permission denied"]) from None
    except UnicodeDecodeError as e:
        raise ConfigError([f"{p}: not UTF-8 text ({e.reason})"]) from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError([f"{p}: TOML syntax error: {e}"]) from None
    where = _too_deep(data)
    if where is not None:
        raise ConfigError([f"{p}: {where}: arrays or tables nested too deeply "
                           f"(allowed: {MAX_TOML_DEPTH} levels)"])
    return data


def deep_merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def validate_config(data: dict, source: str = "") -> Config:
    try:
        return Config.model_validate(data)
    except ValidationError as e:
        raise ConfigError([f"{source}: {line}" if source else line for line in format_errors(e)]) from None


def config_only(data: dict, source: str = "") -> Config:
    """A config file's own sections validated. A ``[scenario]`` table makes it a scenario file,
    which is refused here (it would be ignored: the run would fly another scenario)."""
    if "scenario" in data:
        where = f"{source}: " if source else ""
        raise ConfigError([f"{where}[scenario]: this is a scenario file, not a config (a config file "
                           "holds config sections only; run and sim take a scenario with --scenario FILE)"])
    return validate_config(data, source=source)


def load_file(path: str | Path) -> Config:
    """One config file alone (no scenario applied), validated. Bad files raise ConfigError."""
    return config_only(read_toml(path), source=str(path))


def load_scenario_file(name_or_file: str) -> tuple[ScenarioConfig, dict]:
    """The scenario and its config overrides (a dict of sections)."""
    path = scenario_path(name_or_file)
    data = read_toml(path)
    try:
        sf = ScenarioFile.model_validate(data)
    except ValidationError as e:
        raise ConfigError([f"{path}: {line}" for line in format_errors(e)]) from None
    overrides = {k: v for k, v in data.items() if k in SECTIONS}
    return sf.scenario, overrides


def load(config_file: str | None = None, scenario: str = "paper",
         cli_overrides: dict | None = None) -> tuple[Config, ScenarioConfig]:
    """Resolve the effective config: defaults < config file < scenario file < command line."""
    data: dict = {}
    sources = []
    if config_file is not None:
        file_data = read_toml(config_file)
        # on its own first: a bad value is refused even where the scenario would override it
        config_only(file_data, source=str(config_file))
        data = deep_merge(data, file_data)
        sources.append(str(config_file))
    scen, overrides = load_scenario_file(scenario)
    path = scenario_path(scenario)
    # a scenario file is named by its path too: its name is only what its [scenario] table says
    label = f"scenario {scen.name}" if path.parent == SCENARIO_DIR else f"{path} (scenario {scen.name})"
    data = deep_merge(data, overrides)
    if cli_overrides:
        data = deep_merge(data, cli_overrides)
    cfg = validate_config(data, source=" + ".join(sources + [label]))
    errors = reference_range_errors(scen, cfg)
    if errors:
        raise ConfigError([f"{label}: {line}" for line in errors])
    return cfg, scen


def reference_range_errors(scen: ScenarioConfig, cfg: Config) -> list[str]:
    """The pitch references of ``scen`` (its initial value and every move's target) outside the
    range a setpoint may ask for, ``plant.theta_min <= theta <= plant.theta_max`` (the stops): a
    reference beyond a stop drives the body into it at full thrust for as long as it lasts. A move
    between two values stays between them, so the ends are enough."""
    lo, hi = cfg.plant.theta_min, cfg.plant.theta_max
    refs = [("theta.initial", scen.theta.initial)]
    refs += [(f"theta.moves[{i}].to", mv.to) for i, mv in enumerate(scen.theta.moves)]
    return [f"{name} = {v} rad is outside the pitch range (allowed: {lo} <= theta <= {hi}, "
            "the stops: plant.theta_min, plant.theta_max)" for name, v in refs if not lo <= v <= hi]


def check_file(path: str | Path) -> list[str]:
    """All errors in a config or scenario file (empty list: OK)."""
    try:
        data = read_toml(path)
    except ConfigError as e:
        return e.errors
    errors: list[str] = []
    scen = None
    if "scenario" in data:
        try:
            scen = ScenarioFile.model_validate(data).scenario
        except ValidationError as e:
            errors.extend(format_errors(e))
        data = {k: v for k, v in data.items() if k in SECTIONS}
    try:
        cfg = Config.model_validate(data)
    except ValidationError as e:
        errors.extend(line for line in format_errors(e) if line not in errors)
    else:
        if scen is not None:
            # against the file's own [plant], else the defaults; a run's config may narrow the range,
            # which ``load`` checks again
            errors.extend(f"scenario: {line}" for line in reference_range_errors(scen, cfg))
    return [f"{path}: {line}" for line in errors]


def config_to_toml(cfg: Config) -> str:
    """Render a config as TOML (no external writer needed: the structure is two levels deep)."""
    data = cfg.model_dump()
    lines: list[str] = []

    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        raise TypeError(type(v))

    def table(name: str, d: dict) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict) and v is not None}
        subs = {k: v for k, v in d.items() if isinstance(v, dict)}
        lines.append(f"[{name}]")
        for k, v in scalars.items():
            lines.append(f"{k} = {value(v)}")
        lines.append("")
        for k, v in subs.items():
            table(f"{name}.{k}", v)

    for name, section in data.items():
        table(name, section)
    return "\n".join(lines)
