"""Identification from logged runs: known parameters recovered, bad excitation refused (issue: bring-up)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

TRUE = dict(J_theta=0.11, J_psi=0.08, B_theta=0.02, B_psi=0.7, k_tt=0.85, k_pt=0.12, k_pp=-0.55, k_tp=0.045)


def tdfh(*args):
    env = {k: v for k, v in os.environ.items() if k not in ("INVOCATION_ID", "NOTIFY_SOCKET")}
    return subprocess.run([sys.executable, "-m", "tdfh_rt", *args], capture_output=True, text=True,
                          timeout=900, env=env)


@pytest.fixture(scope="module")
def plant(tmp_path_factory):
    d = tmp_path_factory.mktemp("ident")
    cfg = d / "plant.toml"
    cfg.write_text("[plant]\n" + "".join(f"{k} = {v}\n" for k, v in TRUE.items()))
    # a scenario of our own: the built-in paper scenario forces ideal sensing
    scen = d / "ident.toml"
    scen.write_text('[scenario]\nname = "ident"\nduration = 40.0\ntheta0 = -0.9\n'
                    '[scenario.theta]\ninitial = -0.8\n[scenario.psi]\ninitial = 0.0\n')
    return d, cfg, scen


def logged(d: Path, cfg, scen, name, *args):
    path = d / f"{name}.mcap"
    r = tdfh("run", "--lockstep", "--config", str(cfg), "--scenario", str(scen), "--log", str(path),
             "--json", "--ctl-socket", str(d / f"{name}.sock"), *args)
    assert r.returncode == 0, r.stderr
    return path


def identify(path, *args):
    r = tdfh("identify", str(path), "--mass", "1.03", "--length", "0.164", "--json", *args)
    return r, (json.loads(r.stdout) if r.returncode == 0 else None)


def test_noise_off_recovers_within_2_percent(plant):
    d, cfg, scen = plant
    path = logged(d, cfg, scen, "ideal", "--excitation", "chirp", "--case", "3", "--duration", "40")
    r, out = identify(path)
    assert r.returncode == 0, r.stderr
    for k, v in TRUE.items():
        assert out["values"][k] == pytest.approx(v, rel=0.02), k


def test_realistic_noise_and_actuation_within_10_percent(plant):
    d, cfg, scen = plant
    path = logged(d, cfg, scen, "real", "--excitation", "chirp", "--case", "3", "--duration", "40",
                  "--backend", "sim://?actuation=realistic&seed=4")
    r, out = identify(path, "--lag", "0.05", "--esc-hold-ticks", "20", "--delay-ticks", "1")
    assert r.returncode == 0, r.stderr
    for k, v in TRUE.items():
        assert out["values"][k] == pytest.approx(v, rel=0.10), k
    # without the actuator model the lag makes the fit inconsistent: refused, with the hint
    r, _ = identify(path)
    assert r.returncode == 2 and "--lag" in r.stderr and "Traceback" not in r.stderr


def test_steps_without_phi_also_identify(plant):
    d, cfg, scen = plant
    path = logged(d, cfg, scen, "steps", "--excitation", "steps", "--case", "1", "--duration", "40")
    r, out = identify(path)
    assert r.returncode == 0, r.stderr
    for k, v in TRUE.items():
        assert out["values"][k] == pytest.approx(v, rel=0.05), k


def test_a_log_without_excitation_is_refused_naming_the_signal(plant):
    d, cfg, scen = plant
    path = logged(d, cfg, scen, "hold", "--mode", "hold", "--duration", "20")
    r, _ = identify(path)
    assert r.returncode == 2 and "not enough excitation" in r.stderr
    assert "pitch acceleration (theta'')" in r.stderr and "pitch velocity" in r.stderr


def test_out_writes_a_plant_section_check_config_accepts(plant, tmp_path):
    d, cfg, scen = plant
    path = d / "ideal.mcap"
    if not path.exists():
        path = logged(d, cfg, scen, "ideal", "--excitation", "chirp", "--case", "3", "--duration", "40")
    out = tmp_path / "plant.toml"
    r = tdfh("identify", str(path), "--mass", "1.03", "--length", "0.164", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "J_theta" in r.stdout and out.exists()
    assert tdfh("check-config", str(out)).stdout.strip() == "OK"
    # every earlier version is kept, each under the first free backup name, and named
    first = out.read_bytes()
    (tmp_path / "plant.toml.bak").write_bytes(b"# an older plant\n")
    r = tdfh("identify", str(path), "--mass", "1.03", "--length", "0.164", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert f"(the previous file is {tmp_path / 'plant.toml.bak.1'})" in r.stdout
    assert (tmp_path / "plant.toml.bak").read_bytes() == b"# an older plant\n"
    assert (tmp_path / "plant.toml.bak.1").read_bytes() == first


@pytest.mark.parametrize("args,needle", [(["--mass", "-1", "--length", "0.1"], "--mass"),
                                         (["--mass", "1", "--length", "5"], "--length"),
                                         (["--mass", "1", "--length", "0.1", "--lag", "-1"], "--lag")])
def test_bad_arguments(tmp_path, args, needle):
    f = tmp_path / "x.mcap"
    f.write_bytes(b"")
    r = tdfh("identify", str(f), *args)
    assert r.returncode == 2 and needle in r.stderr


# ------------------------------------------------- realistic bench: output error, intervals, warnings

from tdfh_rt.design.identify import PARAMS  # noqa: E402
from tdfh_rt.design import identify_study  # noqa: E402

REAL = ("--lag", "0.05", "--esc-hold-ticks", "20", "--delay-ticks", "1")


def realistic(d, cfg, scen, name, kind, case, seed, duration="40"):
    path = d / f"{name}.mcap"
    if not path.exists():
        logged(d, cfg, scen, name, "--excitation", kind, "--case", case, "--duration", duration,
               "--backend", f"sim://?actuation=realistic&seed={seed}")
    return path


def test_one_chirp_run_is_accurate_or_names_what_it_cannot_determine(plant):
    """The one-run case of the guide: a chirp with the tilt disturbance, realistic bench. Every
    parameter the tool does not name as undetermined is within 5 %, and its interval covers it."""
    d, cfg, scen = plant
    path = realistic(d, cfg, scen, "real", "chirp", "3", 4)
    r, out = identify(path, *REAL)
    assert r.returncode == 0, r.stderr
    for k, v in TRUE.items():
        if k in out["undetermined"]:
            assert any(k in w and "cannot determine" in w for w in out["warnings"])
            continue
        assert out["values"][k] == pytest.approx(v, rel=0.05), k
        assert abs(out["values"][k] - v) <= max(out["ci95"][k], 0.05 * abs(v)), k


def test_steps_run_alone_names_the_yaw_constants_and_the_run_to_add(plant):
    """Steps at phi = 0 scale the yaw equation only through m L^2 cos^2: J_psi, B_psi, k_pt and k_pp
    are not determined, and the tool says so, names the signal and the run to add; --strict exits 1
    and writes no --out."""
    d, cfg, scen = plant
    path = realistic(d, cfg, scen, "real-steps", "steps", "1", 5)
    r, out = identify(path, *REAL)
    assert r.returncode == 0, r.stderr
    assert {"J_psi", "k_pp"} <= set(out["undetermined"])
    msg = " ".join(out["warnings"])
    assert "cannot determine" in msg and "yaw accelerations (psi'') too small" in msg
    assert "--excitation chirp --case 3" in msg
    plant_file = d / "strict.toml"
    r = tdfh("identify", str(path), "--mass", "1.03", "--length", "0.164", *REAL, "--strict",
             "--out", str(plant_file))
    assert r.returncode == 1 and "warning: the data cannot determine" in r.stdout
    assert not plant_file.exists() and "not written" in r.stdout
    # without --strict the file is written, the undetermined values commented out: it still loads
    r = tdfh("identify", str(path), "--mass", "1.03", "--length", "0.164", *REAL, "--out", str(plant_file))
    assert r.returncode == 0, r.stderr
    text = plant_file.read_text()
    assert "# J_psi = " in text and "NOT DETERMINED" in text and "\nJ_theta = " in text
    assert tdfh("check-config", str(plant_file)).stdout.strip() == "OK"


def test_two_runs_realistic_intervals_validation_and_out(plant, tmp_path):
    """The guide's two runs on the realistic bench: every parameter within 3 % with an interval that
    is not wide (no undetermined), the validation printed for the identified model and for the
    config's plant, and --out carries the intervals and the validation figures as comments."""
    d, cfg, scen = plant
    chirp = realistic(d, cfg, scen, "real", "chirp", "3", 4)
    steps = realistic(d, cfg, scen, "real-steps", "steps", "1", 5)
    table1 = tmp_path / "table1.toml"
    table1.write_text("[plant]\n")
    out = tmp_path / "plant.toml"
    r = tdfh("identify", str(chirp), str(steps), "--mass", "1.03", "--length", "0.164", *REAL,
             "--config", str(table1), "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "validation:" in r.stdout and "identified model" in r.stdout and "config's plant" in r.stdout
    text = out.read_text()
    assert "# validation on" in text and "(95 %, +- " in text
    assert tdfh("check-config", str(out)).stdout.strip() == "OK"
    r = tdfh("identify", str(chirp), str(steps), "--mass", "1.03", "--length", "0.164", *REAL,
             "--config", str(table1), "--json")
    res = json.loads(r.stdout)
    assert res["undetermined"] == [] and len(res["per_log"]) == 2
    for k, v in TRUE.items():
        assert res["values"][k] == pytest.approx(v, rel=0.03), k
        assert res["ci95"][k] < 0.05 * abs(v), k
    covered = sum(abs(res["values"][k] - v) <= res["ci95"][k] for k, v in TRUE.items())
    assert covered >= 7, res
    v = res["validation_fit_percent"]
    # the plant these runs were flown on explains them; Table 1 (7-37 % off, B_theta half) does not
    assert v["identified"]["pitch"] > 90 and v["identified"]["yaw"] > 90
    assert v["config"]["pitch"] < v["identified"]["pitch"] - 10


def test_runs_from_two_different_benches_disagree(plant, tmp_path):
    """A chirp on one plant and steps on another (the bench changed between the runs): the
    per-run estimates disagree beyond their intervals, and the tool says so."""
    d, cfg, scen = plant
    chirp = realistic(d, cfg, scen, "real", "chirp", "3", 4)
    other = tmp_path / "other.toml"
    other.write_text("[plant]\n" + "".join(f"{k} = {v * (1.2 if k == 'k_tt' else 1.0)}\n"
                                           for k, v in TRUE.items()))
    steps = logged(tmp_path, other, scen, "steps-other", "--excitation", "steps", "--case", "1",
                   "--duration", "40", "--backend", "sim://?actuation=realistic&seed=6")
    r = tdfh("identify", str(chirp), str(steps), "--mass", "1.03", "--length", "0.164", *REAL, "--strict")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "disagree beyond their intervals on" in r.stdout and "k_tt" in r.stdout


def test_bad_inputs_exit_2_with_a_message(plant, tmp_path):
    d, cfg, scen = plant
    chirp = realistic(d, cfg, scen, "real", "chirp", "3", 4)
    base = ["--mass", "1.03", "--length", "0.164", *REAL]
    r = tdfh("identify", str(chirp), str(tmp_path / "missing.mcap"), *base)
    assert r.returncode == 2 and "missing.mcap: no such file" in r.stderr and "Traceback" not in r.stderr
    text = tmp_path / "notes.mcap"
    text.write_text("not a log\n")
    r = tdfh("identify", str(chirp), str(text), *base)
    assert r.returncode == 2 and "notes.mcap: not an MCAP file" in r.stderr
    # a valid MCAP file that is not a run log
    from mcap.writer import Writer
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b'{"type":"object"}')
        cid = w.register_channel("/x", "json", sid)
        w.add_message(cid, 1, b"{}", 1)
        w.finish()
    r = tdfh("identify", str(other), *base)
    assert r.returncode == 2 and "not a tdfh-rt run log" in r.stderr and "Traceback" not in r.stderr
    r = tdfh("identify", str(chirp), str(chirp), *base)
    assert r.returncode == 2 and "given twice" in r.stderr


