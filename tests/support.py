"""What several test files share: the HIL emulator in its own process on a real pty
(``python -m hil serial``), the environment child processes get, a scripted mailbox that stands
in for the sidecar's side of the loop's command channel, and the nonlinear bench loop run beside its
linear tick model."""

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


#: ``TDFH_TEST_MCU=core`` runs every emulator of the tests with ``--mcu core`` (the firmware's C core
#: in the emulator's process, through ctypes); unset, each test's own choice: the emulator's default,
#: the compiled firmware (``--mcu sitl``, docs/hil.md)
TEST_MCU = os.environ.get("TDFH_TEST_MCU", "")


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
        if TEST_MCU and "--mcu" not in args:
            args = ("--mcu", TEST_MCU, *args)
        cmd = [PY, "-m", "hil", "serial", "--link", str(self.link), "--summary-json",
               str(self.summary_path), *args]
        if config:
            cmd += ["--config", str(config)]
        self.p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                  env=env())
        Emu.running.append(self)
        self._err = ""
        t0 = time.monotonic()
        while not self.link.is_symlink():
            if self.p.poll() is not None or time.monotonic() - t0 > 30:
                raise AssertionError(f"emulator did not start: {self.p.communicate()}")
            time.sleep(0.02)

    def wait_log(self, needle: str, timeout: float) -> None:
        """Wait until the emulator's stderr has a line with ``needle`` (kept for ``stop``)."""
        import select
        fd = self.p.stderr.fileno()
        t0 = time.monotonic()
        while needle not in self._err:
            left = timeout - (time.monotonic() - t0)
            if left <= 0 or self.p.poll() is not None:
                raise AssertionError(f"the emulator never logged {needle!r}: {self._err}")
            if select.select([fd], [], [], min(left, 0.5))[0]:
                self._err += os.read(fd, 65536).decode(errors="replace")

    def stop(self) -> dict:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGINT)
        out, err = self.p.communicate(timeout=30)
        err = self._err + err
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

    def ack(self, result, reason, detail=0, x1=0.0, x2=0.0):
        self.acks.append((self.k, result, reason))


def nonlinear_vs_linear(name, dx, *, th_r=0.2, ticks=3000, kappa=1.0, config=None):
    """The scalar bench and controller ``name`` from an equilibrium at pitch ``th_r`` perturbed by
    ``dx``, beside the margins' tick model of the same loop (ESC rounding is left to the caller).
    ``kappa`` scales k_tt and k_pt of the true plant; ``config`` is merged into the config. The
    controller's integrators and output ring start at the equilibrium. Returns (largest angle
    mismatch, the pitch error trajectory, the tick model)."""
    import math

    import numpy as np

    from tdfh_rt import config as C
    from tdfh_rt.sim import plant as simplant
    from tdfh_rt.controllers import make_controller
    from tdfh_rt.design.margins import Timing, tick_model
    from tdfh_rt.control.model import PlantParams, steady_input

    cfg = C.validate_config(C.deep_merge(config or {}, {
        "actuation": dict(C.REALISTIC, counts_per_rev=0, noise_counts=0.0), "plant": {"stops": False}}))
    ctrl = make_controller(name, cfg)
    ctrl.reset()
    true = PlantParams().scaled(k_tt=kappa, k_pt=kappa)
    b = simplant.SimBench(true, cfg.loop.period, th_r + dx[0], dx[1], stops=False, esc_hold=True,
                          rotor_lag=0.05, input_delay=1)
    u0 = steady_input(true, th_r)
    if name.startswith("lqr"):
        # start the integrators at the equilibrium: u_g(theta) - K_z z0 = u0 of the true plant
        K = np.array(ctrl.K)
        ug = np.array([ctrl._g1, ctrl._g2]) * math.cos(th_r)
        ctrl.z_th, ctrl.z_ps = np.linalg.solve(K[:, 4:6], ug - np.array(u0))
    n = ctrl.output_average
    if n > 1:
        ctrl._avg_b1[:] = [u0[0]] * n
        ctrl._avg_b2[:] = [u0[1]] * n
        ctrl._avg_s1 = math.fsum(ctrl._avg_b1)
        ctrl._avg_s2 = math.fsum(ctrl._avg_b2)
    b.thrust1, b.thrust2 = u0
    b.esc1, b.esc2 = u0
    b._queue1, b._queue2 = [u0[0]] * 2, [u0[1]] * 2
    tm = tick_model(ctrl, true, Timing.from_config(cfg), th_r)
    s = np.zeros(tm.n)
    s[0:2] = dx
    if name.startswith("lqr"):
        s[6 + 2:6 + 4] = dx        # the rate filter's memory is seeded with the first sample
    err = 0.0
    traj = []
    for k in range(ticks):
        b.sense()
        ctrl.step(b.th_m, b.ps_m, th_r, 0, 0, 0.0, 0, 0, 0.0)
        b.actuate(ctrl.u_theta, ctrl.u_psi, 0.0)
        b.advance()
        s = (tm.A_latch[0] if k % 20 == 0 else tm.A_hold[0]) @ s
        err = max(err, abs(b.plant.th - th_r - s[0]), abs(b.plant.ps - s[1]))
        traj.append(b.plant.th - th_r)
    return err, np.array(traj), tm


def ros1_ticks(path):
    """The ``/tdfh/tick`` messages of a log as mcap-ros1-support's ``DecoderFactory`` (the mcap
    ecosystem's ROS 1 decoder, as Foxglove reads ``ros1``) decodes them, after checking the schema
    and encodings; skips the test without that package (the [test] extra)."""
    import pytest
    from mcap.reader import make_reader
    decoder = pytest.importorskip("mcap_ros1.decoder",
                                  reason="mcap-ros1-support is not installed (the [test] extra)")
    out = []
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[decoder.DecoderFactory()])
        for schema, channel, _, msg in r.iter_decoded_messages(topics=["/tdfh/tick"],
                                                              log_time_order=False):
            assert (schema.name, schema.encoding, channel.message_encoding) == ("tdfh/Tick", "ros1msg", "ros1")
            out.append(msg)
    return out
