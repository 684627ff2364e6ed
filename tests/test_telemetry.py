"""MAVLink telemetry and the signed command channel, as a ground station sees them: a real daemon, a
pymavlink peer on UDP loopback, real signatures; the SELECT / SET_GAIN commands through the real loop;
`tdfh-rt keygen`; and MAVProxy as a peer when it is installed."""

import hashlib
import json
import math
import os
import shutil
import socket
import stat
import struct
import subprocess
import sys
import time

import pytest

from support import ScriptMailbox
from tdfh_rt import config
from tdfh_rt.control.actuation import servo_from_config
from tdfh_rt.backends import open_backend
from tdfh_rt.controllers import loop_settings, make_controller
from tdfh_rt.control.disturbance import phi_case
from tdfh_rt.rt.loop import Loop
from tdfh_rt import ipc
from tdfh_rt.sidecar.process import GAIN_EVENT
from tdfh_rt.ipc import (ARM, REFUSED_ARMED, REFUSED_BAD_GAIN, REFUSED_BAD_SELECTION,
                         REFUSED_GAIN_UNSTABLE, REFUSED_GAIN_VALUE, SELECT, SET_GAIN)
from tdfh_rt.sim.scalar import simulate
from tdfh_rt.rt.supervisor import supervisor_from_config
from tdfh_rt.rt.timing import SimClock

mavlink2 = pytest.importorskip("pymavlink.dialects.v20.common")

PASSPHRASE = "bench-secret-42"
KEY = hashlib.sha256(PASSPHRASE.encode("ascii")).digest()
SYSID = 42


def tdfh(*args, input=None, timeout=120, cwd=None):
    return subprocess.run([sys.executable, "-m", "tdfh_rt", *args], capture_output=True, text=True,
                          input=input, timeout=timeout, cwd=cwd)


def clean_env():
    return {k: v for k, v in os.environ.items()
            if k not in ("INVOCATION_ID", "NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID", "MAVLINK20")}


# ------------------------------------------------------------------------------ the loop side

def _loop(cfg, scen, mailbox, choices, ctrl="ffc"):
    controller = make_controller(ctrl, cfg)
    return Loop(settings=loop_settings(cfg), scenario=scen, controller=controller,
                backend=open_backend("sim://", cfg, scen), supervisor=supervisor_from_config(cfg),
                servo=servo_from_config(cfg), phi_of=phi_case(1), clock=SimClock(), mailbox=mailbox,
                duration=2.0, choices=choices, case=1), controller


def test_select_while_disarmed_is_the_same_as_starting_with_that_selection():
    cfg, paper = config.load(None, "paper")
    _, yaw_move = config.load(None, "paper-yaw-move")
    arm_at = 50
    mb = ScriptMailbox({5: (SELECT, 1, 3.0, 0.0), 8: (SELECT, 2, 1.0, 0.0), 9: (SELECT, 0, 7.0, 0.0),
                        arm_at: (ARM, 0, 0.0, 0.0), arm_at + 100: (SELECT, 0, 1.0, 0.0)})
    loop, _ = _loop(cfg, paper, mb, [(paper, 2.0), (yaw_move, 2.0)])
    out = loop.run()
    acks = {k: (res, why) for k, res, why in mb.acks}
    assert acks[5] == (0, 0)
    assert acks[8] == (1, REFUSED_BAD_SELECTION) and acks[9] == (1, REFUSED_BAD_SELECTION)
    assert acks[arm_at + 100] == (1, REFUSED_ARMED)        # refused while armed: nothing changes
    assert loop.scenario.name == "paper-yaw-move" and loop.case == 3
    ref = simulate(cfg, yaw_move, 3, "ffc", duration=2.0)
    assert out["ise_theta"] == ref["ise_theta"] and out["ise_psi"] == ref["ise_psi"]


