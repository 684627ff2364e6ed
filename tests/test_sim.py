"""Closed-loop simulation: known steady states, ISE definitions, and the actuation effects."""

import math

import pytest

from tdfh_rt import config
from tdfh_rt.control.model import PlantParams, steady_input
from tdfh_rt.sim.scalar import simulate
from tdfh_rt.sim.plant import SimBench, pulse_us


@pytest.fixture(scope="module")
def paper():
    return config.load(None, "paper")


@pytest.mark.parametrize("ctrl", ["ffc", "lqr-paper", "lqr"])
def test_case1_tracks_to_the_known_steady_state(paper, ctrl):
    cfg, scen = paper
    r = simulate(cfg, scen, 1, ctrl, trace_every=1000)
    assert not r["diverged"]
    # at the end theta* = 0.2 and psi* = -0.3 have been held for 30+ s
    assert r["final_theta"] == pytest.approx(0.2, abs=2e-3)
    assert r["final_psi"] == pytest.approx(-0.3, abs=2e-3)
    u_ss = steady_input(PlantParams(), 0.2)
    tr = r["trace"]
    assert tr.u_theta[-1] == pytest.approx(u_ss[0], abs=2e-2)
    assert tr.u_psi[-1] == pytest.approx(u_ss[1], abs=2e-2)
    # ideal sensing: the measured error is the true error
    assert r["ise_theta"] == r["ise_theta_true"] and r["ise_psi"] == r["ise_psi_true"]
    # the cumulative ISE trace ends at the reported ISE (up to the last decimated point)
    assert tr.ise_theta[-1] <= r["ise_theta"] and tr.ise_theta[-1] > 0.9 * r["ise_theta"]


def test_ise_is_T_times_sum_of_squared_errors(paper):
    cfg, scen = paper
    r = simulate(cfg, scen, 1, "ffc", duration=0.003)
    # three ticks from rest at -0.9 with references -0.8 / -0.3: the first error is exact
    assert r["ticks"] == 3
    assert r["ise_theta"] > 3 * 1e-3 * 0.1 ** 2 * 0.9
    r1 = simulate(cfg, scen, 1, "ffc", duration=0.001)
    assert r1["ise_theta"] == pytest.approx(1e-3 * (-0.9 + 0.8) ** 2, rel=1e-12)
    assert r1["ise_psi"] == pytest.approx(1e-3 * 0.3 ** 2, rel=1e-12)


def test_paper_run_dips_below_the_stop_without_end_stops(paper):
    cfg, scen = paper
    # case 3 pushes the nose down to about -1.03 at t = 1.9 s; the stops are off in 'paper'
    r = simulate(cfg, scen, 3, "ffc", duration=4.0, trace_every=1)
    assert -1.04 < min(r["trace"].theta) < -1.01
    cfg2 = config.validate_config({"plant": {"stops": True}})
    r2 = simulate(cfg2, scen, 3, "ffc", duration=4.0, trace_every=1)
    assert min(r2["trace"].theta) >= -0.9


def test_deterministic_and_seeded(paper):
    _, scen = paper
    cfg = config.validate_config({"actuation": config.REALISTIC, "plant": {"stops": True}})
    a = simulate(cfg, scen, 3, "ffc", seed=1, duration=10.0)
    b = simulate(cfg, scen, 3, "ffc", seed=1, duration=10.0)
    c = simulate(cfg, scen, 3, "ffc", seed=2, duration=10.0)
    assert a["ise_theta"] == b["ise_theta"] and a["ise_psi"] == b["ise_psi"]
    assert a["ise_theta"] != c["ise_theta"]
    # with noise, the measured and true errors differ
    assert a["ise_theta"] != a["ise_theta_true"]


def test_pulse_mapping_edges():
    assert pulse_us(0.0) == 800 and pulse_us(-1.0) == 800 and pulse_us(float("nan")) == 800
    assert pulse_us(6.0) == 2000 and pulse_us(7.5) == 2000 and pulse_us(float("inf")) == 2000
    assert pulse_us(2.0731) == 1215  # round(800 + 414.62)
    assert pulse_us(0.0025) == 800 and pulse_us(0.0026) == 801


