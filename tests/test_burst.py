"""Lockstep's compiled tick (tdfh_rt/sim/burst.py, ckernel.c's tdfh_burst) against the loop's own
Python tick: the same records, field for field and bit for bit but the four measured times, the
same summary and the same objects afterwards, for FFC and LQR, the five disturbance cases, the
rotor lag, the three modes, commands in the middle of a run, and every injected fault (a burst stops
before the tick that trips, which the loop then runs). Through the daemon: a lockstep run says
which tick ran, and a real-time run never loads the C kernel."""

import json
import math
import os
import subprocess
import sys

import pytest

from tdfh_rt import config
from tdfh_rt.backends import open_backend
from tdfh_rt.control.actuation import servo_from_config
from tdfh_rt.control.disturbance import phi_case
from tdfh_rt.controllers import loop_settings, make_controller
from tdfh_rt.control.gains import gain_table
from tdfh_rt.ipc import ARM, DISARM, FIELD_NAMES, MODE, SET_GAIN, RecordRing, TickRecord
from tdfh_rt.rt.loop import Loop
from tdfh_rt.rt.supervisor import supervisor_from_config
from tdfh_rt.rt.timing import SimClock
from tdfh_rt.sim import burst as burst_mod
from tdfh_rt.sim import ckernel
from tdfh_rt.states import MODE_HOLD, MODE_SETPOINT

pytestmark = pytest.mark.skipif(ckernel.compiler() is None, reason="no C compiler")

TIMES = {"wake_ns", "compute_ns", "completion_ns", "sample_age_ns"}
FIELDS = [n for n in FIELD_NAMES if n not in TIMES]


class TickMailbox:
    """The sidecar's side of the mailbox, scripted by loop tick: each command is given at the first
    poll on or after its tick (with the compiled tick, the first tick the loop runs itself), and
    the tick it was given at is kept, to give the Python run the same command at the same tick."""

    def __init__(self, script):
        self.script = sorted(script)    # (tick, code, mode, arg1, arg2)
        self.loop = None
        self.given = []
        self.acks = []
        self.mode = 0
        self.arg1 = self.arg2 = 0.0

    def poll(self):
        k = self.loop.ticks
        if self.script and k >= self.script[0][0]:
            _, code, self.mode, self.arg1, self.arg2 = self.script.pop(0)
            self.given.append((k, code, self.mode, self.arg1, self.arg2))
            return code
        return 0

    def ack(self, result, reason, detail=0, x1=0.0, x2=0.0):
        self.acks.append((self.loop.ticks, result, reason))


def _run(cfg, scen, *, compiled, url="sim://", case=1, ctrl="ffc", duration=8.0, script=(), **kw):
    backend = open_backend(url, cfg, scen, seed=3)
    controller = make_controller(ctrl, cfg)
    ring = RecordRing.create(capacity=1 << 15)
    mb = TickMailbox(script) if script else None
    try:
        loop = Loop(settings=loop_settings(cfg), scenario=scen, controller=controller,
                    backend=backend, supervisor=supervisor_from_config(cfg),
                    servo=servo_from_config(cfg), phi_of=phi_case(case), clock=SimClock(),
                    ring=ring, record=TickRecord(), duration=duration, auto_arm=True, mailbox=mb,
                    **kw)
        if mb is not None:
            mb.loop = loop
        why = "python"
        if compiled:
            loop.burst, why = burst_mod.for_loop(loop)
            assert why == "c", why
        out = loop.run()
        recs = ring.pop_into()
    finally:
        ring.close()
        ring.unlink()
    plant = backend.bench.plant
    after = {"plant": (plant.th, plant.ps, plant.thd, plant.psd),
             "bench": (backend.bench.thrust1, backend.bench.thrust2, backend.bench.k),
             "ctrl": controller.internal_states() + (controller.u_theta, controller.u_psi),
             "servo": (loop.servo.phi, loop.servo.pulse),
             "sup": (loop.sup.rate_th, loop.sup.rate_ps),
             "backend": (backend.ticks, backend.active_ticks)}
    return out, recs, after, loop, mb