def test_set_gain_while_disarmed_runs_the_new_design():
    cfg, scen = config.load(None, "paper")
    from tdfh_rt.control.gains import gain_table
    table = gain_table(make_controller("ffc", cfg))
    k_pitch = [v for n, v in table if n.startswith("FFC_P_")]
    k_pitch[2] *= 1.2
    mb = ScriptMailbox({3: (SET_GAIN, 2, k_pitch[2], 0.0), 4: (SET_GAIN, 0, -1.0, 0.0),
                        5: (SET_GAIN, 99, 1.0, 0.0), 6: (SET_GAIN, 1, math.nan, 0.0),
                        10: (ARM, 0, 0.0, 0.0), 200: (SET_GAIN, 2, 1.0, 0.0)})
    loop, ctrl = _loop(cfg, scen, mb, None)
    out = loop.run()
    acks = {k: (res, why) for k, res, why in mb.acks}
    assert acks[3] == (0, 0)
    # each refusal names its cause: not Hurwitz, no such gain, not a finite number
    assert (acks[4], acks[5], acks[6]) == ((1, REFUSED_GAIN_UNSTABLE), (1, REFUSED_BAD_GAIN),
                                           (1, REFUSED_GAIN_VALUE))
    assert acks[200] == (1, REFUSED_ARMED)
    cfg2 = config.validate_config(config.deep_merge(cfg.model_dump(mode="json"), {"ffc": {"pitch": {"poles": None,
                                                                         "k": k_pitch}}}))
    ref = simulate(cfg2, scen, 1, "ffc", duration=2.0)
    assert out["ise_theta"] == ref["ise_theta"] and out["ise_psi"] == ref["ise_psi"]


# ------------------------------------------------------------------------------ keygen and keys

def test_keygen_writes_the_mavproxy_key_with_mode_0600(tmp_path):
    key_file = tmp_path / "tdfh.key"
    r = tdfh("keygen", str(key_file), input=PASSPHRASE + "\n")
    assert r.returncode == 0, r.stderr
    assert stat.S_IMODE(key_file.stat().st_mode) == 0o600
    from tdfh_rt.sidecar.telemetry import load_key
    assert load_key(key_file) == KEY        # SHA-256 of the passphrase, as MAVProxy's signing key
    again = tdfh("keygen", str(key_file), input=PASSPHRASE + "\n")
    assert again.returncode == 2 and "--force" in again.stderr
    assert tdfh("keygen", str(key_file), "--force", input="other-passphrase\n").returncode == 0
    assert load_key(key_file) != KEY
    for bad, needle in (("short\n", "at least 8"), ("has a space in it\n", "no spaces"),
                        ("\n", "at least 8")):
        r = tdfh("keygen", str(tmp_path / "x.key"), input=bad)
        assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("setup,args,needle", [
    ("perm", [], "permissions 0644"),
    ("garbage", [], "not a key file"),
    ("none", ["--mavlink", "tcp:127.0.0.1:5760"], "--mavlink: endpoint 'tcp:127.0.0.1:5760'"),
    ("none", ["--mavlink", "udpout:example.org:14550"], "host 'example.org'"),
    ("none", ["--mavlink", "udpout:127.0.0.1:99999"], "port '99999'"),
])
def test_bad_telemetry_input_exits_2(tmp_path, setup, args, needle):
    key_file = tmp_path / "k.key"
    if setup == "perm":
        key_file.write_text(KEY.hex() + "\n")
        key_file.chmod(0o644)
    elif setup == "garbage":
        key_file.write_text("not a key\n")
        key_file.chmod(0o600)
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[telemetry]\nenabled = true\nkey_file = "{key_file}"\n')
    r = tdfh("run", "--config", str(cfg), "--lockstep", "--duration", "1", "--no-log", "--json",
             "--ctl-socket", str(tmp_path / "c.sock"), *args)
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr and "Traceback" not in r.stderr


