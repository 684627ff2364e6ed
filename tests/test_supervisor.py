"""The latched failsafe state machine, unit level (the loop-level triggers are in test_loop.py)."""

import pytest

from tdfh_rt.rt.supervisor import ACTIVE, ARMING, DISARMED, FAILSAFE, Supervisor


def armed(**kw):
    s = Supervisor(1e-3, arm_time=0.005, **kw)
    assert s.arm(0) == ""
    for k in range(10):
        s.check_sample(k, 0.0, 0.0, True, 0, False, False)
        if s.advance_arming(k):
            break
    assert s.state == ACTIVE
    return s


def test_lifecycle_and_latch():
    s = Supervisor(1e-3, arm_time=0.003)
    assert s.state == DISARMED
    assert s.arm(0) == "" and s.state == ARMING
    assert s.arm(1) == "already armed"
    assert [s.advance_arming(k) for k in range(4)] == [False, False, False, True]
    assert s.state == ACTIVE
    s.trip(5, "x")
    s.trip(6, "y")
    assert s.state == FAILSAFE and s.reason == "x"  # the first reason is kept
    assert s.arm(7) == "failsafe latched: disarm first"
    assert s.advance_arming(8) is False and s.state == FAILSAFE
    s.disarm(9)
    assert s.state == DISARMED and s.reason == ""
    assert s.arm(10) == "" and s.arm_count == 2
    kinds = [(kind, d) for _, kind, d in s.events]
    assert kinds[:3] == [("state", "ARMING"), ("state", "ACTIVE"), ("failsafe", "x")]


@pytest.mark.parametrize("kw,sample,reason", [
    ({}, dict(theta=0.0, psi=0.0, valid=True, age_ns=21_000_000, estop=False, watchdog=False), "stale sample"),
    ({}, dict(theta=0.0, psi=0.0, valid=False, age_ns=0, estop=False, watchdog=False), "invalid sample"),
    ({}, dict(theta=float("nan"), psi=0.0, valid=True, age_ns=0, estop=False, watchdog=False), "non-finite sample"),
    ({}, dict(theta=0.0, psi=float("inf"), valid=True, age_ns=0, estop=False, watchdog=False), "non-finite sample"),
    ({}, dict(theta=1.25, psi=0.0, valid=True, age_ns=0, estop=False, watchdog=False), "theta out of range"),
    ({}, dict(theta=-1.21, psi=0.0, valid=True, age_ns=0, estop=False, watchdog=False), "theta out of range"),
    ({}, dict(theta=0.0, psi=0.0, valid=True, age_ns=0, estop=True, watchdog=False), "MCU e-stop"),
    ({}, dict(theta=0.0, psi=0.0, valid=True, age_ns=0, estop=False, watchdog=True), "MCU watchdog"),
])
def test_sample_triggers(kw, sample, reason):
    s = armed(**kw)
    s.check_sample(20, sample["theta"], sample["psi"], sample["valid"], sample["age_ns"],
                   sample["estop"], sample["watchdog"])
    assert s.state == FAILSAFE and s.reason == reason


def test_no_trip_at_the_limits():
    s = Supervisor(1e-3, arm_time=0.0)
    s.check_sample(0, 1.2, 0.0, True, 0, False, False)   # seeds the rate estimate while disarmed
    s.arm(1)
    assert s.advance_arming(1) and s.state == ACTIVE
    s.check_sample(2, 1.2, 0.0, True, 20_000_000, False, False)  # exactly at the limits
    assert s.state == ACTIVE


def test_rate_triggers():
    s = armed()
    # theta ramps at 6 rad/s: the filtered rate passes 5 rad/s within a few filter time constants
    th = 0.0
    for k in range(20, 400):
        th += 6e-3
        s.check_sample(k, th % 1.0, 0.0, True, 0, False, False)
        if s.state == FAILSAFE:
            break
    assert s.reason == "theta rate too high"
    s = armed()
    ps = 0.0
    for k in range(20, 400):
        ps += 9e-3
        s.check_sample(k, 0.0, ps, True, 0, False, False)
    assert s.state == ACTIVE  # 9 rad/s of yaw is allowed
    for k in range(400, 800):
        ps += 12e-3
        s.check_sample(k, 0.0, ps, True, 0, False, False)
    assert s.reason == "psi rate too high"


