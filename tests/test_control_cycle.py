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
from companion.log.topics import CONTROL_CYCLE
from companion.mavlink import telemetry as tm
from companion.mission import FLYING_PHASES, Phase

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
