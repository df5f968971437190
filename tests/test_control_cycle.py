"""`ControlCycle` (companion/control/cycle.py), the law that flies, stepped on hand-made snapshots: no sockets, no
clock, no files. The flown cycle against the SITL is in the end-to-end tests; `uam bench control` replays a flown
rehearsal's snapshots through a fresh cycle and checks it gives back the flown setpoints (tests/test_bench.py)."""

from __future__ import annotations

import itertools
import math
from typing import Any

import pytest

from companion.config import config_from_mapping
from companion.control.cycle import LIFTOFF_THRUST_RATE_1_S, LIFTOFF_THRUST_START, ControlCycle, Snapshot
from companion.control.thrust_model import GRAVITY_M_S2
from companion.log.topics import CONTROL_CYCLE, ESTIMATOR_CONTACT_FORCE
from companion.mavlink import telemetry as tm
from companion.mission import FLYING_PHASES, LIFTOFF_HEIGHT_M, Phase

YAW_RAD = 0.3
PERIOD_S = 0.01


def _config() -> Any:
    return config_from_mapping({"link": {"endpoint": "udpout:127.0.0.1:14550"}})


def _snap(t: float, *, link: bool = True, armed: bool = False, attitude_mode: bool = False, **kw: Any) -> Snapshot:
    """A cycle's view: level at YAW_RAD, 5 cm above the origin, fresh samples; the autopilot heard when `link`."""
    att = tm.Stamped(tm.Attitude(0.0, 0.0, YAW_RAD, 0.0, 0.0, 0.0), t, t)
    pos = tm.Stamped(tm.LocalPosition((0.0, 0.0, -0.05), (0.0, 0.0, 0.0)), t, t)
    fields: dict[str, Any] = dict(
        now_s=t,
        fresh=True,
        attitude=att,
        position=pos,
        status=tm.VehicleStatus(3, 2, 0, 0, 3, armed) if link else None,
        attitude_age=tm.Age(0.0, 0.0),
        position_age=tm.Age(0.0, 0.0),
        vehicle_time_s=t,
        load_cell_axial_n=None,
        truth=None,
        rejected_non_finite=0,
        attitude_mode=attitude_mode,
        angle_boost=True,
        autopilot_known=link,
        px4=False,
        preflight_ok=True if link else None,
        failure=None,
        operator_abort=None,
        landed_state=1,  # MAV_LANDED_STATE_ON_GROUND
        link_silent_s=0.0,
        setpoint_gap_s=0.0,
        cycle_index=0,
    )
    fields.update(kw)
    return Snapshot(**fields)


def _fly(cycle: ControlCycle, snaps: list[Snapshot]) -> list[Any]:
    return [cycle.step(s) for s in snaps]


def _take_off_sequence(n: int = 300, armed_at: int = 100) -> list[Snapshot]:
    """Heard from cycle 5, armed in the attitude mode at `armed_at`, still on the ground (the lift-off ramp)."""
    return [
        _snap(
            (i + 1) * PERIOD_S,
            link=i >= 5,
            armed=i >= armed_at,
            attitude_mode=i >= armed_at,
            cycle_index=i,
        )
        for i in range(n)
    ]


def test_the_first_cycle_without_a_link_waits_and_sends_nothing() -> None:
    r = ControlCycle(_config()).step(_snap(0.01, link=False))
    assert r.phase == Phase.WAIT_LINK and not r.done
    assert r.setpoint is None and r.action is None
    assert r.phase_change is not None and r.phase_change.previous is None
    topics = [t for t, _ in r.records]
    assert topics.count(CONTROL_CYCLE) == 1
    record = dict(r.records)[CONTROL_CYCLE]
    assert record["setpoint_sent"] is False and record["phase"] == "wait_link"


def test_the_take_off_ramps_the_thrust_level_at_the_current_yaw() -> None:
    config = _config()
    results = _fly(ControlCycle(config), _take_off_sequence())
    phases = [r.phase for r in results]
    assert phases[0] == Phase.WAIT_LINK and Phase.ARM in phases and phases[-1] == Phase.TAKEOFF
    ramp = [r for r in results if r.phase == Phase.TAKEOFF]
    # level at the measured yaw: q = (cos(yaw/2), 0, 0, sin(yaw/2))
    for r in ramp:
        assert r.setpoint is not None
        assert r.setpoint.q_wxyz_frd == pytest.approx((math.cos(YAW_RAD / 2), 0.0, 0.0, math.sin(YAW_RAD / 2)))
    # the open-loop lift-off ramp: thrust / weight = 0.4 + 0.25 per second on the ground
    thrust = [dict(r.records)[CONTROL_CYCLE]["thrust_n"] for r in ramp]
    weight = config.vehicle.weight_n
    assert thrust[0] == pytest.approx(weight * LIFTOFF_THRUST_START, rel=0.02)
    slope = (thrust[-1] - thrust[0]) / ((len(thrust) - 1) * PERIOD_S)
    assert slope == pytest.approx(weight * LIFTOFF_THRUST_RATE_1_S, rel=0.02)
    throttle = [r.setpoint.throttle for r in ramp]
    assert all(b > a for a, b in itertools.pairwise(throttle)) and 0.0 < throttle[-1] < 1.0


