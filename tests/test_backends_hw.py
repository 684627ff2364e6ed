"""The serial and CAN backends against a real pty and python-can's virtual bus: URL checks, the HELLO
handshake and its refusals, sample conversion and the wraps, bad frames, disconnects, the zero command
at close. The test plays the MCU with the real codec and the firmware's own C core (through the
emulator's ctypes binding, hil/mcu_core.py: built on demand, skipped without gcc and make)."""

from __future__ import annotations

import math
import os
import pty
import subprocess
import sys
import threading
import time
import tty

import pytest

from firmware_bridge import codec as C
from hil.fwbuild import FirmwareBuildError
from hil.mcu_core import McuCore


def Mcu(**kw) -> McuCore:
    """The MCU's rules: the C core, or a skip where it cannot be built."""
    try:
        return McuCore(**kw)
    except FirmwareBuildError as e:
        pytest.skip(str(e))
from tdfh_rt.backends import BackendURLError, open_backend
from tdfh_rt.backends.base import BackendError, Command
from tdfh_rt.config import Config, ScenarioConfig, load

CFG, SCEN = load(None, "paper")
K = 2 * math.pi / 4096


class FakeMcuPty:
    """The MCU side of a pty: answers HELLO_REQ with the HELLO of ``mcu`` and records commands."""

    def __init__(self, tmp_path, mcu: Mcu | None = None, answer: bool = True, garbage: bool = False):
        self.master, self.slave = pty.openpty()
        tty.setraw(self.slave)
        self.path = str(tmp_path / "mcu.pty")
        os.symlink(os.ttyname(self.slave), self.path)
        self.mcu = mcu or Mcu()
        self.answer = answer
        self.garbage = garbage
        self.commands: list[dict] = []
        self.stop = False
        self.dec = C.Decoder({C.COMMAND: lambda p: self.commands.append(C.fields(p)),
                              C.HELLO_REQ: self._hello_req})
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def _hello_req(self, p):
        if self.answer:
            self.send(bytes(C.frame(self.mcu.hello())))

    def _run(self):
        os.set_blocking(self.master, False)
        while not self.stop:
            try:
                data = os.read(self.master, 4096)
                self.dec.feed(data)
            except BlockingIOError:
                pass
            except OSError:
                return
            if self.garbage:
                try:
                    os.write(self.master, bytes(range(1, 200)))
                except BlockingIOError:       # a full buffer: noise may as well be dropped
                    pass
            time.sleep(0.002)

    def send(self, data: bytes, timeout: float = 5.0):
        """Write all of ``data``. The master is non-blocking (for the reader thread), and a pty
        whose buffer the kernel has not yet passed on (late on a loaded machine) answers EAGAIN or
        takes part of a write: wait and write the rest, as a UART driver would."""
        rest = memoryview(data)
        deadline = time.monotonic() + timeout
        while rest:
            try:
                rest = rest[os.write(self.master, rest):]
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.001)

    def close(self):
        self.stop = True
        self.t.join(2)
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


def serial_backend(path, cfg=CFG):
    return open_backend(f"serial://{path}", cfg, SCEN)


@pytest.fixture
def fake(tmp_path):
    f = FakeMcuPty(tmp_path)
    yield f
    f.close()


FAST = Config.model_validate({**CFG.model_dump(), "bridge": {"hello_timeout": 0.2}})


@pytest.fixture
def opened(fake):
    b = serial_backend(fake.path, FAST)
    b.open()
    b.wait(0)            # the first wait of a run flushes what piled up since open (and waits for
    #                      a first fresh sample, which this fake MCU does not send by itself)
    yield b, fake
    b.close()


# ----------------------------------------------------------------------------- URLs

@pytest.mark.parametrize("url,needle", [
    ("serial://", "needs a device"),
    ("serial:///dev/ttyX?baud=115200", "1 kHz sensor frames need >= 460800"),
    ("serial:///dev/ttyX?baud=fast", "baud 'fast'"),
    ("serial:///dev/ttyX?parity=E", "unknown serial:// option"),
    ("can://socketcan", "can://INTERFACE/CHANNEL"),
    ("can://nosuchbus/can0", "unknown CAN interface 'nosuchbus'"),
    ("can://virtual/x?bitrate=125000", "bitrate '125000'"),
    ("can://virtual/x?fd=1", "unknown can:// option"),
])
def test_bad_urls_are_refused_with_a_clear_message(url, needle):
    with pytest.raises(BackendURLError, match=None) as e:
        open_backend(url, CFG, SCEN)
    assert needle in str(e.value)


