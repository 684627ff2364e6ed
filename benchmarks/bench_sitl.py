"""A case-3 flight over the SITL firmware next to the lockstep simulation and the in-process C core
(on the pty and on the CAN emulator), printed as one JSON document (not a test; docs/hil.md, the
figures).

    python benchmarks/bench_sitl.py                 # 20 s of case 3 each: sitl, core, can
    python benchmarks/bench_sitl.py --seconds 5 --mcu sitl --drift-ppm 200
    python benchmarks/bench_sitl.py --mcu sitl --transport-delay-ms 2

For each MCU (``--mcu``: sitl and core over a pty, ``python -m hil serial --mcu ...``, with
``--servo-slew 0`` and the MCU clock starting 5 s before its wrap; can: ``python -m hil can``, the
daemon in the emulator's process on the virtual bus) the emulator and the daemon (``tdfh-rt run
--arm --case 3``) fly with the tests' tolerant config (tests/test_hil.py TOLERANT): the ISE of theta
and psi and their difference to the lockstep simulation of the same case and imperfections, the
sample age at the command write (p50/p99/max), the frames lost by sequence number, the loop's queue
overflows and the waits that ended without a frame; from the emulator, its late ticks and, over
SITL, the firmware's ticks, its measured tick rate and the command latency (``--drift-ppm`` and
``--transport-delay-ms`` go to every emulator).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from test_hil import TOLERANT, TOLERANT_EMU  # noqa: E402

PY = sys.executable


def _run_json(cmd: list[str], timeout: float) -> dict:
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd[:4])}... exited {r.returncode}: {r.stderr.strip()[-500:]}")
    return json.loads(r.stdout)


def lockstep(tmp: Path, seconds: float, cfg: Path) -> dict:
    out = _run_json([PY, "-m", "tdfh_rt", "run", "--lockstep", "--backend", "sim://?actuation=realistic",
                     "--case", "3", "--duration", str(seconds), "--json", "--no-log", "--config", str(cfg),
                     "--ctl-socket", str(tmp / "ls.sock")], 600)
    return {"ise_theta": out["ise_theta"], "ise_psi": out["ise_psi"]}


def flight(tmp: Path, mcu: str, seconds: float, cfg: Path, ref: dict, extra: list[str]) -> dict:
    link, summary = tmp / f"{mcu}.pty", tmp / f"{mcu}.json"
    emu_args = ["--t0-us", str(2**32 - 5_000_000), "--servo-slew", "0", *TOLERANT_EMU, *extra,
                "--config", str(cfg)]
    run_args = ["--arm", "--case", "3", "--duration", str(seconds), "--json", "--no-log", "--config",
                str(cfg), "--ctl-socket", str(tmp / f"{mcu}.sock")]
    if mcu == "can":
        out = _run_json([PY, "-m", "hil", "can", "--channel", "bench", "--summary-json", str(summary),
                         *emu_args, "--", *run_args], seconds + 120)
        return report(out, json.loads(summary.read_text()), ref)
    emu = subprocess.Popen([PY, "-m", "hil", "serial", "--mcu", mcu, "--link", str(link), "--summary-json",
                            str(summary), *emu_args], stdout=subprocess.DEVNULL,
                           stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        t0 = time.monotonic()
        while not link.is_symlink():
            if emu.poll() is not None or time.monotonic() - t0 > 60:
                raise SystemExit(f"the {mcu} emulator did not start: {emu.stderr.read()}")
            time.sleep(0.02)
        out = _run_json([PY, "-m", "tdfh_rt", "run", "--backend", f"serial://{link}", *run_args],
                        seconds + 120)
    finally:
        if emu.poll() is None:
            emu.send_signal(2)
        emu.communicate(timeout=30)
    return report(out, json.loads(summary.read_text()), ref)


def report(out: dict, s: dict, ref: dict) -> dict:
    h, lp = out["backend_health"], out["loop"]
    age = lp["sample_age_us"]
    return {"mcu_implementation": s["mcu_implementation"], "final_state": out["final_state"],
            "failsafe_reason": out["failsafe_reason"],
            **{k: out[k] for k in ("ise_theta", "ise_psi")},
            **{f"{k}_vs_lockstep_pct": round(100 * (out[k] / ref[k] - 1), 1) for k in ("ise_theta", "ise_psi")},
            "sample_age_us": age, "lost": h["lost"], "overflow": h["overflow"], "samples": h["samples"],
            "ticks": out["ticks"], "frame_timeouts": lp.get("frame_timeouts"),
            "emulator_late_ticks": s["late_ticks"], "emulator_max_late_ms": s["max_late_ms"],
            "emulator_skipped_ticks": s["skipped_ticks"],
            **{k: s.get("sitl", {}).get(k) for k in ("firmware_ticks", "drift_ppm", "tick_rate_ppm",
                                                      "transport_delay_ms", "command_latency_ms")}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="length of each flight (default 20)")
    ap.add_argument("--mcu", choices=("sitl", "core", "can"), action="append",
                    help="repeatable; default all three")
    ap.add_argument("--drift-ppm", type=float, default=0.0, help="the emulators' --drift-ppm")
    ap.add_argument("--transport-delay-ms", type=int, default=0, help="the emulators' --transport-delay-ms")
    args = ap.parse_args()
    extra = ["--drift-ppm", str(args.drift_ppm), "--transport-delay-ms", str(args.transport_delay_ms)]
    with tempfile.TemporaryDirectory(prefix="bench-sitl-") as d:
        tmp = Path(d)
        cfg = tmp / "tolerant.toml"
        cfg.write_text(TOLERANT)
        ref = lockstep(tmp, args.seconds, cfg)
        res = {"seconds": args.seconds, "load_average": os.getloadavg(), "lockstep": ref}
        res.update(drift_ppm=args.drift_ppm, transport_delay_ms=args.transport_delay_ms)
        for mcu in args.mcu or ["sitl", "core", "can"]:
            res[mcu] = flight(tmp, mcu, args.seconds, cfg, ref, extra)
        res["load_average_after"] = os.getloadavg()
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