def _same(cfg, scen, **kw):
    """Run compiled, then in Python with the commands at the ticks they landed at; compare."""
    out_c, recs_c, after_c, loop_c, mb = _run(cfg, scen, compiled=True, **kw)
    if mb is not None:
        kw["script"] = [g for g in mb.given]
    out_p, recs_p, after_p, loop_p, mb_p = _run(cfg, scen, compiled=False, **kw)
    assert loop_c.burst.ticks > 0.8 * out_c["active_ticks"] - 2000   # the bursts ran the run
    assert len(recs_c) == len(recs_p)
    for a, b in zip(recs_c, recs_p):
        da, db = dict(zip(FIELD_NAMES, a)), dict(zip(FIELD_NAMES, b))
        for n in FIELDS:
            va, vb = da[n], db[n]
            assert va == vb or (va != va and vb != vb), (n, da["seq"], va, vb)
    for key in ("ise_theta", "ise_psi", "ise_theta_true", "ise_psi_true", "saturated_fraction",
                "ticks", "active_ticks", "sim_seconds", "completed", "final_state",
                "failsafe_reason", "events"):
        assert out_c[key] == out_p[key], key
    assert after_c == after_p
    for name in ("wake_lateness_us", "compute_us", "completion_us", "sample_age_us"):
        hc, hp = out_c["loop"][name], out_p["loop"][name]
        assert hc.keys() == hp.keys()
    assert loop_c.h_compute.count == loop_p.h_compute.count == out_c["ticks"]
    assert loop_c.h_wake.count == loop_p.h_wake.count
    if mb is not None:
        assert mb.acks == mb_p.acks
    return out_c, recs_c


@pytest.mark.parametrize("ctrl,case", [("ffc", 1), ("ffc", 2), ("ffc", 3), ("ffc", 4), ("ffc", 5),
                                       ("lqr", 3), ("lqr-paper", 5)])
def test_the_compiled_tick_writes_the_python_ticks_records(ctrl, case):
    cfg, scen = config.load(None, "paper")
    out, recs = _same(cfg, scen, ctrl=ctrl, case=case, duration=12.0)
    assert out["completed"] and out["final_state"] == "DISARMED"
    assert len({r[FIELD_NAMES.index("seq")] for r in recs}) == len(recs) == out["ticks"] + 1


def test_the_rotor_lag_the_end_stops_and_a_known_phi():
    over = {"actuation": {"rotor_lag": 0.05}, "plant": {"stops": True},
            "ffc": {"phi_known": True}}
    cfg, scen = config.load(None, "paper", over)
    _same(cfg, scen, case=3, duration=10.0)


@pytest.mark.parametrize("mode,setpoint", [("hold", None), ("setpoint", (0.3, 0.5))])
def test_the_hold_and_setpoint_modes(mode, setpoint):
    cfg, scen = config.load(None, "paper")
    _same(cfg, scen, mode=mode, setpoint=setpoint, duration=6.0)


def test_commands_in_the_middle_of_a_run_land_on_a_tick_the_loop_runs_itself():
    cfg, scen = config.load(None, "paper")
    script = [(4000, MODE, MODE_SETPOINT, 0.2, -0.4), (6500, MODE, MODE_HOLD, 0.0, 0.0)]
    out, recs = _same(cfg, scen, case=2, duration=8.0, script=script)
    modes = [r[FIELD_NAMES.index("mode")] for r in recs]
    assert MODE_SETPOINT in modes and modes[-2] == MODE_HOLD


