"""The control loop in lockstep against the simulated plant: identity with `tdfh-rt sim`, every
failsafe trigger through the real loop (the sim backend's fault switches), overruns on an injected
clock, re-arming, and the modes."""


import pytest

from support import ScriptMailbox
from tdfh_rt import config
from tdfh_rt.control.actuation import servo_from_config
from tdfh_rt.backends import BackendURLError, open_backend, parse_url
from tdfh_rt.backends.base import Backend
from tdfh_rt.control.base import Controller
from tdfh_rt.controllers import loop_settings, make_controller
from tdfh_rt.control.disturbance import phi_case
from tdfh_rt.rt.loop import Loop
from tdfh_rt.ipc import ARM, DISARM, MODE, STOP, RecordRing, TickRecord
from tdfh_rt.sim.scalar import simulate
from tdfh_rt.rt.supervisor import supervisor_from_config
from tdfh_rt.rt.timing import SimClock


def make_loop(cfg, scen, *, url="sim://", case=1, ctrl="ffc", seed=0, clock=None, ring=None, **kw):
    backend = open_backend(url, cfg, scen, seed=seed)
    controller = make_controller(ctrl, cfg)
    loop = Loop(settings=loop_settings(cfg), scenario=scen, controller=controller, backend=backend,
                supervisor=supervisor_from_config(cfg), servo=servo_from_config(cfg),
                phi_of=phi_case(case), clock=clock or SimClock(), ring=ring,
                record=TickRecord() if ring is not None else None, **kw)
    return loop, backend, controller


def records(ring):
    return ring.pop_into()


@pytest.fixture
def ring():
    r = RecordRing.create(capacity=1 << 14)
    yield r
    r.close()
    r.unlink()


@pytest.mark.parametrize("actuation,case,ctrl", [("ideal", 2, "ffc"), ("realistic", 3, "ffc"),
                                                 ("realistic", 5, "lqr-paper"), ("ideal", 4, "lqr")])
def test_lockstep_is_bit_identical_to_sim(actuation, case, ctrl):
    over = {"actuation": dict(config.REALISTIC), "plant": {"stops": True}} if actuation == "realistic" else {}
    cfg, scen = config.load(None, "paper", over)
    ref = simulate(cfg, scen, case, ctrl, seed=7, duration=20.0)
    loop, _, _ = make_loop(cfg, scen, case=case, ctrl=ctrl, seed=7, duration=20.0, auto_arm=True)
    out = loop.run()
    for key in ("ise_theta", "ise_psi", "ise_theta_true", "ise_psi_true", "saturated_fraction"):
        assert out[key] == ref[key], key
    assert out["final_state"] == "DISARMED" and out["completed"]
    assert out["active_ticks"] == 20000
    # arming held the zero command for 2 s before ACTIVE
    assert [e["kind"] for e in out["events"]] == ["state", "state", "complete", "state"]
    assert out["events"][1] == {"t": 2.0, "t_scenario": 0.0, "kind": "state", "detail": "ACTIVE"}
    assert out["events"][0] == {"t": 0.0, "t_scenario": None, "phase": "disarmed", "kind": "state",
                                "detail": "ARMING"}
    assert out["events"][2]["t_scenario"] == 20.0 and out["events"][2]["t"] == 22.0


