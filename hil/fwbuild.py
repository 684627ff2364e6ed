"""Builds of the firmware sources for the host, on demand: the SITL binary (``make ... sitl``) and the
MCU core's shared library (``make ... libmcu``). Each is built again when missing or older than its
sources; without gcc or make, or when the sources are not beside this installation, the error names
the one command to run. Lifecycle side (never in a tick)."""

from __future__ import annotations

import fcntl
import os
import shutil
import subprocess
from pathlib import Path

FW_DIR = Path(__file__).resolve().parents[1] / "firmware_bridge" / "firmware"
BUILD_DIR = FW_DIR / "build"
CORE_SOURCES = ("tdfh_proto.c", "tdfh_proto.h", "tdfh_mcu.c", "tdfh_mcu.h")


class FirmwareBuildError(Exception):
    """A host build of the firmware cannot be had; the message says what to do."""


def build_command(target: str) -> str:
    return f"make -C firmware_bridge/firmware {target}"


def ensure_built(target: str, output: Path, sources: list[Path], what: str, log=None) -> Path:
    """``output``, built with ``make target`` when it is missing or older than ``sources``."""
    command = build_command(target)
    if not all(s.is_file() for s in sources):
        raise FirmwareBuildError(f"the firmware sources are not beside this installation of hil (use a "
                                 f"source checkout, or build {what} there with: {command})")
    newest = max(s.stat().st_mtime for s in sources)
    if output.is_file() and output.stat().st_mtime >= newest:
        return output
    if shutil.which("make") is None or shutil.which("gcc") is None:
        raise FirmwareBuildError(f"{what} is not built and gcc or make is missing (Debian: apt-get "
                                 f"install gcc make), then build it with: {command}")
    if log:
        log(f"building {what}: {command}")
    output.parent.mkdir(parents=True, exist_ok=True)
    with open(output.parent / f".{target}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)          # two emulators starting at once build it once
        if not (output.is_file() and output.stat().st_mtime >= newest):
            r = subprocess.run(["make", "-s", "-C", str(FW_DIR), target], capture_output=True,
                               text=True, timeout=300)
            if r.returncode != 0 or not output.is_file():
                tail = (r.stderr or r.stdout).strip().splitlines()[-5:]
                raise FirmwareBuildError(f"building {what} failed ({command}): " + " / ".join(tail))
    if not os.access(output, os.R_OK):
        raise FirmwareBuildError(f"{output} is not readable (build it again with: {command})")
    return output