def test_registry_knows_the_bench_backends():
    from tdfh_rt.backends import BACKENDS
    assert BACKENDS["serial"] == "tdfh_rt.backends.serial:SerialBackend"
    assert BACKENDS["can"] == "tdfh_rt.backends.can:CanBackend"
    b = open_backend("serial:///dev/ttyACM0?baud=460800", CFG, SCEN)
    assert b.paced and b.baud == 460800 and b.path == "/dev/ttyACM0"


# ----------------------------------------------------------------------------- open and handshake

def test_missing_device_names_the_path(tmp_path):
    b = serial_backend(tmp_path / "nothing")
    with pytest.raises(BackendError, match="does not exist") as e:
        b.open()
    assert str(tmp_path / "nothing") in str(e.value)
    b.close()
    b.close()


def test_missing_device_exits_2_from_the_cli(tmp_path):
    r = subprocess.run([sys.executable, "-m", "tdfh_rt", "run", "--backend",
                        f"serial://{tmp_path}/ttyNONE", "--arm", "--no-log", "--ctl-socket",
                        str(tmp_path / "c.sock")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert f"{tmp_path}/ttyNONE" in r.stderr and "does not exist" in r.stderr
    assert "not printed its 'hil: PTY' line yet" in r.stderr     # the two usual causes, named
    assert "Traceback" not in r.stderr


def test_handshake_then_zero_command(opened):
    b, fake = opened
    assert b.hello_ok and b.hello["proto"] == C.PROTOCOL_VERSION
    assert b.low_latency.startswith("not supported")      # a pty has no low-latency mode
    time.sleep(0.05)
    first = fake.commands[0]
    assert first["mr"] == first["tr"] == 800 and first["armed"] == 0 and first["servo"] == 1500


@pytest.mark.parametrize("mcu,needle", [
    (dict(proto=2), "protocol version mismatch: the MCU on"),
    (dict(pitch_cpr=2048), "counts per revolution mismatch"),
    (dict(wd_ms=200), "command watchdog of 200 ms"),
])
def test_handshake_mismatch_refuses_with_a_clear_message(tmp_path, mcu, needle):
    f = FakeMcuPty(tmp_path, Mcu(**mcu))
    try:
        b = serial_backend(f.path)
        with pytest.raises(BackendError) as e:
            b.open()
        assert needle in str(e.value) and "refusing to arm" in str(e.value)
        b.close()
        time.sleep(0.05)
        assert f.commands and f.commands[-1]["mr"] == 800 and not f.commands[-1]["armed"]
    finally:
        f.close()


def test_no_hello_times_out_and_says_what_it_saw(tmp_path):
    cfg = Config.model_validate({**CFG.model_dump(), "bridge": {"hello_timeout": 0.3}})
    f = FakeMcuPty(tmp_path, answer=False, garbage=True)
    try:
        b = serial_backend(f.path, cfg)
        t0 = time.monotonic()
        with pytest.raises(BackendError, match="no HELLO from the MCU") as e:
            b.open()
        assert time.monotonic() - t0 < 2.0
        assert "bytes received" in str(e.value) and "at 921600 baud" in str(e.value)
        b.close()
    finally:
        f.close()


# ----------------------------------------------------------------------------- samples

def sensor(seq, t_us, pc, yc, flags=C.F_LINK):
    return bytes(C.encode_sensor(seq, t_us, pc, yc, flags))


def take(b, timeout_ms=200):
    assert b.wait(int(timeout_ms * 1e6)), "no sample"
    return b.read()


def test_counts_become_angles_with_the_encoder_config(opened):
    b, fake = opened
    fake.send(sensor(10, 5000, 100, -50))
    s = take(b)
    assert s.theta == pytest.approx(-0.9 + 100 * K) and s.psi == pytest.approx(-50 * K)
    assert s.valid and not s.estop and not s.watchdog and s.seq == 10 and s.t_us == 5000
    assert s.arrival_ns > 0 and math.isnan(s.theta_true)


def test_wraps_of_sequence_time_and_counts(opened):
    b, fake = opened
    frames = [(65534, 2**32 - 1500, 2**31 - 2, 2**31 - 2), (65535, 2**32 - 500, 2**31 - 1, 2**31 - 1),
              (1, 1500, -2**31 + 1, -2**31 + 1)]     # seq 0 lost, t_us and both counters wrap
    for f in frames:
        fake.send(sensor(*f))
    got = [(s.seq, s.t_us, s.psi) for s in (take(b) for _ in frames)]   # one Sample object, reused
    assert [g[0] for g in got] == [65534, 65535, 65534 + 3]
    assert [g[1] for g in got] == [2**32 - 1500, 2**32 - 500, 2**32 + 1500]
    s = b.read()
    # 2^31 - 2 -> -2^31 + 1 is +3 counts, not -2^32
    assert s.psi == pytest.approx((2**31 - 2 + 3) * K)
    assert b.lost == 1 and b.duplicates == 0


def test_the_start_flush_is_not_counted_as_lost_frames(fake):
    """Samples decoded before the run (during the handshake) and frames that piled up in the device
    are flushed by the first wait; the sequence gap to the first fresh sample is not a loss. A gap
    after that still is."""
    b = serial_backend(fake.path, FAST)
    b.open()
    try:
        for seq in range(5):
            fake.send(sensor(seq, seq * 1000, 0, 0))
        b.pump(0.1)                                   # decoded and queued before the run
        assert b._q_len == 5
        fake.send(b"".join(sensor(seq, seq * 1000, 0, 0) for seq in range(5, 40)))
        time.sleep(0.05)                              # piled up in the device
        threading.Timer(0.05, fake.send, (sensor(60, 60_000, 0, 0),)).start()
        assert b.wait(0) and b.read().seq == 60       # the first fresh sample
        assert b.lost == 0 and b.flushed >= 40
        fake.send(sensor(62, 62_000, 0, 0))
        assert take(b).seq == 62 and b.lost == 1
    finally:
        b.close()


def test_duplicates_and_old_frames_are_dropped(opened):
    b, fake = opened
    for seq in (100, 100, 99, 101):
        fake.send(sensor(seq, seq * 1000, 0, 0))
    assert take(b).seq == 100 and take(b).seq == 101
    assert b.duplicates == 2


def test_mcu_flags_reach_the_sample(opened):
    b, fake = opened
    fake.send(sensor(1, 1000, 0, 0, C.F_ESTOP | C.F_LINK))
    s = take(b)
    assert s.estop and not s.watchdog and s.valid
    fake.send(sensor(2, 2000, 0, 0, C.F_WATCHDOG))
    assert take(b).watchdog
    fake.send(sensor(3, 3000, 0, 0, C.F_ENC_FAULT | C.F_ARMED))
    assert not take(b).valid
    fake.send(sensor(4, 4000, 0, 0, C.F_ARM_REFUSED))
    assert not take(b).valid


def test_timeout_without_frames_keeps_the_old_sample(opened):
    b, fake = opened
    fake.send(sensor(5, 5000, 1, 1))
    s = take(b)
    t0 = time.perf_counter_ns()
    assert b.wait(3_000_000) is False
    assert time.perf_counter_ns() - t0 >= 2_500_000
    assert b.read() is s and s.seq == 5


def test_bad_frames_are_counted_and_a_bad_stream_trips_once(opened):
    b, fake = opened
    good = sensor(7, 7000, 0, 0)
    bad = bytearray(good)
    bad[5] ^= 0x40
    fake.send(b"\x55" * 30 + good + bytes(bad) * 3 + sensor(8, 8000, 0, 0))
    assert take(b).seq == 7 and take(b).seq == 8
    assert b.dec.bad_crc == 3 and b.dec.discarded >= 30 and b.lost == 0
    fake.send(bytes(bad) * (CFG.bridge.bad_frame_limit + 2))
    time.sleep(0.05)
    b.wait(10_000_000)
    with pytest.raises(BackendError, match="bad frame stream"):
        b.read()
    b.read()            # once: the failsafe it trips is latched by the supervisor


def test_write_sends_the_command_frame(opened):
    b, fake = opened
    c = Command()
    c.seq, c.pulse_mr, c.pulse_tr, c.pulse_servo, c.armed = 70000, 1234, 987, 1600, True
    b.write(c)
    time.sleep(0.05)
    assert fake.commands[-1] == {"type": "COMMAND", "seq": 70000 & 0xFFFF, "mr": 1234, "tr": 987,
                                 "servo": 1600, "armed": 1, "reserved": 0}


def test_close_sends_the_zero_command_and_is_idempotent(opened):
    b, fake = opened
    c = Command()
    c.pulse_mr, c.pulse_tr, c.armed = 1500, 1500, True
    b.write(c)
    b.close()
    b.close()
    time.sleep(0.05)
    assert fake.commands[-1]["mr"] == 800 and fake.commands[-1]["tr"] == 800
    assert not fake.commands[-1]["armed"]


def test_device_gone_is_a_backend_error(opened):
    b, fake = opened
    fake.close()
    b.wait(20_000_000)
    with pytest.raises(BackendError, match="disconnected"):
        b.read()
    c = Command()
    b.write(c)          # no device: counted, never raises on the real-time path


# ----------------------------------------------------------------------------- CAN (virtual bus)

can = pytest.importorskip("can")


class FakeMcuCan:
    def __init__(self, channel, mcu: Mcu | None = None):
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.mcu = mcu or Mcu()
        self.commands = []
        self.stop = False
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def _run(self):
        while not self.stop:
            m = self.bus.recv(0.01)
            if m is None:
                continue
            p = C.payload_of_can(m.arbitration_id, m.data)
            if p and p[0] == C.HELLO_REQ:
                cid, data = C.can_of_payload(self.mcu.hello())
                self.bus.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))
            elif p and p[0] == C.COMMAND:
                self.commands.append(C.fields(p))

    def sample(self, *a):
        counts, meta = C.can_sensor(*a)
        self.bus.send(can.Message(arbitration_id=C.CAN_COUNTS, data=counts, is_extended_id=False))
        self.bus.send(can.Message(arbitration_id=C.CAN_META, data=meta, is_extended_id=False))
        return counts, meta

    def close(self):
        self.stop = True
        self.t.join(2)
        self.bus.shutdown()