@pytest.mark.parametrize("fault,reason", [
    ("stale", "stale sample"), ("nan", "non-finite sample"), ("invalid", "invalid sample"),
    ("estop", "MCU e-stop"), ("watchdog", "MCU watchdog"), ("error", "backend error"),
    ("jump", "theta rate too high"), ("range", "theta out of range"),
])
def test_each_trigger_latches_failsafe_and_zeroes_the_outputs(fault, reason, ring):
    cfg, scen = config.load(None, "paper", {"plant": {"stops": True}})
    loop, backend, _ = make_loop(cfg, scen, url=f"sim://?fault={fault}@1.0", ring=ring, duration=5.0,
                                 auto_arm=True)
    out = loop.run()
    assert out["final_state"] == "FAILSAFE" and out["failsafe_reason"] == reason
    fs = [e for e in out["events"] if e["kind"] == "failsafe"]
    assert len(fs) == 1 and fs[0]["detail"].startswith(reason)
    t_trip = fs[0]["t"]
    assert 2.0 + 1.0 <= t_trip <= 2.0 + 1.05 + (0.03 if fault == "stale" else 0.0)
    recs = records(ring)
    names = __import__("tdfh_rt.ipc.layout", fromlist=["FIELD_NAMES"]).FIELD_NAMES
    i_state, i_mr, i_tr, i_sv = (names.index(n) for n in ("state", "pulse_mr", "pulse_tr", "pulse_servo"))
    after = [r for r in recs if r[i_state] == 3]
    assert after, "records after the trip"
    assert all(r[i_mr] == 800 and r[i_tr] == 800 and r[i_sv] == 1500 for r in after)
    before = [r for r in recs if r[i_state] == 2]
    assert any(r[i_mr] > 800 for r in before)
    # the plant really got the zero command (the latched failsafe lingers 0.5 s)
    assert backend.bench.cmd1 == 0.0 and backend.bench.cmd2 == 0.0
    # the failsafe lingered for failsafe_linger before the non-service run ended
    assert out["ticks"] * 1e-3 == pytest.approx(t_trip + 0.5, abs=0.01)


def test_the_sim_error_fault_raises_once_then_the_sample_goes_stale():
    from tdfh_rt.backends.base import BackendError, Command
    from tdfh_rt.rt.supervisor import ACTIVE
    cfg, scen = config.load(None, "paper")
    b = open_backend("sim://?fault=error@0.003", cfg, scen)
    b.on_state(ACTIVE)
    cmd = Command()
    cmd.active = True
    raised = []
    for k in range(10):
        try:
            s = b.read()
        except BackendError as e:
            raised.append((k, str(e)))
            s = b.sample
        if k == 2:
            last_fresh = (s.seq, s.arrival_ns, s.theta)
        b.write(cmd)
    assert raised == [(3, "injected backend fault")]
    assert (s.seq, s.arrival_ns, s.theta) == last_fresh     # nothing new after the failure


class LateClock(SimClock):
    """A simulated clock that wakes 1.5 periods late for the ticks in a window."""

    def __init__(self, start_ns, n_late):
        super().__init__()
        self.start = start_ns
        self.n_late = n_late

    def sleep_until(self, deadline_ns):
        if self.start <= deadline_ns and self.n_late > 0:
            self.n_late -= 1
            deadline_ns += 1_500_000
        return super().sleep_until(deadline_ns)


def test_overruns_are_counted_and_a_streak_trips():
    cfg, scen = config.load(None, "paper", {"plant": {"stops": True}})
    loop, _, _ = make_loop(cfg, scen, clock=LateClock(3_000_000_000, 5), duration=4.0, auto_arm=True)
    out = loop.run()
    assert out["overruns"] == 5 and out["final_state"] == "DISARMED"  # 5 < 10: no trip
    assert out["loop"]["missed_gt_1ms"] == 5
    loop, _, _ = make_loop(cfg, scen, clock=LateClock(3_000_000_000, 12), duration=4.0, auto_arm=True)
    out = loop.run()
    assert out["overruns"] >= 10 and out["failsafe_reason"] == "overrun streak"


class NaNController(Controller):
    """Wraps a real controller and turns its output to NaN after n steps."""

    def __init__(self, inner, n):
        self.inner, self.n = inner, n
        self.u_theta = self.u_psi = self.u_theta_raw = self.u_psi_raw = 0.0

    def reset(self):
        self.inner.reset()

    def step(self, *args):
        self.inner.step(*args)
        self.n -= 1
        bad = float("nan") if self.n < 0 else 0.0
        self.u_theta = self.inner.u_theta + bad
        self.u_psi = self.inner.u_psi
        self.u_theta_raw, self.u_psi_raw = self.inner.u_theta_raw, self.inner.u_psi_raw


