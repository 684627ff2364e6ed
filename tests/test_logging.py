"""MCAP run logs read back with the mcap library; the binary ticks (ROS 1) against the loop's records
and an independent ROS 1 decoder, old JSON-tick logs; recovery, replay --verify, what-if, replay://,
a full disk, rotation, and bad files."""

import json
import math
import os
import signal
import subprocess
import sys
import time

import orjson
import pytest
from mcap.reader import make_reader
from support import ros1_ticks

from tdfh_rt import config, ipc
from tdfh_rt.logs import ticks as tickcodec
from tdfh_rt.sidecar.mcaplog import FLAG_NULLS, McapLogger, rotate


def tdfh(*args, timeout=300, env=None):
    return subprocess.run([sys.executable, "-m", "tdfh_rt", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)


def clean_env():
    return {k: v for k, v in os.environ.items() if k not in ("INVOCATION_ID", "NOTIFY_SOCKET")}


def lockstep_log(path, *extra, duration="20", case="3"):
    r = tdfh("run", "--lockstep", "--case", case, "--duration", duration, "--log", str(path), "--json",
             "--ctl-socket", str(path.with_suffix(".sock")), *extra, env=clean_env())
    assert r.returncode in (0, 3), r.stderr
    return json.loads(r.stdout)


def tick_of(channel, message) -> dict:
    """A /tdfh/tick message decoded as the log readers decode it (by the channel's encoding)."""
    return tickcodec.decode_one(channel.message_encoding, message.data)


def ticks_of(entries) -> list[dict]:
    return [tick_of(c, m) for _, c, m in entries]


def read_all(path):
    topics = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            topics.setdefault(channel.topic, []).append((schema, channel, message))
    return summary, meta, topics


@pytest.fixture(scope="module")
def run20(tmp_path_factory):
    path = tmp_path_factory.mktemp("log") / "run.mcap"
    out = lockstep_log(path)
    return path, out


def test_one_file_per_run_with_every_channel(run20):
    path, out = run20
    summary, meta, topics = read_all(path)
    ticks = topics["/tdfh/tick"]
    # every tick, plus the final record the loop writes on exit (final state, zero command)
    assert out["ticks"] == 22000 and len(ticks) == 22001 and out["log"]["messages"] == 22001
    decoded = ticks_of(ticks)
    seqs = [d["seq"] for d in decoded]
    assert seqs == list(range(22001))
    last = decoded[-1]
    assert last["state_name"] == "DISARMED" and last["pulse_mr"] == 800 and last["pulse_tr"] == 800
    # ROS 1 binary: the record's fields in order, then the state's name
    schema, channel, message = ticks[-1]
    assert (schema.name, schema.encoding, channel.message_encoding) == ("tdfh/Tick", "ros1msg", "ros1")
    lines = schema.data.decode().splitlines()
    types = {"Q": "uint64", "d": "float64", "B": "uint8", "H": "uint16", "I": "uint32", "q": "int64"}
    assert lines == [f"{types[c]} {n}" for n, c in ipc.RECORD_FIELDS] + ["string state_name"]
    assert message.data[:ipc.RECORD_SIZE] == ipc.RECORD_STRUCT.pack(*(last[n] for n in ipc.FIELD_NAMES))
    assert message.data[ipc.RECORD_SIZE:] == b"\x08\x00\x00\x00DISARMED"
    assert list(decoded[0]) == list(ipc.FIELD_NAMES) + ["state_name"]   # the keys of the JSON ticks
    cfg = topics["/tdfh/config"]
    assert len(cfg) == 1
    c = json.loads(cfg[0][2].data)
    assert c["controller"] == "ffc" and c["case"] == 3 and c["config"]["plant"]["m"] == 1.03
    assert c["scenario"]["name"] == "paper"
    events = [json.loads(m.data) for _, _, m in topics["/tdfh/events"]]
    states = [e["detail"] for e in events if e["kind"] == "state"]
    assert states == ["ARMING", "ACTIVE", "DISARMED"]
    run = meta["tdfh-rt"]
    assert {"version", "git", "host", "scenario", "case", "controller"} <= set(run)
    assert run["scenario"] == "paper" and run["case"] == "3" and run["controller"] == "ffc"
    assert meta["tdfh-rt-summary"]["gaps"] == "0"
    # the logged ISE of the ACTIVE ticks is the run's ISE
    ise = 1e-3 * sum(d["e_theta"] ** 2 for d in decoded if d["state"] == 2)
    assert ise == pytest.approx(out["ise_theta"], rel=1e-12)


def test_log_info(run20):
    path, _ = run20
    r = tdfh("log", "info", str(path), "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["channels"]["/tdfh/tick"]["messages"] == 22001
    assert info["drops"] == {"gaps": 0, "missing": 0, "skipped": 0, "skipped_ticks": 0, "nulls": 0}
    assert info["duration_s"] == pytest.approx(21.999, abs=0.01)
    r = tdfh("log", "info", str(path))
    assert "/tdfh/tick" in r.stdout and "drops during the run: 0" in r.stdout


def old_tick_jsonschema() -> dict:
    """The JSON Schema of /tdfh/tick in the logs written before the binary ticks (message encoding
    json), as the logger wrote it."""
    props = {name: {"type": "integer"} if code in "BHIQq" else {"type": ["number", "null"]}
             for name, code in ipc.RECORD_FIELDS}
    props["state_name"] = {"type": "string"}
    return {"type": "object", "title": "tdfh.Tick", "properties": props}


def old_json_tick(d, dumps=orjson.dumps) -> bytes:
    """A tick as the JSON logs had it: null for a non-finite value, and then flags bit 8."""
    if any(v is None for v in d.values()):
        d = dict(d, flags=d["flags"] | FLAG_NULLS)
    return dumps(d)


def _reencode_ticks(src, dst, encode, *, json_ticks=False):
    """Copy a log, every /tdfh/tick message decoded as the readers decode it and re-encoded with
    ``encode(dict) -> bytes`` (None: the tick is left out, a lost record). ``json_ticks``: the tick
    channel of the logs written before the binary ticks (the old JSON Schema, message encoding
    json), for an ``encode`` that writes JSON."""
    from mcap.writer import CompressionType, Writer
    with open(src, "rb") as fin, open(dst, "wb") as fout:
        reader = make_reader(fin)
        w = Writer(fout, compression=CompressionType.NONE)     # the copies are read once: fast
        w.start()
        ids = {}
        for schema, channel, m in reader.iter_messages(log_time_order=False):
            if channel.id not in ids:
                if channel.topic == "/tdfh/tick" and json_ticks:
                    sid = w.register_schema("tdfh.Tick", "jsonschema",
                                            json.dumps(old_tick_jsonschema()).encode())
                    ids[channel.id] = w.register_channel(channel.topic, "json", sid)
                else:
                    sid = w.register_schema(schema.name, schema.encoding, schema.data)
                    ids[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid)
            data = m.data
            if channel.topic == "/tdfh/tick":
                data = encode(tick_of(channel, m))
                if data is None:
                    continue
            w.add_message(ids[channel.id], log_time=m.log_time, publish_time=m.publish_time,
                          sequence=m.sequence, data=data)
        for meta in reader.iter_metadata():
            w.add_metadata(meta.name, dict(meta.metadata))
        w.finish()


def test_replay_verify_bit_for_bit_and_detects_a_change(run20, tmp_path):
    path, _ = run20
    r = tdfh("replay", str(path), "--verify")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "20000 ACTIVE ticks of ffc reproduced bit for bit" in r.stdout
    # rewrite the log with one command changed in the last bit: verify must name that tick
    bad = tmp_path / "tampered.mcap"

    def tamper(d):
        if d["seq"] == 12345:
            d["u_theta"] = d["u_theta"] * (1 + 2 ** -52)
        return tickcodec.encode_dict(d)
    _reencode_ticks(path, bad, tamper)
    r = tdfh("replay", str(bad), "--verify")
    assert r.returncode == 1
    assert "FAILED at tick 12345" in r.stdout and "u_theta" in r.stdout
    # several files (the README's logs/tdfh-*.mcap): each gets its answer, any failure fails the lot
    r = tdfh("replay", str(path), str(bad), "--verify")
    assert r.returncode == 1, r.stderr
    assert f"{path}: OK: 20000 ACTIVE ticks" in r.stdout and f"{bad}: FAILED at tick 12345" in r.stdout
    assert "1 of 2 file(s) reproduced bit for bit" in r.stdout
    r = tdfh("replay", str(path), str(path), "--verify", "--json")
    assert r.returncode == 0 and [json.loads(line)["ok"] for line in r.stdout.splitlines()] == [True, True]
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    r = tdfh("replay", str(junk), str(path), "--verify")
    assert r.returncode == 2 and f"{junk}: error:" in r.stderr and "Traceback" not in r.stderr
    assert f"{path}: OK" in r.stdout and "1 of 2 file(s)" in r.stdout
    r = tdfh("replay", str(path), str(path), "--controller", "lqr")
    assert r.returncode == 2 and "only --verify takes several" in r.stderr


def test_verify_in_two_processes_gives_the_one_process_answer(run20, tmp_path, monkeypatch):
    """replay --verify checks a long log in two processes (the child takes up in the middle from
    the logged states): its answer must be the one-process check's, on a clean log, on changed
    commands in the second half and in the overlap, and with lost records near and far from the middle
    (where the split cannot prove the answer, the one-process check gives it)."""
    from tdfh_rt.logs import reader as replay
    path, _ = run20
    one = replay.verify(path, jobs=1)
    assert one["ok"] and one["ticks"] == 20000
    halves = replay._verify_halves(*replay._scan(path))
    assert halves == one                       # the split proved it: the child's state matched
    assert replay.verify(path, jobs=2) == one
    mid = 22001 // 2
    for name, change, drop in (("overlap", {mid + 3}, ()), ("second", {20000}, ()),
                               ("gap-far", (), {4000, 19000}), ("gap-middle", (), {mid + 2})):
        bad = tmp_path / f"{name}.mcap"

        def encode(d, change=change, drop=drop):
            if d["seq"] in drop:
                return None
            if d["seq"] in change:
                d["u_psi"] = d["u_psi"] * (1 + 2 ** -52)
            return tickcodec.encode_dict(d)
        _reencode_ticks(path, bad, encode)
        one = replay.verify(bad, jobs=1)
        proved = replay._verify_halves(*replay._scan(bad))
        # where the split cannot prove the answer (None), verify gives the one-process check's
        assert (proved is not None) == (name == "gap-far"), name
        if proved is not None:
            assert proved == one == replay.verify(bad, jobs=2)
        if change:
            assert not one["ok"] and one["first_difference"]["seq"] == min(change), name
        else:
            assert one["ok"] and [g["after_seq"] for g in one["gaps"]] == [s - 1 for s in sorted(drop)]
    # a tick that does not decode, in the child's half: the same message as in one process
    broken = tmp_path / "broken.mcap"
    _reencode_ticks(path, broken, lambda d: tickcodec.encode_dict(d)[:100] if d["seq"] == 15000
                    else tickcodec.encode_dict(d))
    for jobs in (1, 2):
        with pytest.raises(replay.LogError, match="a message does not decode .*/tdfh/tick message "
                                                  "15000: 100 bytes, shorter than a tick"):
            replay.verify(broken, jobs=jobs)
    # a log whose middle tick is not ACTIVE (the child starts fresh: the next arm resets)
    short = tmp_path / "short.mcap"
    lockstep_log(short, duration="1")
    monkeypatch.setattr(replay, "HALVES_MIN_TICKS", 100)
    ticks = replay.load(short).ticks
    assert ticks[len(ticks) // 2]["state"] != 2
    assert replay._verify_halves(*replay._scan(short)) == replay.verify(short, jobs=1)


def test_the_controller_snapshot_that_proves_the_split():
    """Two controllers with equal snapshots step alike; one ulp in a state or another phase of the
    output average makes the snapshots differ."""
    from tdfh_rt.controllers import make_controller
    from tdfh_rt.logs.reader import _snapshot
    cfg, _ = config.load(None, "paper")
    for name in ("ffc-tuned", "lqr-tuned"):
        a, b = make_controller(name, cfg), make_controller(name, cfg)
        for c in (a, b):
            c.reset()
            for k in range(37):
                c.step(-0.5 + 1e-3 * k, 0.01 * k, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0)
        assert _snapshot(a) == _snapshot(b)
        b.step(-0.4, 0.3, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0)
        assert _snapshot(a) != _snapshot(b)        # one more step: another phase and states
        c = make_controller(name, cfg)
        c.reset()
        for k in range(37):
            c.step(-0.5 + 1e-3 * k, 0.01 * k, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0)
        if name.startswith("ffc"):
            c.pitch.eta[0] = math.nextafter(c.pitch.eta[0], math.inf)
        else:
            c.z_th = math.nextafter(c.z_th, math.inf)
        assert _snapshot(a) != _snapshot(c)


@pytest.mark.parametrize("encoder", ["orjson", "stdlib"])
def test_old_json_tick_logs_still_read_verify_and_report(run20, tmp_path, encoder):
    """Every log written before the binary ticks has JSON ticks (a JSON Schema, message encoding
    json; written by orjson, and before that by the stdlib encoder): such a log, made here from
    a new one, reads to the same ticks, and passes replay --verify (in two processes: 22 001
    ticks), log info and report as before. A JSON tick that does not decode is refused as before."""
    from tdfh_rt.logs import reader
    path, _ = run20
    old = tmp_path / f"{encoder}-encoded.mcap"
    if encoder == "orjson":
        dumps = orjson.dumps
    else:
        enc = json.JSONEncoder(separators=(",", ":"), check_circular=False, allow_nan=False).encode
        dumps = lambda d: enc(d).encode()        # noqa: E731
    _reencode_ticks(path, old, lambda d: old_json_tick(d, dumps), json_ticks=True)
    _, _, topics = read_all(old)
    schema, channel, message = topics["/tdfh/tick"][0]
    assert (schema.name, schema.encoding, channel.message_encoding) == ("tdfh.Tick", "jsonschema", "json")
    assert json.loads(message.data)["seq"] == 0
    assert reader.load(old).ticks == reader.load(path).ticks
    assert reader.verify(old, jobs=1) == reader.verify(old, jobs=2) == reader.verify(path)
    r = tdfh("replay", str(old), "--verify")
    assert r.returncode == 0 and "20000 ACTIVE ticks of ffc reproduced bit for bit" in r.stdout, r.stdout
    r = tdfh("log", "info", str(old))
    assert r.returncode == 0 and "(json, tdfh.Tick)" in r.stdout, r.stdout + r.stderr
    r = tdfh("report", str(old), "--out", str(tmp_path / "rep"))
    assert r.returncode == 0, r.stdout + r.stderr
    if encoder == "orjson":
        broken = tmp_path / "broken.mcap"
        _reencode_ticks(path, broken, lambda d: b"{not json" if d["seq"] == 15000 else orjson.dumps(d),
                        json_ticks=True)
        for jobs in (1, 2):
            with pytest.raises(reader.LogError, match=r"a message does not decode \(JSONDecodeError\)"):
                reader.verify(broken, jobs=jobs)


def test_what_if(run20, tmp_path):
    path, _ = run20
    r = tdfh("replay", str(path), "--controller", "lqr-paper", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["open_loop"]["ticks"] == 20000 and out["open_loop"]["rms_diff_u_psi"] > 0
    cl = out["closed_loop_resim"]
    assert cl["ise_theta"]["new"] != cl["ise_theta"]["logged_controller"]
    same = tdfh("replay", str(path), "--controller", "ffc", "--json")
    o = json.loads(same.stdout)["open_loop"]
    assert o["max_diff_u_theta"] == 0.0 and o["max_diff_u_psi"] == 0.0
    cfgf = tmp_path / "fast.toml"
    cfgf.write_text("[ffc.pitch]\npoles = [[-40, 0], [-8, 0], [-6, 4], [-6, -4]]\n")
    r = tdfh("replay", str(path), "--config", str(cfgf))
    assert r.returncode == 0, r.stderr
    assert "what-if: ffc -> ffc with" in r.stdout and "closed-loop re-simulation" in r.stdout
    # the what-if config is held to run's rule: valid on its own, and not a scenario file
    bad = tmp_path / "bad.toml"
    bad.write_text("[actuation]\nrotor_lag = -1.0\n")
    for f, needle in ((bad, "actuation.rotor_lag"), (config.SCENARIO_DIR / "paper.toml", "this is a scenario file")):
        r = tdfh("replay", str(path), "--config", str(f))
        assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_replay_backend_feeds_the_loop(run20, tmp_path):
    path, _ = run20
    r = tdfh("run", "--lockstep", "--backend", f"replay://{path}", "--case", "3", "--duration", "15",
             "--no-log", "--json", "--ctl-socket", str(tmp_path / "c.sock"), env=clean_env())
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    h = out["backend_health"]
    assert h["compared"] == 15000 and h["mismatches"] == 0
    r = tdfh("run", "--lockstep", "--backend", f"replay://{path}", "--duration", "30", "--no-log",
             "--json", "--ctl-socket", str(tmp_path / "c.sock"), env=clean_env())
    assert r.returncode == 3 and json.loads(r.stdout)["failsafe_reason"] == "backend error"


def test_sim_log_dir_writes_one_file_per_run(tmp_path):
    r = tdfh("sim", "--case", "1,2", "--controller", "ffc,lqr-paper", "--duration", "3", "--log",
             str(tmp_path), "--json", "--no-progress")
    assert r.returncode == 0, r.stderr
    runs = json.loads(r.stdout)["runs"]
    plain = json.loads(tdfh("sim", "--case", "1,2", "--controller", "ffc,lqr-paper", "--duration", "3",
                            "--json", "--no-progress").stdout)["runs"]
    assert [x["ise_theta"] for x in runs] == [x["ise_theta"] for x in plain]
    files = sorted(p.name for p in tmp_path.glob("*.mcap"))
    assert len(files) == 4
    assert sorted(r.stderr.splitlines()) == sorted(f"wrote {tmp_path / n}" for n in files)
    for name in files:
        v = tdfh("replay", str(tmp_path / name), "--verify")
        assert v.returncode == 0, v.stdout


def test_sim_log_dir_never_overwrites_an_earlier_run_without_force(tmp_path):
    """As run --log FILE: a file of an earlier run at one of the names is refused before any run
    (exit 2, the file named, nothing written), and replaced with --force."""
    old = tmp_path / "paper_case1_ffc_ideal_seed0.mcap"
    old.write_bytes(b"an earlier run")
    args = ("sim", "--case", "1,2", "--controller", "ffc", "--duration", "1", "--log", str(tmp_path),
            "--no-progress")
    r = tdfh(*args)
    assert r.returncode == 2, r.stderr
    assert str(old) in r.stderr and "--force" in r.stderr and "Traceback" not in r.stderr
    assert old.read_bytes() == b"an earlier run"
    assert sorted(p.name for p in tmp_path.iterdir()) == [old.name]    # case 2 did not run either
    r = tdfh(*args, "--force")
    assert r.returncode == 0, r.stderr
    assert old.read_bytes()[:8] == b"\x89MCAP0\r\n"
    assert sorted(p.name for p in tmp_path.glob("*.mcap")) == [old.name, "paper_case2_ffc_ideal_seed0.mcap"]
    r = tdfh("sim", "--case", "1", "--duration", "1", "--force", "--no-progress")
    assert r.returncode == 2 and "--force applies to --log DIR" in r.stderr


def test_crash_loses_at_most_about_a_second_and_recover(tmp_path):
    path = tmp_path / "crash.mcap"
    sock = tmp_path / "c.sock"
    p = subprocess.Popen([sys.executable, "-m", "tdfh_rt", "run", "--duration", "0", "--quiet",
                          "--log", str(path), "--ctl-socket", str(sock)], env=clean_env(),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    # run until the sidecar has taken 6 s of ticks (a loaded machine starts the daemon slowly)
    received = 0
    t_end = time.monotonic() + 120
    while received < 6000 and time.monotonic() < t_end and p.poll() is None:
        st = tdfh("ctl", "--socket", str(sock), "status", "--json", timeout=30)
        if st.returncode == 0:
            received = json.loads(st.stdout)["received"]
        time.sleep(0.2)
    os.killpg(p.pid, signal.SIGKILL)    # the daemon and its sidecar die without finishing the file
    p.wait()
    assert received >= 6000, "the daemon did not get going"
    r = tdfh("log", "info", str(path))
    assert r.returncode == 2 and "log recover" in r.stderr and "Traceback" not in r.stderr
    r = tdfh("replay", str(path), "--verify")
    assert r.returncode == 2 and "log recover" in r.stderr
    fixed = tmp_path / "fixed.mcap"
    r = tdfh("log", "recover", str(path), str(fixed))
    assert r.returncode == 0, r.stderr
    saved = int(r.stdout.split()[1])
    # at least `received` ticks had reached the writer; at most about 1 s (the flush interval, plus
    # the chunk being filled) may be lost
    assert saved >= received - 1500
    _, meta, topics = read_all(fixed)
    n = len(topics["/tdfh/tick"])
    assert n >= 4000 and "tdfh-rt" in meta and len(topics["/tdfh/config"]) == 1
    assert tdfh("log", "info", str(fixed)).returncode == 0
    assert tdfh("log", "recover", str(path), str(fixed)).returncode == 2   # never overwrites


def test_truncated_file_recovers(run20, tmp_path):
    path, _ = run20
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    r = tdfh("log", "info", str(cut))
    assert r.returncode == 2 and "recover" in r.stderr
    r = tdfh("log", "recover", str(cut), str(tmp_path / "ok.mcap"))
    assert r.returncode == 0
    assert int(r.stdout.split()[1]) > 10000


def test_nonfinite_values_are_written_as_they_are_and_read_as_none(tmp_path):
    """A binary tick carries NaN and the infinities as they are (no flag bit, no null count); the
    readers give None for them, as a JSON log's null reads."""
    import struct
    path = tmp_path / "nan.mcap"
    lg = McapLogger(str(path), {"config": {}}, {"a": "b"})
    rec = ipc.TickRecord()
    rows = []
    for i in range(3):
        rec.seq = i
        rec.theta = float("nan") if i == 1 else 0.1
        rec.u_theta = float("-inf") if i == 2 else 1.0
        rows.append(ipc.RECORD_STRUCT.unpack(ipc.RECORD_STRUCT.pack(*[getattr(rec, n) for n in ipc.FIELD_NAMES])))
    lg.consume(rows)
    out = lg.close()
    assert out["nulls"] == 0
    _, _, topics = read_all(path)
    msgs = [m.data for _, _, m in topics["/tdfh/tick"]]
    at = {name: struct.calcsize("<" + "".join(c for _, c in ipc.RECORD_FIELDS[:k]))
          for k, (name, _) in enumerate(ipc.RECORD_FIELDS)}
    assert math.isnan(struct.unpack_from("<d", msgs[1], at["theta"])[0])
    assert struct.unpack_from("<d", msgs[2], at["u_theta"])[0] == -math.inf
    ticks = ticks_of(topics["/tdfh/tick"])
    assert ticks[1]["theta"] is None and ticks[2]["u_theta"] is None and ticks[0]["theta"] == 0.1
    assert ticks[0]["u_theta"] == 1.0 and ticks[2]["theta"] == 0.1
    assert not any(t["flags"] & FLAG_NULLS for t in ticks)
    assert all(t["theta_true"] is None and t["psi_true"] is None for t in ticks)   # as on hardware


def test_full_disk_stops_logging_not_the_loop(tmp_path):
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    link = tmp_path / "full.mcap"
    link.symlink_to("/dev/full")
    r = tdfh("run", "--lockstep", "--duration", "5", "--log", str(link), "--force", "--json",
             "--ctl-socket", str(tmp_path / "c.sock"), env=clean_env())
    assert r.returncode == 0, r.stderr     # the run itself completed
    out = json.loads(r.stdout)
    assert out["completed"] and out["final_state"] == "DISARMED"
    assert "No space left on device" in out["log"]["stopped"]
    ev = [e for e in out["events"] if e["kind"] == "log" and "No space" in e["detail"]]
    assert len(ev) == 1
    # dated when the write failed (the first chunk), not when the run ended
    assert ev[0]["t"] == out["log"]["stopped_t"] < out["ticks"] * 0.001 - 1.0


def test_rotation_by_count_and_size(tmp_path):
    for i in range(6):
        p = tmp_path / f"r{i}.mcap"
        p.write_bytes(b"x" * 1000)
        os.utime(p, (1000 + i, 1000 + i))
    deleted = rotate(tmp_path, keep_files=4, max_total_mb=1.0)
    assert sorted(d.name for d in deleted) == ["r0.mcap", "r1.mcap"]
    deleted = rotate(tmp_path, keep_files=10, max_total_mb=0.0025)
    assert sorted(d.name for d in deleted) == ["r2.mcap", "r3.mcap"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r4.mcap", "r5.mcap"]


@pytest.mark.parametrize("make,needle", [
    (lambda d: d / "missing.mcap", "no such file"),
    (lambda d: (d / "text.mcap").write_text("hello") and d / "text.mcap", "not an MCAP file"),
    (lambda d: d, "is a folder"),
])
def test_bad_files_exit_2(tmp_path, make, needle):
    target = make(tmp_path)
    for args in (["log", "info", str(target)], ["replay", str(target), "--verify"]):
        r = tdfh(*args)
        assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr


def test_foreign_mcap_exits_2(tmp_path):
    from mcap.writer import Writer
    p = tmp_path / "foreign.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/other", "json", sid)
        w.add_message(cid, log_time=1, publish_time=1, data=b"{}")
        w.finish()
    for args in (["log", "info", str(p)], ["replay", str(p), "--verify"],
                 ["run", "--lockstep", "--backend", f"replay://{p}", "--no-log"]):
        r = tdfh(*args, env=clean_env())
        assert r.returncode == 2 and "not a tdfh-rt run log" in r.stderr, r.stderr
    r = tdfh("replay", str(p))
    assert r.returncode == 2 and "--verify" in r.stderr


class _LateClock:
    """A simulated clock that wakes 2.5 periods late at the given deadlines (the loop skips two slots)."""

    def __init__(self, late_at_s):
        from tdfh_rt.rt.timing import SimClock
        self.c = SimClock()
        self.late = {int(round(t * 1e9)) for t in late_at_s}

    def now(self):
        return self.c.now()

    def sleep_until(self, deadline_ns):
        if deadline_ns in self.late:
            deadline_ns += 2_500_000
        return self.c.sleep_until(deadline_ns)

    def __getattr__(self, name):
        return getattr(self.c, name)


class _Losing:
    """A record sink that loses the records with the given sequence numbers (a full ring)."""

    def __init__(self, inner, lose):
        self.inner, self.lose = inner, set(lose)
        self.capacity = inner.capacity
        self.pending = inner.pending

    def push(self, rec):
        return True if rec.seq in self.lose else self.inner.push(rec)


class _Tee:
    """Between the offline sink and the logger: keeps every record the loop handed over (``kept``)
    and gives the logger batches of ``size`` as the ring's ``pop_into`` does (a list that carries
    the records' bytes in ``raw``), or plain lists."""

    def __init__(self, logger, kept: list, raw: bool, size: int) -> None:
        self.logger, self.kept, self.raw, self.size = logger, kept, raw, size

    def consume(self, records) -> None:
        self.kept.extend(records)
        for i in range(0, len(records), self.size):
            part = records[i:i + self.size]
            if self.raw:
                b = ipc.RecordBatch(part)
                b.raw = b"".join(ipc.RECORD_STRUCT.pack(*r) for r in part)
                part = b
            self.logger.consume(part)


def _logged_run(path, *, late_at_s=(), lose=(), faults=None, keep=None, batches=(False, 1024)):
    """A 4 s lockstep case-3 run through the daemon's loop into an MCAP file, with late wakes, lost
    records or ``sim://`` faults injected; the tuned output average on, so the controller carries
    history. With ``keep`` (a list), the records handed to the logger are appended to it, in
    ``batches`` (``_Tee``)."""
    from tdfh_rt.control.actuation import servo_from_config
    from tdfh_rt.backends.sim import SimBackend
    from tdfh_rt.controllers import loop_settings, make_controller
    from tdfh_rt.sidecar.mcaplog import logger_spec
    from tdfh_rt.control.disturbance import phi_case
    from tdfh_rt.rt.loop import Loop
    from tdfh_rt.sim.logged import DirectSink
    from tdfh_rt.rt.supervisor import supervisor_from_config
    cfg, scen = config.load(None, "paper", {"ffc": {"output_average": 20}})
    backend = SimBackend(cfg, scen, seed=0, faults=faults)
    backend.url = "sim://?seed=0"
    _, kw = logger_spec(path, cfg, scen, controller="ffc", case=3, backend=backend.url, seed=0,
                        lockstep=True)
    logger = McapLogger(**kw)
    direct = DirectSink(logger if keep is None else _Tee(logger, keep, *batches))
    loop = Loop(settings=loop_settings(cfg), scenario=scen, controller=make_controller("ffc", cfg),
                backend=backend,
                supervisor=supervisor_from_config(cfg), servo=servo_from_config(cfg), phi_of=phi_case(3),
                clock=_LateClock(late_at_s), ring=_Losing(direct, lose), record=ipc.TickRecord(),
                duration=4.0, auto_arm=True)
    out = loop.run()
    direct.flush()
    return out, logger.close()


def test_slots_skipped_after_a_late_wake_are_not_lost_records_and_the_replay_goes_on(tmp_path):
    """A late wake makes the loop skip its slots (no tick, no step, FLAG_OVERRUN on the next record):
    the log says 'overrun', not 'drop', and replay --verify checks every tick that ran. A record that
    was lost (the loop did tick) still ends the verification: the controller's history is gone."""
    from tdfh_rt.logs import reader as replay
    path = tmp_path / "late.mcap"
    out, log = _logged_run(path, late_at_s=(0.3, 3.0))       # one while arming, one while ACTIVE
    assert out["overruns"] == 4 and out["final_state"] == "DISARMED"
    assert (log["gaps"], log["missing"], log["skipped"], log["skipped_ticks"]) == (0, 0, 2, 4)
    loaded = replay.load(path)
    assert [e["detail"] for e in loaded.events if e["kind"] == "overrun"] == [
        "2 slot(s) skipped after a late wake"] * 2
    assert not [e for e in loaded.events if e["kind"] == "drop"]
    v = replay.verify(path)
    assert v["ok"] and v["ticks"] == sum(1 for d in loaded.ticks if d["state"] == 2) > 1900, v
    r = tdfh("log", "info", str(path), "--json")
    assert json.loads(r.stdout)["drops"] == {"gaps": 0, "missing": 0, "skipped": 2, "skipped_ticks": 4,
                                              "nulls": 0}

    lost = tmp_path / "lost.mcap"
    _, log = _logged_run(lost, lose=(3000,))
    assert (log["gaps"], log["missing"], log["skipped"]) == (1, 1, 0)
    # the check takes the controller up again from the states logged after the gap: the output
    # average (20 ticks) needs the wrap phase found, so 20-40 ticks after the gap go to that
    v = replay.verify(lost)
    kept = replay.load(lost)
    active = sum(1 for d in kept.ticks if d["state"] == 2)
    assert v["ok"], v
    assert v["gaps"] == [{"after_seq": 2999, "missing": 1, "unchecked": v["gaps"][0]["unchecked"]}]
    assert 20 <= v["gaps"][0]["unchecked"] <= 40 and v["ticks"] == active - v["gaps"][0]["unchecked"]
    # the states really are what the check resumes from: with x0 (pitch eta_1) off by one ulp after
    # the gap, no wrap candidate reproduces, and the commands after the gap are not called checked
    from tdfh_rt.controllers import make_controller
    cfg, _ = replay._config_of(kept)
    seg = [d for d in kept.ticks if d["seq"] > 2999]
    assert replay._resume(seg, lambda: make_controller("ffc", cfg))[0] == v["gaps"][0]["unchecked"]
    bent = [dict(d, x0=math.nextafter(d["x0"], math.inf)) for d in seg]
    assert replay._resume(bent, lambda: make_controller("ffc", cfg)) is None


@pytest.mark.parametrize("raw,size", [(True, 4), (True, 256), (False, 1024)])
def test_the_ticks_read_back_are_the_records_the_loop_produced(tmp_path, raw, size):
    """A new log's ticks, as every reader decodes them, are the loop's records field for field, with
    the state's name, and None where a record holds a NaN (the injected fault: the measured angles
    are NaN from 0.5 s of ACTIVE on, and the run fails safe); from the ring's bytes in batches of 4
    (about a drain at 1 kHz) and 256 (a full drain), and from plain tuples (tdfh-rt sim --log)."""
    from tdfh_rt.logs import reader
    path = tmp_path / "nan.mcap"
    kept = []
    out, log = _logged_run(path, faults={"nan": 0.5}, keep=kept, batches=(raw, size))
    assert out["final_state"] == "FAILSAFE" and log["messages"] == len(kept) > 3000
    names = ipc.FIELD_NAMES
    want = [{**{n: (None if isinstance(v, float) and not math.isfinite(v) else v) for n, v in zip(names, r)},
             "state_name": ipc.STATE_NAMES[r[ipc.FIELD_INDEX["state"]]]} for r in kept]
    loaded = reader.load(path)
    assert loaded.ticks == want
    nan = [k for k, r in enumerate(kept) if math.isnan(r[ipc.FIELD_INDEX["theta"]])]
    assert nan and loaded.ticks[nan[0]]["state_name"] == "FAILSAFE"
    assert all(loaded.ticks[k]["theta"] is None and loaded.ticks[k]["psi"] is None for k in nan)
    assert ("failsafe", "non-finite sample") in [(e["kind"], e["detail"]) for e in loaded.events]
    assert log["nulls"] == 0 and not any(d["flags"] & FLAG_NULLS for d in loaded.ticks)
    v = reader.verify(path)
    assert v["ok"] and v["ticks"] == sum(1 for d in want if d["state"] == 2), v


def test_a_daemon_log_reads_the_same_with_the_mcap_ros1_decoder(tmp_path):
    """The independent reader: mcap-ros1-support's DecoderFactory (the mcap ecosystem's ROS 1
    decoder) reads every field of every tick of a daemon run (the sidecar writing the ring's bytes),
    NaN included, with the values our reader gives (None for its NaN)."""
    from tdfh_rt.logs import reader
    path = tmp_path / "nan.mcap"
    out = lockstep_log(path, "--backend", "sim://?fault=nan@0.5", duration="2")
    assert out["final_state"] == "FAILSAFE"
    ours = reader.load(path).ticks
    theirs = ros1_ticks(path)
    assert len(theirs) == len(ours) == out["log"]["messages"]
    nans = 0
    for d, m in zip(ours, theirs):
        for name in tickcodec.KEYS:
            v = getattr(m, name)
            if d[name] is None:
                assert isinstance(v, float) and math.isnan(v), name
                nans += name == "theta"
            else:
                assert v == d[name] and type(v) is type(d[name]), (d["seq"], name)
    assert nans > 400


def test_replay_counts_the_gain_changes_a_log_names_without_their_value():
    # replay --verify's note on a failed check: set_gain commands accepted or taken but unanswered
    # (the loop may have acted), less those with a gain event; one never taken (no answer) is not
    # a change
    from tdfh_rt.ipc.mailbox import NO_ACK, NO_ANSWER
    from tdfh_rt.logs.reader import _untold_gain_changes

    def cmd(detail):
        return {"kind": "command", "detail": detail}
    events = [cmd("ctl: set_gain ffc.theta.k0 2: accepted"),
              cmd(f"mavlink: set_gain ffc.psi.k1 3: refused: {NO_ACK}"),
              cmd(f"ctl: set_gain ffc.psi.k1 3: refused: {NO_ANSWER}"),
              cmd("ctl: set_gain ffc.psi.k1 3: refused: the loop is armed"),
              cmd("ctl: arm: accepted"),
              {"kind": "state", "detail": "set_gain x: accepted"}]
    assert _untold_gain_changes(events, 0) == 2
    assert _untold_gain_changes(events, 1) == 1
    assert _untold_gain_changes(events, 5) == 0