@pytest.mark.parametrize("ctrl,index", [("ffc", 2), ("lqr", 0)])
def test_a_gain_changed_while_disarmed_is_the_gain_of_the_compiled_ticks(ctrl, index):
    """SET_GAIN (a MAVLink PARAM_SET) between two arms: the bursts after it run the new gain, as the
    loop's own ticks do (the burst had copied the gains once, when it was built)."""
    cfg, scen = config.load(None, "paper")
    value = gain_table(make_controller(ctrl, cfg))[index][1] * 1.25
    script = [(3000, DISARM, 0, 0.0, 0.0), (3100, SET_GAIN, index, value, 0.0),
              (3200, ARM, 0, 0.0, 0.0)]
    out, _ = _same(cfg, scen, ctrl=ctrl, case=3, duration=4.0, script=script)
    assert out["completed"]


@pytest.mark.parametrize("fault", ["stale", "nan", "invalid", "estop", "watchdog", "error", "jump",
                                   "range"])
def test_an_injected_fault_trips_on_the_same_tick(fault):
    cfg, scen = config.load(None, "paper", {"plant": {"stops": True}})
    out, _ = _same(cfg, scen, url=f"sim://?fault={fault}@1.5", duration=5.0)
    assert out["final_state"] == "FAILSAFE"


def test_a_theta_out_of_range_from_the_flight_itself():
    # the body flies above the supervisor's limit: the trip tick is found by the burst's own checks
    cfg, scen = config.load(None, "paper", {"safety": {"theta_max": 0.25}})
    out, _ = _same(cfg, scen, case=1, duration=10.0, mode="setpoint", setpoint=(0.3, 0.0))
    assert out["failsafe_reason"] == "theta out of range"


def test_what_a_burst_does_not_cover_runs_in_python():
    cfg, scen = config.load(None, "paper", {"actuation": dict(config.REALISTIC)})
    backend = open_backend("sim://", cfg, scen)
    loop = Loop(settings=loop_settings(cfg), scenario=scen, controller=make_controller("ffc", cfg),
                backend=backend, supervisor=supervisor_from_config(cfg),
                servo=servo_from_config(cfg), phi_of=phi_case(1), clock=SimClock(), ring=None,
                duration=1.0)
    assert burst_mod.for_loop(loop)[0] is None


def _cli(*args, env=None):
    e = {k: v for k, v in os.environ.items() if k not in (ckernel.ENV, "INVOCATION_ID",
                                                          "NOTIFY_SOCKET")}
    e.update(env or {})
    return subprocess.run([sys.executable, "-m", "tdfh_rt", *args], capture_output=True, text=True,
                          env=e, timeout=300)


def test_a_lockstep_run_says_which_tick_ran(tmp_path):
    sock = str(tmp_path / "c.sock")
    base = ["run", "--lockstep", "--case", "3", "--duration", "6", "--json", "--no-log",
            "--ctl-socket", sock]
    c = _cli(*base)
    p = _cli(*base, env={ckernel.ENV: "python"})
    assert c.returncode == 0 and p.returncode == 0, c.stderr + p.stderr
    sc, sp = json.loads(c.stdout), json.loads(p.stdout)
    assert sc["tick"]["kernel"] == "c" and sc["tick"]["compiled_ticks"] > 3000
    assert sp["tick"] == {"kernel": "python (TDFH_SIM_KERNEL=python)", "compiled_ticks": 0}
    for key in ("ise_theta", "ise_psi", "ticks", "active_ticks", "final_state"):
        assert sc[key] == sp[key]
    assert math.isfinite(sc["ise_theta"])


def test_a_real_time_run_never_loads_the_c_kernel(tmp_path):
    code = ("import sys, json; from tdfh_rt.cli.main import main\n"
            "sys.argv = ['tdfh-rt', 'run', '--duration', '0.3', '--no-log', '--json', '--no-realtime',"
            f" '--ctl-socket', {str(tmp_path / 'c.sock')!r}]\n"
            "try:\n    main()\nexcept SystemExit:\n    pass\n"
            "print([m for m in sys.modules if m in ('tdfh_rt.sim.ckernel', 'tdfh_rt.sim.burst')],"
            " file=sys.stderr)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       env={k: v for k, v in os.environ.items() if k not in ("INVOCATION_ID", "NOTIFY_SOCKET")})
    assert r.stderr.strip().splitlines()[-1] == "[]", r.stderr