def test_nonfinite_controller_output_trips():
    cfg, scen = config.load(None, "paper", {"plant": {"stops": True}})
    loop, backend, ctrl = make_loop(cfg, scen, duration=3.0, auto_arm=True)
    loop.ctrl = NaNController(ctrl, 100)
    out = loop.run()
    assert out["failsafe_reason"] == "non-finite controller output"
    assert backend.bench.cmd1 == 0.0


def test_stop_flag_trips_operator_stop():
    cfg, scen = config.load(None, "paper", {"plant": {"stops": True}})
    mb = ScriptMailbox({2500: (STOP, 0, 0.0, 0.0)})
    loop, _, _ = make_loop(cfg, scen, mailbox=mb, duration=10.0, auto_arm=True)
    out = loop.run()
    assert out["final_state"] == "FAILSAFE" and out["failsafe_reason"] == "operator stop"
    assert out["ticks"] == 2501 and mb.acks == [(2500, 0, 0)]


def test_a_signal_in_the_middle_of_an_active_tick_still_latches_operator_stop():
    """SIGTERM/SIGINT set the stop flag from a signal handler, which runs between any two bytecodes:
    a flag set after the tick's stop check (here: during the controller's step) must latch FAILSAFE
    (operator stop) on the next tick, not end the loop in ACTIVE (seen under systemctl stop)."""
    cfg, scen = config.load(None, "paper", {"plant": {"stops": True}})
    loop, _, ctrl = make_loop(cfg, scen, duration=10.0, auto_arm=True)
    step, calls = ctrl.step, [0]

    def step_then_signal(*a):
        calls[0] += 1
        if calls[0] == 500:
            loop.stop.set = True
            loop.stop.why = "SIGTERM"
        step(*a)

    ctrl.step = step_then_signal
    out = loop.run()
    assert out["final_state"] == "FAILSAFE" and out["failsafe_reason"] == "operator stop", out
    assert calls[0] == 500             # the controller never stepped again


def test_rearm_resets_the_controller_and_never_jumps(ring):
    cfg, scen = config.load(None, "paper", {"plant": {"stops": True}})
    script = {2500: (DISARM, 0, 0.0, 0.0), 2501: (ARM, 0, 0.0, 0.0), 2502: (ARM, 0, 0.0, 0.0)}
    mb = ScriptMailbox(script)
    loop, backend, ctrl = make_loop(cfg, scen, mailbox=mb, ring=ring, duration=1.5, auto_arm=True)
    out = loop.run()
    assert [a[1:] for a in mb.acks] == [(0, 0), (0, 0), (1, 2)]  # the second arm is refused
    recs = records(ring)
    from tdfh_rt.ipc.layout import FIELD_NAMES as F
    col = {n: F.index(n) for n in F}
    actives = [r for r in recs if r[col["state"]] == 2]
    # the second activation starts at the measured attitude; a fresh controller gives the same command
    second = [r for r in actives if r[col["seq"]] >= 2501 + 2000][0]
    fresh = make_controller("ffc", cfg)
    fresh.reset()
    r1, r1d, r1dd = loop.scn_th.at(0.0)
    r2, r2d, r2dd = loop.scn_ps.at(0.0)
    fresh.step(second[col["theta"]], second[col["psi"]], r1, r1d, r1dd, r2, r2d, r2dd, 0.0)
    assert second[col["t"]] == 0.0
    assert second[col["u_theta"]] == fresh.u_theta and second[col["u_psi"]] == fresh.u_psi
    assert second[col["x0"]] == fresh.pitch.eta[0] and second[col["x3"]] == fresh.yaw.eta[0]
    assert out["completed"]


