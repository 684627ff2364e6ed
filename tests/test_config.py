"""Config models: strictness, ranges, defaults, precedence, and check-config."""

import math
import subprocess
import sys

import pytest

from tdfh_rt import config


def test_defaults_are_table1_and_table2():
    cfg = config.Config()
    p = cfg.plant
    assert (p.L, p.m, p.J_theta, p.J_psi, p.B_theta, p.B_psi) == (0.164, 1.03, 0.09359, 0.0947, 0.01, 1.0)
    assert (p.k_tt, p.k_pt, p.k_pp, p.k_tp) == (0.7901, 0.1426, -0.5078, 0.0329)
    assert cfg.ffc.pitch.pole_list() == [complex(-43.28), complex(-0.74), -0.48 + 2.17j, -0.48 - 2.17j]
    assert cfg.ffc.yaw.pole_list() == [complex(-5.01), complex(-0.55), -1.06 + 1.79j, -1.06 - 1.79j]
    assert cfg.saturation.u_min == 0.0 and cfg.saturation.u_max == 6.0
    assert cfg.loop.rate_hz == 1000.0


def test_frozen_and_strict():
    cfg = config.Config()
    with pytest.raises(Exception):
        cfg.plant.m = 2.0
    with pytest.raises(config.ConfigError) as e:
        config.validate_config({"plant": {"m": "1.0"}})
    assert "plant.m" in e.value.errors[0]
    with pytest.raises(config.ConfigError) as e:
        config.validate_config({"plant": {"mass": 1.0}})
    assert e.value.errors == ["plant.mass: unknown key; did you mean m?"]
    # strict mode still takes an int for a float
    assert config.validate_config({"loop": {"rate_hz": 500}}).loop.rate_hz == 500.0


@pytest.mark.parametrize("bad", [math.inf, -math.inf, math.nan])
def test_no_inf_nan(bad):
    with pytest.raises(config.ConfigError) as e:
        config.validate_config({"plant": {"J_theta": bad}})
    assert "plant.J_theta" in e.value.errors[0]


def test_ranges_name_the_allowed_values():
    with pytest.raises(config.ConfigError) as e:
        config.validate_config({"plant": {"m": -1.0}, "saturation": {"u_max": 7.0}})
    text = "\n".join(e.value.errors)
    assert "plant.m" in text and "(allowed: > 0.0" in text
    assert "saturation.u_max" in text and "<= 6.0" in text
    with pytest.raises(config.ConfigError) as e:
        config.validate_config({"saturation": {"u_min": 3.0, "u_max": 2.0}})
    assert "0 <= u_min < u_max <= 6" in e.value.errors[0]


def test_poles_must_be_hurwitz_and_paired():
    ok = config.validate_config({"ffc": {"pitch": {"poles": [[-1, 0], [-2, 0], [-3, 1], [-3, -1], [-4, 0]]}}})
    assert ok.ffc.pitch.m == 2
    for poles, word in (([[-1, 0], [-2, 0], [-3, 1], [-3, 2]], "conjugate"),
                        ([[-1, 0], [0.5, 0], [-3, 1], [-3, -1]], "left half-plane"),
                        ([[-1, 0], [-2, 0], [-3, 0]], "at least 4"),
                        ([[-1, 0, 3], [-2, 0], [-3, 0], [-4, 0]], "[re, im]")):
        with pytest.raises(config.ConfigError) as e:
            config.validate_config({"ffc": {"pitch": {"poles": poles}}})
        assert word in e.value.errors[0] and e.value.errors[0].startswith("ffc.pitch")
    with pytest.raises(config.ConfigError) as e:
        config.validate_config({"ffc": {"yaw": {"k": [1.0, 1.0, 1.0, -1.0]}}})
    assert "Hurwitz" in e.value.errors[0]
    with pytest.raises(config.ConfigError) as e:
        config.validate_config({"ffc": {"yaw": {"k": [1.0, 4.0, 6.0, 4.0], "poles": [[-1, 0]] * 4}}})
    assert "exactly one" in e.value.errors[0]
    k = config.validate_config({"ffc": {"yaw": {"k": [1.0, 4.0, 6.0, 4.0]}}})
    assert [round(abs(p), 3) for p in k.ffc.yaw.pole_list()] == [1.0] * 4


