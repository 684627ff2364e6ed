"""run --foxglove: a real WebSocket client (the websockets package) on the daemon's live server, the
same topics in the recorded MCAP (read back with the mcap library), the shipped layout against the
topics of a recorded log, and the layout's picture script on a real log."""

import json
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from tdfh_rt.logs.ticks import decode_one

pytest.importorskip("foxglove", reason="foxglove-sdk is not installed: pip install -e '.[foxglove]'")
ws_sync = pytest.importorskip("websockets.sync.client",
                              reason="the websockets package is not installed (the [test] extra)")

ROOT = Path(__file__).resolve().parents[1]
LAYOUT = ROOT / "docs" / "foxglove" / "tdfh-rt.json"
TOPICS = {"/tdfh/signals": "tdfh.Signals", "/tdfh/log": "foxglove.Log",
          "/tdfh/tf": "foxglove.FrameTransforms", "/tdfh/scene": "foxglove.SceneUpdate"}
SUBPROTOCOL = "foxglove.sdk.v1"


def clean_env():
    return {k: v for k, v in os.environ.items() if k not in ("INVOCATION_ID", "NOTIFY_SOCKET")}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tdfh(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "tdfh_rt", *args], capture_output=True, text=True,
                          timeout=timeout, env=clean_env())


def start_run(tmp_path, port, *extra, duration="2.5"):
    sock = tmp_path / "ctl.sock"
    cmd = [sys.executable, "-m", "tdfh_rt", "run", "--case", "3", "--duration",
           duration, "--foxglove", f"127.0.0.1:{port}", "--log", str(tmp_path / "run.mcap"),
           "--json", "--ctl-socket", str(sock), *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=clean_env(), start_new_session=True)


