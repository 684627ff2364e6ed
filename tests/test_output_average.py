"""The controllers' output stage: clamp, then the moving average of the last N commands (the host-side
anti-alias filter for the ESC's 50 Hz latch), in the scalar controllers, the batched loop, the
linearized tick model, the config, the daemon's log and replay --verify."""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from support import nonlinear_vs_linear
from tdfh_rt import config as C
from tdfh_rt.sim import plant as simplant
from tdfh_rt.sim.batch import ControllerSpec, RunSpec, simulate_batch
from tdfh_rt.controllers import make_controller
from tdfh_rt.control.ffc import FFC, AxisDesign
from tdfh_rt.control.lqr import LQR, PAPER_K
from tdfh_rt.design.margins import Timing, loop_margins, spectral_radius, tick_model
from tdfh_rt.control.model import PlantParams, steady_input
from tdfh_rt.sim.scalar import simulate

T = 1e-3
P = PlantParams()
AVG = {"ffc": {"output_average": 20}, "lqr": {"output_average": 20}}


def tdfh(*args, timeout=300, env=None):
    return subprocess.run([sys.executable, "-m", "tdfh_rt", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)


class _Fixed(FFC):
    """An FFC whose inversion output is forced: exercises the output stage alone."""

    def feed(self, u1, u2):
        self.u_theta_raw = u1
        self.u_psi_raw = u2
        self._output(u1, u2)


def _stage(n, lo=0.0, hi=6.0):
    d = AxisDesign.from_poles([complex(a, b) for a, b in C.PITCH_POLES], T)
    return _Fixed(P, d, d, u_min=lo, u_max=hi, output_average=n)


# ------------------------------------------------------------------------------- the scalar stage

def test_output_is_the_mean_of_the_last_n_clamped_commands_from_a_cleared_ring():
    rng = np.random.default_rng(1)
    u = rng.uniform(-2.0, 8.0, size=(3000, 2))
    c = _stage(20)
    clamped = np.clip(u, 0.0, 6.0)
    hist = np.vstack([np.zeros((19, 2)), clamped])      # the ring starts at the zero command
    for k in range(len(u)):
        c.feed(*u[k])
        want = hist[k:k + 20].mean(axis=0)
        assert c.u_theta == pytest.approx(want[0], abs=1e-13)
        assert c.u_psi == pytest.approx(want[1], abs=1e-13)
        assert 0.0 <= c.u_theta <= 6.0 and 0.0 <= c.u_psi <= 6.0
        assert c.u_theta_raw == u[k, 0]                  # the raw command is left unsaturated


def test_n_1_is_the_plain_clamp():
    c = _stage(1)
    for a, b in ((-1.0, 7.0), (2.5, 3.25), (6.0, 0.0)):
        c.feed(a, b)
        assert (c.u_theta, c.u_psi) == (min(max(a, 0.0), 6.0), min(max(b, 0.0), 6.0))


@pytest.mark.parametrize("n", [1, 20])
def test_an_infinite_or_nan_raw_command_trips_instead_of_saturating(n):
    """A clamp would turn +-inf into u_max/u_min, a valid-looking command: the stage makes it NaN, and
    the supervisor trips 'non-finite controller output'."""
    from tdfh_rt.rt.supervisor import ACTIVE, Supervisor
    for bad in (float("inf"), float("-inf"), float("nan")):
        c = _stage(n)
        c.feed(3.0, 3.0)
        assert c.u_theta == c.u_theta                    # finite in, finite out
        c.feed(bad, 3.0)
        assert math.isnan(c.u_theta) and not math.isnan(c.u_psi)
        c.feed(3.0, bad)
        assert math.isnan(c.u_psi)
        s = Supervisor(T, arm_time=0.0)
        s.arm(0)
        s.advance_arming(1)
        assert s.state == ACTIVE
        s.check_output(2, c.u_theta, c.u_psi)
        assert s.reason == "non-finite controller output"
        c.reset()
        c.feed(3.0, 3.0)                                 # a re-arm starts from a cleared ring
        assert c.u_theta == pytest.approx(3.0 / n) and c.u_psi == pytest.approx(3.0 / n)


def test_running_sum_does_not_drift_and_is_deterministic():
    """2e5 ticks of values spanning 12 decades: the periodic exact recompute keeps the running sum
    equal to the exact mean of the window; two instances give the same bits."""
    rng = np.random.default_rng(2)
    a, b = _stage(20), _stage(20)
    win = []
    for k in range(200_000):
        x = float(rng.uniform(0, 6) * 10.0 ** rng.integers(-12, 0))
        a.feed(x, 6.0 - x)
        b.feed(x, 6.0 - x)
        win.append(x)
        assert a.u_theta == b.u_theta and a.u_psi == b.u_psi
    assert a.u_theta == pytest.approx(math.fsum(win[-20:]) / 20, rel=1e-12)
    assert a.u_psi == pytest.approx(math.fsum(6.0 - x for x in win[-20:]) / 20, rel=1e-12)


def test_boxcar_has_its_zeros_at_every_multiple_of_the_esc_rate():
    """N = 20 at 1 kHz: a command ripple at 50, 100, 150 Hz (any phase) is removed exactly, so the
    value the ESC latches is the frame's mean; a 25 Hz ripple passes with |H| = |sin(pi f N T) /
    (N sin(pi f T))|."""
    for f, gain in ((50.0, 0.0), (100.0, 0.0), (150.0, 0.0), (25.0, None)):
        c = _stage(20)
        out = []
        for k in range(400):
            c.feed(3.0 + 0.5 * math.sin(2 * math.pi * f * k * T + 0.3), 3.0)
            out.append(c.u_theta - 3.0)
        tail = np.array(out[40:])              # 360 ticks: a whole number of 25 Hz periods
        if gain == 0.0:
            assert np.abs(tail).max() < 1e-12
        else:
            h = abs(math.sin(math.pi * f * 20 * T) / (20 * math.sin(math.pi * f * T)))
            amplitude = math.sqrt(2.0 * np.mean(tail ** 2))
            assert amplitude == pytest.approx(0.5 * h, rel=1e-9)


def test_reset_clears_the_average_and_the_window():
    for ctrl in (make_controller("ffc-tuned", C.Config()), make_controller("lqr-tuned", C.Config())):
        assert ctrl.output_average == 20
        for _ in range(37):
            ctrl.step(-0.85, 0.1, -0.8, 0, 0, -0.3, 0, 0, 0.0)
        first = []
        ctrl.reset()
        assert (ctrl.u_theta, ctrl.u_psi) == (0.0, 0.0)
        for _ in range(45):
            ctrl.step(-0.85, 0.1, -0.8, 0, 0, -0.3, 0, 0, 0.0)
            first.append((ctrl.u_theta, ctrl.u_psi))
        fresh = make_controller(ctrl.name, C.Config())
        again = []
        for _ in range(45):
            fresh.step(-0.85, 0.1, -0.8, 0, 0, -0.3, 0, 0, 0.0)
            again.append((fresh.u_theta, fresh.u_psi))
        assert first == again


def test_bad_lengths_are_refused():
    d = AxisDesign.from_poles([complex(a, b) for a, b in C.PITCH_POLES], T)
    for bad in (0, -3, 101, 2.0, True):
        with pytest.raises(ValueError, match="output_average"):
            FFC(P, d, d, output_average=bad)
        with pytest.raises(ValueError, match="output_average"):
            LQR(P, PAPER_K, T, output_average=bad)


# ------------------------------------------------------------------------------- config and CLI

@pytest.mark.parametrize("value,needle", [(0, ">= 1"), (101, "<= 100"), (2.5, "valid integer"),
                                          ("20", "valid integer")])
def test_config_names_the_field_and_the_allowed_values(value, needle):
    for section in ("ffc", "lqr"):
        with pytest.raises(C.ConfigError) as e:
            C.validate_config({section: {"output_average": value}})
        text = "\n".join(e.value.errors)
        assert f"{section}.output_average" in text and needle in text


def test_defaults_keep_the_paper_controllers_unfiltered():
    cfg = C.Config()
    assert cfg.ffc.output_average == 1 and cfg.lqr.output_average == 1
    for name in ("ffc", "ffc-paper", "lqr", "lqr-paper"):
        assert make_controller(name, cfg).output_average == 1
    cfg20 = C.validate_config(AVG)
    for name in ("ffc", "ffc-paper", "lqr", "lqr-paper"):
        assert make_controller(name, cfg20).output_average == 20


@pytest.mark.slow  # a real process run, seconds: the full suite's, not the fast path's
def test_bad_value_on_the_command_line_exits_2_without_a_traceback(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[ffc]\noutput_average = 0\n")
    for args in (("check-config", str(bad)),
                 ("sim", "--config", str(bad), "--case", "1", "--duration", "0.1", "--no-progress")):
        r = tdfh(*args)
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        assert "ffc.output_average" in r.stdout + r.stderr
        assert "Traceback" not in r.stderr
    r = tdfh("tune", "--output-average", "0", "--no-progress")
    assert r.returncode == 2 and "--output-average: 0" in r.stderr and "Traceback" not in r.stderr


# ------------------------------------------------------------------------------- batched path

@pytest.mark.parametrize("act", [None, dict(C.REALISTIC, counts_per_rev=0)], ids=["ideal", "realistic"])
def test_batch_agrees_with_the_scalar_path_with_the_filter_on(act):
    over = dict(AVG)
    if act is not None:
        over = C.deep_merge(over, {"actuation": act, "plant": {"stops": True}})
    cfg, scen = C.load(None, "paper", over)
    runs = [RunSpec(c, case=k, seed=3 + k) for c in ("ffc", "lqr-paper", "ffc-tuned", "lqr-tuned")
            for k in (1, 2, 3)]
    for r, b in zip(runs, simulate_batch(cfg, scen, runs, duration=2.5)):
        s = simulate(cfg, scen, r.case, r.controller, seed=r.seed, duration=2.5)
        for key in ("ise_theta", "ise_psi", "ise_theta_true", "ise_psi_true"):
            assert b[key] == pytest.approx(s[key], rel=1e-9, abs=1e-15), (r.controller, key)
        assert abs(b["final_theta"] - s["final_theta"]) < 1e-9
        assert b["saturated_fraction"] == s["saturated_fraction"]


def test_batch_groups_runs_with_different_lengths_and_matches_each():
    cfg, scen = C.load(None, "paper", {"actuation": dict(C.REALISTIC, counts_per_rev=0)})
    poles = tuple(complex(a, b) for a, b in C.PITCH_POLES)
    yaw = tuple(complex(a, b) for a, b in C.YAW_POLES)
    specs = [ControllerSpec("ffc", name=f"n{n}", pitch=poles, yaw=yaw, output_average=n) for n in (1, 5, 20)]
    runs = [RunSpec(s, case=3, seed=1) for s in specs]
    res = simulate_batch(cfg, scen, runs, duration=1.5)
    assert len({r["ise_theta_true"] for r in res}) == 3
    for s, b in zip(specs, res):
        over = {"actuation": dict(C.REALISTIC, counts_per_rev=0), "ffc": {"output_average": s.output_average}}
        cfg_n, _ = C.load(None, "paper", over)
        ref = simulate(cfg_n, scen, 3, "ffc-paper", seed=1, duration=1.5)
        assert b["ise_theta_true"] == pytest.approx(ref["ise_theta_true"], rel=1e-9)


def test_effort_and_chatter_are_of_the_command_sent():
    cfg, scen = C.load(None, "paper", C.deep_merge(AVG, {"actuation": dict(C.REALISTIC, counts_per_rev=0)}))
    s = simulate(cfg, scen, 3, "ffc", seed=3, duration=1.5, trace_every=1)
    tr = s["trace"]
    g1, g2 = steady_input(cfg.plant.params(), 0.0)
    u = np.array([tr.u_theta, tr.u_psi])
    ff = np.array([g1 * np.cos(tr.theta_ref), g2 * np.cos(tr.theta_ref)])
    b = simulate_batch(cfg, scen, [RunSpec("ffc", case=3, seed=3)], duration=1.5)[0]
    assert b["effort"] == pytest.approx(T * np.sum((u - ff) ** 2), rel=1e-9)
    assert b["chatter"] == pytest.approx(T * np.sum((np.diff(u, axis=1) / T) ** 2), rel=1e-9)


# ------------------------------------------------------------------------------- linear model

def _nonlinear_vs_linear(name, dx, th_r=0.2, ticks=3000):
    """Scalar bench + controller with the filter on, from a perturbed equilibrium, against the tick
    model (ESC rounding off); the ring starts at the equilibrium command."""
    err, _, tm = nonlinear_vs_linear(name, dx, th_r=th_r, ticks=ticks, config=AVG)
    n = 20
    assert tm.n == 4 + 2 + tm.n_ctrl + 2 * (n - 1) + 2 + 2
    return err


@pytest.mark.parametrize("name", ["ffc", "lqr-paper", "ffc-tuned", "lqr-tuned"])
def test_tick_model_with_the_filter_is_the_linearization_of_the_simulated_loop(monkeypatch, name):
    """From 2 / 4 mrad (the tuned FFC's fast pitch pole, 142 rad/s, saturates the rotors from 10 mrad),
    within 2e-6 rad over 3 s, and the mismatch is second order in the perturbation."""
    monkeypatch.setattr(simplant, "pulse_us", lambda u: 800 + 200 * min(max(u, 0.0), 6.0))
    e1 = _nonlinear_vs_linear(name, (0.002, 0.004))
    e2 = _nonlinear_vs_linear(name, (0.001, 0.002))
    assert e1 < 2e-6
    assert e2 < e1 / 3


def test_spectral_radius_drops_only_exactly_zero_columns():
    cfg = C.validate_config({"actuation": C.REALISTIC, "ffc": {"output_average": 25}})
    timing = Timing.from_config(cfg)
    tm = tick_model(make_controller("ffc", cfg), [P, P.scaled(k_tt=0.8)], timing, 0.2, 0.3)
    M = tm.monodromy()
    full = np.abs(np.linalg.eigvals(M)).max(axis=-1)
    assert np.allclose(spectral_radius(M), full, rtol=1e-12, atol=0)
    rng = np.random.default_rng(0)
    A = rng.normal(size=(3, 6, 6))
    A[:, :, 2] = 0.0
    assert np.allclose(spectral_radius(A), np.abs(np.linalg.eigvals(A)).max(axis=-1), rtol=1e-12)


def test_the_filter_costs_the_phase_of_its_mean_delay():
    """A boxcar of N taps delays by (N - 1) T / 2: at the U_theta crossover w_c it costs
    w_c (N - 1) T / 2 of phase margin (plus a little more from the gain change it makes)."""
    from tdfh_rt.controllers import tuned_preset
    cfg = C.validate_config({"actuation": C.REALISTIC})
    timing = Timing.from_config(cfg)
    pre = tuned_preset().ffc
    pitch, yaw = tuple(pre.pitch.pole_list()), tuple(pre.yaw.pole_list())
    off, on = (loop_margins(ControllerSpec("ffc", pitch=pitch, yaw=yaw, output_average=n).build(cfg),
                            P, timing, thetas=(-0.8,)) for n in (1, 20))
    ch_off = off["points"][0]["channels"][0]
    ch_on = on["points"][0]["channels"][0]
    loss = ch_off["pm_deg"] - ch_on["pm_deg"]
    expect = math.degrees(ch_off["w_c"] * 19 * T / 2)
    assert loss == pytest.approx(expect, rel=0.15)


# ------------------------------------------------------------------------------- daemon, log, replay

@pytest.mark.slow  # a real process run, seconds: the full suite's, not the fast path's
def test_daemon_log_replays_bit_for_bit_with_the_filter_and_flags_saturation_from_raw(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("INVOCATION_ID", "NOTIFY_SOCKET")}
    path = tmp_path / "run.mcap"
    r = tdfh("run", "--lockstep", "--case", "2", "--duration", "3", "--controller", "ffc-tuned",
             "--log", str(path), "--json", "--ctl-socket", str(tmp_path / "s.sock"), env=env)
    assert r.returncode in (0, 3), r.stderr
    out = json.loads(r.stdout)
    sim_cfg, scen = C.load(None, "paper", {"actuation": C.REALISTIC})
    v = tdfh("replay", str(path), "--verify")
    assert v.returncode == 0, v.stdout + v.stderr
    assert "ffc-tuned reproduced bit for bit" in v.stdout
    from tdfh_rt.logs import reader as replay
    log = replay.load(path)
    active = [d for d in log.ticks if d["state"] == 2]
    assert len(active) == 3000
    for d in active:
        sat = not (0.0 <= d["u_theta_raw"] <= 6.0) or not (0.0 <= d["u_psi_raw"] <= 6.0)
        assert bool(d["flags"] & 48) == sat
    # the command sent is the mean of the last 20 clamped commands (zeros before the first ACTIVE tick)
    clamp = np.clip([[d["u_theta_raw"], d["u_psi_raw"]] for d in active], 0.0, 6.0)
    hist = np.vstack([np.zeros((19, 2)), clamp])
    for k in (0, 5, 19, 20, 777, 2999):
        want = hist[k:k + 20].mean(axis=0)
        assert active[k]["u_theta"] == pytest.approx(want[0], abs=1e-12)
        assert active[k]["u_psi"] == pytest.approx(want[1], abs=1e-12)
    assert out["ticks"] >= 3000 and sim_cfg is not None and scen is not None


class _Rec(dict):
    """A logged tick as replay reads it: export_states writes attributes, import_states reads keys."""

    def __setattr__(self, key, value):
        self[key] = value


@pytest.mark.parametrize("name", ["ffc", "lqr"])
@pytest.mark.parametrize("n", [1, 20])
def test_resume_from_a_logged_tick_at_a_wrap_goes_on_bit_for_bit(name, n):
    """replay --verify across a lost record: a controller resumed from one logged tick (its exported
    states, its commands, the raw commands of the last N steps, the ring taken as just wrapped) steps
    on exactly as the one that ran; resumed off the wrap it does not (the phase matters)."""
    cfg, _ = C.load(None, "paper", {name: {"output_average": n}})
    rng = np.random.default_rng(3)
    ref = make_controller(name, cfg)
    ref.reset()
    inputs = [(0.05 * math.sin(2e-3 * k) + 1e-4 * rng.standard_normal(), 0.05 * math.cos(3e-3 * k),
               0.04, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0) for k in range(5 * 20 + 60)]
    raws, ticks = [], []
    for x in inputs:
        ref.step(*x)
        d = _Rec(theta=x[0], psi=x[1], u_theta=ref.u_theta, u_psi=ref.u_psi,
                 u_theta_raw=ref.u_theta_raw, u_psi_raw=ref.u_psi_raw)
        ref.export_states(d)
        raws.append((ref.u_theta_raw, ref.u_psi_raw))
        ticks.append(d)
    assert all(cfg.saturation.u_min < u < cfg.saturation.u_max for r in raws for u in r)  # no clamp hides a phase
    for w, should_match in ((5 * 20 - 1, True), (5 * 20 + 6, n == 1)):   # a wrap, then off it
        resumed = make_controller(name, cfg)
        resumed.resume(ticks[w], raws[w - n + 1:w + 1])
        outs = []
        for x, d in zip(inputs[w + 1:], ticks[w + 1:]):
            resumed.step(*x)
            outs.append((resumed.u_theta, resumed.u_psi, resumed.u_theta_raw, resumed.u_psi_raw)
                        == (d["u_theta"], d["u_psi"], d["u_theta_raw"], d["u_psi_raw"]))
        assert all(outs) == should_match, (w, outs.count(False))