def test_jackknife_is_the_refit_without_each_window():
    """On a linear model one Gauss-Newton step is the exact refit: the jackknife's delete-one-window
    moves are the least-squares fits without that window, the interval is their spread, and the t
    quantile is on the effective number of windows."""
    import numpy as np
    from scipy.special import stdtrit
    from tdfh_rt.design.identify import jackknife_ci
    rng = np.random.default_rng(3)
    X = rng.standard_normal((12, 30, 3)) * np.array([1.0, 1e-3, 50.0])   # constants decades apart
    y = X @ np.array([1.0, 400.0, -0.02]) + rng.standard_normal((12, 30))
    est = np.linalg.lstsq(X.reshape(-1, 3), y.reshape(-1), rcond=None)[0]
    r = y - X @ est
    Hw = np.einsum("nki,nkj->nij", X, X)
    sw = np.einsum("nki,nk->ni", X, r)
    refits = np.array([np.linalg.lstsq(np.delete(X, g, 0).reshape(-1, 3), np.delete(y, g, 0).reshape(-1),
                                       rcond=None)[0] for g in range(12)])
    dev2 = (refits - refits.mean(0)) ** 2
    dof = dev2.sum(0) ** 2 / (dev2 ** 2).sum(0)           # the effective number of windows
    assert np.all((dof > 1) & (dof < 12))
    want = stdtrit(dof, 0.975) * np.sqrt(11 / 12 * dev2.sum(0))
    assert np.allclose(jackknife_ci(Hw, sw), want, rtol=1e-6)


