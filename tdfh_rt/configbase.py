"""The parts of the config that need no pydantic: the sections' methods, the paper's poles, the
endpoint syntax and the built-in scenario files.

``tdfh_rt.config`` builds its pydantic models on these (each model with a method inherits it from
here), and the validated configs of past runs (``tdfh_rt.configcache``) are read back as objects
with the same methods, so that ``tdfh-rt run`` can start without importing pydantic
(docs/daemon.md, "Start-up"). Lifecycle side only: nothing here runs per tick.
"""

from __future__ import annotations

from pathlib import Path

from tdfh_rt.control import model as _model
from tdfh_rt.errors import ConfigError

#: Table 2 of the paper: the FFC closed-loop poles, [re, im] per pole
PITCH_POLES = [[-43.28, 0.0], [-0.74, 0.0], [-0.48, 2.17], [-0.48, -2.17]]
YAW_POLES = [[-5.01, 0.0], [-0.55, 0.0], [-1.06, 1.79], [-1.06, -1.79]]

#: the built-in scenario files (``--scenario NAME``)
SCENARIO_DIR = Path(__file__).parent / "scenarios"


# ------------------------------------------------------------------------- the sections' methods

class PlantMethods:
    """``[plant]``: the plant parameters of the control math."""

    __slots__ = ()

    def params(self) -> _model.PlantParams:
        return _model.PlantParams(L=self.L, m=self.m, J_theta=self.J_theta, J_psi=self.J_psi,
                                  B_theta=self.B_theta, B_psi=self.B_psi, k_tt=self.k_tt,
                                  k_pt=self.k_pt, k_pp=self.k_pp, k_tp=self.k_tp, g=self.g)


class AxisDesignMethods:
    """``[ffc.pitch]``, ``[ffc.yaw]``: the poles of a design given by poles or by gains."""

    __slots__ = ()

    def pole_list(self) -> list[complex]:
        if self.poles is not None:
            return [complex(re, im) for re, im in self.poles]
        import numpy as np  # lazy: only a design given by its gains needs it (start-up)
        return list(np.roots(np.concatenate(([1.0], np.asarray(self.k[::-1], dtype=float)))))

    @property
    def m(self) -> int:
        return (len(self.poles) if self.poles is not None else len(self.k)) - 3


class LoopMethods:
    """``[loop]``: the period of the loop."""

    __slots__ = ()

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz


#: the methods of each config model that has some, by the model's class name
METHODS = {"PlantConfig": PlantMethods, "AxisDesignConfig": AxisDesignMethods,
           "LoopConfig": LoopMethods}


# ------------------------------------------------------------------------------------- endpoints

def parse_endpoint(text: str) -> tuple[str, str, int]:
    """``udpout:HOST:PORT`` (send to a ground station listening there) or ``udpin:HOST:PORT`` (listen
    there, answer whoever sent last) -> (kind, host, port). HOST is an IPv4 address or ``localhost``.
    Raises ValueError with the allowed forms."""
    import ipaddress  # lazy: only a telemetry endpoint needs it (start-up)
    allowed = "allowed: udpout:HOST:PORT or udpin:HOST:PORT, HOST an IPv4 address or localhost"
    parts = text.split(":") if isinstance(text, str) else []
    if len(parts) != 3 or parts[0] not in ("udpout", "udpin"):
        raise ValueError(f"endpoint '{text}' ({allowed}, e.g. udpout:127.0.0.1:14550)")
    kind, host, port = parts
    if host == "localhost":
        host = "127.0.0.1"
    try:
        ipaddress.IPv4Address(host)
    except ValueError:
        raise ValueError(f"endpoint '{text}': host '{parts[1]}' ({allowed})") from None
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"endpoint '{text}': port '{port}' (allowed: 1-65535)")
    return kind, host, int(port)


# ------------------------------------------------------------------------------------- scenarios

def scenario_names() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def scenario_path(name_or_file: str) -> Path:
    p = Path(name_or_file)
    if p.suffix == ".toml" or p.exists() or "/" in name_or_file:
        return p
    builtin = SCENARIO_DIR / f"{name_or_file}.toml"
    if not builtin.exists():
        raise ConfigError([f"--scenario: unknown scenario '{name_or_file}' "
                           f"(allowed: {', '.join(scenario_names())} or a .toml file)"])
    return builtin
