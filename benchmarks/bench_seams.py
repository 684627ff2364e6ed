"""Safety at the process seams: how fast a lost sidecar gives the zero command, and how fast the
operator's stop gets through while 40 idle connections are held. Prints one JSON document.

- ``sidecar_loss``: ``tdfh-rt run`` flying (HIL over a pty with ``python -m hil serial``, or
  ``sim://``), SIGKILL of its sidecar process at a random moment of ACTIVE flight. The figure is the
  time from just before ``kill()`` to the moment the host wrote its first zero command (the
  ``perf_counter_ns`` the daemon reports in ``summary.sidecar``; both ends read CLOCK_MONOTONIC), and
  to the tick that noticed the loss.
- ``stop_with_idle``: a ``sim://`` run, 40 idle control connections held, then ``stop``: the round
  trip of the request in this process (socket, sidecar, mailbox, the loop's ack), and the wall time of
  the ``tdfh-rt ctl stop`` command (which adds a Python start-up).

Usage: python benchmarks/bench_seams.py [--tries 20] [--backend hil|sim] [--stop-tries 10]
Nothing here asserts.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tdfh_rt.cli.ctl import CtlError, request

PY = sys.executable
HIL_CONFIG = """\
[esc]
arm_time = 0.5
[bridge]
reconnect_s = 0.05
watchdog_max_ms = 255
rx_queue = 64
[safety]
stale_ms = 250
"""


def _env() -> dict:
    return {k: v for k, v in os.environ.items() if k not in ("INVOCATION_ID", "NOTIFY_SOCKET")}


def _status(sock: str) -> dict | None:
    try:
        r = request(sock, {"cmd": "status"}, timeout=5)
    except CtlError:
        return None
    return r.get("status") if r.get("ok") else None


def _wait(pred, timeout: float, proc):
    """The value of ``pred`` once true; None if the daemon ended (or never got there) first."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if proc.poll() is not None:
            return None
        v = pred()
        if v:
            return v
        time.sleep(0.02)
    return None


def _early(proc) -> str:
    """What a daemon that ended before the measurement said (counted, not measured)."""
    if proc.poll() is None:
        proc.kill()
    out, err = proc.communicate()
    try:
        s = json.loads(out)
        return f"ended before the kill: {proc.returncode} {s['final_state']} {s['failsafe_reason']}"
    except ValueError:
        return f"ended before the kill: exit {proc.returncode}: {err.strip()[-200:]}"


def _emulator(d: Path, i: int, cfg: Path):
    link = d / f"emu{i}.pty"
    p = subprocess.Popen([PY, "-m", "hil", "serial", "--link", str(link), "--watchdog-ms", "250",
                          "--config", str(cfg), "--summary-json", str(d / f"emu{i}.json")],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=_env())
    t0 = time.monotonic()
    while not link.is_symlink():
        if p.poll() is not None or time.monotonic() - t0 > 30:
            raise SystemExit(f"the emulator did not start: {p.communicate()[1][-2000:]}")
        time.sleep(0.02)
    return p, link


def sidecar_loss(tries: int, backend: str, d: Path) -> dict:
    cfg = d / "hil.toml"
    cfg.write_text(HIL_CONFIG)
    to_zero, to_detect, reasons = [], [], []
    for i in range(tries):
        emu = None
        args = ["run", "--duration", "0", "--quiet", "--json", "--no-log",
                "--ctl-socket", str(d / f"s{i}.sock")]
        if backend == "hil":
            emu, link = _emulator(d, i, cfg)
            args += ["--backend", f"serial://{link}", "--arm", "--config", str(cfg)]
        p = subprocess.Popen([PY, "-m", "tdfh_rt", *args], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, env=_env())
        try:
            sock = str(d / f"s{i}.sock")
            st = _wait(lambda: (s := _status(sock)) and s.get("state") == "ACTIVE" and s, 60, p)
            time.sleep(random.uniform(0.2, 0.7))
            if st is None or p.poll() is not None:
                reasons.append(_early(p))
                continue
            t_kill = time.perf_counter_ns()
            os.kill(st["sidecar_pid"], signal.SIGKILL)
            out, err = p.communicate(timeout=60)
        finally:
            if p.poll() is None:
                p.kill()
                p.communicate()
            if emu is not None:
                emu.send_signal(signal.SIGINT)
                emu.communicate(timeout=30)
        s = json.loads(out)
        reasons.append(f"{p.returncode} {s['failsafe_reason']}: {s.get('sidecar', {}).get('lost')}")
        side = s.get("sidecar") or {}
        if side.get("zero_command_ns"):
            to_zero.append((side["zero_command_ns"] - t_kill) / 1e6)
            to_detect.append((side["detected_ns"] - t_kill) / 1e6)
    return {"backend": backend, "tries": tries,
            "outcomes": {r: reasons.count(r) for r in sorted(set(reasons))},
            "kill_to_zero_command_ms": _stats(to_zero), "kill_to_detection_ms": _stats(to_detect)}


def stop_with_idle(tries: int, d: Path, idle: int = 40) -> dict:
    inproc, cli, outcomes = [], [], []
    for i in range(2 * tries):
        sock = str(d / f"t{i}.sock")
        p = subprocess.Popen([PY, "-m", "tdfh_rt", "run", "--duration", "0", "--quiet", "--json",
                              "--no-log", "--ctl-socket", sock], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, env=_env())
        held = []
        try:
            if not _wait(lambda: (s := _status(sock)) and s.get("state") == "ACTIVE", 60, p):
                outcomes.append(_early(p))
                continue
            for _ in range(idle):
                c = socket.socket(socket.AF_UNIX)
                c.connect(sock)
                held.append(c)
            time.sleep(0.2)
            t0 = time.perf_counter()
            if i % 2 == 0:
                ok = request(sock, {"cmd": "stop"}, timeout=10)["ok"]
                inproc.append((time.perf_counter() - t0) * 1e3)
            else:
                r = subprocess.run([PY, "-m", "tdfh_rt", "ctl", "--socket", sock, "stop"],
                                   capture_output=True, text=True, timeout=60, env=_env())
                ok = r.returncode == 0
                cli.append((time.perf_counter() - t0) * 1e3)
            outcomes.append("ok" if ok else "refused")
            p.communicate(timeout=60)
        finally:
            for c in held:
                c.close()
            if p.poll() is None:
                p.kill()
                p.communicate()
    return {"idle_connections": idle, "outcomes": {o: outcomes.count(o) for o in set(outcomes)},
            "request_round_trip_ms": _stats(inproc), "ctl_stop_command_ms": _stats(cli)}


def _stats(xs: list[float]) -> dict:
    if not xs:
        return {"n": 0}
    return {"n": len(xs), "median": round(statistics.median(xs), 3), "max": round(max(xs), 3),
            "min": round(min(xs), 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tries", type=int, default=20)
    ap.add_argument("--backend", choices=("hil", "sim"), default="hil")
    ap.add_argument("--stop-tries", type=int, default=10)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-seams-") as d:
        out = {"sidecar_loss": sidecar_loss(a.tries, a.backend, Path(d)),
               "stop_with_idle": stop_with_idle(a.stop_tries, Path(d)),
               "cpus": os.cpu_count(), "root": os.geteuid() == 0}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