def test_output_and_overrun_triggers():
    s = armed()
    s.check_output(1, 1.0, 2.0)
    assert s.state == ACTIVE
    s.check_output(2, float("nan"), 2.0)
    assert s.reason == "non-finite controller output"
    s = armed()
    s.check_output(2, 1.0, float("inf"))
    assert s.reason == "non-finite controller output"
    s = armed(overrun_streak=3)
    for late in (True, True, False, True, True):
        s.overrun(0, late)
    assert s.state == ACTIVE  # the streak was broken
    s.overrun(0, True)
    assert s.state == FAILSAFE and s.reason == "overrun streak"


def test_disarmed_ignores_sensor_faults():
    s = Supervisor(1e-3)
    s.check_sample(0, float("nan"), 0.0, False, 10**9, True, True)
    assert s.state == DISARMED


# ----------------------------------------------------------------------------- the link's loss window

def test_link_loss_over_the_sliding_window_trips_link_degraded():
    s = armed(link_loss_max=0.2, link_window=100)
    for k in range(300):                         # 1 lost in 10: 10 % over any 100 periods
        s.check_link(k, 2 if k % 9 == 0 else 1)
    assert s.state == ACTIVE and s.link_lost_window <= 12 and s.link_lost == 34
    for k in range(300, 400):                    # every other sample lost: 50 %
        s.check_link(k, 2)
        if s.state == FAILSAFE:
            break
    assert s.state == FAILSAFE and s.reason == "link degraded"
    assert "of the last 100 MCU samples lost (limit 0.2)" in s.events[-1][2]
    assert k - 300 < 25                          # 21 lost on top of the ~10 still in the window


def test_link_window_slides_and_forgets():
    s = armed(link_loss_max=0.5, link_window=10)
    s.check_link(0, 5)                           # 4 lost
    assert s.link_lost_window == 4
    for k in range(1, 6):
        s.check_link(k, 1)
    assert s.link_lost_window == 4               # 10 periods: 4 lost + 6 received
    s.check_link(6, 1)
    assert s.link_lost_window == 3               # the oldest lost one slid out
    for k in range(7, 20):
        s.check_link(k, 1)
    assert s.link_lost_window == 0 and s.link_lost_peak == 4 and s.state == ACTIVE
    s.check_link(20, 1000)                       # a gap longer than the window: all of it lost
    assert s.link_lost_window == 9 and s.state == FAILSAFE and s.reason == "link degraded"
    assert s.link_summary() == {"samples": 21, "lost": 1003, "window_samples": 10, "loss_max": 0.5,
                                "peak_lost_in_window": 9}


def test_link_loss_trips_only_while_armed():
    s = Supervisor(1e-3, link_loss_max=0.1, link_window=10)
    for k in range(20):
        s.check_link(k, 3)
    assert s.state == DISARMED and s.link_lost_window == 6     # 2 lost in 3, counted while disarmed
    assert s.arm(20) == ""
    s.check_link(21, 2)
    assert s.state == FAILSAFE and s.reason == "link degraded"   # a degraded link is not armed into


def test_mcu_reset_and_link_degraded_have_their_own_reason_codes():
    from tdfh_rt.backends.base import BackendError, McuResetError
    from tdfh_rt.rt.supervisor import LINK_DEGRADED, MCU_RESET
    from tdfh_rt.states import FAILSAFE_REASONS as REASONS
    assert (MCU_RESET, LINK_DEGRADED) == ("MCU reset", "link degraded")
    assert len(set(REASONS)) == len(REASONS) and {MCU_RESET, LINK_DEGRADED} <= set(REASONS)
    assert len(REASONS) <= 64                      # bits 10-15 of the record's flags
    assert McuResetError.reason == MCU_RESET and BackendError.reason == "backend error"
    s = armed()
    s.trip(3, McuResetError.reason, "boot HELLO")
    assert s.reason_code == REASONS.index("MCU reset") and s.events[-1][2] == "MCU reset: boot HELLO"


