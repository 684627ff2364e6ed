"""What several test files share: the HIL emulator in its own process on a real pty
(``python -m hil serial``), the environment child processes get, and a scripted mailbox that stands
in for the sidecar's side of the loop's command channel."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

PY = sys.executable


def env():
    return {k: v for k, v in os.environ.items()
            if k not in ("INVOCATION_ID", "NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}


class Emu:
    """``python -m hil serial`` in its own process. ``Emu.reap()`` (after each test, tests/conftest.py)
    kills those a failed test left running."""

    running: list["Emu"] = []

    @classmethod
    def reap(cls) -> None:
        for e in cls.running:
            if e.p.poll() is None:
                e.p.kill()
                e.p.communicate(timeout=30)
        cls.running.clear()

    def __init__(self, tmp: Path, name: str, *args, config: Path | None = None):
        self.link = tmp / f"{name}.pty"
        self.summary_path = tmp / f"{name}.emu.json"
        cmd = [PY, "-m", "hil", "serial", "--link", str(self.link), "--summary-json",
               str(self.summary_path), *args]
        if config:
            cmd += ["--config", str(config)]
        self.p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                  env=env())
        Emu.running.append(self)
        t0 = time.monotonic()
        while not self.link.is_symlink():
            if self.p.poll() is not None or time.monotonic() - t0 > 30:
                raise AssertionError(f"emulator did not start: {self.p.communicate()}")
            time.sleep(0.02)

    def stop(self) -> dict:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGINT)
        out, err = self.p.communicate(timeout=30)
        assert self.p.returncode == 0, err
        assert "Traceback" not in err
        self.stderr = err
        return json.loads(self.summary_path.read_text())


class ScriptMailbox:
    """The sidecar's side of the Mailbox, scripted: commands at given ticks, acks recorded."""

    def __init__(self, script):
        self.script = dict(script)   # tick -> (code, mode, arg1, arg2)
        self.k = -1
        self.acks = []
        self.mode = 0
        self.arg1 = self.arg2 = 0.0

    def poll(self):
        self.k += 1
        if self.k in self.script:
            code, self.mode, self.arg1, self.arg2 = self.script[self.k]
            return code
        return 0

    def ack(self, result, reason):
        self.acks.append((self.k, result, reason))
