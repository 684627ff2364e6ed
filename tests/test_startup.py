"""Start-up through real processes: a sidecar interpreter launched early is configured by the
daemon or ended, a refused start leaves nothing behind, and the logger fills in what the loop's
process left to it (issue: offline speed)."""

from __future__ import annotations

import subprocess
import sys

import pytest
from mcap.reader import make_reader

from tdfh_rt.ipc import RecordRing
from tdfh_rt.sidecar.process import Sidecar, SidecarError, launch


def test_a_launched_sidecar_is_configured_by_the_sidecar_or_ended_by_discard():
    early = launch(["tdfh_rt.sidecar.consumers", "no_such_module_at_all"])   # a bad hint is no error
    ring = RecordRing.create(64)
    try:
        side = Sidecar(ring, consumers=["counting"], launched=early).start(timeout=60)
        assert side.pid == early.proc.pid and side.alive
        early.discard()                      # taken: nothing happens to it
        assert side.alive
        out = side.stop(timeout=30)
        assert out["exit"] == "stop" and "counting" in out["consumers"]
    finally:
        ring.close()
        ring.unlink()
    unused = launch()
    unused.discard()
    assert unused.proc.returncode is not None
    unused.discard()                          # twice: no error


def test_a_launched_sidecar_whose_consumer_fails_reports_it_and_exits():
    early = launch()
    ring = RecordRing.create(64)
    try:
        with pytest.raises(SidecarError, match="no_such_module"):
            Sidecar(ring, consumers=["no_such_module:Thing"], launched=early).start(timeout=60)
        assert early.proc.poll() is not None
    finally:
        ring.close()
        ring.unlink()


def test_the_logger_fills_in_git_describe_that_the_loop_process_left_to_it(tmp_path):
    """``run_metadata`` leaves ``git`` to the logger in the sidecar (``git describe`` is a process
    of its own, run while the sidecar warms up): the file still carries it."""
    from tdfh_rt.sidecar import mcaplog
    meta = mcaplog.run_metadata(scenario="paper", case=1, controller="ffc", backend="sim://", seed=0)
    assert meta["git"] is None
    lg = mcaplog.McapLogger(str(tmp_path / "a.mcap"), {"config": {}}, meta)
    lg.close()
    with open(tmp_path / "a.mcap", "rb") as f:
        run = {m.name: m.metadata for m in make_reader(f).iter_metadata()}["tdfh-rt"]
    assert run["git"] == mcaplog.git_describe() and run["git"] not in ("", "None")


def _marked(mark: str) -> list[int]:
    """Pids of the processes whose environment carries ``mark``."""
    import os
    pids = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/environ", "rb") as f:
                    if mark.encode() in f.read():
                        pids.append(int(d))
            except OSError:
                pass
    return pids


@pytest.mark.parametrize("refusal", ["bad input", "socket taken"])
def test_a_refused_start_leaves_no_sidecar_interpreter_and_no_log(tmp_path, refusal):
    """The sidecar is launched before the config is read: a start refused on bad input (before
    the sidecar step) or at it (another daemon answers on the socket) still exits 2 with one
    message, writes no log and leaves no process behind."""
    import os
    import socket
    import uuid
    mark = f"TDFH_TEST_MARK={uuid.uuid4().hex}"
    env = dict(os.environ, TDFH_TEST_MARK=mark.split("=", 1)[1])
    sock_path = tmp_path / "c.sock"
    args = ["run", "--lockstep", "--duration", "1", "--ctl-socket", str(sock_path),
            "--log", str(tmp_path / "run.mcap")]
    listener = None
    if refusal == "bad input":
        args += ["--case", "9"]
    else:
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        listener.bind(str(sock_path))
        listener.listen(1)
    try:
        r = subprocess.run([sys.executable, "-m", "tdfh_rt", *args], capture_output=True, text=True,
                           timeout=120, env=env, cwd=tmp_path)
    finally:
        if listener is not None:
            listener.close()
    assert r.returncode == 2, r.stderr
    assert ("--case" if refusal == "bad input" else "another daemon answers") in r.stderr
    assert "Traceback" not in r.stderr and "internal error" not in r.stderr
    assert not (tmp_path / "run.mcap").exists()
    assert _marked(mark) == []
