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


# ---------------------------------------------------------------------------- the design cache

def _random_poles(rng, n: int) -> list[complex]:
    zs: list[complex] = []
    while len(zs) < n:
        if n - len(zs) >= 2 and rng.random() < 0.5:
            re, im = -rng.uniform(0.5, 60.0), rng.uniform(0.1, 40.0)
            zs += [complex(re, im), complex(re, -im)]
        else:
            zs.append(complex(-rng.uniform(0.5, 60.0), 0.0))
    return zs


def _fresh(monkeypatch, tmp_path):
    """The design cache of a new process, in its own folder."""
    from tdfh_rt import controllers
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.setattr(controllers, "_designs", {})
    return controllers, tmp_path / "cache" / "tdfh-rt" / controllers.DESIGN_CACHE


def test_a_cached_design_is_the_design_bit_for_bit(monkeypatch, tmp_path):
    """``axis_design`` gives exactly ``AxisDesign.from_poles`` (every gain, coefficient and alpha),
    computed on a miss and read back from the file by a process that has not made it."""
    import random
    from tdfh_rt.config import PITCH_POLES, YAW_POLES
    from tdfh_rt.control.ffc import AxisDesign
    controllers, path = _fresh(monkeypatch, tmp_path)
    rng = random.Random(5)
    sets = [[complex(a, b) for a, b in PITCH_POLES], [complex(a, b) for a, b in YAW_POLES]]
    sets += [_random_poles(rng, rng.choice((4, 5, 6))) for _ in range(38)]
    for T in (0.001, 0.002):
        for poles in sets:
            assert controllers.axis_design(poles, T) == AxisDesign.from_poles(poles, T)
    want = {T: [AxisDesign.from_poles(p, T) for p in sets] for T in (0.001, 0.002)}
    import json
    assert len(json.loads(path.read_text())["designs"]) == controllers.DESIGN_CACHE_MAX
    # a new process: only the file is left, and it must answer without designing
    monkeypatch.setattr(controllers, "_designs", {})
    made = []
    real = AxisDesign.from_poles.__func__
    monkeypatch.setattr(AxisDesign, "from_poles", classmethod(lambda cls, p, T: made.append(T) or real(cls, p, T)))
    assert [controllers.axis_design(p, 0.002) for p in sets] == want[0.002] and made == []
    # the oldest designs were dropped for the newest (the last 64 kept): made again
    assert controllers.axis_design(sets[0], 0.001) == want[0.001][0] and made == [0.001]


def test_a_damaged_foreign_or_unwritable_cache_is_recomputed(monkeypatch, tmp_path):
    """A cache file that is not JSON, has a changed digit, another design code's stamp, or entries
    of the wrong shape is not used: the design is made again and the file rewritten; a cache folder
    that cannot be made only costs the time."""
    import json
    from tdfh_rt.config import PITCH_POLES
    from tdfh_rt.control.ffc import AxisDesign
    poles = [complex(a, b) for a, b in PITCH_POLES]
    want = AxisDesign.from_poles(poles, 0.001)
    controllers, path = _fresh(monkeypatch, tmp_path)
    assert controllers.axis_design(poles, 0.001) == want
    good = json.loads(path.read_text())
    key, = good["designs"]

    def changed(f):
        data = json.loads(json.dumps(good))
        f(data)
        return json.dumps(data)

    def digit(data):
        data["designs"][key]["k"][0] *= 1.01

    def short(data):
        data["designs"][key]["c"] = data["designs"][key]["c"][:1]
        data["sha"] = controllers._digest(data["stamp"], data["designs"])

    def stamp(data):
        data["stamp"] = "another design code"
        data["designs"][key]["alpha"] = 1.0
        data["sha"] = controllers._digest(data["stamp"], data["designs"])

    for text in ("not json {", "[]", changed(digit), changed(short), changed(stamp)):
        path.write_text(text)
        monkeypatch.setattr(controllers, "_designs", {})
        assert controllers.axis_design(poles, 0.001) == want, text
        assert json.loads(path.read_text()) == good, text
    (tmp_path / "file").write_text("")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "file"))   # a file where the folder goes
    monkeypatch.setattr(controllers, "_designs", {})
    assert controllers.axis_design(poles, 0.001) == want


def test_a_run_whose_design_was_made_before_imports_no_numpy(tmp_path):
    """``tdfh-rt run`` of an FFC on the simulated plant, through the real command: the first run
    makes the design (numpy) and caches it; the next one, and its ``replay --verify``, import
    neither numpy nor scipy (start-up time; the sidecar is another process). One with telemetry
    imports numpy before its first tick, for the redesign a MAVLink PARAM_SET may ask for."""
    import os
    import socket
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "cache"))
    probe = ("import sys\nfrom tdfh_rt.cli.main import main\nrc = main({args!r})\n"
             "print('imported', [m for m in ('numpy', 'scipy', 'matplotlib') if m in sys.modules])\n"
             "sys.exit(rc)")
    run = ["run", "--lockstep", "--case", "3", "--duration", "0.2", "--json",
           "--ctl-socket", str(tmp_path / "c.sock")]
    got = []
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)     # a ground station that only listens
    gcs.bind(("127.0.0.1", 0))
    mavlink = ["--mavlink", f"udpout:127.0.0.1:{gcs.getsockname()[1]}", "--no-log"]
    try:
        runs = [run + ["--no-log"], run + ["--log", str(tmp_path / "a.mcap")],
                ["replay", str(tmp_path / "a.mcap"), "--verify"], run + mavlink]
        for args in runs:
            r = subprocess.run([sys.executable, "-c", probe.format(args=args)], capture_output=True,
                               text=True, timeout=120, env=env, cwd=tmp_path)
            assert r.returncode == 0, r.stderr
            got.append(r.stdout.strip().splitlines()[-1])
    finally:
        gcs.close()
    assert got[0] == "imported ['numpy']", got       # the first run made the design
    assert got[1:3] == ["imported []", "imported []"], got
    # with telemetry a PARAM_SET may redesign while DISARMED: numpy is imported before the first tick
    assert got[3] == "imported ['numpy']", got