def test_hold_and_setpoint_modes_are_bumpless(ring):
    cfg, scen = config.load(None, "paper", {"plant": {"stops": True}, "daemon": {"setpoint_speed": 1.0}})
    script = {2000 + 3000: (MODE, 2, 0.1, 0.2), 2000 + 3500: (MODE, 0, 0.0, 0.0),
              2000 + 3600: (MODE, 2, 2.0, 0.0), 2000 + 3700: (MODE, 7, 0.0, 0.0)}
    mb = ScriptMailbox(script)
    loop, _, _ = make_loop(cfg, scen, mailbox=mb, ring=ring, duration=6.0, auto_arm=True, mode="hold")
    out = loop.run()
    # scenario refused while ACTIVE, setpoint outside the stops refused, unknown mode refused
    assert [(a[1], a[2]) for a in mb.acks] == [(0, 0), (1, 5), (1, 7), (1, 4)]
    from tdfh_rt.ipc.layout import FIELD_NAMES as F
    col = {n: F.index(n) for n in F}
    act = [r for r in ring.pop_into() if r[col["state"]] == 2]
    first = act[0]
    assert first[col["theta_ref"]] == first[col["theta"]] and first[col["e_theta"]] == 0.0
    assert first[col["psi_ref"]] == first[col["psi"]]
    refs = [r[col["theta_ref"]] for r in act]
    modes = [r[col["mode"]] for r in act]
    i = modes.index(2)
    assert modes[i - 1] == 1
    # the setpoint move starts from the held reference at rest: no step at the mode change
    assert abs(refs[i] - refs[i - 1]) < 1e-9 and abs(refs[i + 1] - refs[i]) < 1e-9
    # and nowhere a step larger than the move's own top speed (2.6 x 1 rad / 2 s, per 1 ms)
    assert max(abs(b - a) for a, b in zip(refs, refs[1:])) < 1.4e-3
    assert act[-1][col["theta_ref"]] == pytest.approx(0.1, abs=1e-9)   # arrived at the setpoint
    assert act[-1][col["psi_ref"]] == pytest.approx(0.2, abs=1e-9)
    assert act[-1][col["mode"]] == 2 and out["completed"]


def test_backend_urls():
    assert parse_url("sim://?actuation=realistic&seed=3") == ("sim", "", {"actuation": "realistic", "seed": "3"})
    cfg, scen = config.load(None, "paper")
    for url, needle in (("sim", "not a URL"), ("tcp://x", "unknown scheme 'tcp://'"),
                        ("sim://?speed=3", "unknown sim:// option"), ("sim://?seed=x", "seed must be"),
                        ("sim://?actuation=wild", "ideal or realistic"),
                        ("sim://?fault=melt@1", "fault 'melt@1'"), ("sim://?fault=estop@x", "fault 'estop@x'"),
                        ("sim://dev/x", "takes no path")):
        with pytest.raises(BackendURLError) as e:
            open_backend(url, cfg, scen)
        assert needle in str(e.value)
    b = open_backend("sim://?actuation=realistic&seed=3", cfg, scen)
    assert b.seed == 3 and b.bench.quantize and b.bench.plant.stops


class RaisingController(NaNController):
    def step(self, *args):
        super().step(*args)
        if self.n < 0:
            raise ZeroDivisionError("a bug in a controller")


def test_an_exception_in_the_loop_still_sends_the_zero_command():
    cfg, scen = config.load(None, "paper", {"plant": {"stops": True}})
    loop, backend, ctrl = make_loop(cfg, scen, duration=3.0, auto_arm=True)
    loop.ctrl = RaisingController(ctrl, 500)
    with pytest.raises(ZeroDivisionError):
        loop.run()
    assert backend.bench.cmd1 == 0.0 and backend.bench.cmd2 == 0.0
    assert loop.cmd.pulse_mr == 800 and loop.cmd.pulse_tr == 800 and not loop.cmd.armed


# ----------------------------------------------------------------------------- time follows the MCU

class LossyMcu(Backend):
    """A device-paced backend whose MCU sequence follows ``pattern`` tick by tick: the sequence step
    of each wait, 0 for a wait that times out (no sample), 2 or more for lost samples. The attitude is
    at rest; the sample is always valid."""

    paced = True
    url = "lossy://"

    def __init__(self, pattern, clock):
        from tdfh_rt.backends.base import Sample
        self.sample = Sample()
        self.sample.theta, self.sample.psi, self.sample.valid = -0.9, 0.0, True
        self.pattern, self.clock, self.i = pattern, clock, 0
        self.written = []

    def wait(self, timeout_ns):
        d = self.pattern[self.i % len(self.pattern)]
        self.i += 1
        self.clock.t += 1_000_000 * max(d, 1)
        if d == 0:
            return False
        self.sample.seq += d
        self.sample.arrival_ns = self.clock.t
        return True

    def read(self):
        return self.sample

    def write(self, cmd):
        self.written.append((cmd.pulse_mr, cmd.pulse_tr, cmd.armed))

    def on_state(self, state):
        pass

    def close(self):
        pass

    def health(self):
        return {}