def test_can_handshake_samples_pairing_and_zero_command():
    mcu = FakeMcuCan("t_hw1")
    try:
        b = open_backend("can://virtual/t_hw1", FAST, SCEN)
        b.open()
        b.wait(0)
        mcu.sample(3, 3000, 4096, -4096, C.F_LINK)
        s = take(b)
        assert s.seq == 3 and s.theta == pytest.approx(-0.9 + 2 * math.pi) and s.psi == pytest.approx(-2 * math.pi)
        # a META whose COUNTS was lost never joins another sample's COUNTS
        counts, meta = C.can_sensor(4, 4000, 1, 1, C.F_LINK)
        mcu.bus.send(can.Message(arbitration_id=C.CAN_COUNTS, data=C.can_sensor(9, 0, 77, 77, 0)[0],
                                 is_extended_id=False))
        mcu.bus.send(can.Message(arbitration_id=C.CAN_META, data=meta, is_extended_id=False))
        mcu.sample(5, 5000, 2, 2, C.F_LINK)
        s = take(b)
        assert s.seq == 5 and b.pair_errors == 1 and b.lost == 1
        c = Command()
        c.seq, c.pulse_mr, c.pulse_tr, c.pulse_servo, c.armed = 9, 1100, 1000, 1500, True
        b.write(c)
        b.close()
        time.sleep(0.05)
        assert mcu.commands[0]["mr"] == 800 and not mcu.commands[0]["armed"]
        assert mcu.commands[-2]["mr"] == 1100 and mcu.commands[-2]["armed"] == 1
        assert mcu.commands[-1]["mr"] == 800 and not mcu.commands[-1]["armed"]
    finally:
        mcu.close()


