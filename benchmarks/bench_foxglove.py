"""The live Foxglove server on vs off: does `run --foxglove` with a client connected hurt the loop?

Runs `tdfh-rt run` on sim:// in real time (the default real-time setup: SCHED_FIFO where permitted),
alternating the server off and on (``--foxglove 127.0.0.1:PORT`` with a WebSocket client in this
process that subscribes to every channel and reads everything), ``--repeat`` times each, interleaved
(the order flips every round) so that drifts in the machine's load hit both sides alike. Both sides
run with ``--no-log``: the server's cost alone (benchmarks/bench_logging.py measures the log's).
Prints one JSON document.

Target (the Foxglove issue): with the server on and a client connected, the medians over the runs of
the wake-lateness p99 and of the tick-completion p99 stay within max(10 %, 2 us) of the same medians
with the server off. ``pass`` says whether they did; nothing here asserts.

Usage: python benchmarks/bench_foxglove.py [--seconds 30] [--repeat 3]
Run as root (or with LimitRTPRIO) on a quiet machine for figures worth quoting.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time

from bench_telemetry import compare, loop_figures


class Client(threading.Thread):
    """Connects once the server listens, subscribes to every channel, counts what arrives."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.port = port
        self.messages = 0
        self.connected = False
        self.error = ""

    def run(self) -> None:
        from websockets.sync.client import connect
        give_up = time.monotonic() + 60
        while True:
            try:
                ws = connect(f"ws://127.0.0.1:{self.port}", subprotocols=["foxglove.sdk.v1"],
                             open_timeout=5, max_size=None)
                break
            except OSError:
                if time.monotonic() > give_up:
                    self.error = "no server"
                    return
                time.sleep(0.05)
        with ws:
            self.connected = True
            subscribed = False
            while True:
                try:
                    frame = ws.recv(timeout=30)
                except Exception:
                    return
                if isinstance(frame, str):
                    m = json.loads(frame)
                    if m.get("op") == "advertise" and not subscribed:
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": c["id"], "channelId": c["id"]} for c in m["channels"]]}))
                        subscribed = True
                elif frame[:1] == b"\x01":
                    struct.unpack_from("<IQ", frame, 1)
                    self.messages += 1


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(seconds: float, *, server: bool) -> dict:
    with tempfile.TemporaryDirectory() as d:
        cmd = [sys.executable, "-m", "tdfh_rt", "run", "--duration", str(seconds), "--case", "3",
               "--json", "--quiet", "--no-log", "--ctl-socket", os.path.join(d, "c.sock")]
        client = None
        if server:
            port = free_port()
            cmd += ["--foxglove", f"127.0.0.1:{port}"]
            client = Client(port)
            client.start()
        env = {k: v for k, v in os.environ.items() if k not in ("INVOCATION_ID", "NOTIFY_SOCKET")}
        r = subprocess.run(cmd, capture_output=True, text=True, env=env)
        if client:
            client.join(timeout=40)
    s, out = loop_figures(r)
    rt = s["loop"].get("realtime") or {}
    out["realtime"] = {k: (v.get("applied") if isinstance(v, dict) else v) for k, v in rt.items()}
    if client:
        out["client_connected"] = client.connected
        out["client_messages"] = client.messages
        out["server"] = s.get("foxglove")
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    runs: dict[str, list[dict]] = {"off": [], "on": []}
    load_before = os.getloadavg()
    for i in range(args.repeat):      # interleaved, and the order flips every round
        order = ("off", "on") if i % 2 == 0 else ("on", "off")
        for name in order:
            runs[name].append(run(args.seconds, server=name == "on"))
            time.sleep(0.5)
    summary, verdict = compare(runs)
    summary["on"]["client_messages"] = [r.get("client_messages") for r in runs["on"]]
    json.dump({"seconds": args.seconds, "repeat": args.repeat, "cpus": os.cpu_count(),
               "loadavg_before": load_before, "loadavg_after": os.getloadavg(),
               "summary": summary, "target": verdict, "runs": runs}, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