def test_a_missing_key_file_runs_telemetry_only(tmp_path):
    gcs = Peer()
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[telemetry]\nkey_file = "{tmp_path / "absent.key"}"\n')
    r = tdfh("run", "--config", str(cfg), "--lockstep", "--duration", "2", "--no-log", "--json",
             "--mavlink", f"udpout:127.0.0.1:{gcs.port}", "--ctl-socket", str(tmp_path / "c.sock"))
    assert r.returncode == 0, r.stderr
    assert "command channel is off" in r.stderr
    out = json.loads(r.stdout)
    assert out["telemetry"]["signed"] is False and out["telemetry"]["attitudes"] > 0
    assert any(m.get_type() == "ATTITUDE" for m in gcs.drain(0.5))


def test_a_rate_of_0_sends_none_of_that_message(tmp_path):
    """named_value_hz = 0 is off (docs/telemetry.md): not one NAMED_VALUE_FLOAT, not even at the
    start (a burst of the five values went out before), while ATTITUDE streams."""
    gcs = Peer()
    cfg = tmp_path / "c.toml"
    cfg.write_text("[telemetry]\nnamed_value_hz = 0\nattitude_hz = 20\n")
    r = tdfh("run", "--config", str(cfg), "--lockstep", "--duration", "2", "--no-log", "--json",
             "--mavlink", f"udpout:127.0.0.1:{gcs.port}", "--ctl-socket", str(tmp_path / "c.sock"))
    assert r.returncode == 0, r.stderr
    tel = json.loads(r.stdout)["telemetry"]
    got = gcs.drain(0.5)
    assert tel["named_values"] == 0 and tel["attitudes"] > 0
    assert not [m for m in got if m.get_type() == "NAMED_VALUE_FLOAT"]
    assert any(m.get_type() == "ATTITUDE" for m in got)


# ------------------------------------------------------------------------------ the ground station