def test_esc_hold_delay_and_lag():
    p = PlantParams()
    b = SimBench(p, 1e-3, 0.0, 0.0, stops=False, esc_hold=True, input_delay=1, rotor_lag=0.05)
    seen = []
    for k in range(45):
        b.sense()
        b.actuate(1.0 + k * 0.01, 0.5, 0.0)
        seen.append((b.cmd1, b.esc1, b.pulse1, b.thrust1))
        b.advance()
    assert seen[0][0] == 0.0                      # one tick of delay
    assert seen[1][0] == pytest.approx(1.0)
    assert seen[0][2] == 800                     # ESC latched at k = 0 the (delayed) zero
    assert seen[19][2] == 800 and seen[20][2] == pulse_us(1.19)  # next frame at k = 20
    assert seen[39][1] == seen[21][1]            # held between frames
    assert seen[40][2] == pulse_us(1.39)
    beta = 1 - math.exp(-1e-3 / 0.05)
    assert seen[20][3] == pytest.approx(seen[19][3] + beta * (seen[20][1] - seen[19][3]))


def test_quantization_and_zero_at_stop():
    p = PlantParams()
    b = SimBench(p, 1e-3, -0.9, 0.0, stops=True, counts_per_rev=4096)
    b.plant.th = -0.9 + 1.6 * 2 * math.pi / 4096
    b.sense()
    assert b.th_m == pytest.approx(-0.9 + 2 * 2 * math.pi / 4096, abs=1e-15)


def _moving_scenario(scen):
    """The paper scenario with its moves (and a step) inside 3.6 s, so a short run
    crosses every branch of the reference: hold, move, step, hold after."""
    return config.ScenarioConfig.model_validate({
        "name": "short-moves", "duration": 3.6, "theta0": scen.theta0, "psi0": scen.psi0,
        "theta": {"initial": -0.8, "moves": [{"t_i": 0.5, "t_f": 2.0, "to": 0.1},
                                              {"t_i": 3.0, "t_f": 3.0, "to": 0.15}]},
        "psi": {"initial": -0.3, "moves": [{"t_i": 1.0, "t_f": 3.4, "to": 0.4}]}})


@pytest.mark.parametrize("overrides", [
    {},
    {"plant": {"stops": True}, "actuation": {"rotor_lag": 0.05}},
    {"ffc": {"phi_known": True}, "servo": {"slew": 2.0}, "lqr": {"gravity_ff": "trim"}},
], ids=["paper", "stops-lag", "phi-known-slew-trim"])
def test_fused_kernel_equals_the_object_loop_bit_for_bit(overrides):
    """tdfh_rt.sim.kernel is the same arithmetic as the daemon's objects: every figure of the run
    (ISE measured and true, saturation, final state) is equal as floats to the reference loop."""
    from tdfh_rt.sim import kernel as simkernel
    cfg, scen = config.load(None, "paper", overrides)
    scen = _moving_scenario(scen)
    many = not overrides     # every controller on the paper config (and two cases), three on the rest
    for ctrl in ("ffc", "lqr-paper", "lqr") + (("ffc-tuned", "lqr-tuned") if many else ()):
        for case in (2, 5) if many and ctrl == "ffc" else (5,):
            fused = simulate(cfg, scen, case, ctrl)
            ref = simulate(cfg, scen, case, ctrl, kernel="reference")
            fused.pop("wall_seconds")
            ref.pop("wall_seconds")
            assert ref.pop("kernel") == "loop" and fused.pop("kernel") in ("c", "python", "loop")
            assert fused == ref, (ctrl, case)
    # the kernel really ran (not a fallback to the object loop) for the plain controllers
    from tdfh_rt.controllers import make_controller
    from tdfh_rt.control.reference import scenario_references as references
    from tdfh_rt.sim.plant import bench_from_config
    th, ps = references(scen)
    assert simkernel.supported(make_controller("ffc", cfg), bench_from_config(cfg, scen), th, ps)


@pytest.mark.parametrize("ctrl", ["ffc", "lqr-paper"])
def test_fused_kernel_traces_what_the_daemons_loop_records(ctrl):
    """``sim --plot`` runs the fused kernel too: its trace (every 7th tick: time, true angles,
    references, commands, phi, cumulative ISE) is equal as floats to the one the reference path takes
    from the loop's records, and the run's figures are unchanged by tracing."""
    cfg, scen = config.load(None, "paper")
    scen = _moving_scenario(scen)
    fused = simulate(cfg, scen, 5, ctrl, trace_every=7)
    ref = simulate(cfg, scen, 5, ctrl, trace_every=7, kernel="reference")
    plain = simulate(cfg, scen, 5, ctrl)
    for r in (fused, ref, plain):
        r.pop("wall_seconds"), r.pop("kernel")
    assert len(fused["trace"].t) == math.ceil(3600 / 7)
    assert fused["trace"] == ref["trace"]
    fused.pop("trace"), ref.pop("trace")
    assert fused == ref == plain


