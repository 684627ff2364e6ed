"""The MCU seam's figures, printed as one JSON document (not a test).

    python benchmarks/bench_mcu_seam.py                     # both parts
    python benchmarks/bench_mcu_seam.py --resets 20 --no-loss
    python benchmarks/bench_mcu_seam.py --resets 0 --seconds 20

- ``resets``: ``--resets N`` flights of ``tdfh-rt run --arm --case 3`` against ``python -m hil serial``
  over a pty, each with an MCU reboot 1 s after arming, rotating over the kinds ``reset`` (counts go
  on), ``reset-zero`` (counts restart) and ``reset-silent`` (boot HELLO lost). Per flight, from the
  emulator: the time from the reboot to the first zero command that reached the rebooted MCU
  (``zero_command_ms``: the host noticed, latched FAILSAFE and its command came back), and the largest
  ESC pulse the rebooted MCU drove (``max_esc_us_after``, must be 800). Median and max over the tries.
- ``loss``: ``--seconds`` (20) of case 3 over the emulator at 0, 1 and 5 % random frame loss (both
  directions), the ISE of each, next to ``tdfh-rt run --lockstep`` with the same realistic actuation.
  The loss-rate limit in force (``bridge.link_loss_max`` over ``bridge.link_window_ms``) is printed.

The runs use the slack of a loaded machine (MCU watchdog 250 ms, stale limit 250 ms, as
tests/test_hil.py) but the default loss limit, which is what they measure; the machine's load
average is printed beside the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
# the slack of tests/test_hil.py's TOLERANT config: short arming, MCU watchdog and stale limit 250 ms
CONFIG = ("esc = {arm_time = 0.5}\n"
          "bridge = {reconnect_s = 0.05, watchdog_max_ms = 255, rx_queue = 64}\n"
          "safety = {stale_ms = 250}\n")
EMU_SLACK = ["--watchdog-ms", "250"]
KINDS = ("reset", "reset-zero", "reset-silent")


def _env() -> dict:
    return {k: v for k, v in os.environ.items()
            if k not in ("INVOCATION_ID", "NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}


def flight(tmp: Path, name: str, emu_args: list[str], seconds: float, cfg: Path) -> tuple[dict, dict, int]:
    """One emulator + daemon pair; (daemon summary, emulator summary, daemon exit code)."""
    link = tmp / f"{name}.pty"
    emu_json = tmp / f"{name}.emu.json"
    emu = subprocess.Popen([PY, "-m", "hil", "serial", "--link", str(link), "--summary-json", str(emu_json),
                            "--config", str(cfg), *emu_args], cwd=ROOT, env=_env(),
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        t0 = time.monotonic()
        while not link.is_symlink():
            if emu.poll() is not None or time.monotonic() - t0 > 30:
                raise SystemExit(f"the emulator did not start: {emu.communicate()[1]}")
            time.sleep(0.02)
        d = subprocess.run([PY, "-m", "tdfh_rt", "run", "--backend", f"serial://{link}", "--arm", "--case", "3",
                            "--duration", str(seconds), "--json", "--no-log", "--config", str(cfg),
                            "--ctl-socket", str(tmp / f"{name}.sock")],
                           cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=300 + 2 * seconds)
    finally:
        if emu.poll() is None:
            emu.send_signal(signal.SIGINT)
        emu.communicate(timeout=60)
    out = json.loads(d.stdout) if d.stdout.strip() else {"error": d.stderr[-500:]}
    return out, json.loads(emu_json.read_text()), d.returncode


def bench_resets(tmp: Path, cfg: Path, n: int) -> dict:
    tries = []
    for i in range(n):
        kind = KINDS[i % len(KINDS)]
        out, emu, rc = flight(tmp, f"r{i}", ["--fault", f"{kind}@1.0", "--seed", str(i), *EMU_SLACK], 3.0, cfg)
        f = emu["faults"][0]
        tries.append({"kind": kind, "rc": rc, "failsafe_reason": out.get("failsafe_reason"),
                      "zero_command_ms": f.get("zero_command_ms"),
                      "max_esc_us_after": f.get("max_esc_us_after"), "armed_after": f.get("armed_after")})
    ms = [t["zero_command_ms"] for t in tries if t["zero_command_ms"] is not None]
    return {"tries": n,
            "all_failsafe_mcu_reset": all(t["failsafe_reason"] == "MCU reset" and t["rc"] == 3 for t in tries),
            "reset_to_zero_command_ms": {"median": statistics.median(ms) if ms else None,
                                         "max": max(ms) if ms else None, "measured": len(ms)},
            "largest_pulse_after_reset_us": max((t["max_esc_us_after"] or 0) for t in tries) if tries else None,
            "ever_armed_after_reset": any(t["armed_after"] for t in tries),
            "per_try": tries}


def bench_loss(tmp: Path, cfg: Path, seconds: float) -> dict:
    sim = subprocess.run([PY, "-m", "tdfh_rt", "run", "--lockstep", "--backend", "sim://?actuation=realistic",
                          "--case", "3", "--duration", str(seconds), "--json", "--no-log", "--config", str(cfg),
                          "--ctl-socket", str(tmp / "lockstep.sock")],
                         cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=600)
    ref = json.loads(sim.stdout)
    rows = {"lockstep": {"ise_theta": ref["ise_theta"], "ise_psi": ref["ise_psi"]}}
    for p in (0.0, 0.01, 0.05):
        out, emu, rc = flight(tmp, f"loss{p}", ["--drop", str(p), "--servo-slew", "0", *EMU_SLACK], seconds, cfg)
        link = out.get("link") or {}
        rows[f"{p:.0%}"] = {"rc": rc, "final_state": out.get("final_state"),
                            "failsafe_reason": out.get("failsafe_reason"), "completed": out.get("completed"),
                            "ise_theta": out.get("ise_theta"), "ise_psi": out.get("ise_psi"),
                            "sim_seconds": out.get("sim_seconds"), "held_ticks": out.get("held_ticks"),
                            "samples": link.get("samples"), "lost": link.get("lost"),
                            "peak_lost_in_window": link.get("peak_lost_in_window"),
                            "emulator_skipped_ticks": emu.get("skipped_ticks")}
    from tdfh_rt.config import BridgeConfig
    b = BridgeConfig()
    return {"seconds": seconds, "limit": {"link_loss_max": b.link_loss_max, "link_window_ms": b.link_window_ms},
            "runs": rows}


def main() -> int:
    sys.path.insert(0, str(ROOT))
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resets", type=int, default=20, help="reset flights (default 20; 0 = none)")
    ap.add_argument("--seconds", type=float, default=20.0, help="length of each loss flight (default 20)")
    ap.add_argument("--no-loss", action="store_true", help="skip the loss flights")
    a = ap.parse_args()
    if a.resets < 0 or not 1.0 <= a.seconds <= 600.0:
        print("bench_mcu_seam: --resets must be >= 0 and --seconds within 1..600", file=sys.stderr)
        return 2
    out = {"load_average_before": os.getloadavg(), "cores": os.cpu_count()}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        cfg = tmp / "slack.toml"
        cfg.write_text(CONFIG)
        if a.resets:
            out["resets"] = bench_resets(tmp, cfg, a.resets)
        if not a.no_loss:
            out["loss"] = bench_loss(tmp, cfg, a.seconds)
    out["load_average_after"] = os.getloadavg()
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