@pytest.mark.parametrize("before", ["active", "failsafe", "disarmed"])
def test_an_mcu_reset_locks_arming_for_good_and_disarm_does_not_clear_it(before):
    """After an MCU reset the encoder zero is unverified: disarm clears the failsafe, never the lock,
    whatever the state was when the reset came (a failsafe already latched for another reason, or
    disarmed)."""
    from tdfh_rt.rt.supervisor import MCU_RESET
    s = armed() if before != "disarmed" else Supervisor(1e-3, arm_time=0.005)
    if before == "failsafe":
        s.trip(2, "stale sample")
    s.trip(3, MCU_RESET, "its BOOT flag is set again")
    assert s.state == FAILSAFE and s.arm_lock == MCU_RESET
    assert s.reason == ("stale sample" if before == "failsafe" else MCU_RESET)
    n = s.arm_count
    for k in range(4, 8):
        s.disarm(k)
        assert s.state == DISARMED
        assert s.arm(k) == "MCU reset: arming is refused until the daemon is restarted"
        assert s.state == DISARMED and s.arm_count == n and not s.advance_arming(k)


def test_no_other_failsafe_reason_locks_arming():
    from tdfh_rt.rt.supervisor import MCU_RESET
    from tdfh_rt.states import FAILSAFE_REASONS as REASONS
    for reason in REASONS[1:]:
        if reason == MCU_RESET:
            continue
        s = armed()
        s.trip(5, reason)
        s.disarm(6)
        assert s.arm_lock == "" and s.arm(7) == "" and s.state == ARMING, reason


def test_each_state_and_reason_is_written_once_in_states():
    """The supervisor, the record layout and the mailbox use the names of tdfh_rt.states (the same
    objects), and each failsafe reason's code in the record's flags is its index there."""
    from tdfh_rt import ipc, states
    from tdfh_rt.ipc import layout
    from tdfh_rt.rt import supervisor
    assert supervisor.STATE_NAMES is states.STATE_NAMES is layout.STATE_NAMES is ipc.STATE_NAMES
    # and the two meanings of "reason" no longer share one name anywhere
    assert not hasattr(supervisor, "REASONS") and not hasattr(ipc, "REASONS")
    for code, reason in enumerate(states.FAILSAFE_REASONS[1:], start=1):
        s = armed()
        s.trip(5, reason)
        assert s.reason == reason and s.reason_code == code < 64     # 6 bits of the flags
    assert states.state_name(3) == "FAILSAFE" and states.state_name(9) == "state 9"
    assert states.refusal_text(states.REFUSED_ARMED) == "not allowed while armed: disarm first"


@pytest.mark.parametrize("theta,psi,valid,estop,watchdog", [
    (0.0, 0.0, True, False, False), (1.2, 0.0, True, False, False), (-1.2, 3.0, True, False, False),
    (1.25, 0.0, True, False, False), (-1.21, 0.0, True, False, False), (0.0, 0.0, False, False, False),
    (float("nan"), 0.0, True, False, False), (0.0, float("inf"), True, False, False),
    (0.0, 0.0, True, True, False), (0.0, 0.0, True, False, True), (2.0, 0.0, False, True, True),
])
def test_arm_blocker_names_the_trip_an_arm_on_that_sample_would_latch(theta, psi, valid, estop, watchdog):
    """Refusing an arm must not change what can fly: the blocker is exactly the trip that
    check_sample (age aside) latches on the first ARMING tick with the same sample."""
    s = Supervisor(1e-3, arm_time=0.005)
    s.check_sample(0, 0.0, 0.0, True, 0, False, False)      # a first, good sample
    s.check_sample(1, theta, psi, valid, 0, estop, watchdog)  # the last sample before the arm
    blocker = s.arm_blocker(theta, psi, valid, estop, watchdog)
    assert s.arm(2) == "" and s.state == ARMING
    s.check_sample(2, theta, psi, valid, 0, estop, watchdog)  # the same sample again
    assert (s.reason if s.state == FAILSAFE else "") == blocker


def test_arm_blocker_sees_a_fast_swing_and_nothing_before_the_first_sample():
    s = Supervisor(1e-3)
    assert s.arm_blocker(5.0, 0.0, False, True, True) == ""   # no sample yet: the first tick judges
    th = -1.0
    for k in range(200):                                     # 8 rad/s of pitch, within the range
        th += 8e-3
        s.check_sample(k, th, 0.0, True, 0, False, False)
    assert s.arm_blocker(th, 0.0, True, False, False) == "theta rate too high"