def test_precedence(tmp_path):
    cfgfile = tmp_path / "c.toml"
    cfgfile.write_text("[plant]\nstops = true\nm = 1.2\n[loop]\nrate_hz = 500\n")
    cfg, scen = config.load(str(cfgfile), "paper")
    assert cfg.plant.m == 1.2          # config file over default
    assert cfg.plant.stops is False    # scenario file over config file
    assert cfg.loop.rate_hz == 500
    cfg, _ = config.load(str(cfgfile), "paper", {"plant": {"stops": True}})
    assert cfg.plant.stops is True     # command line over scenario
    assert scen.name == "paper" and scen.duration == 150.0 and scen.theta0 == -0.9


def test_builtin_scenarios():
    assert set(config.scenario_names()) >= {"paper", "paper-yaw-move"}
    _, s = config.load(None, "paper")
    assert s.psi.initial == -0.3 and s.psi.moves[0].to == -0.3
    assert s.theta.initial == -0.8 and (s.theta.moves[0].t_i, s.theta.moves[0].t_f) == (46.0, 66.0)
    _, s = config.load(None, "paper-yaw-move")
    assert s.psi.moves[0].to == 0.3
    with pytest.raises(config.ConfigError) as e:
        config.load(None, "nope")
    assert "unknown scenario 'nope'" in e.value.errors[0]