class CountingController(Controller):
    def __init__(self, inner):
        self.inner, self.steps, self.times = inner, 0, []
        self.u_theta = self.u_psi = self.u_theta_raw = self.u_psi_raw = 0.0

    def reset(self):
        self.inner.reset()

    def step(self, *args):
        self.inner.step(*args)
        self.steps += 1
        i = self.inner
        self.u_theta, self.u_psi, self.u_theta_raw, self.u_psi_raw = i.u_theta, i.u_psi, i.u_theta_raw, i.u_psi_raw


def test_scenario_time_follows_the_mcu_sequence_and_a_tick_without_a_sample_holds(ring):
    """Per 5 ticks: 2 samples in order, two after a lost sample (2 periods each), one timeout. The 1 s
    scenario lasts 1000 MCU periods (833 ticks), not 1000 ticks; the controller steps once per new
    sample; the timeout ticks hold the command and are flagged."""
    from tdfh_rt.ipc.layout import FLAG_HELD, FIELD_INDEX
    cfg, scen = config.load(None, "paper", {"esc": {"arm_time": 0.01}, "bridge": {"link_loss_max": 0.5}})
    clock = SimClock()
    backend = LossyMcu([1, 1, 2, 0, 2], clock)
    ctrl = CountingController(make_controller("ffc", cfg))
    loop = Loop(settings=loop_settings(cfg), scenario=scen, controller=ctrl, backend=backend,
                supervisor=supervisor_from_config(cfg), servo=servo_from_config(cfg),
                phi_of=phi_case(3), clock=clock, ring=ring, record=TickRecord(), duration=1.0,
                auto_arm=True)
    out = loop.run()
    assert out["completed"] and out["final_state"] == "DISARMED", out["events"]
    assert out["sim_seconds"] == pytest.approx(1.0)
    recs = records(ring)
    act = [r for r in recs if r[FIELD_INDEX["state"]] == 2]
    held = [r for r in act if r[FIELD_INDEX["flags"]] & FLAG_HELD]
    fresh = [r for r in act if not r[FIELD_INDEX["flags"]] & FLAG_HELD]
    assert ctrl.steps == len(fresh) and len(held) == out["held_ticks"] > 150
    assert len(act) == pytest.approx(833, abs=3)
    # the scenario clock of each step is its sample's MCU time since activation
    s0 = fresh[0][FIELD_INDEX["sample_seq"]]
    for r in fresh:
        assert r[FIELD_INDEX["t"]] == pytest.approx((r[FIELD_INDEX["sample_seq"]] - s0) * 1e-3)
    # a held tick sends the previous tick's command again
    i_u = FIELD_INDEX["u_theta"]
    pos = {id(r): n for n, r in enumerate(act)}
    for r in held:
        prev = act[pos[id(r)] - 1]
        assert r[i_u] == prev[i_u] and r[FIELD_INDEX["pulse_mr"]] == prev[FIELD_INDEX["pulse_mr"]]
    assert out["link"]["lost"] == pytest.approx(333, abs=5) and out["failsafe_reason"] == ""


def test_a_lossy_link_beyond_the_limit_trips_link_degraded():
    cfg, scen = config.load(None, "paper", {"esc": {"arm_time": 0.01}})
    clock = SimClock()
    backend = LossyMcu([1, 2, 2, 3], clock)          # 4 lost in 8 periods: 50 %
    ctrl = make_controller("ffc", cfg)
    loop = Loop(settings=loop_settings(cfg), scenario=scen, controller=ctrl, backend=backend,
                supervisor=supervisor_from_config(cfg), servo=servo_from_config(cfg),
                phi_of=phi_case(3), clock=clock, duration=5.0, auto_arm=True)
    out = loop.run()
    assert out["final_state"] == "FAILSAFE" and out["failsafe_reason"] == "link degraded"
    assert backend.written[-1] == (800, 800, False)
    t_trip = [e["t"] for e in out["events"] if e["kind"] == "failsafe"][0]
    assert t_trip < 1.0                               # within the 1 s window of the default


