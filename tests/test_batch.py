"""The batched simulation against the scalar path (sim.simulate), and its executors."""

import math

import numpy as np
import pytest

from tdfh_rt import config
from tdfh_rt.sim import scalar as sim_mod
from tdfh_rt.sim.batch import ControllerSpec, RunSpec, simulate_batch
from tdfh_rt.sim.executors import LocalExecutor, chunks, make_executor, parse_executor, run_batches
from tdfh_rt.control.lqr import PAPER_K
from tdfh_rt.control.model import PlantParams, steady_input
from tdfh_rt.sim.plant import SimBench
from tdfh_rt.sim.scalar import simulate

KEYS = ("ise_theta", "ise_psi", "ise_theta_true", "ise_psi_true")
NO_QUANT = dict(config.REALISTIC, counts_per_rev=0)   # hold + rounding, lag, delay, noise; no encoder counts


def load(actuation=None, stops=None, extra=None):
    over = {}
    if actuation is not None:
        over["actuation"] = dict(actuation)
    if stops is not None:
        over["plant"] = {"stops": stops}
    if extra:
        over = config.deep_merge(over, extra)
    return config.load(None, "paper", over)


def assert_same(scalar, batch, tol=1e-9):
    assert scalar["diverged"] == batch["diverged"] is False
    for k in KEYS:
        assert batch[k] == pytest.approx(scalar[k], rel=tol, abs=1e-15), k
    assert abs(batch["final_theta"] - scalar["final_theta"]) < tol
    assert abs(batch["final_psi"] - scalar["final_psi"]) < tol
    assert batch["saturated_fraction"] == scalar["saturated_fraction"]
    assert batch["ticks"] == scalar["ticks"]


@pytest.mark.parametrize("avg", [1, 20], ids=["no-average", "average-20"])
@pytest.mark.parametrize("act,stops", [(None, None), (NO_QUANT, True), (NO_QUANT, False)],
                         ids=["paper-ideal", "realistic-no-quantization", "no-stops"])
def test_matches_the_scalar_path_for_ffc_and_lqr(act, stops, avg):
    """With the controllers' output average off and on (20 ticks, the ESC frame)."""
    cfg, scen = load(act, stops, {"ffc": {"output_average": avg}, "lqr": {"output_average": avg}})
    runs = [RunSpec(c, case=k, seed=7 + k) for c in ("ffc", "lqr-paper", "lqr") for k in (1, 2, 3, 5)]
    res = simulate_batch(cfg, scen, runs, duration=2.5)
    for r, b in zip(runs, res):
        s = simulate(cfg, scen, r.case, r.controller, seed=r.seed, duration=2.5)
        assert_same(s, b)
        assert b["controller"] == r.controller and b["case"] == r.case


def test_matches_across_a_reference_move_and_a_perturbed_config_plant():
    """Scenario times where the pitch reference moves (46-66 s), with a +20 % J / -20 % k plant;
    the tuned presets run with their output average."""
    cfg, scen = load(NO_QUANT, True, {"plant": {"J_theta": 0.09359 * 1.2, "k_pp": -0.5078 * 0.8}})
    scen = scen.model_copy(update={"theta": scen.theta.model_copy(
        update={"moves": [config.MoveConfig(t_i=0.5, t_f=2.5, to=0.2)]})})
    runs = [RunSpec(c, case=4, seed=1) for c in ("ffc", "lqr-paper", "ffc-tuned", "lqr-tuned")]
    for r, b in zip(runs, simulate_batch(cfg, scen, runs, duration=3.0)):
        assert_same(simulate(cfg, scen, 4, r.controller, seed=1, duration=3.0), b)


def test_matches_with_the_tilt_servo_slew_limit():
    if not hasattr(config.Config(), "servo"):
        pytest.skip("this config has no tilt servo section")
    cfg, scen = load(NO_QUANT, True, {"servo": {"slew": 8.0, "phi_max": 0.4}})
    runs = [RunSpec("ffc", case=3, seed=2), RunSpec("lqr-paper", case=3, seed=2)]
    for r, b in zip(runs, simulate_batch(cfg, scen, runs, duration=2.0)):
        assert_same(simulate(cfg, scen, 3, r.controller, seed=2, duration=2.0), b)


