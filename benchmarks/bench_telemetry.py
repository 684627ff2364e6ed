"""Telemetry on vs off: does MAVLink in the sidecar hurt the 1 kHz loop?

Runs `tdfh-rt run` on sim:// in real time (the default real-time setup: SCHED_FIFO where permitted),
alternating telemetry off and on (``--mavlink udpout:127.0.0.1:PORT`` to a ground station in this
process that receives everything; a key file is set, so every packet is signed), ``--repeat`` times each,
interleaved so that drifts in the machine's load hit both sides alike. Prints one JSON document.

Target (the telemetry issue): with telemetry on, the median over the runs of the wake-lateness p99 and
of the tick-completion p99 stay within max(10 %, 2 us) of the same medians with telemetry off.
``pass`` says whether they did; nothing here asserts.

Usage: python benchmarks/bench_telemetry.py [--seconds 60] [--repeat 5]
Run as root (or with LimitRTPRIO) on a quiet machine for figures worth quoting.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time


class GroundStation:
    """Receives the telemetry on 127.0.0.1 and counts the datagrams."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.datagrams = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.sock.recvfrom(65536)
                self.datagrams += 1
            except (TimeoutError, socket.timeout):
                continue

    def close(self) -> None:
        self._stop.set()
        self._t.join()
        self.sock.close()


def loop_figures(r: subprocess.CompletedProcess) -> tuple[dict, dict]:
    """The summary of a finished ``run --json`` and its loop figures; exits on a failed run. Also
    used by bench_foxglove.py."""
    if r.returncode != 0:
        raise SystemExit(f"run failed ({r.returncode}): {r.stderr[-2000:]}")
    s = json.loads(r.stdout)
    lp = s["loop"]
    out = {k: lp[k] for k in ("wake_lateness_us", "compute_us", "completion_us", "overruns",
                              "missed_gt_1ms")}
    out["ticks"] = s["ticks"]
    out["dropped"] = s["records"]["dropped"]
    return s, out


def run(seconds: float, *, telemetry: bool, gcs: GroundStation) -> dict:
    with tempfile.TemporaryDirectory() as d:
        key = os.path.join(d, "k.key")
        fd = os.open(key, os.O_WRONLY | os.O_CREAT, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(hashlib.sha256(b"benchmark-passphrase").hexdigest() + "\n")
        cfg = os.path.join(d, "c.toml")
        with open(cfg, "w") as f:
            f.write(f'[telemetry]\nkey_file = "{key}"\n')
        cmd = [sys.executable, "-m", "tdfh_rt", "run", "--config", cfg, "--duration", str(seconds),
               "--case", "3", "--json", "--quiet", "--no-log", "--ctl-socket", os.path.join(d, "c.sock")]
        if telemetry:
            cmd += ["--mavlink", f"udpout:127.0.0.1:{gcs.port}"]
        env = {k: v for k, v in os.environ.items() if k not in ("INVOCATION_ID", "NOTIFY_SOCKET")}
        before = gcs.datagrams
        r = subprocess.run(cmd, capture_output=True, text=True, env=env)
    s, out = loop_figures(r)
    lp = s["loop"]
    out["sched_fifo"] = (lp["realtime"].get("sched_fifo") or {}).get("applied") if isinstance(
        lp["realtime"].get("sched_fifo"), dict) else None
    out["datagrams_received"] = gcs.datagrams - before
    if telemetry:
        out["telemetry_sent"] = s.get("telemetry", {}).get("sent")
    return out


def compare(runs: dict[str, list[dict]]) -> tuple[dict, dict]:
    """The medians of each side's runs and the target's verdict: with the feature on, the wake
    p99 and the completion p99 within max(10 %, 2 us) of off. Also used by bench_foxglove.py."""
    summary = {}
    for name, rs in runs.items():
        summary[name] = {
            "wake_p99_us": statistics.median(r["wake_lateness_us"]["p99"] for r in rs),
            "wake_p999_us": statistics.median(r["wake_lateness_us"]["p999"] for r in rs),
            "completion_p99_us": statistics.median(r["completion_us"]["p99"] for r in rs),
            "compute_p50_us": statistics.median(r["compute_us"]["p50"] for r in rs),
            "overruns": sum(r["overruns"] for r in rs),
            "dropped": sum(r["dropped"] or 0 for r in rs),
        }
    verdict = {}
    for key in ("wake_p99_us", "completion_p99_us"):
        off, on = summary["off"][key], summary["on"][key]
        allowed = off + max(0.10 * off, 2.0)
        verdict[key] = {"off": off, "on": on, "allowed": allowed, "pass": on <= allowed}
    return summary, verdict


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    gcs = GroundStation()
    runs: dict[str, list[dict]] = {"off": [], "on": []}
    try:
        for i in range(args.repeat):      # interleaved, and the order flips every round
            order = ("off", "on") if i % 2 == 0 else ("on", "off")
            for name in order:
                runs[name].append(run(args.seconds, telemetry=name == "on", gcs=gcs))
                time.sleep(0.5)
    finally:
        gcs.close()
    summary, verdict = compare(runs)
    json.dump({"seconds": args.seconds, "repeat": args.repeat, "summary": summary, "target": verdict,
               "pass": all(v["pass"] for v in verdict.values()), "runs": runs}, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