class Peer:
    """A ground station on 127.0.0.1: listens, answers whoever sent, signs when asked."""

    def __init__(self, key=None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.addr = None
        self.rx = mavlink2.MAVLink(None)
        self.rx.robust_parsing = True
        self.log = []
        self.sent = []
        self.tx = {}
        for name, k in (("unsigned", None), ("signed", key), ("wrong", hashlib.sha256(b"wrong").digest())):
            mav = mavlink2.MAVLink(self, srcSystem=255, srcComponent=190)
            if k is not None:
                mav.signing.secret_key = k
                mav.signing.sign_outgoing = True
                mav.signing.timestamp = int((time.time() - 1420070400) * 1e5)
            self.tx[name] = mav

    def write(self, buf):
        self.sent.append(bytes(buf))
        self.sock.sendto(buf, self.addr)

    def drain(self, seconds, until=None):
        got = []
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            try:
                data, addr = self.sock.recvfrom(65536)
            except (TimeoutError, socket.timeout):
                continue
            self.addr = addr
            for m in self.rx.parse_buffer(data) or []:
                got.append(m)
                self.log.append(m)
                if until is not None and until(m):
                    return got
        return got

    def wait(self, mtype, seconds=10.0, pred=lambda m: True):
        for m in self.drain(seconds, until=lambda m: m.get_type() == mtype and pred(m)):
            if m.get_type() == mtype and pred(m):
                return m
        raise AssertionError(f"no {mtype} within {seconds} s")

    def command(self, how, cmd, p1=0.0, p2=0.0, wait=1.0):
        self.tx[how].command_long_send(SYSID, 1, cmd, 0, p1, p2, 0, 0, 0, 0, 0)
        got = self.drain(wait, until=lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd)
        acks = [m for m in got if m.get_type() == "COMMAND_ACK" and m.command == cmd]
        texts = [m.text for m in got if m.get_type() == "STATUSTEXT"]
        return (acks[0] if acks else None), texts


def start_daemon(tmp, cfg, port: int, duration: float, *log_args: str) -> subprocess.Popen:
    """``tdfh-rt run`` disarmed on sim://, streaming MAVLink to 127.0.0.1:port."""
    return subprocess.Popen([sys.executable, "-m", "tdfh_rt", "run", "--config", str(cfg), "--no-auto-arm",
                             "--duration", str(duration), "--mavlink", f"udpout:127.0.0.1:{port}", "--json",
                             "--quiet", *log_args, "--ctl-socket", str(tmp / "c.sock")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=clean_env())


@pytest.fixture
def bench(tmp_path):
    key_file = tmp_path / "tdfh.key"
    assert tdfh("keygen", str(key_file), input=PASSPHRASE + "\n").returncode == 0
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[esc]\narm_time = 0.2\n[telemetry]\nkey_file = "{key_file}"\nsystem_id = {SYSID}\n')
    return tmp_path, cfg


def test_live_telemetry_and_the_signed_command_channel(bench):
    tmp, cfg = bench
    gcs = Peer(KEY)
    log = tmp / "run.mcap"
    p = start_daemon(tmp, cfg, gcs.port, 1.5, "--log", str(log))
    try:
        hb = gcs.wait("HEARTBEAT", 20.0)
        assert (hb.type, hb.autopilot) == (mavlink2.MAV_TYPE_HELICOPTER, mavlink2.MAV_AUTOPILOT_GENERIC)
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (SYSID, 1)
        assert not hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        gcs.wait("HEARTBEAT", 5.0, lambda m: m.system_status == mavlink2.MAV_STATE_STANDBY)

        # the gains, unsigned (a read)
        gcs.tx["unsigned"].param_request_list_send(SYSID, 1)
        got = gcs.drain(1.0)
        params = {m.param_id: m.param_value for m in got if m.get_type() == "PARAM_VALUE"}
        from tdfh_rt.control.gains import gain_table
        expect = gain_table(make_controller("ffc", config.load(str(cfg), "paper")[0]))
        assert set(params) == {n for n, _ in expect}
        assert all(params[n] == pytest.approx(v, rel=1e-6) for n, v in expect)

        # unsigned, badly signed and malformed: no answer, nothing happens
        for how in ("unsigned", "wrong"):
            ack, _ = gcs.command(how, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, wait=1.0)
            assert ack is None
        gcs.sock.sendto(b"\xfd\x09garbage that is not mavlink", gcs.addr)
        gcs.tx["unsigned"].param_set_send(SYSID, 1, b"FFC_P_K0", 1.0, mavlink2.MAV_PARAM_TYPE_REAL32)
        assert not [m for m in gcs.drain(0.5) if m.get_type() in ("COMMAND_ACK", "PARAM_VALUE")]
        hb = gcs.wait("HEARTBEAT", 3.0)
        assert not hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED

        # signed: every command is answered
        ack, texts = gcs.command("signed", 31010, 9.0, 1.0)         # no scenario 9
        assert ack.result == mavlink2.MAV_RESULT_DENIED and any("scenario 9" in t for t in texts)
        ack, _ = gcs.command("signed", 31010, 2.0, 3.0)             # paper-yaw-move, case 3
        assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
        ack, _ = gcs.command("signed", 12345)
        assert ack.result == mavlink2.MAV_RESULT_UNSUPPORTED
        gcs.tx["signed"].param_set_send(SYSID, 1, b"FFC_P_K0", 1.0, mavlink2.MAV_PARAM_TYPE_REAL32)
        pv = gcs.wait("PARAM_VALUE", 2.0, lambda m: m.param_id == "FFC_P_K0")
        assert pv.param_value == pytest.approx(params["FFC_P_K0"])  # read-only: unchanged
        ack, _ = gcs.command("signed", mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
        arm_packet = gcs.sent[-1]
        gcs.wait("HEARTBEAT", 3.0, lambda m: m.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
        gcs.sock.sendto(arm_packet, gcs.addr)                       # a replay: dropped, no answer
        assert not [m for m in gcs.drain(0.5) if m.get_type() == "COMMAND_ACK"]
        ack, texts = gcs.command("signed", 31010, 1.0, 2.0)         # refused while armed
        assert ack.result == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
        assert any("while armed" in t for t in texts)
        gcs.drain(3.0, until=lambda m: m.get_type() == "STATUSTEXT" and m.text == "tdfh-rt: DISARMED")
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 0, err
    summary = json.loads(out)
    assert (summary["scenario"], summary["case"]) == ("paper-yaw-move", 3)
    tel = summary["telemetry"]
    assert tel["rejected_unsigned"] >= 2 and tel["rejected_bad_signature"] >= 2   # wrong key, replay
    assert tel["malformed"] >= 1 and tel["commands_accepted"] == 2
    texts = [m.text for m in gcs.log if m.get_type() == "STATUSTEXT"]
    for state in ("ARMING", "ACTIVE", "DISARMED"):
        assert any(t.startswith(f"tdfh-rt: {state}") for t in texts), texts

    # ATTITUDE at about 50 Hz while the loop ran, and equal to the logged ticks
    from tdfh_rt.logs.reader import load
    run = load(log)
    by_seq = {d["seq"]: d for d in run.ticks}
    att = [m for m in gcs.log if m.get_type() == "ATTITUDE"]
    assert len(att) > 50
    for m in att:
        d = by_seq[m.time_boot_ms]       # t_loop in ms = seq at 1 kHz
        assert m.pitch == struct.unpack("f", struct.pack("f", d["theta"]))[0]
        assert m.yaw == struct.unpack("f", struct.pack("f", d["psi"]))[0]
    times = sorted(m.time_boot_ms for m in att)
    assert 10 <= (times[-1] - times[0]) / (len(times) - 1) <= 40          # ~20 ms apart
    active = [m for m in att if by_seq[m.time_boot_ms]["state"] == 2]
    assert active and any(abs(m.pitch + 0.9) > 1e-3 for m in active)   # it moved
    named = {m.name for m in gcs.log if m.get_type() == "NAMED_VALUE_FLOAT"}
    assert named == {"U_theta", "U_psi", "phi", "e_theta", "e_psi"}
    assert any(m.get_type() == "SYS_STATUS" for m in gcs.log)
    kinds = [(e["kind"], e["detail"]) for e in run.events]
    assert ("select", "scenario paper-yaw-move case 3") in kinds
    assert any(k == "command" and "arm: accepted" in d for k, d in kinds)


def test_signed_param_set_changes_the_gain_when_allowed(bench):
    tmp, cfg = bench
    cfg.write_text(cfg.read_text() + "allow_param_write = true\n")
    gcs = Peer(KEY)
    log = tmp / "run.mcap"
    p = start_daemon(tmp, cfg, gcs.port, 0.5, "--log", str(log))
    try:
        gcs.wait("HEARTBEAT", 20.0, lambda m: m.system_status == mavlink2.MAV_STATE_STANDBY)
        gcs.tx["signed"].param_set_send(SYSID, 1, b"FFC_P_K2", 95.0, mavlink2.MAV_PARAM_TYPE_REAL32)
        assert gcs.wait("PARAM_VALUE", 2.0, lambda m: m.param_id == "FFC_P_K2").param_value == 95.0
        gcs.tx["signed"].param_set_send(SYSID, 1, b"FFC_P_K0", -5.0, mavlink2.MAV_PARAM_TYPE_REAL32)
        assert gcs.wait("PARAM_VALUE", 2.0, lambda m: m.param_id == "FFC_P_K0").param_value > 0  # refused
        gcs.tx["unsigned"].param_request_read_send(SYSID, 1, b"FFC_P_K2", -1)
        assert gcs.wait("PARAM_VALUE", 2.0, lambda m: m.param_id == "FFC_P_K2").param_value == 95.0
        ack, _ = gcs.command("signed", mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 0, err
    # the refusal names its cause (STATUSTEXT in 50-character chunks, joined by their id)
    chunks: dict = {}
    for m in gcs.log:
        if m.get_type() == "STATUSTEXT":
            chunks.setdefault(m.id or id(m), []).append((m.chunk_seq, m.text))
    texts = ["".join(t for _, t in sorted(c)) for c in chunks.values()]
    assert any(t.startswith("PARAM_SET FFC_P_K0 refused: ") and "not Hurwitz" in t for t in texts), texts
    # the accepted change is in the log: the (DISARMED) tick it took effect on and its exact value
    from tdfh_rt.logs.reader import load
    run = load(log)
    assert any(e["kind"] == "command" and "FFC_P_K2 = 95: accepted" in e["detail"] for e in run.events)
    gains = [json.loads(e["detail"]) for e in run.events if e["kind"] == GAIN_EVENT]
    assert [(g["index"], g["value"]) for g in gains] == [(2, 95.0)]
    by_seq = {d["seq"]: d for d in run.ticks}
    assert by_seq[gains[0]["tick"]]["state"] == ipc.STATE_DISARMED      # the tick it took effect on
    assert gains[0]["tick"] < min(d["seq"] for d in run.ticks if d["state"] == ipc.STATE_ACTIVE)
    # so replay --verify repeats the change and reproduces the loop that ran the new gain
    v = tdfh("replay", str(log), "--verify", "--json")
    assert v.returncode == 0, v.stdout + v.stderr
    got = json.loads(v.stdout)
    assert got["ok"] and got["gain_changes"] == 1 and got["ticks"] > 0
    assert "1 gain change(s) (set_gain) repeated" in tdfh("replay", str(log), "--verify").stdout
    # without the change repeated the commands differ: the check is not vacuous
    from tdfh_rt.logs import reader
    cfg_run, _ = reader._config_of(run)
    make = lambda: make_controller("ffc", cfg_run)                     # noqa: E731
    plain, _ = reader._check(run.ticks, make, "")
    assert not plain["ok"] and plain["first_difference"] is not None
    # across a gap after the change, the check takes the controller up with the new gain too
    changes = reader._gain_changes(run.events)
    active = [i for i, d in enumerate(run.ticks) if d["state"] == ipc.STATE_ACTIVE]
    mid = active[len(active) // 2]
    res, _ = reader._check(run.ticks[:mid] + run.ticks[mid + 5:], make, "", changes=changes)
    assert res["ok"] and [g["missing"] for g in res["gaps"]] == [5], res
    # a logged change that the replayed controller refuses is named, not skipped
    res, _ = reader._check(run.ticks, make, "", changes=[(changes[0][0], 0, -1.0)])
    assert not res["ok"] and "refused on replay (unstable)" in res["error"], res
    # a log of such a run without its gain events (as written before they existed) fails, and says why
    old = tmp / "old.mcap"
    _copy_log(log, old, drop=lambda channel, data: channel.topic == "/tdfh/events"
              and json.loads(data)["kind"] == GAIN_EVENT)
    v = tdfh("replay", str(old), "--verify")
    assert v.returncode == 1 and "FAILED at tick" in v.stdout, v.stdout + v.stderr
    assert "changed 1 gain(s)" in v.stdout and "without their values in this log" in v.stdout, v.stdout


def _copy_log(src, dst, drop):
    """A copy of the MCAP file ``src`` (through the mcap library) without the messages ``drop``
    picks."""
    from mcap.reader import make_reader
    from mcap.writer import Writer
    with open(src, "rb") as f, open(dst, "wb") as g:
        r = make_reader(f)
        w = Writer(g)
        w.start(profile="", library="test")
        schemas, channels = {}, {}
        for schema, channel, message in r.iter_messages(log_time_order=False):
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding,
                                                          schemas.get(channel.schema_id, 0),
                                                          dict(channel.metadata))
            if not drop(channel, message.data):
                w.add_message(channels[channel.id], message.log_time, message.data,
                              message.publish_time, message.sequence)
        for m in r.iter_metadata():
            w.add_metadata(m.name, dict(m.metadata))
        w.finish()


# ------------------------------------------------------------------------------ MAVProxy

def test_mavproxy_as_a_ground_station_peer(bench):
    """MAVProxy, a real ground station: it sees the vehicle; its unsigned arm is dropped; after
    ``signing key PASSPHRASE`` (the keygen passphrase) its selection and its arm are accepted."""
    pytest.importorskip("MAVProxy")
    mavproxy = shutil.which("mavproxy.py") or os.path.join(os.path.dirname(sys.executable), "mavproxy.py")
    if not os.path.exists(mavproxy):
        pytest.skip("mavproxy.py not found")
    import threading
    tmp, cfg = bench
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    daemon = start_daemon(tmp, cfg, port, 0.5, "--no-log")
    env = dict(clean_env(), HOME=str(tmp), MAVLINK20="1")
    gcs = subprocess.Popen([sys.executable, mavproxy, f"--master=udpin:127.0.0.1:{port}", "--no-state",
                            "--default-modules=signing,arm,cmdlong", "--source-system=250",
                            f"--target-system={SYSID}"],
                           stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                           text=True, cwd=tmp, env=env)
    lines = []
    threading.Thread(target=lambda: lines.extend(gcs.stdout), daemon=True).start()

    def say(cmd):
        gcs.stdin.write(cmd + "\n")
        gcs.stdin.flush()

    try:
        t_end = time.monotonic() + 40
        while time.monotonic() < t_end and not any(f"Detected vehicle {SYSID}:1" in ln for ln in lines):
            time.sleep(0.1)
        assert any(f"Detected vehicle {SYSID}:1" in ln for ln in lines), "".join(lines)[-2000:]
        say("arm throttle")                      # unsigned: dropped, no answer
        time.sleep(1.5)
        assert not any("COMMAND_ACK" in ln for ln in lines)
        say(f"signing key {PASSPHRASE}")
        time.sleep(0.5)
        say("long USER_1 2 3")                   # select: scenario 2 (paper-yaw-move), case 3
        time.sleep(0.5)
        say("arm throttle")
        out, err = daemon.communicate(timeout=40)
    finally:
        for proc in (daemon, gcs):
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.communicate(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.communicate()
    text = "".join(lines)
    assert daemon.returncode == 0, err
    tel = json.loads(out)["telemetry"]
    assert tel["rejected_unsigned"] >= 1 and tel["commands_accepted"] == 2, text[-2000:]
    assert (tel["scenario"], tel["case"]) == ("paper-yaw-move", 3)
    assert "COMPONENT_ARM_DISARM: ACCEPTED" in text and "tdfh-rt: ACTIVE" in text


def test_a_command_the_loop_did_not_answer_is_failed_not_rejected():
    # COMMAND_ACK: no ack from the loop (never taken, or taken and not answered) is FAILED, which a
    # ground station does not read as the state refusing it; refusals keep their results
    from pymavlink.dialects.v20 import common as m
    from tdfh_rt.sidecar.telemetry import command_result
    assert command_result(m, ipc.NO_ANSWER) == m.MAV_RESULT_FAILED
    assert command_result(m, ipc.NO_ACK) == m.MAV_RESULT_FAILED
    assert command_result(m, ipc.REFUSAL_REASONS[ipc.REFUSED_MCU_RESET]) == m.MAV_RESULT_DENIED
    assert command_result(m, ipc.REFUSAL_REASONS[ipc.REFUSED_BAD_SELECTION]) == m.MAV_RESULT_DENIED
    assert command_result(m, ipc.REFUSAL_REASONS[ipc.REFUSED_FAILSAFE_LATCHED]) == \
        m.MAV_RESULT_TEMPORARILY_REJECTED