def test_a_vehicle_found_armed_in_another_mode_gets_no_setpoint() -> None:
    """Someone else flies it (armed, not in the attitude mode, from the first HEARTBEAT): the companion never
    sends a setpoint, never moves the arm, and is not in a flying phase of its own."""
    snaps = [_snap((i + 1) * PERIOD_S, armed=True, landed_state=2, cycle_index=i) for i in range(300)]
    results = _fly(ControlCycle(_config()), snaps)
    assert all(r.setpoint is None for r in results)
    assert all(r.servo is None for r in results)
    assert results[-1].phase not in FLYING_PHASES


def test_the_same_snapshots_give_the_same_results() -> None:
    """Pure: two cycles of one config fed the same snapshots decide the same, record for record."""
    snaps = _take_off_sequence()
    a, b = _fly(ControlCycle(_config()), snaps), _fly(ControlCycle(_config()), snaps)
    assert [r.setpoint for r in a] == [r.setpoint for r in b]
    assert [r.records for r in a] == [r.records for r in b]


def test_a_non_finite_attitude_in_flight_trips_the_supervisor_and_keeps_the_weight() -> None:
    """NaN in the attitude mid take-off: no state to fly on, so the setpoint is level with the weight's thrust
    (never zero thrust in the air), and the supervisor calls a non-finite abort."""
    config = _config()
    cycle = ControlCycle(config)
    _fly(cycle, _take_off_sequence())
    t = 3.01
    nan_att = tm.Stamped(tm.Attitude(math.nan, 0.0, YAW_RAD, 0.0, 0.0, 0.0), t, t)
    r = cycle.step(_snap(t, armed=True, attitude_mode=True, attitude=nan_att, rejected_non_finite=1, cycle_index=300))
    assert r.safety_event is not None and r.safety_event["cause"] == "non_finite_telemetry", r.safety_event
    assert r.setpoint is not None and r.setpoint.throttle > 0.0
    assert dict(r.records)[CONTROL_CYCLE]["thrust_n"] == pytest.approx(config.vehicle.weight_n)


def _lift_off(cycle: ControlCycle, v_up_m_s: float, ground_cycles: int = 250) -> tuple[list[Any], float]:
    """The take-off ramp on the ground, then one sample 4 cm up climbing at `v_up_m_s`: (the lift-off cycle's and
    the next cycle's results, the motors' lagged thrust in the last cycle on the ground)."""
    results = _fly(cycle, _take_off_sequence(ground_cycles))
    applied = dict(results[-1].records)[ESTIMATOR_CONTACT_FORCE]["thrust_applied_n"]
    up = []
    for k in range(2):
        t = (ground_cycles + k + 1) * PERIOD_S
        pos = tm.Stamped(tm.LocalPosition((0.0, 0.0, -0.09 - 0.002 * k), (0.0, 0.0, -v_up_m_s)), t, t)
        up.append(_snap(t, armed=True, attitude_mode=True, position=pos, cycle_index=ground_cycles + k))
    return _fly(cycle, up), applied


def test_the_lift_off_seeds_the_thrust_scale_from_the_thrust_that_lifted_the_vehicle() -> None:
    """Real thrust at lift-off = m (g + v^2 / 2h): the model's scale becomes m (g + a) / (the motors' thrust), so the
    climb flies a vehicle off its model on what lifted it (the hover calibration measures it later)."""
    config = _config()
    cycle = ControlCycle(config)
    (lift, after), applied = _lift_off(cycle, 0.2)
    seeded = [m for _, m in lift.events if m.startswith("lift-off: thrust scale")]
    a_up = 0.2**2 / (2.0 * LIFTOFF_HEIGHT_M)
    expected = config.vehicle.mass_kg * (GRAVITY_M_S2 + a_up) / applied
    assert len(seeded) == 1 and f"{expected:.4f}" in seeded[0], (seeded, expected)
    assert cycle.thrust_model.scale == pytest.approx(expected, rel=0.01)  # the lag's one more cycle on the ground
    assert dict(after.records)[CONTROL_CYCLE]["phase"] == "takeoff"
    # lifted 1.5 s into the ramp (at ~0.75 of the weight): a strong vehicle, the same newtons on less throttle
    assert expected > 1.2
    assert cycle.thrust_model.throttle(20.0) < ControlCycle(config).thrust_model.throttle(20.0)
    assert not [m for _, m in after.events if "thrust scale" in m]  # once


def test_an_implausible_lift_off_thrust_leaves_the_configured_model() -> None:
    """A lift-off at a thrust that would mean a scale outside the hover calibration's plausible range (here a
    10 m/s climb 4 cm up: an estimator jump, not a lift-off) is said and not used."""
    cycle = ControlCycle(_config())
    (lift, _), _ = _lift_off(cycle, 10.0)
    warned = [m for lvl, m in lift.events if "implausible" in m]
    assert len(warned) == 1 and warned[0].startswith("lift-off: thrust scale"), lift.events
    assert cycle.thrust_model.scale == 1.0


