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


def test_a_run_starts_its_sidecar_interpreter_first_and_takes_it():
    """``prelaunch_for`` starts an interpreter for ``run`` only (not its ``--help``, not another
    command), once; the run's ``launch`` takes that one and sends it its hints; a second launch
    starts a new one."""
    from tdfh_rt.sidecar import launch as L
    assert L.prelaunch_for(["run", "--help"]) is None and L.prelaunch_for(["sim", "--case", "1"]) is None
    assert L.prelaunch_for([]) is None and L._prelaunched is None
    early = L.prelaunch_for(["run", "--lockstep"])
    try:
        assert early is not None and not early.warmed and early.proc.poll() is None
        assert L.prelaunch_for(["run"]) is early
        got = launch(["tdfh_rt.sidecar.consumers"])
        assert got is early and got.warmed and L._prelaunched is None
        other = launch()
        assert other is not early
        other.discard()
        ring = RecordRing.create(64)
        try:
            side = Sidecar(ring, consumers=["counting"], launched=early).start(timeout=60)
            assert side.pid == early.proc.pid
            assert side.stop(timeout=30)["exit"] == "stop"
        finally:
            ring.close()
            ring.unlink()
    finally:
        early.discard()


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


@pytest.mark.parametrize("refusal", ["bad input", "bad flag", "socket taken"])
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
    elif refusal == "bad flag":               # refused by the parser, after the sidecar's launch
        args += ["--no-such-flag"]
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
    assert {"bad input": "--case", "bad flag": "--no-such-flag",
            "socket taken": "another daemon answers"}[refusal] in r.stderr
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
    from tdfh_rt.fileio import json_digest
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
        data["sha"] = json_digest(data["stamp"], data["designs"])

    def stamp(data):
        data["stamp"] = "another design code"
        data["designs"][key]["alpha"] = 1.0
        data["sha"] = json_digest(data["stamp"], data["designs"])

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


# ---------------------------------------------------------------------------- the config cache

def _same(want, got, where="config"):
    """``got`` (a ConfigView) holds what the pydantic model ``want`` holds: the class name, every
    field's value and type, down through the sections, lists and moves."""
    from tdfh_rt.configcache import ConfigView
    assert isinstance(got, ConfigView) and type(got).__name__ == type(want).__name__, where
    assert list(got.__dict__) == list(type(want).model_fields), where
    for name in type(want).model_fields:
        a, b = getattr(want, name), getattr(got, name)
        if hasattr(type(a), "model_fields"):
            _same(a, b, f"{where}.{name}")
        elif isinstance(a, list) and a and hasattr(type(a[0]), "model_fields"):
            assert len(a) == len(b), where
            for i, (x, y) in enumerate(zip(a, b)):
                _same(x, y, f"{where}.{name}[{i}]")
        else:
            assert type(a) is type(b) and a == b, f"{where}.{name}: {a!r} != {b!r}"


def _gains_config(tmp_path):
    """A config with a design given by gains, an LQR of its own, lists and strings set."""
    p = tmp_path / "bench.toml"
    p.write_text('[ffc.yaw]\nk = [40.0, 90.0, 70.0, 20.0]\n[ffc]\noutput_average = 20\n'
                 '[lqr]\nQ = [100.0, 100.0, 1.0, 1.0, 10.0, 10.0]\ngravity_ff = "trim"\n'
                 '[realtime]\ncpus = [1]\n[daemon]\nlog_dir = "runs"\n[plant]\nm = 1.1\n')
    return p


def test_a_cached_config_is_the_validated_config_field_for_field(monkeypatch, tmp_path):
    """``configcache.load`` gives what ``config.load`` gives, for every built-in scenario with and
    without a config file: on the first call (validated, then written) and on the next (read back,
    nothing validated), with the same methods, equality, dump and pickle, read-only."""
    import pickle
    from tdfh_rt import config, configcache
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    real = config.load
    for conf in (None, str(_gains_config(tmp_path))):
        for name in config.scenario_names():
            want_cfg, want_scen = real(conf, name)
            first = configcache.load(conf, name)
            monkeypatch.setattr(config, "load", lambda *a, **k: pytest.fail("validated again"))
            second = configcache.load(conf, name)
            monkeypatch.setattr(config, "load", real)
            for cfg, scen in (first, second):
                _same(want_cfg, cfg)
                _same(want_scen, scen, "scenario")
                assert cfg.plant.params() == want_cfg.plant.params()
                for axis in ("pitch", "yaw"):
                    assert getattr(cfg.ffc, axis).pole_list() == getattr(want_cfg.ffc, axis).pole_list()
                    assert getattr(cfg.ffc, axis).m == getattr(want_cfg.ffc, axis).m
                assert cfg.loop.period == want_cfg.loop.period
                assert cfg == want_cfg and want_cfg == cfg and scen == want_scen
                assert cfg.model_dump(mode="json") == want_cfg.model_dump(mode="json")
                assert scen.model_dump() == want_scen.model_dump()
                back = pickle.loads(pickle.dumps(cfg))
                assert back == cfg and hash(back) == hash(cfg) and back.ffc.yaw.m == cfg.ffc.yaw.m
                with pytest.raises(AttributeError, match="read-only"):
                    cfg.plant.m = 2.0
                with pytest.raises(AttributeError, match="no_such"):
                    cfg.no_such
            assert first[0] != configcache.load(None if conf else str(_gains_config(tmp_path)), name)[0]