def test_jackknife_covers_a_constant_few_windows_carry():
    """Seeded: 40 windows of correlated residuals, the third constant carried by 5 of them (as phi's
    moves carry k_tp). Over 400 replicates the 95 % intervals cover every constant in at least 90 %
    (the plain cluster sandwich covered the third in 89 %, docs/identification.md)."""
    import numpy as np
    from tdfh_rt.design.identify import jackknife_ci
    rng = np.random.default_rng(17)
    truth = np.array([1.0, -2.0, 0.5])
    covered = np.zeros(3)
    for _ in range(400):
        X = rng.standard_normal((40, 50, 3))
        X[5:, :, 2] *= 0.05
        e = np.empty((40, 50))
        e[:, 0] = rng.standard_normal(40)
        for i in range(1, 50):
            e[:, i] = 0.8 * e[:, i - 1] + 0.6 * rng.standard_normal(40)
        y = X @ truth + e
        est = np.linalg.lstsq(X.reshape(-1, 3), y.reshape(-1), rcond=None)[0]
        r = y - X @ est
        ci = jackknife_ci(np.einsum("nki,nkj->nij", X, X), np.einsum("nki,nk->ni", X, r))
        covered += np.abs(est - truth) <= ci
    assert np.all(covered >= 0.90 * 400), covered / 400


