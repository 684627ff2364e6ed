"""The command line as a user runs it: real subprocesses, exit codes, stdout/stderr contracts."""

import json
import os
import subprocess
import sys

import pytest


def tdfh(*args, **kw):
    return subprocess.run([sys.executable, "-m", "tdfh_rt", *args], capture_output=True, text=True,
                          timeout=kw.pop("timeout", 120), **kw)


@pytest.mark.slow  # a process: the full suite's, not the fast path's
def test_sim_json_is_one_document_with_the_contract_keys(tmp_path):
    r = tdfh("sim", "--case", "1,3", "--controller", "ffc,lqr-paper", "--duration", "2", "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert len(doc["runs"]) == 4
    keys = {"scenario": str, "case": int, "controller": str, "actuation": str, "seed": int,
            "ise_theta": float, "ise_psi": float, "ise_theta_true": float, "ise_psi_true": float,
            "saturated_fraction": float, "sim_seconds": float, "wall_seconds": float}
    for run in doc["runs"]:
        for k, t in keys.items():
            assert isinstance(run[k], t), k
        assert run["scenario"] == "paper" and run["actuation"] == "ideal"
        assert run["sim_seconds"] == pytest.approx(2.0)
    assert [(x["case"], x["controller"]) for x in doc["runs"]] == [
        (1, "ffc"), (1, "lqr-paper"), (3, "ffc"), (3, "lqr-paper")]


@pytest.mark.slow  # a real process run, seconds: the full suite's, not the fast path's
def test_sim_table_and_plots(tmp_path):
    r = tdfh("sim", "--case", "2", "--controller", "all", "--duration", "3", "--actuation", "realistic",
             "--plot", str(tmp_path / "png"), "--no-progress")
    assert r.returncode == 0, r.stderr
    # 3 s runs are not Table 4's 150 s: no paper column (tests/test_sim.py has the full-length table)
    assert "not compared with Table 4, whose runs are 150 s long" in r.stdout, r.stdout
    assert " | " not in r.stdout and "actuation realistic" in r.stdout
    pngs = sorted(p.name for p in (tmp_path / "png").iterdir())
    assert pngs == ["paper_case2_ffc.png", "paper_case2_lqr-paper.png", "paper_case2_lqr.png",
                    "paper_case2_overlay.png"]      # several controllers: one overlay per case
    assert all((tmp_path / "png" / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for n in pngs)
    assert r.stderr.splitlines() == [f"wrote {tmp_path / 'png' / n}" for n in
                                     ["paper_case2_ffc.png", "paper_case2_lqr-paper.png", "paper_case2_lqr.png",
                                      "paper_case2_overlay.png"]]
    one = tdfh("sim", "--case", "2", "--controller", "ffc", "--duration", "1", "--plot",
               str(tmp_path / "one"), "--no-progress")
    assert one.returncode == 0 and sorted(p.name for p in (tmp_path / "one").iterdir()) == ["paper_case2_ffc.png"]


@pytest.mark.parametrize("args,needle", [
    (["sim", "--case", "7"], "--case: '7'"),
    (["sim", "--controller", "pid"], "unknown controller 'pid'"),
    (["sim", "--actuation", "wild"], "--actuation"),
    (["sim", "--seed", "x"], "--seed"),
    (["sim", "--seed", "-3"], "--seed"),
    (["sim", "--scenario", "nope"], "unknown scenario 'nope'"),
    (["sim", "--config", "/nonexistent/c.toml"], "no such file"),
    (["sim", "--duration", "-1"], "--duration"),
    (["sim", "--case", "1,1"], "--case: case 1 is given twice"),
    (["sim", "--case", "2,3,2"], "--case: case 2 is given twice"),
    (["sim", "--controller", "ffc,lqr,ffc"], "--controller: 'ffc' is given twice"),
    (["sim", "--jobs", "-1"], "--jobs: -1"),
    (["frobnicate"], "invalid choice"),
    (["bode", "--plot", "/nonexistent/dir/x.png"], "does not exist"),
])
@pytest.mark.slow  # a process each: the full suite's, not the fast path's
def test_bad_input_exits_2_with_a_clear_message(args, needle):
    r = tdfh(*args)
    assert r.returncode == 2
    assert needle in r.stderr
    assert "Traceback" not in r.stderr and r.stdout == ""


def test_check_config(tmp_path):
    good = tmp_path / "good.toml"
    good.write_text("[plant]\nm = 1.1\n[ffc.pitch]\nk = [1.0, 4.0, 6.0, 4.0]\n")
    r = tdfh("check-config", str(good))
    assert r.returncode == 0 and r.stdout.strip() == "OK"
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant]\nm = 0\n[saturation]\nu_min = 5\nu_max = 4\n[loop]\nrate = 3\n")
    r = tdfh("check-config", str(bad))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "plant.m" in r.stderr and "(allowed: > 0.0" in r.stderr
    assert "saturation" in r.stderr and "loop.rate: unknown key" in r.stderr
    r = tdfh("check-config", "tdfh_rt/scenarios/paper.toml")
    assert r.returncode == 0, r.stderr


@pytest.mark.slow  # a real process run, seconds: the full suite's, not the fast path's
def test_bode_json_and_plot(tmp_path):
    out = tmp_path / "bode.png"
    r = tdfh("bode", "--json", "--plot", str(out))
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    eps = [c["eps"] for c in doc["axes"]["pitch"]["curves"]]
    assert eps == [1.0, 0.5, 0.1, 0.05, 0.01]
    # the Table 2 pitch loop leaves the 1 rad/s disturbance at about 0.2
    assert doc["axes"]["pitch"]["curves"][0]["at_1rad"] == pytest.approx(0.206, abs=0.002)
    assert out.read_bytes()[:4] == b"\x89PNG"


def test_version_and_help():
    assert tdfh("--version").stdout.startswith("tdfh-rt ")
    r = tdfh()
    assert r.returncode == 2 and "COMMAND" in r.stderr
    # sim --jobs 0 is accepted, and means all cores: the help says so
    assert "--jobs N parallel processes (default 0: all cores)" in " ".join(tdfh("sim", "--help").stdout.split())


def _empty_helps(parser, path):
    """Every argument and subcommand of ``parser`` (recursively) whose --help text is empty."""
    import argparse
    out = []
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            texts = {c.dest: c.help for c in a._choices_actions}
            for name, sub in a.choices.items():
                if not (texts.get(name) or "").strip():
                    out.append(f"{path} {name}")
                out += _empty_helps(sub, f"{path} {name}")
        elif not isinstance(a, (argparse._HelpAction, argparse._VersionAction)):
            if not (a.help or "").strip() or a.help == argparse.SUPPRESS:
                out.append(f"{path} {'/'.join(a.option_strings) or a.dest}")
    return out


def test_every_option_of_every_command_has_help_text():
    from hil.cli import _add_transports
    from tdfh_rt.cli.main import build_parser
    from tdfh_rt.cli.parser import Parser
    main = build_parser()
    hil = Parser(prog="python -m hil")
    _add_transports(hil.add_subparsers(dest="hil_cmd"))
    assert _empty_helps(main, "tdfh-rt") + _empty_helps(hil, "python -m hil") == []
    # the texts the first hour looks for
    r = tdfh("--help")
    assert "robustness, effort" in r.stdout
    text = " ".join(tdfh("run", "--help").stdout.split())     # argparse wraps to the terminal
    for words in ("serial://DEVICE", "can://INTERFACE/CHANNEL", "replay://FILE.mcap", "ffc-tuned",
                  "paper-yaw-move", "hold the attitude measured at activation"):
        assert words in text, words
    r = tdfh("sim", "--help")
    assert "ffc-tuned" in r.stdout and "lqr-tuned" in r.stdout


def test_the_help_walk_finds_an_empty_help():
    from tdfh_rt.cli.parser import Parser
    p = Parser(prog="x")
    p.add_argument("--documented", help="text")
    p.add_argument("--bare")
    assert _empty_helps(p, "x") == ["x --bare"]


HEAVY = ("numpy", "pydantic", "scipy", "matplotlib", "mcap", "tqdm")


def _imported_after(code: str) -> list[str]:
    """The heavy libraries a fresh interpreter has imported after running ``code``."""
    probe = code + f"\nimport sys\nprint(' '.join(m for m in {HEAVY!r} if m in sys.modules))"
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return r.stdout.split()


def test_help_imports_no_heavy_library():
    """``tdfh-rt --help`` builds every command's parser: none of them may import numpy, pydantic,
    scipy, matplotlib, mcap or tqdm to do it (start-up time; issue: offline speed)."""
    assert _imported_after("from tdfh_rt.cli.main import build_parser\nbuild_parser().format_help()") == []
    r = tdfh("--help")
    assert r.returncode == 0 and "identify" in r.stdout and "sim" in r.stdout


def test_the_run_path_of_an_ffc_run_imports_neither_scipy_nor_matplotlib():
    """What ``run`` builds before its first tick (config, FFC design, loop, backend): pydantic is
    used, numpy only to make an FFC design not made before (tests/test_startup.py), scipy and
    matplotlib are not (lqr imports scipy only to design an LQR)."""
    code = ("from tdfh_rt import config as C\nfrom tdfh_rt.controllers import make_controller\n"
            "from tdfh_rt import daemon\nfrom tdfh_rt.rt import loop, supervisor\nfrom tdfh_rt.sidecar import process\nfrom tdfh_rt.ipc import layout, mailbox, ring\n"
            "from tdfh_rt.backends import open_backend\n"
            "cfg, scen = C.load(None, 'paper')\nmake_controller('ffc', cfg)\n"
            "make_controller('lqr-paper', cfg)")
    got = _imported_after(code)
    assert "scipy" not in got and "matplotlib" not in got, got


def test_a_scenario_may_override_every_config_section(tmp_path):
    """The sections a scenario file may override come from the config model, not a hand list: the
    [telemetry] section, once left out of two such lists, is applied like any other."""
    from tdfh_rt import config
    from tdfh_rt.errors import ConfigError
    assert config.SECTIONS == tuple(config.Config.model_fields) and "telemetry" in config.SECTIONS
    paper = (config.SCENARIO_DIR / "paper.toml").read_text()
    scen = tmp_path / "with-telemetry.toml"
    scen.write_text(paper + "\n[telemetry]\nsystem_id = 7\n")
    cfg, _ = config.load(None, str(scen))
    assert cfg.telemetry.system_id == 7
    assert config.check_file(scen) == []
    bad = tmp_path / "bad-section.toml"
    bad.write_text(paper + "\n[telemetri]\nsystem_id = 7\n")
    with pytest.raises(ConfigError, match="telemetri"):
        config.load(None, str(bad))


def test_every_project_error_has_the_one_base_and_every_exit_code_is_distinct():
    """The command line catches one base: each setup error of a library exits 2 and names where;
    ctl's refusal and a failed bring-up no longer share code 1 with an internal error."""
    from tdfh_rt import errors
    from tdfh_rt.backends import BackendURLError
    from tdfh_rt.backends.base import BackendError
    from tdfh_rt.cli.ctl import CtlError
    from tdfh_rt.logs.reader import LogError
    from tdfh_rt.rt.rtsetup import RealtimeError
    from tdfh_rt.service import RenderError
    from tdfh_rt.sidecar.process import SidecarError, SocketPathError
    from tdfh_rt.sidecar.signing import KeyFileError
    from tdfh_rt.sidecar.telemetry import TelemetryError
    for cls in (BackendURLError, BackendError, CtlError, LogError, RealtimeError, RenderError,
                SidecarError, SocketPathError, KeyFileError, TelemetryError, errors.ConfigError,
                errors.UsageError):
        assert issubclass(cls, errors.SetupError) and cls.exit_code == errors.EXIT_USAGE, cls
    codes = [getattr(errors, n) for n in dir(errors) if n.startswith("EXIT_")]
    assert len(codes) == len(set(codes)) and errors.EXIT_REFUSED != errors.EXIT_INTERNAL != errors.EXIT_FAILED
    e = BackendURLError("--backend: unknown scheme 'x://'")
    assert e.lines() == ["--backend: unknown scheme 'x://'"]          # where is not said twice
    assert errors.SetupError("two\nproblems", where="loop.period").lines() == [
        "loop.period: two", "loop.period: problems"]


def test_hil_adds_its_command_through_the_entry_point():
    """``tdfh-rt hil`` is registered by the installed hil package (pyproject's tdfh_rt.commands
    entry point), not named by the command line; a stale install (pip install -e . not re-run)
    shows here."""
    from importlib.metadata import entry_points
    from tdfh_rt.cli import main
    assert [ep.value for ep in entry_points(group=main.ENTRY_POINT_GROUP)] == ["hil.cli:register"]
    assert "hil" not in {m.__name__ for m in main.COMMANDS}
    r = tdfh("hil", "serial")
    assert r.returncode == 2 and "--link" in r.stderr and "Traceback" not in r.stderr


def test_a_missing_dependency_is_named_not_an_internal_error(tmp_path):
    """Run with a Python that lacks one of the dependencies (here tqdm, shadowed by a package
    that cannot be imported, as for an interpreter without it): exit 2 naming the package and
    the interpreter, not an internal error; one of the project's own modules missing stays one."""
    shadow = tmp_path / "tqdm"
    shadow.mkdir()
    (shadow / "__init__.py").write_text("raise ModuleNotFoundError(\"No module named 'tqdm'\", name='tqdm')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, (str(tmp_path), os.environ.get("PYTHONPATH"))))}
    env.pop("TDFH_DEBUG", None)
    r = subprocess.run([sys.executable, "-m", "tdfh_rt", "tune", "--budget", "4", "--popsize", "4",
                        "--duration", "0.1", "--out", str(tmp_path / "t.toml")],
                       capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 2, r.stderr
    assert "the Python package 'tqdm' is not installed for" in r.stderr and sys.executable in r.stderr
    assert "internal error" not in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "t.toml").exists()
    from tdfh_rt.cli.parser import missing_package
    assert missing_package(ModuleNotFoundError("x", name="tdfh_rt.nothing")) is None
    assert "'python-can'" in missing_package(ModuleNotFoundError("x", name="can.interfaces"))
