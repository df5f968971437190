"""The SITL's hot-path shortcuts (lazy state, quiet-step skips, sensor sampling from the state vector, the
servo at rest) give exactly what the plain path gives: same messages, same outputs, same numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as m

from sitl.autopilot.px4 import Px4Flavour
from sitl.autopilot.streams import StreamScheduler
from sitl.autopilot.truth import GroundTruthPublisher
from sitl.harness import Sim, ack_of
from sitl.physics.arm import ArmServo
from sitl.physics.presets import load_preset
from sitl.physics.sensors import Sensors
from sitl.physics.types import WorldState

ENCODER = m.MAVLink(None, 1, 1)


def _wire(sim: Sim) -> list[tuple[float, int, bytes]]:
    """(time, component, packed frame) of everything sent: the bytes compare every field of every message."""
    out = []
    for t, o in sim.log:
        ENCODER.seq = 0  # the frame bytes without the sequence counter's history
        out.append((t, o.component, o.msg.pack(ENCODER)))
    return out


def _fly(lazy: bool, flavour: str) -> Sim:
    if flavour == "px4":
        s = Sim(Px4Flavour, arming_settle_s=0.0, position_source_delay_s=0.5)
    else:
        s = Sim(arming_settle_s=0.0, position_source_delay_s=0.5, param_values={"GUID_OPTIONS": 8})
    s.lazy_state = lazy
    for msg_id, interval_us in ((30, 10000), (31, 20000), (32, 20000), (36, 100000)):
        s.cmd(m.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us)
    s.run(1.0)
    if flavour == "px4":
        s.run(1.2, (1, 0, 0, 0), 0.3, rate_hz=100.0)  # OFFBOARD needs a setpoint stream first
        assert ack_of(s.cmd(m.MAV_CMD_DO_SET_MODE, 1, 6)).result == 0
    else:
        assert ack_of(s.cmd(m.MAV_CMD_DO_SET_MODE, 1, 20)).result == 0
    assert ack_of(s.cmd(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)).result == 0
    s.send(m.MAVLink_param_request_list_message(1, 1))  # the queued PARAM_VALUEs go out between loop runs
    s.run(4.0, (1, 0, 0, 0), 0.45 if flavour == "px4" else 0.6, rate_hz=100.0)
    s.cmd(m.MAV_CMD_DO_SET_SERVO, 9, 1500)  # the arm moves: the servo leaves rest and comes back to it
    s.run(1.5, (0.9990482, 0.0, -0.0436194, 0.0), 0.55, rate_hz=100.0)
    return s


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_lazy_state_gives_the_same_flight_and_messages(flavour: str) -> None:
    eager, lazy = _fly(False, flavour), _fly(True, flavour)
    assert -eager.world.state().pos_ned_m[2] > 0.5  # it flew (the comparison below is not of two idle runs)
    assert eager.world.state() == lazy.world.state()
    wire_e, wire_l = _wire(eager), _wire(lazy)
    assert len(wire_e) > 1000
    assert wire_e == wire_l
    types = {o.msg.get_type() for _, o in lazy.log}
    assert {"ATTITUDE", "LOCAL_POSITION_NED", "SERVO_OUTPUT_RAW", "DEBUG_FLOAT_ARRAY", "PARAM_VALUE"} <= types
    assert eager.last.motor_pwm_us == lazy.last.motor_pwm_us
    assert eager.last.servo_pwm_us == lazy.last.servo_pwm_us == {**lazy.last.servo_pwm_us, 9: 1500}


def test_ground_truth_next_due_is_when_it_sends() -> None:
    rig = GroundTruthPublisher(25, 100.0)
    ws = Sim().world.state()
    assert rig.next_due_us == 10_000
    sent_at = [t for t in range(0, 1_000_001, 1000) if (t >= rig.next_due_us) == bool(rig.tick(t, ws))]
    assert len(sent_at) == 1001  # never sends before next_due_us, always sends at or after it
    assert rig.next_due_us == 1_010_000


def test_stream_next_due_is_the_earliest_stream() -> None:
    sched = StreamScheduler({0: 1_000_000})
    assert sched.next_due_us is None
    sched.add_link(0, 0)
    assert sched.next_due_us == 1_000_000
    sched.set_interval(0, 30, 10_000, 5_000)
    assert sched.next_due_us == 5_000
    assert sched.due(4_999) == [] and sched.next_due_us == 5_000
    assert sched.due(5_000) == [(0, 30)] and sched.next_due_us == 15_000


def test_sensors_from_state_vector_equal_sensors_from_tuples() -> None:
    params = load_preset("x680").sensors

    def sensors() -> Sensors:
        g = [np.random.Generator(np.random.PCG64(k)) for k in (1, 2, 3)]
        return Sensors(params, True, *g, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0)

    a, b = sensors(), sensors()
    rng = np.random.default_rng(5)
    for k in range(1, 200):
        t = k * 0.001
        s = rng.normal(size=13).tolist()
        f = float(rng.normal())
        a.update(t, (s[6], s[7], s[8], s[9]), (s[10], s[11], s[12]), (s[0], s[1], s[2]), (s[3], s[4], s[5]), f)
        b.update_from_state(t, s, f)
        assert a.attitude() == b.attitude() and a.position() == b.position() and a.load_cell() == b.load_cell()
    assert b.attitude().stamp_s > 0.1 and b.position().stamp_s > 0.1  # samples were taken, not just the first


def test_servo_at_rest_stays_exactly_and_moves_on_a_new_command() -> None:
    arm = load_preset("x680").arm
    sv = ArmServo(arm, 0.001, 0.3)
    for _ in range(100):
        sv.update(0.3)
    assert (sv.angle_rad, sv.rate_rad_s, sv.accel_rad_s2) == (0.3, 0.0, 0.0)
    sv.update(0.5)
    assert sv.angle_rad > 0.3 and sv.rate_rad_s > 0.0 and sv.accel_rad_s2 > 0.0
    for _ in range(5000):
        sv.update(0.5)
    assert sv.angle_rad == pytest.approx(0.5, abs=1e-12)
    sv.update(math.nan)  # a NaN command holds the angle (the normal path, not the rest shortcut)
    assert math.isfinite(sv.angle_rad)


def test_world_state_is_only_built_when_read() -> None:
    calls = []
    sim = Sim()
    world = sim.world
    real = world.state

    def counting() -> WorldState:
        calls.append(world.time_s)
        return real()

    for _ in range(100):
        sim.f.tick(world.time_s, counting, world.attitude_sample(), world.position_sample(), None)
        world.step((1000.0,) * 4, 0.0)
    # the 400 Hz main loop (2.5 ms) and the 100 Hz truth rig (10 ms) read it, the other steps do not
    assert 38 <= len(calls) <= 52
    # with the true attitude and specific force given apart, only the truth rig builds the state
    calls.clear()
    for _ in range(100):
        sim.f.tick(world.time_s, counting, world.attitude_sample(), world.position_sample(), None, world.imu_truth)
        world.step((1000.0,) * 4, 0.0)
    assert 9 <= len(calls) <= 11


def test_imu_truth_is_the_states_attitude_and_specific_force() -> None:
    sim = Sim()
    world = sim.world
    assert world.imu_truth() == (world.state().q_wxyz, world.state().specific_force_frd_m_s2)  # before a step
    for i in range(300):
        world.step((1000.0 + 2.0 * i,) * 4, 0.002 * i)
        q, sf = world.imu_truth()  # computed before the state of this step exists
        st = world.state()
        assert (q, sf) == (st.q_wxyz, st.specific_force_frd_m_s2), i
        assert world.imu_truth() == (q, sf)  # and read from the state once it does


def test_slot_constructor_builds_the_same_frozen_object_and_refuses_what_it_cannot_build() -> None:
    import dataclasses

    import pytest

    from sitl.autopilot.types import MixerOutput, new_mixer_output
    from sitl.physics.types import AttitudeSample, new_attitude_sample, slot_constructor

    args = ((1100.0, 1200.0, 1300.0, 1400.0), (0.1, 0.2, 0.3, 0.4), True, False, True, False)
    fast, slow = new_mixer_output(*args), MixerOutput(*args)
    assert type(fast) is MixerOutput and fast == slow and hash(fast) == hash(slow)
    with pytest.raises(dataclasses.FrozenInstanceError):
        fast.limit_yaw = True  # type: ignore[misc]
    a = new_attitude_sample(0.5, (1.0, 0.0, 0.0, 0.0), (0.0, 0.1, 0.0))
    assert a == AttitudeSample(0.5, (1.0, 0.0, 0.0, 0.0), (0.0, 0.1, 0.0))

    @dataclasses.dataclass(frozen=True, slots=True)
    class Checked:
        x: float

        def __post_init__(self) -> None:  # a constructor that skips this would skip its checks
            if self.x < 0:
                raise ValueError("x < 0")

    @dataclasses.dataclass(slots=True)
    class Mutable:
        x: float

    for cls in (Checked, Mutable):
        with pytest.raises(TypeError, match="frozen, slotted dataclass without __post_init__"):
            slot_constructor(cls)


def test_world_at_rest_skips_steps_and_gives_exactly_the_integrated_result() -> None:
    from sitl.physics.world import World, WorldScenario

    preset = load_preset("x680")
    resting = World(preset, WorldScenario(load_cell_fitted=True), 3)
    plain = World(preset, WorldScenario(load_cell_fitted=True), 3)
    rested = 0
    for i in range(4000):
        # 1.5 s standing still, the servo moving, a push, the motors spinning up (not lifting off)
        pwm = 1000.0 + (min(1.0, (i - 3000) / 400.0) * 200.0 if i >= 3000 else 0.0)
        servo = 0.6 if 1500 <= i < 2100 else 0.0
        if i in (2500, 2600):
            for w in (resting, plain):
                w.set_disturbance((0.4, 0.0, 0.0) if i == 2500 else (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        plain._rest_held = None  # the plain world integrates every step
        resting.step((pwm,) * 4, servo)
        plain.step((pwm,) * 4, servo)
        rested += resting.resting
        assert resting._s == plain._s, i
        assert resting.state() == plain.state(), i
        assert resting.attitude_sample() == plain.attitude_sample(), i
        assert resting.position_sample() == plain.position_sample(), i
        assert resting.load_cell_sample() == plain.load_cell_sample(), i
        if i == 1499:
            assert resting.resting, "standing still with the motors stopped, yet integrating"
        if i in (1500, 2500, 3300):  # the servo's move, the push, spinning motors
            assert not resting.resting, f"an input changed at step {i}, yet still resting"
    assert 1400 < rested < 3000  # the standing time skipped, not the rest of the run


def test_world_in_turbulence_or_touching_the_target_never_rests() -> None:
    from sitl.physics.environment import WindParams
    from sitl.physics.world import World, WorldScenario

    preset = load_preset("x680")
    windy = World(preset, WorldScenario(wind=WindParams(mean_ned_m_s=(2.0, 0.0, 0.0), turbulence_std_m_s=0.5)), 3)
    for _ in range(1000):
        windy.step((1000.0,) * 4, 0.0)
        assert not windy.resting
    # the tip pressed on a floor target with the vehicle on the ground: the tip's anchor is in play
    from sitl.physics.contact import TargetParams

    floor = WorldScenario(target=TargetParams(point_ned_m=(0.0, 0.0, 0.0), inclination_deg=0.0))
    touching = World(preset, floor, 3)
    for _ in range(1000):
        touching.step((1000.0,) * 4, 1.2)  # arm down onto the floor
    assert touching.state().contact.in_contact or touching._tip_active
    assert not touching.resting