def test_a_run_with_its_own_plant_matches_the_scalar_loop_with_that_plant(monkeypatch):
    """RunSpec.plant changes the simulated plant only; the controller keeps the config's model."""
    cfg, scen = load(NO_QUANT, True)
    true = PlantParams().scaled(J_theta=1.25, B_psi=0.7, k_tt=0.8, k_tp=1.3)
    real = sim_mod.bench_from_config

    def bench(cfg_, scen_, seed=0):
        b = real(cfg_, scen_, seed=seed)
        a = cfg_.actuation
        return SimBench(true, cfg_.loop.period, scen_.theta0, scen_.psi0, stops=cfg_.plant.stops,
                        esc_hold=a.esc_hold, rotor_lag=a.rotor_lag, counts_per_rev=a.counts_per_rev,
                        noise_counts=a.noise_counts, input_delay=a.input_delay, seed=b.seed)

    monkeypatch.setattr(sim_mod, "bench_from_config", bench)
    for name in ("ffc", "lqr-paper"):
        s = simulate(cfg, scen, 3, name, seed=4, duration=2.0)
        b = simulate_batch(cfg, scen, [RunSpec(name, case=3, plant=true, seed=4)], duration=2.0)[0]
        assert_same(s, b)
    monkeypatch.undo()
    nominal = simulate(cfg, scen, 3, "ffc", seed=4, duration=2.0)
    assert nominal["ise_theta"] != pytest.approx(b["ise_theta"], rel=1e-6)  # the plant mattered


def test_quantization_on_agrees_up_to_rounding_boundaries():
    cfg, scen = load(config.REALISTIC, True)
    runs = [RunSpec(c, case=3, seed=5) for c in ("ffc", "lqr-paper")]
    for r, b in zip(runs, simulate_batch(cfg, scen, runs, duration=3.0)):
        s = simulate(cfg, scen, 3, r.controller, seed=5, duration=3.0)
        for k in KEYS:
            assert b[k] == pytest.approx(s[k], rel=1e-3), k


def test_controller_spec_equals_the_named_preset():
    cfg, scen = load(NO_QUANT, True)
    poles = [complex(a, b) for a, b in config.PITCH_POLES], [complex(a, b) for a, b in config.YAW_POLES]
    specs = [ControllerSpec("ffc", pitch=tuple(poles[0]), yaw=tuple(poles[1])),
             ControllerSpec("lqr", K=PAPER_K)]
    named = simulate_batch(cfg, scen, [RunSpec("ffc-paper", case=2), RunSpec("lqr-paper", case=2)],
                           duration=1.0)
    spec = simulate_batch(cfg, scen, [RunSpec(s, case=2) for s in specs], duration=1.0)
    for a, b in zip(named, spec):
        for k in KEYS:
            assert a[k] == b[k]


def test_effort_chatter_and_saturation_follow_their_definitions():
    """effort = T sum |U - u_ff(theta*)|^2, chatter = T sum |(U[k] - U[k-1]) / T|^2, from the scalar trace."""
    cfg, scen = load(NO_QUANT, True)
    T = cfg.loop.period
    for name in ("ffc", "lqr"):
        s = simulate(cfg, scen, 3, name, seed=3, duration=1.5, trace_every=1)
        tr = s["trace"]
        g1, g2 = steady_input(cfg.plant.params(), 0.0)
        u = np.array([tr.u_theta, tr.u_psi])
        ff = np.array([g1 * np.cos(tr.theta_ref), g2 * np.cos(tr.theta_ref)])
        effort = T * np.sum((u - ff) ** 2)
        du = np.diff(u, axis=1) / T
        chatter = T * np.sum(du ** 2)
        b = simulate_batch(cfg, scen, [RunSpec(name, case=3, seed=3)], duration=1.5)[0]
        assert b["effort"] == pytest.approx(effort, rel=1e-9)
        assert b["chatter"] == pytest.approx(chatter, rel=1e-9)
        assert b["saturated_fraction"] == s["saturated_fraction"]
    assert b["saturated_fraction"] > 0  # our LQR saturates in the first instants: the count is exercised