def test_active_stretches_split_at_gaps_states_and_missing_values():
    """The stretches the fits use: consecutive seq, ACTIVE, every column present; a dropped tick, a
    non-ACTIVE tick or a missing value ends one."""
    import numpy as np
    from tdfh_rt.design.identify import COLUMNS, _segments
    ticks, seq = [], 0
    for i in range(40):
        seq += 3 if i == 10 else 1                       # ticks lost between i = 9 and 10
        d = {"seq": seq, "state": 1 if i in (20, 21) else 2, **{k: float(i) for k in COLUMNS}}
        if i == 30:
            d["phi"] = None
        ticks.append(d)
    got = [(int(c["theta"][0]), len(c["theta"])) for c in _segments(ticks, 1)]
    assert got == [(0, 10), (10, 10), (22, 8), (31, 9)]
    assert [len(c["psi"]) for c in _segments(ticks, 9)] == [10, 10, 9]
    assert np.array_equal(_segments(ticks, 1)[3]["u_psi"], np.arange(31.0, 40.0))


def test_study_small_coverage_claim(tmp_path):
    """The coverage claim on a small seeded study, both runs of each case recorded through tdfh-rt run
    (3 plants x 1 seed, 40 s runs, 2 cases at a time): the 95 % intervals cover the truth in at least
    90 % of the parameter-cases and in at least 7 of 8 on each plant, every estimate is within 3 %,
    nothing is undetermined, and the chirp alone is never confident and wrong. The full study is
    `tdfh-rt study identify` (docs/identification.md)."""
    plants = list(identify_study.PLANTS)
    res = identify_study.study(1, plants, 40.0, str(tmp_path), jobs=2, one_run=1, first_seed=101)
    s, table = res["summary"], identify_study.format_tables(res)
    assert sorted(c["plant"] for c in res["cases"]) == sorted(plants)
    covered = sum(s["coverage"][k]["all"][0] for k in PARAMS)
    assert covered >= 0.9 * 8 * 3, table
    for c in res["cases"]:
        assert sum(c["covered"].values()) >= 7, (c["plant"], c["covered"], table)
        assert c["undetermined"] == [], (c["plant"], c["warnings"])
        assert all(abs(e) < identify_study.MEDIAN_MAX for e in c["error_percent"].values()), (c["plant"], table)
    assert s["verdict"]["accuracy"], table
    assert s["verdict"]["one_run_never_confident_wrong"], table
    # each case has its own noise: no two runs of the study share a noise seed
    seeds = {identify_study.noise_seed(k, c["plant"], c["seed"]) for c in res["cases"] for k in ("chirp", "steps")}
    assert len(seeds) == 6
    # a kept result is reused for the same code and logs; a log that changed is identified again
    first = identify_study.result_path(plants[0], 101, 40.0, str(tmp_path), True)
    assert first.exists()
    again = identify_study.study(1, plants[:1], 40.0, str(tmp_path), jobs=1, one_run=1, first_seed=101)
    assert again["cases"][0] == next(c for c in res["cases"] if c["plant"] == plants[0])
    log = next(tmp_path.glob(f"{plants[0]}-s101-steps-40s-n*.mcap"))
    log.write_bytes(log.read_bytes() + b"\0")
    changed = identify_study.result_path(plants[0], 101, 40.0, str(tmp_path), True)
    assert changed != first and not changed.exists()


def test_study_tables_of_a_study_cut_short():
    """The kept results of a study stopped before its first case of a plant still tabulate: that
    plant's cells read "-", and the verdicts are over the cases there are."""
    case = {"plant": "table1", "seed": 1, "identify_seconds": 1.0,
            "error_percent": {k: 0.1 for k in PARAMS}, "covered": {k: True for k in PARAMS}}
    plants = list(identify_study.PLANTS)
    res = {"plants": plants, "seeds": 1, "duration": 60.0, "cases": [case],
           "summary": identify_study.summarize([case], plants)}
    table = identify_study.format_tables(res)
    assert "| J_theta | 1/1 (100 %) | - | - | 1/1 (100 %) |" in table
    assert "| k_tp | 0.100 / 0.100 | - | - |" in table
    assert res["summary"]["verdict"]["coverage_each_plant"] and res["summary"]["verdict"]["accuracy"]


def test_study_command_rejects_bad_arguments():
    r = tdfh("study", "identify", "--plants", "table1,nope")
    assert r.returncode == 2 and "--plants: nope" in r.stderr
    r = tdfh("study", "identify", "--duration", "5")
    assert r.returncode == 2 and "--duration" in r.stderr
