"""Option values shared by several commands: disturbance cases and the actuation presets."""

from __future__ import annotations

from tdfh_rt.errors import UsageError


def parse_cases(spec: str) -> list[int]:
    """``--case N[,N...]|all`` -> the cases in order; a bad or repeated entry is a ``UsageError``."""
    if spec == "all":
        return [1, 2, 3, 4, 5]
    out = []
    for part in spec.split(","):
        part = part.strip()
        if not part.isdigit() or int(part) not in (1, 2, 3, 4, 5):
            raise UsageError(f"--case: '{part}' is not a disturbance case (allowed: 1-5, a comma list, or all)")
        if int(part) in out:
            raise UsageError(f"--case: case {int(part)} is given twice (each case runs once)")
        out.append(int(part))
    return out


def actuation_overrides(mode: str | None) -> dict:
    if mode is None:
        return {}
    from tdfh_rt.config import IDEAL, REALISTIC   # lazy: pydantic kept off --help
    if mode == "realistic":
        return {"actuation": dict(REALISTIC), "plant": {"stops": True}}
    if mode == "ideal":
        return {"actuation": dict(IDEAL)}
    raise UsageError(f"--actuation: '{mode}' (allowed: ideal, realistic)")


def actuation_label(cfg) -> str:
    from tdfh_rt.config import IDEAL, REALISTIC   # lazy: pydantic kept off --help
    a = cfg.actuation.model_dump()
    if all(a[k] == v for k, v in REALISTIC.items()) and cfg.plant.stops:
        return "realistic"
    if all(a[k] == v for k, v in IDEAL.items()):
        return "ideal"
    return "custom"