def test_can_version_mismatch_and_silence():
    mcu = FakeMcuCan("t_hw2", Mcu(proto=3))
    try:
        b = open_backend("can://virtual/t_hw2", CFG, SCEN)
        with pytest.raises(BackendError, match="protocol version mismatch"):
            b.open()
        b.close()
    finally:
        mcu.close()
    cfg = Config.model_validate({**CFG.model_dump(), "bridge": {"hello_timeout": 0.2}})
    b = open_backend("can://virtual/t_hw_nobody", cfg, SCEN)
    with pytest.raises(BackendError, match="virtual bus reaches only this process"):
        b.open()
    b.close()


def vcan_available() -> str:
    try:
        bus = can.Bus(interface="socketcan", channel="vcan0")
        bus.shutdown()
        return ""
    except Exception as e:
        return (f"SocketCAN vcan0 is not available here ({type(e).__name__}: {e}); create it with "
                "'ip link add dev vcan0 type vcan && ip link set vcan0 up' where the vcan module exists")


@pytest.mark.skipif(bool(vcan_available()), reason=vcan_available() or "vcan0 available")
def test_socketcan_handshake_over_vcan():
    import can as _can
    bus = _can.Bus(interface="socketcan", channel="vcan0")
    mcu_hello = Mcu().hello()
    stop = []

    def answer():
        while not stop:
            m = bus.recv(0.01)
            if m is not None and m.arbitration_id == C.CAN_HELLO_REQ:
                cid, data = C.can_of_payload(mcu_hello)
                bus.send(_can.Message(arbitration_id=cid, data=data, is_extended_id=False))
    t = threading.Thread(target=answer, daemon=True)
    t.start()
    try:
        b = open_backend("can://socketcan/vcan0", CFG, SCEN)
        b.open()
        assert b.hello_ok
        b.close()
    finally:
        stop.append(1)
        t.join(2)
        bus.shutdown()