def test_every_method_of_a_config_model_is_shared_with_the_cached_views():
    """A model defines only fields and validators: each method is a ``configbase`` mixin's, the one
    ``configbase.METHODS`` gives the views of that model (a method defined on a model alone would
    be missing from a run whose config came from the cache)."""
    import inspect
    from tdfh_rt import config, configbase
    mixins = set(configbase.METHODS.values())
    for cls in config._all_models():
        own = [n for n, v in vars(cls).items() if not n.startswith("_") and n != "model_config"
               and (inspect.isfunction(v) or isinstance(v, (property, classmethod, staticmethod)))]
        assert own == [], f"{cls.__name__} defines {own}: put them in a configbase mixin"
        bases = [b for b in cls.__mro__ if b in mixins]
        assert bases == ([configbase.METHODS[cls.__name__]] if cls.__name__ in configbase.METHODS
                         else []), cls.__name__
    assert set(configbase.METHODS) <= {c.__name__ for c in config._all_models()}


def test_changed_damaged_or_bad_input_is_validated_again(monkeypatch, tmp_path):
    """A changed config file is validated again (its new value is used), a damaged entry is
    validated again and rewritten, a bad config is never cached (its errors come from pydantic each
    time), ``TDFH_CONFIG_CACHE=0`` validates every time, a file changed during the validation is not
    cached, and a cache folder that cannot be made only costs the time."""
    import json
    from tdfh_rt import config, configcache
    from tdfh_rt.errors import ConfigError
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    folder = tmp_path / "cache" / "tdfh-rt" / configcache.FOLDER
    real, calls = config.load, []
    monkeypatch.setattr(config, "load", lambda *a, **k: calls.append(a) or real(*a, **k))
    p = tmp_path / "bench.toml"
    p.write_text("[plant]\nm = 1.1\n")
    assert configcache.load(str(p))[0].plant.m == 1.1 and len(calls) == 1
    assert configcache.load(str(p))[0].plant.m == 1.1 and len(calls) == 1
    p.write_text("[plant]\nm = 1.2\n")
    assert configcache.load(str(p))[0].plant.m == 1.2 and len(calls) == 2
    entry = folder / f"{configcache.key(str(p), 'paper', None)}.json"
    good = entry.read_text()
    damaged = json.loads(good)
    damaged["config"]["plant"]["m"] = 5.0            # a changed digit: the digest fails
    for text in ("not json {", "[]", json.dumps(damaged)):
        entry.write_text(text)
        assert configcache.load(str(p))[0].plant.m == 1.2
        assert json.loads(entry.read_text()) == json.loads(good)
    assert len(calls) == 5
    n = len(list(folder.glob("*.json")))
    p.write_text("[plant]\nm = -1.0\n")
    for _ in range(2):
        with pytest.raises(ConfigError) as e:
            configcache.load(str(p))
        assert "plant.m" in str(e.value.errors)
    assert len(list(folder.glob("*.json"))) == n and len(calls) == 7
    p.write_text("[plant]\nm = 1.3\n")
    monkeypatch.setenv("TDFH_CONFIG_CACHE", "0")
    assert [configcache.load(str(p))[0].plant.m for _ in range(2)] == [1.3, 1.3] and len(calls) == 9
    assert len(list(folder.glob("*.json"))) == n
    monkeypatch.delenv("TDFH_CONFIG_CACHE")

    def changing(*a, **k):                           # the file changes while it is validated
        out = real(*a, **k)
        p.write_text("[plant]\nm = 1.4\n")
        return out
    monkeypatch.setattr(config, "load", changing)
    assert configcache.load(str(p))[0].plant.m == 1.3
    assert len(list(folder.glob("*.json"))) == n
    (tmp_path / "file").write_text("")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "file"))   # a file where the folder goes
    assert configcache.load(str(p))[0].plant.m == 1.4