def kill(proc) -> None:
    """The daemon and its sidecar, if still running (a leaked daemon spins at SCHED_FIFO)."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def finish(proc, timeout=60):
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        kill(proc)
    return out, err


def connect(port, deadline=30.0, **kw):
    """Connect once the server listens (the sidecar starts it a moment after the daemon starts)."""
    give_up = time.monotonic() + deadline
    while True:
        try:
            return ws_sync.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL],
                                   open_timeout=5, max_size=None, **kw)
        except (OSError, TimeoutError):
            if time.monotonic() > give_up:
                raise
            time.sleep(0.05)


def handshake(ws) -> tuple[dict, dict]:
    """serverInfo, then the channels advertised (by id), then subscribe to every one of them."""
    info, channels = None, {}
    while info is None or set(TOPICS) - {c["topic"] for c in channels.values()}:
        m = json.loads(ws.recv(timeout=10))
        if m["op"] == "serverInfo":
            info = m
        elif m["op"] == "advertise":
            channels.update({c["id"]: c for c in m["channels"]})
    ws.send(json.dumps({"op": "subscribe",
                        "subscriptions": [{"id": cid, "channelId": cid} for cid in channels]}))
    return info, channels


def read_messages(ws, channels) -> dict:
    """Binary message data frames until the server goes: {topic: [(log_time, decoded)]}."""
    got = {c["topic"]: [] for c in channels.values()}
    while True:
        try:
            frame = ws.recv(timeout=30)
        except Exception:   # the daemon ended: the server closed the connection
            return got
        if isinstance(frame, bytes) and frame[0] == 1:
            sub, ts = struct.unpack_from("<IQ", frame, 1)
            got[channels[sub]["topic"]].append((ts, json.loads(frame[13:])))


def read_log(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            topics.setdefault(channel.topic, []).append((schema, channel, message))
    return summary, topics


def test_live_client_sees_the_run_as_logged(tmp_path):
    port = free_port()
    # armed by hand once the client has subscribed: a run that arms itself at its first tick can
    # publish its ARMING line before a client that connects as the server comes up is subscribed
    proc = start_run(tmp_path, port, "--no-auto-arm")
    try:
        with connect(port) as ws:
            info, channels = handshake(ws)
            arm = subprocess.run([sys.executable, "-m", "tdfh_rt", "ctl", "--socket",
                                  str(tmp_path / "ctl.sock"), "arm"], capture_output=True, text=True,
                                 timeout=60, env=clean_env())
            assert arm.returncode == 0, arm.stdout + arm.stderr
            got = read_messages(ws, channels)
        out, err = finish(proc)
    finally:
        kill(proc)
    assert proc.returncode == 0, err
    summary = json.loads(out)
    assert summary["records"]["dropped"] == 0 and summary["records"]["gaps"] == 0
    assert summary["foxglove"]["clients"] >= 1 and summary["foxglove"]["decimation"] == 10
    assert info["name"] == "tdfh-rt"

    # the advertised channels: our topics, their schema names, JSON, and the very schemas of the log
    _, log = read_log(tmp_path / "run.mcap")
    by_topic = {c["topic"]: c for c in channels.values()}
    for topic, schema_name in TOPICS.items():
        c = by_topic[topic]
        assert (c["schemaName"], c["encoding"], c["schemaEncoding"]) == (schema_name, "json", "jsonschema")
        schema, channel, _ = log[topic][0]
        assert schema.name == schema_name and json.loads(c["schema"]) == json.loads(schema.data)
        assert c.get("metadata", {}) == dict(channel.metadata)
    assert by_topic["/tdfh/signals"]["metadata"]["decimation"] == "10"

    # the signals: 100 Hz of a 1 kHz loop, each the same bytes as the log's, and equal to its tick
    live = got["/tdfh/signals"]
    assert len(live) > 100
    seqs = [m["seq"] for _, m in live]
    # one per block of 10 ticks (a late wake may skip a block's first slots), then the final record
    blocks = [q // 10 for q in seqs[:-1]]
    assert blocks == sorted(set(blocks)) and seqs[-1] > seqs[-2]
    logged = {json.loads(m.data)["seq"]: json.loads(m.data) for _, _, m in log["/tdfh/signals"]}
    # a client that reads gets every message from its subscription on
    assert seqs == [q for q in sorted(logged) if q >= seqs[0]]
    ticks = {t["seq"]: t for t in (decode_one(c.message_encoding, m.data) for _, c, m in log["/tdfh/tick"])}
    for _, m in live:
        assert m == logged[m["seq"]]
        t = ticks[m["seq"]]
        for k in ("theta", "theta_ref", "psi", "psi_ref", "u_theta", "u_psi", "phi", "pulse_mr",
                  "pulse_tr", "pulse_servo", "state_name"):
            assert m[k] == t[k], k
        assert m["wake_us"] == t["wake_ns"] / 1000.0
    # the run's end as the summary has it: the final record, its state and the tick count
    assert live[-1][1]["seq"] == summary["ticks"] and live[-1][1]["state_name"] == summary["final_state"]
    assert max(m["wake_max_us"] for _, m in live) <= summary["loop"]["wake_lateness_us"]["max"] + 1e-6

    # state changes as Foxglove log lines, in order; the 3D scene and the transforms
    lines = [m["message"] for _, m in got["/tdfh/log"]]
    assert lines.index("ARMING") < lines.index("ACTIVE")
    assert got["/tdfh/scene"] and {e["id"] for e in got["/tdfh/scene"][0][1]["entities"]} == \
        {"stand", "body", "tail_rotor"}
    last_tf = got["/tdfh/tf"][-1][1]["transforms"]
    assert [(t["parent_frame_id"], t["child_frame_id"]) for t in last_tf] == \
        [("world", "yaw"), ("yaw", "pitch"), ("pitch", "tail")]
    # one transform per signals record, at its log time, from the later of the two subscriptions on
    # (the server takes a subscribe message's channels one by one while the run publishes)
    tf_times, sig_times = [ts for ts, _ in got["/tdfh/tf"]], [ts for ts, _ in live]
    start = max(tf_times[0], sig_times[0])
    assert [ts for ts in tf_times if ts >= start] == [ts for ts in sig_times if ts >= start]
    assert len(tf_times) >= len(sig_times) - 5 and len(sig_times) >= len(tf_times) - 5


def _listening_pids(port: int) -> set[int]:
    """The processes holding the listening socket of ``port`` (from /proc)."""
    inodes = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            rows = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            f = row.split()
            if int(f[1].rsplit(":", 1)[1], 16) == port and f[3] == "0A":
                inodes.add(f[9])
    pids = set()
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            for fd in (d / "fd").iterdir():
                if os.readlink(fd) in {f"socket:[{i}]" for i in inodes}:
                    pids.add(int(d.name))
        except OSError:
            continue
    return pids


def test_slow_and_vanished_clients_never_stall_the_loop_or_the_log(tmp_path):
    """A client that subscribes to everything and never reads (a 4 KiB receive buffer), and one
    that subscribes and vanishes without a close: the run ends normally, every record logged, and
    the server is the sidecar's, not the loop process's."""
    port = free_port()
    proc = start_run(tmp_path, port, duration="4")
    try:
        raw = socket.socket()
        raw.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        give_up = time.monotonic() + 30
        while True:
            try:
                raw.connect(("127.0.0.1", port))
                break
            except OSError:
                if time.monotonic() > give_up:
                    raise
                time.sleep(0.05)
        # the server's socket belongs to the sidecar, not to the loop's process
        r = tdfh("ctl", "--socket", str(tmp_path / "ctl.sock"), "status", "--json", timeout=30)
        sidecar = json.loads(r.stdout)["sidecar_pid"]
        holders = _listening_pids(port)
        assert sidecar in holders and proc.pid not in holders, (sidecar, proc.pid, holders)
        # and the SDK's native library is loaded in the sidecar only, never in the loop's process
        assert "_foxglove_py" in Path(f"/proc/{sidecar}/maps").read_text()
        assert "_foxglove_py" not in Path(f"/proc/{proc.pid}/maps").read_text()
        with ws_sync.connect(f"ws://127.0.0.1:{port}", sock=raw, subprotocols=[SUBPROTOCOL],
                             max_queue=1, open_timeout=5, max_size=None) as slow:
            handshake(slow)          # subscribed; from here on it reads nothing
            with connect(port) as gone:
                handshake(gone)
                gone.recv(timeout=10)
                gone.socket.shutdown(socket.SHUT_RDWR)   # vanishes: no close frame
                gone.socket.close()
            out, err = finish(proc)
    finally:
        kill(proc)
    assert proc.returncode == 0, err
    s = json.loads(out)
    assert s["final_state"] == "DISARMED" and not s["failsafe_reason"], (s["failsafe_reason"], err)
    assert s["records"]["dropped"] == 0 and s["records"]["gaps"] == 0
    # every record the loop wrote reached the log (a stalled sidecar would have tripped the
    # loop's sidecar watch into FAILSAFE above)
    assert s["log"]["messages"] == s["records"]["written"] and s["log"]["missing"] == 0
    assert not s["log"].get("stopped")
    assert s["foxglove"]["clients"] >= 2


def test_bad_foxglove_values_exit_2_naming_the_flag(tmp_path):
    for value in ("abc", "127.0.0.1:70000"):
        r = tdfh("run", "--lockstep", "--duration", "1", "--no-log", "--foxglove", value,
                 "--ctl-socket", str(tmp_path / "c.sock"))
        assert r.returncode == 2 and "--foxglove" in r.stderr and "Traceback" not in r.stderr, value
    # a port already taken: refused before the loop starts, no log left behind
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        log = tmp_path / "x.mcap"
        r = tdfh("run", "--lockstep", "--duration", "1", "--log", str(log), "--foxglove", str(port),
                 "--ctl-socket", str(tmp_path / "c.sock"))
    assert r.returncode == 2 and "--foxglove: cannot serve on 127.0.0.1" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and not log.exists()


def test_without_the_sdk_the_run_names_the_extra(tmp_path):
    code = ("import sys; sys.modules['foxglove'] = None; from tdfh_rt.cli.main import main; "
            "sys.exit(main(sys.argv[1:]))")
    r = subprocess.run([sys.executable, "-c", code, "run", "--lockstep", "--duration", "1",
                        "--no-log", "--foxglove", "8765", "--ctl-socket", str(tmp_path / "c.sock")],
                       capture_output=True, text=True, timeout=60, env=clean_env())
    assert r.returncode == 2 and "pip install -e '.[foxglove]'" in r.stderr, r.stderr


@pytest.fixture(scope="module")
def lockstep_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("fg")
    r = tdfh("run", "--lockstep", "--case", "3", "--duration", "3", "--backend",
             "sim://?fault=estop@2", "--log", str(d / "run.mcap"), "--json", "--ctl-socket",
             str(d / "c.sock"))
    assert r.returncode == 3, r.stderr     # the e-stop at 2 s: FAILSAFE
    return d / "run.mcap"


def test_the_log_has_the_states_and_the_failsafe_reason_as_foxglove_log_lines(lockstep_log):
    _, topics = read_log(lockstep_log)
    lines = [json.loads(m.data) for _, _, m in topics["/tdfh/log"]]
    why = [json.loads(m.data)["detail"] for _, _, m in topics["/tdfh/events"]
           if json.loads(m.data)["kind"] == "failsafe"]
    assert len(why) == 1 and why[0]
    assert [(x["level"], x["message"]) for x in lines if x["level"] >= 2][1:4] == \
        [(2, "ARMING"), (2, "ACTIVE"), (4, f"FAILSAFE: {why[0]}")]
    assert lines[-1]["message"] == "run ended in FAILSAFE"
    sig = [json.loads(m.data) for _, _, m in topics["/tdfh/signals"]]
    assert sig[-1]["state_name"] == "FAILSAFE" and sig[-1]["pulse_mr"] == 800


def _layout_refs(layout: dict):
    """(panel, topic, field or None) of every topic and message path the layout's panels name."""
    for pid, cfg in layout["configById"].items():
        for p in cfg.get("paths", []):
            topic, _, field = p["value"].partition(".")
            yield pid, topic, field
        if "topicToRender" in cfg:
            yield pid, cfg["topicToRender"], None
        for topic in cfg.get("topics", {}):
            yield pid, topic, None


