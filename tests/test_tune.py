"""Loop margins with hold, lag and delay; the optimizer; tune's scoring, output and command line."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from support import nonlinear_vs_linear
from tdfh_rt import config
from tdfh_rt.sim import plant as simplant
from tdfh_rt.sim.executors import LocalExecutor
from tdfh_rt.controllers import make_controller
from tdfh_rt.control.ffc import discrete_coefficients, nominal_closed_loop
from tdfh_rt.design.margins import (Timing, gain_margins, loop_margins, phase_margin, robust_stability,
                             spectral_radius, tick_model)
from tdfh_rt.control.model import PlantParams
from tdfh_rt.design.tune import (Constraints, DifferentialEvolution, FFCSpace, Objective,
                          evaluate_candidates, result_toml, tune)

T = 1e-3
REAL = config.validate_config({"actuation": config.REALISTIC, "plant": {"stops": True}})
TIMING = Timing.from_config(REAL)
P = PlantParams()


def tdfh(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "tdfh_rt", *args], capture_output=True, text=True,
                          timeout=timeout)


# ------------------------------------------------------------------------------- margins, known loops

@pytest.mark.parametrize("kT", [0.2, 0.5, 1.2])
def test_margins_of_a_sampled_integrator_loop_are_the_textbook_values(kT):
    """L(z) = kT / (z - 1): pole 1 - kappa kT, stable for 0 < kappa < 2/(kT); |L| = 1 at
    2 sin(w/2) = kT, where arg L = -(pi/2 + w/2), so PM = pi/2 - w/2."""
    Phi, Gam, Cm = np.array([[1.0]]), np.array([[1.0]]), np.array([[-kT]])
    up, low = gain_margins(Phi, Gam, Cm)
    assert up == pytest.approx(20 * math.log10(2 / kT), abs=1e-3)
    assert low == math.inf
    pm, wc = phase_margin(Phi, Gam, Cm, Tf=1.0)
    w = 2 * math.asin(kT / 2)
    assert wc == pytest.approx(w, rel=1e-6)
    assert pm == pytest.approx(math.degrees(math.pi / 2 - w / 2), abs=1e-6)


def test_conditionally_stable_loop_gets_both_margins_as_the_root_locus_says():
    """The ZOH chain e'' = e_v with the Table 2 pitch compensator: characteristic polynomial
    delta^3 (delta + alpha) + kappa (1 + T delta / 2) N(delta); stable iff |1 + T delta| < 1."""
    poles = [complex(a, b) for a, b in config.PITCH_POLES]
    c, alpha = discrete_coefficients(poles, T)
    Acl, Bcl, _ = nominal_closed_loop(c, alpha, T)
    # the loop broken at e_v: the plant input is kappa * (controller output)
    n = Acl.shape[0]
    from tdfh_rt.control.ffc import discrete_ss
    Phi_c, Gam_c, H, J = discrete_ss(c, alpha, T)
    Ap = np.array([[1.0, T], [0.0, 1.0]]); Bp = np.array([[0.5 * T * T], [T]])
    Phi = np.zeros((n, n)); Phi[:2, :2] = Ap; Phi[2:, :2] = Gam_c @ np.array([[1.0, 0.0]]); Phi[2:, 2:] = Phi_c
    Gam = np.zeros((n, 1)); Gam[:2] = Bp
    Cm = np.hstack([J @ np.array([[1.0, 0.0]]), H])
    assert np.allclose(Phi + Gam @ Cm, Acl)

    def stable(kappa):
        num = np.polymul([T / 2, 1.0], c[::-1]) * kappa
        den = np.polymul([1.0, 0, 0, 0], [1.0, alpha])
        d = np.roots(np.polyadd(den, num))
        return bool(np.all(np.abs(1 + T * d) < 1))

    kap = np.geomspace(0.01, 100, 4001)      # +-40 dB, the span gain_margins searches
    ok = np.array([stable(k) for k in kap])
    lo = kap[np.nonzero(~ok & (kap < 1))[0].max()]
    up, low = gain_margins(Phi, Gam, Cm)
    assert low == pytest.approx(-20 * math.log10(lo), abs=0.05)
    assert 3 < low < 20                        # conditionally stable: too little gain destabilizes
    assert ok[kap > 1].all() and up == math.inf   # the ideal chain tolerates any gain up to 40 dB


# ------------------------------------------------------------------------------- margins, the bench loop

def _nonlinear_vs_linear(name, dx, th_r=0.2, ticks=3000, kappa=1.0):
    """Scalar bench + controller from a perturbed equilibrium, and the tick model; ESC rounding off."""
    err, traj, _ = nonlinear_vs_linear(name, dx, th_r=th_r, ticks=ticks, kappa=kappa)
    return err, traj


@pytest.mark.parametrize("name", ["ffc", "lqr-paper"])
def test_tick_model_is_the_linearization_of_the_simulated_loop(monkeypatch, name):
    monkeypatch.setattr(simplant, "pulse_us", lambda u: 800 + 200 * min(max(u, 0.0), 6.0))
    e1, _ = _nonlinear_vs_linear(name, (0.01, 0.02))
    e2, _ = _nonlinear_vs_linear(name, (0.005, 0.01))
    assert e1 < 5e-5
    assert e2 < e1 / 3          # the mismatch is second order in the perturbation


def test_frame_map_and_broken_loops_agree():
    ctrl = make_controller("lqr-paper", REAL)
    tm = tick_model(ctrl, P, TIMING, -0.3)
    M = tm.monodromy()[0]
    manual = np.eye(tm.n)
    manual = tm.A_latch[0]
    for _ in range(19):
        manual = tm.A_hold[0] @ manual
    assert np.allclose(M, manual, atol=1e-14)
    for ch in (0, 1):
        Phi, Gam, Cm = tm.broken(ch)
        assert np.allclose(Phi[0] + Gam[0] @ Cm[0], M, atol=1e-13)
    assert spectral_radius(M[None])[0] < 1


def test_upper_gain_margin_is_where_the_simulated_loop_starts_to_oscillate(monkeypatch):
    """Our LQR has a small upper margin at U_theta under the 50 Hz hold: scaling that input by a factor
    below it decays, above it grows, in the nonlinear loop."""
    monkeypatch.setattr(simplant, "pulse_us", lambda u: 800 + 200 * min(max(u, 0.0), 6.0))
    ctrl = make_controller("lqr", REAL)
    m = loop_margins(ctrl, P, TIMING, thetas=(0.2,))
    up = m["points"][0]["channels"][0]["gm_upper_db"]
    assert 1.0 < up < 6.0
    kap = 10 ** (up / 20)
    _, below = _nonlinear_vs_linear("lqr", (0.002, 0.0), kappa=0.85 * kap, ticks=4000)
    _, above = _nonlinear_vs_linear("lqr", (0.002, 0.0), kappa=1.15 * kap, ticks=4000)
    assert np.abs(below[-500:]).max() < 0.1 * np.abs(below[:500]).max()
    assert np.abs(above[-500:]).max() > 3.0 * np.abs(above[:500]).max()
    for f, stable in ((0.85, True), (1.15, False)):
        tm = tick_model(ctrl, P.scaled(k_tt=f * kap, k_pt=f * kap), TIMING, 0.2)
        assert (spectral_radius(tm.monodromy())[0] < 1) == stable


@pytest.mark.parametrize("name", ["ffc-tuned", "lqr-tuned", "lqr-paper"])
def test_phase_margin_is_the_same_bits_with_the_reduced_response(monkeypatch, name):
    """phase_margin takes the sign of log |L| from the loop reduced to the states the frame keeps
    where it is clear of 0, and from the full loop_response elsewhere: the margins are unchanged to
    the bit, and the two responses agree far inside SIGN_TOL."""
    from tdfh_rt.design import margins as mg
    ctrl = make_controller(name, REAL)
    loops = []
    for th in (-0.8, 0.2):
        tm = tick_model(ctrl, P, TIMING, th)
        loops += [[a[0] for a in tm.broken(ch)] for ch in (0, 1)]
    w = np.geomspace(1e-2, 150.0, 200)
    fast = []
    for Phi, Gam, Cm in loops:
        red = mg._log_gain_reduced(Phi, Gam, Cm, TIMING.frame)
        assert red is not None        # the 20-tick average and the hold leave zero columns
        full = np.log(np.abs(mg.loop_response(Phi, Gam, Cm, w, TIMING.frame)))
        assert np.abs(red(w) - full).max() < 1e-3 * mg.SIGN_TOL
        fast.append(phase_margin(Phi, Gam, Cm, TIMING.frame, n_w=300))
    monkeypatch.setattr(mg, "_log_gain_reduced", lambda *a: None)
    exact = [phase_margin(Phi, Gam, Cm, TIMING.frame, n_w=300) for Phi, Gam, Cm in loops]
    assert repr(fast) == repr(exact)
    assert all(math.isfinite(pm) and wc > 0 for pm, wc in fast)


def test_the_hold_lag_and_delay_cost_margin():
    ctrl = make_controller("lqr", REAL)
    ideal = loop_margins(ctrl, P, Timing(T=T))
    real = loop_margins(ctrl, P, TIMING)
    assert real["gm_upper_db"] < ideal["gm_upper_db"] - 10
    assert real["pm_deg"] < ideal["pm_deg"] - 20


def test_robust_check_covers_the_corners():
    ctrl = make_controller("lqr-paper", REAL)
    r = robust_stability(ctrl, P, TIMING, phis=(0.0,), thetas=(0.2,), n_interior=0)
    assert r["checked"] == 257
    small = robust_stability(ctrl, P, TIMING, spread=0.01, phis=(0.0,), thetas=(0.2,), n_interior=0)
    assert small["max_rho"] < 1.0 and small["max_rho"] <= r["max_rho"]


# ------------------------------------------------------------------------------- optimizer

def test_differential_evolution_is_seeded_and_finds_a_quadratic_minimum():
    target = np.array([0.2, 0.7, 0.4])

    def run(seed, k=1):
        de = DifferentialEvolution(3, 12, np.random.default_rng(seed))
        for _ in range(40):
            X = de.ask(k)
            assert X.shape == (12, k, 3) and X.min() >= 0 and X.max() <= 1
            alt = np.zeros(12, dtype=int) if k == 1 else np.argmin(((X - target) ** 2).sum(axis=2), axis=1)
            de.tell(((X[np.arange(12), alt] - target) ** 2).sum(axis=1), alt)
        return de.best

    x, f = run(1)
    assert np.allclose(x, target, atol=0.02) and f < 1e-3
    x2, f2 = run(1)
    assert np.array_equal(x, x2) and f == f2
    assert not np.array_equal(run(2)[0], x)
    # with alternatives, the evaluator picks one per member and the search gets there too
    x3, f3 = run(1, k=3)
    assert np.allclose(x3, target, atol=0.02)


# ------------------------------------------------------------------------------- scoring

def test_objective_is_ise_plus_the_stated_penalties():
    ob = Objective(effort_weight=0.5, chatter_weight=1e-3)
    sims = [{"ise_theta_true": 1.0, "ise_psi_true": 2.0, "effort": 4.0, "chatter": 1000.0},
            {"ise_theta_true": 0.5, "ise_psi_true": 0.0, "effort": 0.0, "chatter": 0.0}]
    s = ob.score(sims)
    assert s["ise"] == 3.5 and s["J"] == pytest.approx(3.5 + 2.0 + 1.0)


def test_infeasible_designs_rank_behind_feasible_ones_and_are_not_simulated():
    cfg, scen = config.load(None, "paper", {"actuation": config.REALISTIC, "plant": {"stops": True}})
    space = FFCSpace()
    fast = [math.log10(200), math.log10(100), math.log10(60), 0.5] * 2    # far too fast for 50 Hz
    slow = [math.log10(20), math.log10(0.8), math.log10(2.0), 0.7] * 2
    out = evaluate_candidates((cfg, scen, space, np.array([fast, slow]), Objective(), Constraints(), 1.0))
    bad, good = out
    assert not bad["feasible"] and bad["f"] >= 1e6 and "cases" not in bad
    assert good["feasible"] and good["f"] < 100 and set(good["cases"]) == {"1", "2", "3", "4", "5"}
    ob = Objective()
    assert good["f"] == pytest.approx(good["ise"] + ob.effort_weight * good["effort"]
                                      + ob.chatter_weight * good["chatter"])
    assert good["check"]["gm_upper_db"] >= 6 and good["check"]["gm_lower_db"] >= 6
    assert good["check"]["pm_deg"] >= 30 and good["check"]["robust"]["max_rho"] < 1


def test_tune_is_deterministic_across_executors_and_writes_a_valid_config(tmp_path):
    cfg, scen = config.load(None, "paper", {"actuation": config.REALISTIC, "plant": {"stops": True}})
    kw = dict(kinds=("ffc", "lqr"), budget=8, popsize=4, seed=3, duration=0.3, progress=False)
    with LocalExecutor(1) as one, LocalExecutor(2) as two:
        a = tune(cfg, scen, executor=one, **kw)
        b = tune(cfg, scen, executor=two, **kw)
    assert a.history == b.history
    assert a.meta["evaluations"] == {"ffc": 8, "lqr": 8}
    text = result_toml(a)
    found = sum(1 for k in ("ffc", "lqr") if a.best.get(k))
    assert found >= 1 and text.count("output_average = 20") == found   # each design carries its output stage
    assert a.meta["output_average"] == {"ffc": 20, "lqr": 20}
    path = tmp_path / "t.toml"
    path.write_text(text)
    assert config.check_file(path) == []


def test_scoring_is_the_same_bits_without_the_reduced_response_and_the_signal_cache(monkeypatch):
    """tune's speed-ups change no score: with the reduced loop response in the phase margin and the
    per-process cache of the scenario signals, a task scores a feasible and an infeasible design to
    the bit as with the full response and the signals computed anew for every batch."""
    from tdfh_rt.design import margins as mg
    from tdfh_rt.sim import batch
    cfg, scen = config.load(None, "paper", {"actuation": config.REALISTIC, "plant": {"stops": True}})
    fast = [math.log10(200), math.log10(100), math.log10(60), 0.5] * 2    # misses the margins
    slow = [math.log10(20), math.log10(0.8), math.log10(2.0), 0.7] * 2
    task = (cfg, scen, FFCSpace(), np.array([fast, slow]), Objective(), Constraints(), 0.3)
    monkeypatch.setattr(batch, "_SIGNALS", {})
    quick = evaluate_candidates(task)
    (sig,) = batch._SIGNALS.values()                    # kept for the next batch, read-only
    assert not sig["R"].flags.writeable and not sig["shapes"].flags.writeable
    monkeypatch.setattr(mg, "_log_gain_reduced", lambda *a: None)
    monkeypatch.setattr(batch, "_signals", lambda c, sc, n, cases: batch._scenario_signals(c, sc, n, cases))
    plain = evaluate_candidates(task)
    assert json.dumps(quick) == json.dumps(plain)
    assert [e["feasible"] for e in plain] == [False, True] and "cases" in plain[1]


# ------------------------------------------------------------------------------- presets

def test_tuned_presets_are_selectable_and_all_is_unchanged():
    from tdfh_rt.controllers import ALL_NAMES, expand
    assert expand("all") == ["ffc", "lqr-paper", "lqr"]
    assert "ffc-tuned" in ALL_NAMES and "lqr-tuned" in ALL_NAMES
    assert expand("ffc-tuned,lqr-tuned") == ["ffc-tuned", "lqr-tuned"]
    f = make_controller("ffc-tuned", REAL)
    q = make_controller("lqr-tuned", REAL)
    assert f.name == "ffc-tuned" and q.name == "lqr-tuned"


@pytest.mark.parametrize("name", ["ffc-tuned", "lqr-tuned"])
def test_shipped_presets_meet_the_tuning_constraints(name):
    """With their output average (20 ticks, the same for both: equal conditions) in the model."""
    ctrl = make_controller(name, REAL)
    assert ctrl.output_average == 20
    m = loop_margins(ctrl, P, TIMING)
    assert m["gm_upper_db"] >= 6.0 and m["gm_lower_db"] >= 6.0 and m["pm_deg"] >= 30.0
    r = robust_stability(ctrl, P, TIMING, phis=(-0.6, -0.3, 0.0, 0.3, 0.6), n_interior=64)
    assert r["stable"]


@pytest.mark.parametrize("name", ["ffc-paper", "lqr-paper"])
def test_paper_presets_do_not_meet_them_under_realistic_actuation(name):
    """A result, kept on record: the published gains fail the constraints the tuned ones meet."""
    m = loop_margins(make_controller(name, REAL), P, TIMING)
    r = robust_stability(make_controller(name, REAL), P, TIMING)
    assert not (m["gm_upper_db"] >= 6 and m["gm_lower_db"] >= 6 and m["pm_deg"] >= 30 and r["stable"])


def test_sim_runs_the_tuned_presets():
    r = tdfh("sim", "--case", "3", "--controller", "ffc-tuned,lqr-tuned", "--duration", "1",
             "--actuation", "realistic", "--json", "--no-progress")
    assert r.returncode == 0, r.stderr
    runs = json.loads(r.stdout)["runs"]
    assert [x["controller"] for x in runs] == ["ffc-tuned", "lqr-tuned"]


# ------------------------------------------------------------------------------- command line

def test_tune_command_writes_a_config_and_reports(tmp_path):
    out = tmp_path / "tuned.toml"
    rep = tmp_path / "tune.json"
    r = tdfh("tune", "--budget", "8", "--popsize", "4", "--duration", "0.3", "--no-progress",
             "--jobs", "1", "--out", str(out), "--report", str(rep), "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["meta"]["evaluations"] == {"ffc": 8, "lqr": 8}
    # the report keeps every design scored, with its point and, if simulated, its cases: what a
    # smaller budget (a prefix of the generations) would have chosen can be read back from it
    hist = json.loads(rep.read_text())["history"]
    for kind, dim in (("ffc", 8), ("lqr", 8)):
        entries = [e for gen in hist[kind] for e in gen]
        assert len(hist[kind]) == 2 and len(entries) == 8
        assert all(len(e["x"]) == dim and "f" in e for e in entries)
        assert all(set(e["cases"]) == {"1", "2", "3", "4", "5"} for e in entries if e["feasible"])
    assert config.check_file(out) == []
    r2 = tdfh("check-config", str(out))
    assert r2.returncode == 0 and r2.stdout.strip() == "OK"


def test_tune_that_finds_no_design_writes_no_preset_and_exits_5(tmp_path):
    """A search with no feasible design (a tiny budget on 10 s runs) has no preset to write: the
    file is not written (an earlier one stays as it was), the report still is, exit 5."""
    out, rep = tmp_path / "tuned.toml", tmp_path / "tune.json"
    out.write_text("# my earlier preset\n")
    r = tdfh("tune", "--controller", "ffc", "--budget", "4", "--popsize", "4", "--duration", "10",
             "--jobs", "1", "--no-progress", "--out", str(out), "--report", str(rep))
    assert r.returncode == 5, r.stderr
    assert f"not written: {out} (no design); wrote {rep}" in r.stdout
    assert "error: no feasible design found for ffc within the budget" in r.stderr
    assert out.read_text() == "# my earlier preset\n" and not (tmp_path / "tuned.toml.bak").exists()
    assert not json.loads(rep.read_text())["best"].get("ffc")


@pytest.mark.parametrize("args,needle", [
    (["--budget", "3"], "--budget: 3 (allowed: --popsize (32) to 10000000)"),
    (["--popsize", "2"], "--popsize: 2"),
    (["--budget", "x"], "--budget"),
    (["--pole-range", "5:1"], "--pole-range: '5:1'"),
    (["--pole-range", "abc"], "not a range"),
    (["--pole-range", "0.1:1e9"], "HI <="),
    (["--weight-range", "0:nan"], "--weight-range"),
    (["--cutoff-range", "1:inf"], "finite"),
    (["--controller", "pid"], "--controller: 'pid'"),
    (["--executor", "spark://x:1"], "--executor"),
    (["--executor", "dask://h:notaport"], "dask://HOST:PORT"),
    (["--jobs", "-1"], "--jobs"),
    (["--duration", "0"], "--duration"),
    (["--effort-weight", "-1"], "--effort-weight"),
    (["--out", "/nonexistent/dir/t.toml"], "does not exist"),
])
def test_tune_bad_input_exits_2_with_a_clear_message(args, needle, capsys):
    from tdfh_rt.cli.main import main
    assert main(["tune", *args, "--no-progress"]) == 2
    cap = capsys.readouterr()
    assert needle in cap.err
    assert "Traceback" not in cap.err and cap.out == ""


def test_tune_bad_input_in_a_real_process():
    r = tdfh("tune", "--budget", "0", "--no-progress")
    assert r.returncode == 2 and "--budget: 0" in r.stderr and "Traceback" not in r.stderr


def test_tune_progress_moves_per_few_designs_not_per_generation(capsys):
    """'tune 0/64, ETA ?' for most of a minute: a generation was one task per controller. Now each
    task holds PROGRESS_CHUNK designs, and the bar moves as each task ends."""
    from tdfh_rt.design import tune as T

    class Counting(LocalExecutor):
        tasks: list[int] = []

        def submit(self, fn, arg):
            Counting.tasks.append(len(arg[3]))
            return super().submit(fn, arg)

    cfg, scen = config.load(None, "paper", {"actuation": config.REALISTIC, "plant": {"stops": True}})
    with Counting(1) as ex:
        r = T.tune(cfg, scen, executor=ex, kinds=("ffc", "lqr"), budget=16, popsize=8, seed=3,
                   duration=0.3, progress=True)
    assert Counting.tasks == [T.PROGRESS_CHUNK] * (2 * 2 * 8 // T.PROGRESS_CHUNK)
    assert r.meta["evaluations"] == {"ffc": 16, "lqr": 16}
    bar = capsys.readouterr().err
    assert "tune:" in bar and "32/32" in bar