def test_a_run_whose_config_was_validated_before_imports_no_pydantic(tmp_path):
    """``tdfh-rt run`` through the real command: the first run validates its config with pydantic
    and caches it; the next runs of the same inputs, with the default config and with a config
    file, read it back and never import pydantic (nor numpy: the design is cached too). A changed
    file is validated again, and the run flies its new value."""
    import json
    import os
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "cache"))
    env.pop("TDFH_CONFIG_CACHE", None)
    # nor multiprocessing (no resource tracker is started) and, when it validates, no
    # importlib.metadata (pydantic's plugin loader, with every plugin disabled)
    probe = ("import sys\nfrom tdfh_rt.cli.main import main\nrc = main({args!r})\n"
             "print('imported', [m for m in ('pydantic', 'numpy', 'tdfh_rt.config', 'multiprocessing', "
             "'importlib.metadata') if m in sys.modules])\nsys.exit(rc)")
    conf = tmp_path / "bench.toml"           # (a design given by its gains k would need numpy)
    conf.write_text('[plant]\nm = 1.1\n[ffc]\noutput_average = 20\n[ffc.yaw]\n'
                    'poles = [[-6.0, 0.0], [-0.6, 0.0], [-1.0, 1.5], [-1.0, -1.5]]\n')
    run = ["run", "--lockstep", "--case", "3", "--duration", "0.05", "--json", "--no-log",
           "--ctl-socket", str(tmp_path / "c.sock")]
    got, ise = [], []
    for args in (run, run, run + ["--config", str(conf)], run + ["--config", str(conf)], "m = 1.2",
                 run + ["--config", str(conf)]):
        if isinstance(args, str):                    # an edit: the next run flies the new value
            conf.write_text(conf.read_text().replace("m = 1.1", args))
            continue
        r = subprocess.run([sys.executable, "-c", probe.format(args=args)], capture_output=True,
                           text=True, timeout=120, env=env, cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        got.append(r.stdout.strip().splitlines()[-1])
        summary = json.loads(r.stdout.strip().splitlines()[0])
        assert summary["final_state"] == "DISARMED" and summary["active_ticks"] == 50, summary
        ise.append(summary["ise_theta"])
    assert got[0] == "imported ['pydantic', 'numpy', 'tdfh_rt.config']", got
    assert got[1] == "imported []", got
    assert got[2] == "imported ['pydantic', 'numpy', 'tdfh_rt.config']" and got[3] == "imported []", got
    assert got[4] == "imported ['pydantic', 'tdfh_rt.config']", got     # the design is cached
    assert ise[0] == ise[1] and ise[2] == ise[3] and len({ise[0], ise[2], ise[4]}) == 3, ise
    # a bad edit: refused by pydantic, exit 2, one message
    conf.write_text("[plant]\nm = -1.0\n")
    r = subprocess.run([sys.executable, "-m", "tdfh_rt", *run, "--config", str(conf)],
                       capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path)
    assert r.returncode == 2 and "plant.m" in r.stderr and "Traceback" not in r.stderr, r.stderr


@pytest.mark.parametrize("plugins", ["__all__", "some_plugin"])
def test_the_stand_in_plugin_loader_is_only_used_with_every_plugin_disabled(plugins):
    """With every pydantic plugin disabled, ``tdfh_rt.config`` validates without importing
    pydantic's plugin loader (nor ``importlib.metadata``), and a name of the loader other than
    ``get_plugins`` still reaches the real one; with only some disabled, the real loader runs."""
    import os
    probe = ("import sys\nimport tdfh_rt.config as C\nC.load(None, 'paper')\n"
             "print('importlib.metadata' in sys.modules, getattr(sys.modules['pydantic.plugin._loader'], '__file__', None) is None)\n"
             "from pydantic.plugin._loader import PYDANTIC_ENTRY_POINT_GROUP\n"
             "print(PYDANTIC_ENTRY_POINT_GROUP, getattr(sys.modules['pydantic.plugin._loader'], '__file__', None) is None)\n")
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, PYDANTIC_DISABLE_PLUGINS=plugins))
    assert r.returncode == 0, r.stderr
    first, second = r.stdout.split("\n")[:2]
    if plugins == "__all__":
        assert first == "False True", r.stdout      # validated with the stand-in, no metadata
    else:
        assert first == "True False", r.stdout      # the real loader looked for plugins
    assert second == "pydantic False", r.stdout     # another name: the real loader