def test_a_nan_climb_rate_at_lift_off_seeds_nothing_and_sends_a_finite_throttle() -> None:
    """A NaN velocity in the first sample off the ground (a broken estimator, a forged frame): no state that cycle,
    so no seed and no exception; the throttle sent stays finite and the configured model stays."""
    cycle = ControlCycle(_config())
    (lift, after), _ = _lift_off(cycle, math.nan)
    assert not [m for _, m in lift.events + after.events if "thrust scale" in m]
    assert cycle.thrust_model.scale == 1.0
    for r in (lift, after):
        assert r.setpoint is None or math.isfinite(r.setpoint.throttle)


def _operator_config() -> Any:
    return config_from_mapping({"link": {"endpoint": "udpout:127.0.0.1:14550"}, "mission": {"takeoff": False}})


def _hand_over(
    cycle: ControlCycle, throttle: float | None, px4: bool = False, n: int = 200, last: Any = "same"
) -> list[Any]:
    """The operator flow: an armed vehicle hovering 1 m up in the hold mode (the autopilot reporting `throttle`,
    and `last` over the ten cycles before the switch unless "same"), switched to the attitude mode at cycle n // 2."""
    snaps = []
    for i in range(n):
        t = (i + 1) * PERIOD_S
        pos = tm.Stamped(tm.LocalPosition((0.0, 0.0, -1.0), (0.0, 0.0, 0.0)), t, t)
        mode = i >= n // 2
        u = last if n // 2 - 10 <= i and last != "same" else throttle
        snaps.append(
            _snap(t, armed=True, attitude_mode=mode, position=pos, landed_state=2, cycle_index=i, px4=px4,
                  autopilot_throttle=u)
        )  # fmt: skip
    return _fly(cycle, snaps)


def test_the_hand_over_flies_on_the_throttle_the_autopilot_hovered_on() -> None:
    """A vehicle 30 % heavier than configured hovers on 0.48, not the configured 0.37: from the hand-over the thrust
    model's scale is W / T_model(0.48), so the first setpoint asks for the thrust that holds it (a campaign run that
    engaged on the configured model sank into the target and crashed), and PX4's stream before OFFBOARD mirrors it."""
    config = _operator_config()
    cycle = ControlCycle(config)
    results = _hand_over(cycle, 0.48, px4=True)
    expected = config.vehicle.weight_n / ControlCycle(config).thrust_model.nominal_thrust_n(0.48)
    assert cycle.thrust_model.scale == pytest.approx(expected)
    engaged = next(r for r in results if r.phase == Phase.CALIBRATE)
    told = [m for _, m in engaged.events if m.startswith("engage: thrust scale")]
    assert len(told) == 1 and f"{expected:.4f}" in told[0] and "0.4800" in told[0], engaged.events
    assert engaged.setpoint is not None and engaged.setpoint.throttle == pytest.approx(0.48, abs=0.01)
    before = [r for r in results if r.phase == Phase.ARM and r.setpoint is not None]
    assert before and all(r.setpoint.throttle == pytest.approx(0.48, abs=1e-6) for r in before)  # PX4's pre-stream


@pytest.mark.parametrize(
    ("throttle", "words"),
    [(None, "reported no throttle"), (0.95, "implausible"), (math.nan, "reported no throttle")],
)
def test_a_hand_over_without_a_plausible_autopilot_throttle_flies_the_configured_model(
    throttle: float | None, words: str
) -> None:
    cycle = ControlCycle(_operator_config())
    results = _hand_over(cycle, throttle)
    engaged = next(r for r in results if r.phase == Phase.CALIBRATE)
    warned = [m for lvl, m in engaged.events if m.startswith("engage:")]
    assert len(warned) == 1 and words in warned[0], engaged.events
    assert cycle.thrust_model.scale == 1.0


@pytest.mark.parametrize(
    ("last", "words"),
    [(None, "reported no throttle"), (0.97, "implausible"), (0.0, "reported no throttle")],
    ids=["went-stale", "forged-or-implausible", "zero"],
)
def test_a_seed_is_dropped_when_the_autopilots_throttle_stops_being_fresh_or_plausible(
    last: float | None, words: str
) -> None:
    """A good hover throttle (0.48) for a second, then none fresh (the stream stopped: the app gives None past
    1.5 s), an implausible one (a forged or broken frame) or 0 just before the switch: the hand-over flies the
    configured model, not the old seed, and says so truly."""
    cycle = ControlCycle(_operator_config())
    results = _hand_over(cycle, 0.48, last=last)
    engaged = next(r for r in results if r.phase == Phase.CALIBRATE)
    told = [m for _, m in engaged.events if m.startswith("engage:")]
    assert len(told) == 1 and words in told[0], engaged.events
    assert "configured thrust model" in told[0]
    assert cycle.thrust_model.scale == 1.0