def test_unknown_keys_get_the_nearest_key_or_the_allowed_ones(tmp_path):
    bad = tmp_path / "typos.toml"
    bad.write_text("[plnat]\nm = 1.0\n[plant]\nJtheta = 0.1\nzzz = 1\n[ffc.pitch]\npoless = [[-1, 0]]\n"
                   "[scenario]\nname = 'x'\nduratoin = 3\n")
    r = subprocess.run([sys.executable, "-m", "tdfh_rt", "check-config", str(bad)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    for line in ("plnat: unknown key; did you mean plant?", "plant.Jtheta: unknown key; did you mean J_theta?",
                 "ffc.pitch.poless: unknown key; did you mean poles?",
                 "scenario.duratoin: unknown key; did you mean duration?",
                 "plant.zzz: unknown key (allowed keys: L, m, J_theta,"):
        assert f"{bad}: {line}" in r.stderr, line


def test_check_file_lists_every_error(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant]\nm = -1\nJ_psi = nan\nfoo = 1\n[saturation]\nu_max = 9\n")
    errs = config.check_file(bad)
    assert len(errs) == 4
    assert any("plant.m" in e for e in errs) and any("plant.J_psi" in e for e in errs)
    assert any("plant.foo: unknown key" in e for e in errs) and any("saturation.u_max" in e for e in errs)
    syntax = tmp_path / "syntax.toml"
    syntax.write_text("[plant\n")
    assert "TOML syntax error" in config.check_file(syntax)[0]
    assert "no such file" in config.check_file(tmp_path / "missing.toml")[0]
    scen = tmp_path / "s.toml"
    scen.write_text('[scenario]\nname = "x"\nduration = -1\n[scenario.theta]\ninitial = 0\n'
                    '[scenario.psi]\ninitial = 0\nmoves = [{t_i = 5, t_f = 2, to = 1}]\n')
    errs = config.check_file(scen)
    assert any("scenario.duration" in e for e in errs)
    assert any("scenario.psi.moves[0]" in e and "t_f" in e for e in errs)


def _scenario(path, theta: str, extra: str = "") -> str:
    path.write_text(f'[scenario]\nname = "x"\nduration = 20.0\n[scenario.theta]\n{theta}\n'
                    f'[scenario.psi]\ninitial = 0.0\n{extra}')
    return str(path)


def test_a_pitch_reference_beyond_the_stops_is_refused_by_check_config_and_run(tmp_path):
    """A scenario's pitch references (the initial value, every move's target) must stay inside
    plant.theta_min..theta_max, the range a setpoint may ask for: a reference beyond a stop would
    drive the body into it at full thrust. check-config and run refuse it, exit 2, naming the
    value; the scenario's own [plant] or the run's config sets the range."""
    far = _scenario(tmp_path / "far.toml", "initial = -0.8\nmoves = [{t_i = 2.0, t_f = 5.0, to = 3.0}]")
    high = _scenario(tmp_path / "high.toml", "initial = 1.5")
    for path, name in ((far, "theta.moves[0].to = 3.0 rad"), (high, "theta.initial = 1.5 rad")):
        r = subprocess.run([sys.executable, "-m", "tdfh_rt", "check-config", path], capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 2 and name in r.stderr and "-0.9 <= theta <= 0.9" in r.stderr, r.stderr
        r = subprocess.run([sys.executable, "-m", "tdfh_rt", "run", "--lockstep", "--scenario", path,
                            "--log", str(tmp_path / "run.mcap"), "--ctl-socket", str(tmp_path / "c.sock")],
                           capture_output=True, text=True, timeout=60, cwd=tmp_path)
        assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
        assert r.stderr.startswith(f"tdfh-rt: error: {path} (scenario x): " + name), r.stderr
        assert "Traceback" not in r.stderr and not (tmp_path / "run.mcap").exists()
    # the range is the plant's: a scenario that widens it may go further, a config that narrows it
    # refuses what the defaults allow
    wide = _scenario(tmp_path / "wide.toml", "initial = -0.8\nmoves = [{t_i = 2.0, t_f = 5.0, to = 1.2}]",
                     "[plant]\ntheta_max = 1.3\n")
    assert config.check_file(wide) == []
    assert config.load(None, wide)[0].plant.theta_max == 1.3
    narrow = tmp_path / "narrow.toml"
    narrow.write_text("[plant]\ntheta_max = 0.1\n")
    with pytest.raises(config.ConfigError, match=r"scenario paper: theta.moves\[0\].to = 0.2 rad .* 0.1"):
        config.load(str(narrow), "paper")
    for name in ("paper", "paper-yaw-move"):       # the built-in scenarios are inside the stops
        config.load(None, name)


def test_a_config_file_is_valid_on_its_own_and_is_not_a_scenario_file(tmp_path):
    """--config FILE is validated alone before the scenario is applied: a bad value is refused even
    where the scenario would override it (the paper scenario sets actuation.rotor_lag), as
    check-config refuses it; and a scenario file given as --config is refused by name, where its
    [scenario] table used to be dropped silently (the run flew the paper scenario instead)."""
    bad = tmp_path / "bad.toml"
    bad.write_text("[actuation]\nrotor_lag = -1.0\n")
    scen = config.SCENARIO_DIR / "paper-yaw-move.toml"
    for args, needle in (
            (["sim", "--case", "1", "--config", bad], f"{bad}: actuation.rotor_lag: Input should be greater"),
            (["run", "--lockstep", "--no-log", "--duration", "1", "--config", bad], "actuation.rotor_lag"),
            (["sim", "--case", "1", "--config", scen], f"{scen}: [scenario]: this is a scenario file, "
             "not a config (a config file holds config sections only; run and sim take a scenario "
             "with --scenario FILE)"),
            (["run", "--lockstep", "--no-log", "--duration", "1", "--config", scen], "--scenario FILE")):
        r = subprocess.run([sys.executable, "-m", "tdfh_rt", *map(str, args)], capture_output=True,
                           text=True, timeout=60, cwd=tmp_path)
        assert r.returncode == 2 and needle in r.stderr, (args, r.stderr)
        assert "Traceback" not in r.stderr and r.stdout == ""
    r = subprocess.run([sys.executable, "-m", "tdfh_rt", "check-config", str(bad)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "actuation.rotor_lag" in r.stderr
    ok = tmp_path / "ok.toml"
    ok.write_text("[actuation]\nrotor_lag = 0.05\n")
    assert config.load(str(ok), "paper")[0].actuation.rotor_lag == 0.0   # the scenario still wins


def test_config_roundtrips_through_toml(tmp_path):
    cfg = config.validate_config({"plant": {"m": 1.1}, "ffc": {"yaw": {"k": [1.0, 4.0, 6.0, 4.0]}}})
    path = tmp_path / "out.toml"
    path.write_text(config.config_to_toml(cfg))
    again = config.validate_config(config.read_toml(path))
    assert again == cfg