def test_scenario_type_is_what_backends_expect():
    assert isinstance(SCEN, ScenarioConfig)


# ----------------------------------------------------------------------------- an MCU reset mid-run

def test_lost_frames_and_old_frames_are_not_an_mcu_reset(opened):
    """Frame loss moves the sequence and the MCU clock together; an old frame a step back is dropped."""
    b, fake = opened
    for seq in (10, 11, 15, 14, 16, 400):
        fake.send(sensor(seq, seq * 1000, 0, 0))
    got = [take(b).seq for _ in range(4)]
    assert got == [10, 11, 15, 16] and take(b).seq == 400
    assert b.lost == 3 + 383 and b.duplicates == 1 and b.resets == 0
    b.read()                                   # nothing raised


def _raises_reset(b, needle):
    from tdfh_rt.backends.base import McuResetError
    with pytest.raises(McuResetError, match=needle) as e:
        for _ in range(5):
            take(b)
    assert e.value.reason == "MCU reset" and b.resets == 1
    assert "rebooted" in str(e.value)


@pytest.mark.parametrize("frames, needle", [
    # a fresh MCU: sequence and clock restart (the sequence looks 'old', the clock too)
    ([(5000, 5_000_000), (5001, 5_001_000), (0, 0), (1, 1000)], "discontinuity"),
    # the sequence restarts forward of the old one (mod 2^16), the clock does not agree
    ([(40000, 40_000_000), (40001, 40_001_000), (0, 0)], "discontinuity"),
    # the same sequence step, a clock that jumped: not a lost frame
    ([(7, 7000), (8, 8000), (9, 90_000)], "discontinuity"),
    # a 'duplicate' with another timestamp
    ([(7, 7000), (8, 8000), (8, 3000)], "discontinuity"),
])
def test_a_sequence_or_clock_discontinuity_is_an_mcu_reset(opened, frames, needle):
    b, fake = opened
    for seq, t in frames:
        fake.send(sensor(seq, t, 0, 0))
    _raises_reset(b, needle)


def test_the_boot_flag_again_is_an_mcu_reset(opened):
    """BOOT while the handshake's zero command is on its way is normal; BOOT again after it cleared
    is a reboot whose HELLO was lost, even with a sequence and clock that look continuous."""
    b, fake = opened
    fake.send(sensor(1, 1000, 0, 0, C.F_BOOT))
    fake.send(sensor(2, 2000, 0, 0, C.F_BOOT | C.F_LINK))
    fake.send(sensor(3, 3000, 0, 0, C.F_LINK))
    for _ in range(3):
        take(b)
    assert b.resets == 0
    fake.send(sensor(4, 4000, 0, 0, C.F_BOOT))
    _raises_reset(b, "BOOT flag is set again")


def test_an_unrequested_hello_mid_run_is_an_mcu_reset(opened):
    b, fake = opened
    fake.send(sensor(1, 1000, 0, 0))
    take(b)
    time.sleep(1.3)                           # past bridge.hello_timeout (0.2 s) + 1 s after the request
    fake.send(bytes(C.frame(fake.mcu.hello())) + sensor(2, 2000, 0, 0))
    _raises_reset(b, "boot HELLO arrived mid-run")
    assert b.hello_ok and b.hellos == 2


def test_a_late_answer_to_the_handshake_is_not_an_mcu_reset(opened):
    b, fake = opened
    fake.send(bytes(C.frame(fake.mcu.hello())) + sensor(1, 1000, 0, 0))   # within hello_timeout
    take(b)
    assert b.resets == 0 and b.hellos == 2
