"""Damaged and tiny run logs: every cut and every flipped byte gets a clear answer from ``log info``,
``log recover``, ``replay --verify``, ``report`` and ``identify`` (exit 0, 1 or 2 as documented,
never an internal error); a recovery keeps every intact chunk and passes the readers. Also: a run
never overwrites a log, a refused start writes none, and figures follow the umask.

The fuzz runs the CLI in-process (``tdfh_rt.cli.main.main``) for speed; a few cases go through real
processes."""

from __future__ import annotations

import contextlib
import io
import json
import os
import socket
import stat
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from tdfh_rt.cli import main as cli

FUZZ = settings(max_examples=20, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def run(*args) -> tuple[int, str, str]:
    """``tdfh-rt ARGS`` in this process: (exit code, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main([str(a) for a in args])
    return rc, out.getvalue(), err.getvalue()


def clean(r, allowed) -> None:
    rc, out, err = r
    assert rc in allowed, (rc, out, err)
    assert "internal error" not in err and "Traceback" not in err, err


def tdfh(*args, cwd=None, timeout=300):
    env = {k: v for k, v in os.environ.items() if k not in ("INVOCATION_ID", "NOTIFY_SOCKET")}
    return subprocess.run([sys.executable, "-m", "tdfh_rt", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, env=env, cwd=cwd)


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    """A 3 s lockstep run through the daemon's loop with 16 KiB chunks (a dozen chunks), and the
    layout of the intact file as the mcap library reads it: each chunk's byte range and its ticks."""
    from tdfh_rt import config
    from tdfh_rt.sim.logged import simulate_logged
    d = tmp_path_factory.mktemp("damaged")
    cfg, scen = config.load(None, "paper", {"daemon": {"log_chunk_kib": 16}})
    r = simulate_logged(cfg, scen, 3, "ffc", seed=0, actuation="ideal", duration=2.0, log_dir=str(d))
    path = Path(r["log"])
    data = path.read_bytes()
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        ticks = {m.sequence: m.data for _, ch, m in reader.iter_messages(log_time_order=False)
                 if ch.topic == "/tdfh/tick"}
    tick_id = next(cid for cid, ch in summary.channels.items() if ch.topic == "/tdfh/tick")
    chunks = []
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        # the chunk's ticks: the entries of its tick message index (16 bytes each)
        at = ci.message_index_offsets.get(tick_id)
        n = struct.unpack_from("<I", data, at + 9 + 2)[0] // 16 if at is not None else 0
        chunks.append((ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length, n))
    assert len(chunks) >= 8 and sum(n for *_, n in chunks) == len(ticks) == r["log_messages"]
    summary_start = struct.unpack_from("<Q", data, len(data) - 8 - 20)[0]
    return {"path": path, "data": data, "ticks": ticks, "chunks": chunks,
            "summary_start": summary_start}


def _recovered_ticks(path: Path) -> dict:
    with open(path, "rb") as f:
        return {m.sequence: m.data for _, ch, m in make_reader(f).iter_messages(log_time_order=False)
                if ch.topic == "/tdfh/tick"}


def _readers_refuse(p: Path, tmp: Path, hint: bool) -> None:
    """log info, replay --verify, report and identify all exit 2 with one clear message."""
    for args in (("log", "info", p), ("replay", p, "--verify"), ("report", p, "--out", tmp / "rep"),
                 ("identify", p, "--mass", "1.0", "--length", "0.2")):
        r = run(*args)
        clean(r, (2,))
        if hint:
            assert "log recover" in r[2], (args, r[2])
    assert not (tmp / "rep").exists(), "report created its folder for a file it cannot read"


# ----------------------------------------------------------------------------------- tiny files

@pytest.mark.parametrize("size", list(range(0, 41)))
def test_a_file_cut_to_a_few_bytes_gets_exit_2_and_the_recover_hint(log, tmp_path, size):
    p = tmp_path / "tiny.mcap"
    p.write_bytes(log["data"][:size])
    _readers_refuse(p, tmp_path, hint=size >= 8)
    out = tmp_path / "fixed.mcap"
    r = run("log", "recover", p, out)
    clean(r, (2,))
    assert "nothing to recover" in r[2] or "shorter than the MCAP magic" in r[2] or size < 8
    assert not out.exists() and not list(tmp_path.glob("*.partial"))


# ----------------------------------------------------------------------------------- truncation

def _cut_offsets(log) -> st.SearchStrategy[int]:
    data, chunks, ss = log["data"], log["chunks"], log["summary_start"]
    first = chunks[0]
    inside = [st.integers(a + 1, b - 1) for a, b, _ in chunks]
    return st.one_of(
        st.integers(8, first[0]),                                   # the header and metadata
        st.integers(first[0] + 1, first[1] - 1),                    # inside the first chunk
        st.sampled_from([b for _, b, _ in chunks]),                 # exactly between chunks
        st.one_of(*inside),                                         # inside any chunk
        st.integers(chunks[-1][1], ss),                             # after the last chunk
        st.integers(ss, len(data) - 1),                             # inside the summary or footer
    )


def test_truncation_at_every_offset_class(log, tmp_path):
    @FUZZ
    @given(cut=_cut_offsets(log))
    def check(cut):
        d = Path(tempfile.mkdtemp(dir=tmp_path))
        p = d / "cut.mcap"
        p.write_bytes(log["data"][:cut])
        r = run("log", "info", p)
        clean(r, (2,))
        assert "log recover" in r[2]
        r = run("replay", p, "--verify")
        clean(r, (2,))
        assert "log recover" in r[2]
        r = run("identify", p, "--mass", "1.0", "--length", "0.2")
        clean(r, (2,))
        r = run("report", p, "--out", d / "rep")
        clean(r, (2,))
        assert "log recover" in r[2] and not (d / "rep").exists()
        out = d / "fixed.mcap"
        r = run("log", "recover", p, out)
        # every tick of the chunks that end before the cut survives, and nothing else is made up
        expected = sum(n for _, b, n in log["chunks"] if b <= cut)
        if cut <= log["chunks"][0][1]:
            clean(r, (2,))             # the config is in the first chunk: nothing to recover
            assert not out.exists() and "nothing to recover" in r[2]
            return
        clean(r, (0,))
        got = _recovered_ticks(out)
        assert len(got) == expected and all(log["ticks"][k] == v for k, v in got.items())
        if expected < len(log["ticks"]):
            assert f"the ticks after seq {max(got)}" in r[1], r[1]
        # a recovered file passes log info (with its check) and the bit-for-bit replay
        clean(run("log", "info", out), (0,))
        rv = run("replay", out, "--verify")
        clean(rv, (0,))
    check()


# ----------------------------------------------------------------------------------- byte flips

def _chunk_of(log, offset: int):
    for i, (a, b, n) in enumerate(log["chunks"]):
        if a <= offset < b:
            return i, n
    return None, 0


@pytest.mark.slow  # a process per flip, seconds: the full suite's, not the fast path's
@pytest.mark.parametrize("bit", range(8))
def test_a_flipped_opcode_of_a_message_index_loses_no_tick(log, tmp_path, bit):
    """Found by test_random_byte_flips: the opcode byte of a MessageIndex between two chunks, one
    bit flipped. 7 -> 5 read its entries as a top-level message (a bogus tick, kept by recover,
    refused by replay); 7 -> 6 read it as a chunk and the resync lost ticks. Now every tick is
    kept and the recovered file replays bit for bit, whichever bit flips."""
    with open(log["path"], "rb") as f:
        summary = make_reader(f).get_summary()
    second = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[1]
    offset = min(second.message_index_offsets.values())
    data = bytearray(log["data"])
    assert data[offset] == 7                      # the MessageIndex opcode
    data[offset] ^= 1 << bit
    p, out = tmp_path / "flip.mcap", tmp_path / "fixed.mcap"
    p.write_bytes(bytes(data))
    r = run("log", "recover", p, out)
    clean(r, (0,))
    got = _recovered_ticks(out)
    assert got == log["ticks"], (len(got), len(log["ticks"]))
    clean(run("replay", out, "--verify"), (0,))


@pytest.mark.slow  # a real process run, seconds: the full suite's, not the fast path's
def test_random_byte_flips(log, tmp_path):
    data = log["data"]

    @FUZZ
    @given(offset=st.integers(0, len(data) - 1), bit=st.integers(0, 7))
    def check(offset, bit):
        d = Path(tempfile.mkdtemp(dir=tmp_path))
        p = d / "flip.mcap"
        b = bytearray(data)
        b[offset] ^= 1 << bit
        p.write_bytes(bytes(b))
        # every byte is under a CRC or the magic: log info's check never calls a flipped file intact
        r = run("log", "info", p)
        clean(r, (1, 2))
        if r[0] == 1:
            assert "DAMAGED" in r[1] and "log recover" in r[1]
        clean(run("log", "info", "--no-check", p), (0, 2))
        v = run("replay", p, "--verify")
        clean(v, (0, 2))              # the chunks are intact (0), or the readers refuse (2)
        out = d / "fixed.mcap"
        r = run("log", "recover", p, out)
        chunk, n = _chunk_of(log, offset)
        if chunk == 0:               # the config is in the first chunk: it may be all lost
            clean(r, (0, 2))
        else:
            clean(r, (0,))
        if r[0] == 2:
            assert not out.exists() and "nothing to recover" in r[2]
            return
        got = _recovered_ticks(out)
        # every intact chunk is kept, message for message: at most the flipped chunk's ticks are lost
        assert len(got) >= len(log["ticks"]) - n
        assert all(log["ticks"][k] == v for k, v in got.items())
        lost = len(log["ticks"]) - len(got)
        if lost and max(got) > min(set(log["ticks"]) - set(got)):
            assert f"{lost} tick(s) lost, seq {min(set(log['ticks']) - set(got))}-" in r[1], r[1]
        # the recovered file is intact, and passes the bit-for-bit replay (across its gap, from the
        # logged controller states)
        clean(run("log", "info", out), (0,))
        rv = run("replay", out, "--verify")
        clean(rv, (0,))
        assert ("gap" in rv[1]) == (lost > 0 and max(got) > min(set(log["ticks"]) - set(got))), rv[1]
    check()


def test_flipped_bytes_through_report(log, tmp_path):
    data = log["data"]

    @settings(FUZZ, max_examples=4)
    @given(offset=st.integers(0, len(data) - 1))
    def check(offset):
        d = Path(tempfile.mkdtemp(dir=tmp_path))
        p = d / "flip.mcap"
        b = bytearray(data)
        b[offset] ^= 0x10
        p.write_bytes(bytes(b))
        r = run("report", p, "--out", d / "out")
        clean(r, (0, 2))
        if r[0] == 2:
            assert "log recover" in r[2] and not (d / "out").exists()
    check()


@pytest.mark.slow  # a real process run, seconds: the full suite's, not the fast path's
def test_a_flipped_byte_in_a_chunk_through_the_real_commands(log, tmp_path):
    """The case of the issue, through real processes: a flipped byte in a zstd chunk."""
    a, b, n = log["chunks"][3]
    p = tmp_path / "flip.mcap"
    raw = bytearray(log["data"])
    raw[(a + b) // 2] ^= 0x01
    p.write_bytes(bytes(raw))
    r = tdfh("log", "info", p)
    assert r.returncode == 1 and "DAMAGED" in r.stdout and f"byte {a}" in r.stdout, r.stdout
    r = tdfh("replay", p, "--verify")
    assert r.returncode == 2 and "log recover" in r.stderr and "internal error" not in r.stderr
    out = tmp_path / "fixed.mcap"
    r = tdfh("log", "recover", p, out)
    assert r.returncode == 0, r.stderr
    first = sum(k for *_, k in log["chunks"][:3])
    assert f"{n} tick(s) lost, seq {first}-{first + n - 1}" in r.stdout and f"byte {a}" in r.stdout
    assert len(_recovered_ticks(out)) == len(log["ticks"]) - n
    r = tdfh("log", "info", out)
    assert r.returncode == 0 and "check: OK" in r.stdout and f"{n} tick(s) lost" in r.stdout
    # a recovered file passes replay --verify: past the lost chunk the check takes the controller up
    # again from the logged states, and says so
    r = tdfh("replay", out, "--verify")
    assert r.returncode == 0 and "reproduced bit for bit across 1 gap(s)" in r.stdout, r.stdout
    assert f"({n} tick(s) lost;" in r.stdout
    # nothing to save: exit 2, nothing written
    tiny = tmp_path / "tiny.mcap"
    tiny.write_bytes(log["data"][:20])
    r = tdfh("log", "recover", tiny, tmp_path / "none.mcap")
    assert r.returncode == 2 and "nothing to recover" in r.stderr
    assert not (tmp_path / "none.mcap").exists()


def test_recover_refuses_an_out_in_a_missing_folder_up_front(log, tmp_path):
    """As every output path: the folder is named (not the internal temporary name), exit 2, and
    nothing is created."""
    p = tmp_path / "in.mcap"
    p.write_bytes(log["data"][:len(log["data"]) // 2])
    r = tdfh("log", "recover", p, tmp_path / "nodir" / "x.mcap")
    assert r.returncode == 2, r.stderr
    assert f"folder '{tmp_path / 'nodir'}' does not exist" in r.stderr
    assert ".partial" not in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "nodir").exists()


# ------------------------------------------------------------------------- runs never overwrite

@pytest.mark.slow  # a real process run, seconds: the full suite's, not the fast path's
def test_run_refuses_an_existing_log_unless_force(tmp_path):
    p = tmp_path / "run.mcap"
    p.write_bytes(b"an earlier run")
    r = tdfh("run", "--lockstep", "--duration", "0.5", "--log", p, "--quiet",
             "--ctl-socket", tmp_path / "c.sock")
    assert r.returncode == 2 and "exists" in r.stderr and "--force" in r.stderr
    assert p.read_bytes() == b"an earlier run"
    r = tdfh("run", "--lockstep", "--duration", "0.5", "--log", p, "--force", "--quiet",
             "--ctl-socket", tmp_path / "c.sock")
    assert r.returncode == 0, r.stderr
    assert p.read_bytes()[:8] == b"\x89MCAP0\r\n"
    r = tdfh("run", "--lockstep", "--duration", "0.5", "--force", "--quiet", "--ctl-socket",
             tmp_path / "c.sock")
    assert r.returncode == 2 and "--force applies to --log" in r.stderr


def test_stats_json_is_never_overwritten_without_force(tmp_path):
    """--stats-json FILE follows --log FILE's rule, checked before the run (never after it, which
    would lose the run's figures): exit 2 naming the file, its bytes unchanged; --force replaces."""
    s = tmp_path / "stats.json"
    s.write_bytes(b"earlier figures")
    r = tdfh("run", "--lockstep", "--duration", "0.5", "--no-log", "--quiet", "--stats-json", s,
             "--ctl-socket", tmp_path / "c.sock")
    assert r.returncode == 2, r.stderr
    assert f"--stats-json: '{s}' exists" in r.stderr and "--force" in r.stderr
    assert "final state" not in r.stderr          # refused before the run, not after it
    assert s.read_bytes() == b"earlier figures"
    r = tdfh("run", "--lockstep", "--duration", "0.5", "--no-log", "--quiet", "--stats-json", s,
             "--force", "--ctl-socket", tmp_path / "c.sock")
    assert r.returncode == 0, r.stderr
    assert "compute_us" in json.loads(s.read_text())


def test_auto_named_logs_never_collide(tmp_path):
    """Files already at the names of this second and the next few are left alone: the run takes
    the next free name."""
    from tdfh_rt.sidecar.mcaplog import create_log_file, default_log_path
    logs = tmp_path / "logs"
    logs.mkdir()
    now = time.time()
    taken = {}
    for dt in range(0, 30):
        stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(now + dt))
        q = logs / f"tdfh-{stamp}-paper-ffc-case1.mcap"
        q.write_bytes(b"earlier")
        taken[q] = b"earlier"
    r = tdfh("run", "--lockstep", "--duration", "0.5", "--quiet", "--ctl-socket", tmp_path / "c.sock",
             cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert all(q.read_bytes() == v for q, v in taken.items())
    new = [q for q in logs.iterdir() if q not in taken]
    assert len(new) == 1 and new[0].name.endswith("-case1-2.mcap"), new
    # the writer side: the same name twice gives two files
    base = default_log_path(str(tmp_path), "paper", "ffc", 1)
    f1, p1 = create_log_file(base, replace=False, unique=True)
    f2, p2 = create_log_file(base, replace=False, unique=True)
    f1.close()
    f2.close()
    assert p1 != p2 and p1.exists() and p2.exists()


@pytest.mark.slow  # a real process run, seconds: the full suite's, not the fast path's
def test_a_start_refused_by_a_live_socket_writes_no_log(tmp_path):
    """Another daemon answers on the control socket (here a real listening Unix socket): the run
    is refused with exit 2 and leaves no file in logs/ nor at --log."""
    sock_path = tmp_path / "live.sock"
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    srv.bind(str(sock_path))
    srv.listen(4)
    try:
        r = tdfh("run", "--lockstep", "--duration", "1", "--quiet", "--ctl-socket", sock_path,
                 cwd=tmp_path)
        assert r.returncode == 2 and "another daemon answers" in r.stderr, r.stderr
        logs = tmp_path / "logs"
        assert not logs.exists() or not any(logs.iterdir()), list(logs.iterdir())
        r = tdfh("run", "--lockstep", "--duration", "1", "--quiet", "--ctl-socket", sock_path,
                 "--log", tmp_path / "mine.mcap", cwd=tmp_path)
        assert r.returncode == 2 and "another daemon answers" in r.stderr
        assert not (tmp_path / "mine.mcap").exists()
    finally:
        srv.close()


@pytest.mark.slow  # a real process run, seconds: the full suite's, not the fast path's
def test_a_refused_start_rotates_nothing_away(tmp_path):
    """Rotation happens once the run has started: a refused start leaves the old logs alone."""
    logs = tmp_path / "logs"
    logs.mkdir()
    old = []
    for i in range(3):
        q = logs / f"old{i}.mcap"
        q.write_bytes(b"x")
        os.utime(q, (1000 + i, 1000 + i))
        old.append(q)
    cfg = tmp_path / "keep2.toml"
    cfg.write_text("[daemon]\nlog_keep_files = 2\n")
    sock_path = tmp_path / "live.sock"
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    srv.bind(str(sock_path))
    srv.listen(4)
    try:
        r = tdfh("run", "--config", cfg, "--lockstep", "--duration", "0.5", "--quiet", "--ctl-socket",
                 sock_path, cwd=tmp_path)
        assert r.returncode == 2 and "another daemon answers" in r.stderr, r.stderr
        assert sorted(logs.iterdir()) == old
    finally:
        srv.close()
    r = tdfh("run", "--config", cfg, "--lockstep", "--duration", "0.5", "--quiet", "--ctl-socket",
             tmp_path / "c.sock", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    left = sorted(q.name for q in logs.iterdir())
    assert len(left) == 2 and left[0] == "old2.mcap" and left[1].startswith("tdfh-"), left


# -------------------------------------------------------------------------------- permissions

@pytest.mark.slow  # processes that draw figures: the full suite's, not the fast path's
@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_figures_and_atomic_files_follow_the_umask(tmp_path, umask):
    from tdfh_rt.fileio import write_atomic
    old = os.umask(umask)
    try:
        rc, _, err = run("bode", "--plot", tmp_path / "bode.png")
        assert rc == 0, err
        write_atomic(tmp_path / "a.json", "{}")
        # replacing a file keeps its permissions
        (tmp_path / "keep.png").write_bytes(b"x")
        os.chmod(tmp_path / "keep.png", 0o640)
        from tdfh_rt.logs.plots import _save, plt
        _save(plt.figure(), tmp_path / "keep.png")
    finally:
        os.umask(old)
    want = 0o666 & ~umask
    assert stat.S_IMODE((tmp_path / "bode.png").stat().st_mode) == want
    assert stat.S_IMODE((tmp_path / "a.json").stat().st_mode) == want
    assert stat.S_IMODE((tmp_path / "keep.png").stat().st_mode) == 0o640
    assert (tmp_path / "keep.png").read_bytes()[:4] == b"\x89PNG"
    assert not [q for q in tmp_path.iterdir() if q.name.startswith(".")]


def test_log_info_json_has_the_check(log):
    rc, out, err = run("log", "info", "--json", log["path"])
    assert rc == 0, err
    chk = json.loads(out)["check"]
    assert chk["ok"] and chk["chunks"] == chk["chunks_ok"] == len(log["chunks"])
    assert chk["data_crc"] == "ok" and chk["summary_crc"] == "ok"
    rc, out, _ = run("log", "info", "--json", "--no-check", log["path"])
    assert rc == 0 and "check" not in json.loads(out)