# ----------------------------------------------------------------------------- the seams' defaults

class BareBackend(Backend):
    """A self-paced backend with only what the interface requires (read, write, close): the loop
    must run it through the base class's hooks (bind_clock, on_scenario, on_state). It stamps its
    samples with the clock it was built with."""

    url = "bare://"

    def __init__(self, clock):
        super().__init__()
        self.sample.theta, self.sample.psi, self.sample.valid = -0.9, 0.0, True
        self.now = clock.now
        self.written = []

    def read(self):
        self.sample.arrival_ns = self.now()
        return self.sample

    def write(self, cmd):
        self.written.append((cmd.pulse_mr, cmd.pulse_tr, cmd.armed))

    def close(self):
        pass


class StatelessController(Controller):
    """A controller without internal states: the base class's export_states logs zeros."""

    def __init__(self, inner):
        self.inner = inner
        self.u_theta = self.u_psi = self.u_theta_raw = self.u_psi_raw = 0.0

    def reset(self):
        self.inner.reset()

    def step(self, *args):
        i = self.inner
        i.step(*args)
        self.u_theta, self.u_psi, self.u_theta_raw, self.u_psi_raw = i.u_theta, i.u_psi, i.u_theta_raw, i.u_psi_raw


def test_a_backend_and_a_controller_with_only_the_required_methods_run_through_the_default_hooks(ring):
    from tdfh_rt.ipc.layout import FIELD_INDEX
    from tdfh_rt.ipc.mailbox import SELECT
    cfg, scen = config.load(None, "paper")
    clock = SimClock()
    backend = BareBackend(clock)
    inner = make_controller("ffc", cfg)
    mb = ScriptMailbox({0: (SELECT, 0, 2.0, 0.0), 5: (ARM, 0, 0.0, 0.0)})
    loop = Loop(settings=loop_settings(cfg), scenario=scen, controller=StatelessController(inner),
                backend=backend, supervisor=supervisor_from_config(cfg), servo=servo_from_config(cfg),
                phi_of=phi_case(1), clock=clock, ring=ring, record=TickRecord(), mailbox=mb,
                duration=0.5)
    s = loop.run()
    assert [(k, result, reason) for k, result, reason in mb.acks] == [(0, 0, 0), (5, 0, 0)]
    assert loop.case == 2 and s["completed"] and s["final_state"] == "DISARMED"
    recs = records(ring)
    active = [r for r in recs if r[FIELD_INDEX["state"]] == 2]
    assert len(active) == 500
    # the controller stepped (its commands went out), and its states were logged as the zeros of the base
    assert any(r[FIELD_INDEX["u_theta"]] != 0.0 for r in active)
    assert all(r[FIELD_INDEX[f"x{j}"]] == 0.0 for r in active for j in range(6))
    assert backend.written[-1] == (800, 800, False)


def test_loop_settings_carry_the_config_the_loop_reads():
    cfg, _ = config.load(None, "paper", {"saturation": {"u_min": 0.5, "u_max": 4.0},
                                    "safety": {"failsafe_linger": 0.25}})
    st = loop_settings(cfg)
    assert (st.period, st.u_min, st.u_max, st.failsafe_linger) == (cfg.loop.period, 0.5, 4.0, 0.25)
    assert (st.theta_min, st.theta_max) == (cfg.plant.theta_min, cfg.plant.theta_max)
    assert (st.stale_margin_us, st.setpoint_speed, st.setpoint_min_time) == (
        cfg.realtime.stale_margin_us, cfg.daemon.setpoint_speed, cfg.daemon.setpoint_min_time)
    with pytest.raises(AttributeError):
        st.period = 0.002     # frozen: built once, before the run