def test_runs_are_independent_of_the_batch_they_are_in():
    cfg, scen = load(config.REALISTIC, True)
    runs = [RunSpec(c, case=k, seed=k) for c in ("ffc", "lqr-paper") for k in (1, 3, 5)]
    together = simulate_batch(cfg, scen, runs, duration=1.0)
    alone = [simulate_batch(cfg, scen, [r], duration=1.0)[0] for r in runs[::2]]
    for a, b in zip(together[::2], alone):
        for k in KEYS + ("effort", "chatter", "final_theta"):
            assert a[k] == b[k]


def test_a_diverging_run_is_flagged_and_does_not_touch_the_others():
    cfg, scen = load(None, None)
    # negative yaw friction: psi' grows like exp(t B/J), past 1e6 rad within a few seconds
    bad = PlantParams(B_psi=-8.0)
    runs = [RunSpec("ffc", case=1), RunSpec("ffc", case=1, plant=bad), RunSpec("ffc", case=3)]
    res = simulate_batch(cfg, scen, runs, duration=4.0)
    assert res[1]["diverged"] and res[1]["final_psi"] is None and res[1]["ticks"] < 4000
    assert not res[0]["diverged"] and not res[2]["diverged"]
    ref = simulate_batch(cfg, scen, [runs[0], runs[2]], duration=4.0)
    assert res[0]["ise_psi"] == ref[0]["ise_psi"] and res[2]["ise_theta"] == ref[1]["ise_theta"]


def test_chunks_and_local_executors_give_the_same_results():
    assert chunks(list(range(7)), 3) == [[0, 1, 2], [3, 4, 5], [6]]
    with pytest.raises(ValueError):
        chunks([1], 0)
    cfg, scen = load(config.REALISTIC, True)
    runs = [RunSpec(c, case=k, seed=k) for c in ("ffc", "lqr-paper") for k in (2, 4)]
    with LocalExecutor(1) as one, LocalExecutor(2) as two:
        a = run_batches(one, cfg, scen, runs, chunk=3, duration=0.5)
        b = run_batches(two, cfg, scen, runs, chunk=3, duration=0.5)
    strip = [{k: v for k, v in r.items() if k != "wall_seconds"} for r in a]
    assert strip == [{k: v for k, v in r.items() if k != "wall_seconds"} for r in b]


@pytest.mark.parametrize("spec,needle", [
    ("dask://localhost", "dask://HOST:PORT"), ("dask://:8786", "dask://HOST:PORT"),
    ("dask://h:99999", "PORT in 1-65535"), ("spark://x:1", "allowed: local or dask"), ("", "allowed")])
def test_bad_executor_specs(spec, needle):
    with pytest.raises(ValueError, match=needle.replace("/", ".")):
        parse_executor(spec)


def test_executor_spec_parsing():
    assert parse_executor("local") == ("local", None)
    assert parse_executor("dask://127.0.0.1:8786") == ("dask", "tcp://127.0.0.1:8786")
    ex = make_executor("local", 1)
    assert ex.map(math.sqrt, [4.0, 9.0]) == [2.0, 3.0]


@pytest.mark.parametrize("avg", [1, 20])
def test_an_infinite_command_diverges_the_run_in_both_paths(avg):
    """An infinite pitch gain makes the command +-inf on the first pitch error: the output stage makes
    it NaN (not a saturated command), in the scalar controller and in the batch alike, and the run is
    flagged diverged, not flown at full throttle."""
    cfg, scen = load(None, None)
    K = np.array(PAPER_K, float)
    K[0, 0] = math.inf
    spec = ControllerSpec("lqr", K=tuple(map(tuple, K)), output_average=avg)
    batch = simulate_batch(cfg, scen, [RunSpec(spec, case=1)], duration=1.0)[0]
    ctrl = spec.build(cfg)
    ctrl.step(0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert math.isinf(ctrl.u_theta_raw) and math.isnan(ctrl.u_theta)
    assert batch["diverged"] and batch["final_theta"] is None
