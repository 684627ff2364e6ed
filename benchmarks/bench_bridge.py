"""The bench wire protocol's figures, printed as one JSON document (not a test).

    python benchmarks/bench_bridge.py                  # codec, then 30 s of the daemon over a pty
    python benchmarks/bench_bridge.py --seconds 600    # the 10-minute no-loss run
    python benchmarks/bench_bridge.py --codec-only

- ``codec``: encode + decode of one SENSOR frame (the emulator encodes, the daemon decodes) and of one
  COMMAND frame (the daemon encodes, the MCU decodes), microseconds per frame; median of 7 rounds.
  Target: <= 10 us per frame.
- ``pty``: the daemon (``tdfh-rt run --backend serial://... --arm``, holding a setpoint) against the
  HIL emulator for ``--seconds``: sample arrival to command write (p50/p99/p99.9/max, target p99 <=
  200 us), and the frames lost by sequence number (target: 0 without faults), plus the loop's own
  figures. As root the daemon's loop runs SCHED_FIFO; the emulator never does.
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
sys.path.insert(0, str(ROOT))

from firmware_bridge import codec as C  # noqa: E402


def bench_codec(n: int = 20000, rounds: int = 7) -> dict:
    sensor = [(i & 0xFFFF, i * 1000, 100 + i % 7, -3 * i, C.F_ARMED | C.F_LINK) for i in range(n)]
    cmds = [(i & 0xFFFF, 1200 + i % 50, 950 + i % 30, 1500 + i % 100, True) for i in range(n)]
    sink = []
    out = {}
    # "command" is the daemon's write (the preallocated CommandEncoder); "command_alloc" the plain
    # encode_command that allocates a frame per call, for comparison in the same run
    for name, enc, args, t in (("sensor", C.encode_sensor, sensor, C.SENSOR),
                               ("command", C.CommandEncoder().encode, cmds, C.COMMAND),
                               ("command_alloc", C.encode_command, cmds, C.COMMAND)):
        unpack = C.SENSOR_S.unpack if t == C.SENSOR else C.COMMAND_S.unpack
        d = C.Decoder({t: lambda p: sink.append(unpack(p))})
        per = []
        for _ in range(rounds):
            sink.clear()
            t0 = time.perf_counter_ns()
            for a in args:
                d.feed(enc(*a))
            per.append((time.perf_counter_ns() - t0) / n / 1000)
            assert len(sink) == n
        enc_only = []
        for _ in range(rounds):
            t0 = time.perf_counter_ns()
            for a in args:
                enc(*a)
            enc_only.append((time.perf_counter_ns() - t0) / n / 1000)
        e = statistics.median(enc_only)
        tot = statistics.median(per)
        out[name] = {"encode_plus_decode_us": round(tot, 2), "encode_us": round(e, 2),
                     "decode_us": round(tot - e, 2), "frame_bytes": C.FRAME_LEN[t]}
    out["target_us"] = 10.0
    return out


def bench_pty(seconds: float, watchdog_ms: int = 50) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="tdfh-bench-"))
    link = tmp / "mcu.pty"
    env = {k: v for k, v in os.environ.items() if k not in ("INVOCATION_ID", "NOTIFY_SOCKET")}
    emu = subprocess.Popen([sys.executable, "-m", "hil", "serial", "--link", str(link),
                            "--summary-json", str(tmp / "emu.json"), "--watchdog-ms", str(watchdog_ms)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
    t0 = time.monotonic()
    while not link.is_symlink():
        if emu.poll() is not None or time.monotonic() - t0 > 30:
            raise SystemExit(f"emulator did not start: {emu.communicate()}")
        time.sleep(0.02)
    try:
        r = subprocess.run([sys.executable, "-m", "tdfh_rt", "run", "--backend", f"serial://{link}",
                            "--arm", "--mode", "setpoint", "--setpoint", "-0.3", "0", "--duration",
                            str(seconds), "--json", "--no-log", "--ctl-socket", str(tmp / "c.sock")],
                           capture_output=True, text=True, timeout=seconds + 300, env=env)
    finally:
        emu.send_signal(signal.SIGINT)
        emu.communicate(timeout=30)
    if r.returncode not in (0, 3):
        raise SystemExit(f"daemon failed ({r.returncode}): {r.stderr[-2000:]}")
    d = json.loads(r.stdout)
    e = json.loads((tmp / "emu.json").read_text())
    h = d["backend_health"]
    return {
        "seconds": seconds, "final_state": d["final_state"], "failsafe_reason": d["failsafe_reason"],
        "arrival_to_write_us": h["arrival_to_write_us"], "target_p99_us": 200.0,
        "frames_lost": h["lost"], "duplicates": h["duplicates"], "queue_overflow": h["overflow"],
        "samples": h["samples"], "loop_ticks": d["ticks"],
        "loop_timeouts": d["ticks"] - h["samples"], "watchdog_ms": watchdog_ms,
        "completed": d.get("completed"),
        "decoder": h["decoder"], "loop": d["loop"],
        "emulator": {k: e[k] for k in ("ticks", "late_ticks", "max_late_ms", "skipped_ticks",
                                       "frames_sent", "commands_seen", "watchdog_trips", "watchdog",
                                       "nice")},
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="length of the pty run")
    ap.add_argument("--codec-only", action="store_true")
    ap.add_argument("--watchdog-ms", type=int, default=50,
                    help="the emulated MCU's command watchdog (on a loaded shared machine the pty's "
                         "kernel workers can hold bytes back for tens of ms)")
    a = ap.parse_args(argv)
    out = {"codec": bench_codec()}
    if not a.codec_only:
        out["pty"] = bench_pty(a.seconds, a.watchdog_ms)
    out["load_average"] = os.getloadavg()
    json.dump(out, sys.stdout, indent=1)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
