"""U -> ESC pulse and the phi servo, at the edges (SPEC §6)."""

import math

import pytest

from tdfh_rt.control.actuation import Servo, pulse_to_u, pulse_us


@pytest.mark.parametrize("u,pulse", [(-1.0, 800), (0.0, 800), (float("nan"), 800), (float("-inf"), 800),
                                     (0.0024, 800), (0.0025, 800), (0.003, 801), (3.0, 1400),
                                     (5.997, 1999), (6.0, 2000), (6.5, 2000), (float("inf"), 2000)])
def test_esc_pulse_edges(u, pulse):
    assert pulse_us(u) == pulse


def test_duty_is_4_plus_u():
    for u in (0.0, 1.0, 2.5, 6.0):
        p = pulse_us(u)
        assert p / 20000 * 100 == pytest.approx(4.0 + u)  # 20 ms frame
        assert pulse_to_u(p) == pytest.approx(u)
    assert all(800 <= pulse_us(u / 10) <= 2000 for u in range(-100, 100))


def test_servo_limits_slew_and_pulse():
    s = Servo(center_us=1500, us_per_rad=600, phi_min=-0.5, phi_max=0.6, slew=10.0, T=1e-3)
    assert s.phi == 0.0 and s.pulse == 1500
    # slew: 10 rad/s is 0.01 rad per tick
    assert s.step(0.3) == pytest.approx(0.01)
    for _ in range(100):
        s.step(0.3)
    assert s.phi == pytest.approx(0.3)
    assert s.pulse == 1500 + 180
    for _ in range(200):
        s.step(5.0)
    assert s.phi == pytest.approx(0.6)          # clamped at phi_max
    for _ in range(300):
        s.step(-5.0)
    assert s.phi == pytest.approx(-0.5)
    s.step(float("nan"))                       # NaN target heads back to centre
    assert s.phi == pytest.approx(-0.49)
    s.reset()
    assert s.phi == 0.0 and s.pulse == 1500
    free = Servo(slew=0.0)
    assert free.step(0.7) == 0.7                # no slew limit
    with pytest.raises(ValueError):
        Servo(phi_min=0.1, phi_max=0.5)


def test_mirrored_servo():
    s = Servo(center_us=1500, us_per_rad=-600, slew=0.0)
    s.step(0.5)
    assert s.pulse == 1200
    assert math.isclose(s.phi, 0.5)