def test_every_panel_of_the_layout_points_at_a_logged_topic(lockstep_log):
    layout = json.loads(LAYOUT.read_text())
    kinds = {pid.split("!")[0] for pid in layout["configById"]}
    assert {"Plot", "StateTransitions", "RosOut", "3D"} <= kinds
    _, topics = read_log(lockstep_log)
    # the log's first message of each topic, decoded by its encoding (/tdfh/tick is ROS 1)
    first = {t: decode_one(v[0][1].message_encoding, v[0][2].data) if t == "/tdfh/tick"
             else json.loads(v[0][2].data) for t, v in topics.items()}
    refs = list(_layout_refs(layout))
    assert len(refs) >= 14
    for pid, topic, field in refs:
        assert topic in topics, f"{pid}: {topic} is not in a recorded log"
        if field:
            assert field in first[topic], f"{pid}: {topic}.{field} is not a field of {topic}"
    # every panel of the mosaic has a config, and every config is in the mosaic
    sys.path.insert(0, str(LAYOUT.parent))
    try:
        import render
    finally:
        sys.path.remove(str(LAYOUT.parent))
    seen = [pid for pid, _ in render.panels(layout)]
    assert sorted(seen) == sorted(layout["configById"]) and len(seen) == len(set(seen))


def test_the_layout_picture_script_draws_a_real_log(lockstep_log, tmp_path):
    out = tmp_path / "fg.png"
    r = subprocess.run([sys.executable, str(ROOT / "docs" / "foxglove" / "render.py"),
                        str(lockstep_log), "--out", str(out)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20000
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file")
    r = subprocess.run([sys.executable, str(ROOT / "docs" / "foxglove" / "render.py"), str(bad),
                        "--out", str(tmp_path / "b.png")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "bad.mcap" in r.stderr
    # a log of the ticks only (as written before these topics): said so, exit 2
    from mcap.writer import Writer
    old = tmp_path / "old.mcap"
    with open(old, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("tdfh.Tick", "jsonschema", b'{"type":"object"}')
        ch = w.register_channel("/tdfh/tick", "json", sid)
        w.add_message(ch, log_time=1, publish_time=1, data=b'{"seq":0}')
        w.finish()
    r = subprocess.run([sys.executable, str(ROOT / "docs" / "foxglove" / "render.py"), str(old),
                        "--out", str(tmp_path / "o.png")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no /tdfh/signals" in r.stderr and "Traceback" not in r.stderr
