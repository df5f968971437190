"""The emulated autopilot's land detector on its own (sitl/autopilot/land_detector.py)."""

from __future__ import annotations

from sitl.autopilot.land_detector import LandDetector

DT_S = 0.0025  # the 400 Hz main loop


def run(det: LandDetector, seconds: float, **kw) -> None:
    args = dict(armed=True, spooled_up=True, throttle=0.1, throttle_floor=True, takeoff_throttle=0.2)
    args.update(kw)
    accel = args.pop("accel_ned", (0.0, 0.0, 0.0))
    vel_down = args.pop("vel_down_m_s", 0.0)
    for _ in range(round(seconds / DT_S)):
        det.update(DT_S, args["armed"], args["spooled_up"], args["throttle"], args["throttle_floor"],
                   args["takeoff_throttle"], accel, vel_down)  # fmt: skip


def test_takes_off_above_half_hover_spooled_up_and_lands_after_the_trigger_time_at_the_floor() -> None:
    det = LandDetector(trigger_s=1.0)
    assert det.landed
    run(det, 0.5, spooled_up=False, throttle=0.5)  # spooling up: still landed, whatever the throttle
    assert det.landed
    run(det, 0.01, throttle=0.19)  # under the take-off throttle
    assert det.landed
    run(det, 0.01, throttle=0.3)
    assert not det.landed
    run(det, 0.9, throttle_floor=True)  # at the floor, still, not descending: not yet the trigger time
    assert not det.landed
    run(det, 0.2, throttle_floor=True)
    assert det.landed


def test_descending_accelerating_or_off_the_floor_restarts_the_timer_and_disarming_lands_at_once() -> None:
    det = LandDetector(trigger_s=1.0)
    run(det, 0.01, throttle=0.3)
    assert not det.landed
    run(det, 0.8)
    run(det, 0.01, vel_down_m_s=1.5)  # descending: the timer restarts
    assert det.timer_s == 0.0
    run(det, 0.8)
    run(det, 0.01, throttle_floor=False)  # the motors off their floor: restarts
    run(det, 0.8)
    assert not det.landed
    run(det, 3.0, accel_ned=(0.0, 0.0, 3.0))  # accelerating (filtered past 1 m/s^2): never landed
    assert not det.landed and det.timer_s == 0.0
    run(det, 0.01, armed=False)
    assert det.landed and det.timer_s == 0.0
