"""The setpoints' round trip from ATTITUDE_TARGET's echo of their thrust (companion/mavlink/echo.py)."""

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mavlink.echo import HISTORY, SetpointEcho, as_float32


def _wire(thrust: float) -> float:
    """The thrust as an ATTITUDE_TARGET carries it: packed and decoded by pymavlink."""
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    buf = mav.attitude_target_encode(0, 0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, thrust).pack(mav)
    return mavlink.MAVLink(None).decode(bytearray(buf)).thrust


def test_an_echo_names_its_setpoint_and_measures_the_round_trip():
    e = SetpointEcho()
    for k in range(10):
        e.sent(1.0 + 0.01 * k, 0.40 + 0.001 * k)  # a force loop's thrust: a new value every cycle
    assert e.echoed(1.075, _wire(0.403)) == pytest.approx(0.045)  # the 4th, sent at 1.03 s
    assert (e.round_trip_s, e.measured_at_s, e.samples) == (pytest.approx(0.045), 1.075, 1)
    assert e.current_s(1.5, 1.0) == pytest.approx(0.045) and e.current_s(2.1, 1.0) is None  # too old: unmeasured


def test_echoes_that_name_no_single_setpoint_are_not_taken():
    e = SetpointEcho()
    e.sent(1.0, 0.3)
    for k in range(5):
        e.sent(1.01 + 0.01 * k, 0.6)  # a climb at constant thrust: which of the five is echoed is unknown
    assert e.echoed(1.1, _wire(0.6)) is None
    assert e.echoed(1.1, _wire(0.45)) is None  # the autopilot's own throttle (LOITER): matches nothing
    assert e.echoed(0.5, _wire(0.3)) is None  # heard before it was sent: a clock step
    assert e.samples == 0 and e.current_s(1.1, 1.0) is None
    assert e.echoed(1.1, _wire(0.3)) == pytest.approx(0.1)  # the one before the run is unique: taken


def test_an_autopilot_ignoring_the_setpoints_shows_as_a_growing_round_trip():
    """Setpoints the autopilot drops (the reference capture's |q| = 2 ones, silently ignored) leave its echo on the
    last one it took: the round trip grows with the time since, what the supervisor's limit catches."""
    e = SetpointEcho()
    e.sent(1.0, 0.36886662)
    for k in range(100):
        e.sent(1.02 + 0.02 * k, 0.36888048)  # ignored by the autopilot
    assert e.echoed(3.0, _wire(0.36886662)) == pytest.approx(2.0)


def test_float32_rounding_reset_and_the_history_bound():
    assert as_float32(0.1) != 0.1 and as_float32(0.1) == _wire(0.1)
    e = SetpointEcho()
    e.sent(1.0, math.nan)  # never matched, never kept
    e.sent(1.0, 0.5)
    e.reset()
    assert e.echoed(1.1, 0.5) is None
    for k in range(HISTORY + 10):
        e.sent(0.01 * k, 0.001 * k)
    assert e.echoed(10.0, as_float32(0.0)) is None  # forgotten: older than the history