@pytest.mark.parametrize("ctrl", ["ffc", "lqr", "lqr-paper"])
def test_fused_kernel_equals_the_loop_with_the_realistic_actuation_set(ctrl):
    """Noise, quantization, ESC hold, delay and rotor lag: the kernel lets the bench sense and actuate
    and inlines the rest; every figure, the trace included, equals the daemon's loop as floats."""
    from tdfh_rt.sim import kernel as simkernel
    from tdfh_rt.controllers import make_controller
    from tdfh_rt.control.reference import scenario_references as references
    from tdfh_rt.sim.plant import bench_from_config
    cfg, scen = config.load(None, "paper", {"actuation": dict(config.REALISTIC), "plant": {"stops": True}})
    scen = _moving_scenario(scen)
    th, ps = references(scen)
    assert simkernel.supported(make_controller(ctrl, cfg), bench_from_config(cfg, scen), th, ps)
    for seed in (0, 3):
        fused = simulate(cfg, scen, 5, ctrl, seed=seed, trace_every=5)
        ref = simulate(cfg, scen, 5, ctrl, seed=seed, trace_every=5, kernel="reference")
        fused.pop("wall_seconds"), ref.pop("wall_seconds")
        assert (fused.pop("kernel"), ref.pop("kernel")) == ("python", "loop")  # C: ideal bench only
        assert fused["ise_theta"] != fused["ise_theta_true"]     # the sensing really is not ideal
        assert fused["trace"] == ref["trace"], (ctrl, seed)
        fused.pop("trace"), ref.pop("trace")
        assert fused == ref, (ctrl, seed)


def test_fused_kernel_falls_back_where_it_does_not_reproduce(paper):
    """The output average runs the loop-based reference."""
    from tdfh_rt.sim import kernel as simkernel
    from tdfh_rt.controllers import make_controller
    from tdfh_rt.control.reference import scenario_references as references
    from tdfh_rt.sim.plant import bench_from_config
    cfg, scen = config.load(None, "paper", {"actuation": dict(config.REALISTIC), "plant": {"stops": True}})
    th, ps = references(scen)
    cfg, scen = config.load(None, "paper", {"ffc": {"output_average": 20}})
    assert not simkernel.supported(make_controller("ffc", cfg), bench_from_config(cfg, scen), th, ps)
    a = simulate(cfg, scen, 3, "ffc", duration=0.5)
    b = simulate(cfg, scen, 3, "ffc", duration=0.5, kernel="reference")
    a.pop("wall_seconds"), b.pop("wall_seconds")
    assert a.pop("kernel") == b.pop("kernel") == "loop"
    assert a == b
    with pytest.raises(ValueError, match="kernel"):
        simulate(cfg, scen, 3, "ffc", duration=0.01, kernel="numba")


def test_the_table_compares_with_table_4_only_over_its_150_s():
    """``sim``'s table puts the paper's Table 4 beside our ISE only for full-length runs of the
    paper scenario: an ISE over 10 s next to one over 150 s would read as a 20x better controller."""
    from tdfh_rt.sim.table import format_table

    def runs(seconds):
        return [{"case": 1, "controller": c, "ise_theta": 0.01, "ise_psi": 0.1, "sim_seconds": seconds,
                 "wall_seconds": 0.1, "kernel": "c"} for c in ("ffc", "lqr-paper")]
    full = format_table(runs(150.0), "paper", "ideal", 0)
    assert "(ours | paper Table 4)" in full and "0.01 | 0.004" in full and "0.01 | 0.14" in full
    short = format_table(runs(10.0), "paper", "ideal", 0)
    assert "not compared with Table 4, whose runs are 150 s long" in short and " | " not in short
    other = format_table(runs(150.0), "paper-yaw-move", "ideal", 0)
    assert " | " not in other and "Table 4" not in other
    assert full.startswith("ISE of the measured angles")
