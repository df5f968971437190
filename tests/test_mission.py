"""The contact task's state machine (companion/mission.py), driven by a tiny fake vehicle on synthetic inputs."""

import dataclasses
import itertools
import math
from typing import Any

import pytest

from companion.mission import (
    ABORT_STOW_CLEAR_FRACTION,
    BLIND_PHASES,
    CONTACT_LOST_CAUSE,
    CONTACT_PHASES,
    DROP_FORCE_CAUSES,
    END_PHASES,
    POSITION_PHASES,
    Action,
    Geometry,
    Mission,
    MissionInputs,
    MissionOutput,
    MissionParams,
    Phase,
)
from companion.safety import AbortCause

DT = 0.02
MASS, G = 1.8, 9.80665
W = MASS * G
ARM_L, ARM_D = 0.4, 0.1
HOME = (-1.5, 0.0, -1.2)  # on the ground below and before the slope, mission frame (z up)
HAPPY_PATH = [
    Phase.WAIT_LINK,
    Phase.PREFLIGHT,
    Phase.ARM,
    Phase.TAKEOFF,
    Phase.CALIBRATE,
    Phase.GOTO_STANDOFF,
    Phase.APPROACH,
    Phase.CONTACT,
    Phase.RAMP,
    Phase.HOLD,
    Phase.RELEASE,
    Phase.RETRACT,
    Phase.HOVER,
    Phase.RETURN,
    Phase.LAND,
    Phase.DONE,
]


def normal(deg: float) -> tuple[float, float, float]:
    phi = math.radians(deg)
    return (-math.sin(phi), 0.0, math.cos(phi))


def geometry(deg: float = 30.0) -> Geometry:
    return Geometry(normal(deg), ARM_L, ARM_D, W)


def dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


class FakeVehicle:
    """Tracks the mission's reference exactly (one cycle late) and pushes the force the reference asks for once
    the tip is at or below the surface (a stiff spring on the reference's penetration before that, the surface
    stopping the tip: the vehicle still along n there).

    `t_s` is the time of the next step; knobs (`armed`, `attitude_mode`, `abort`, ...) may be set between steps."""

    def __init__(self, params: MissionParams, geo: Geometry, home=HOME, takeoff: bool = True) -> None:
        self.mission = Mission(params, geo)
        self.params, self.geo = params, geo
        self.k = 0
        self.pos, self.vel = home, (0.0, 0.0, 0.0)
        self.armed = self.attitude_mode = self.airborne = not takeoff
        self.link_up_at_s, self.preflight_at_s = 0.1, 0.3
        self.calibrated_after_s = 0.5  # in CALIBRATE
        self.disarm_after_land_s: float | None = 2.0
        self.abort: str | None = None
        self.failure: str | None = None
        self.force_override: float | None = None
        self.force_missing = False  # no force estimate at all (None)
        self.force_scale = 1.0  # the load cell's measured force per commanded newton
        self.block = True  # the surface stops the tip (False: the vehicle follows the reference through it)
        self.vel_override: tuple[float, float, float] | None = None  # the velocity reported instead of the vehicle's
        self.react_to_arm = True
        self.force = 0.0
        self.out: MissionOutput | None = None
        self.trace: list[tuple[float, MissionInputs, MissionOutput]] = []
        self._land_at_s: float | None = None

    @property
    def t_s(self) -> float:
        return self.k * DT

    def tip(self, force_n: float) -> tuple[float, float, float]:
        return self.geo.tip_for_centre(self.pos, self.geo.arm_joint_rad(self.params.force_n), force_n)

    def inputs(self) -> MissionInputs:
        t = self.t_s
        ph = self.mission.phase
        if ph == Phase.CALIBRATE and self.mission.phase_since_s is not None:
            calibrated = t - self.mission.phase_since_s >= self.calibrated_after_s
        else:
            calibrated = ph not in (Phase.WAIT_LINK, Phase.PREFLIGHT, Phase.ARM, Phase.TAKEOFF)
        return MissionInputs(
            t_s=t,
            link_up=t >= self.link_up_at_s,
            preflight_ok=True if t >= self.preflight_at_s else None,
            armed=self.armed,
            attitude_mode=self.attitude_mode,
            pos_m=self.pos,
            vel_m_s=self.vel if self.vel_override is None else self.vel_override,
            force_n=None if self.force_missing else self.force if self.force_override is None else self.force_override,
            hover_calibrated=calibrated,
            abort=self.abort,
            failure=self.failure,
            airborne=self.airborne,
            force_scale=self.force_scale,
        )

    def step(self) -> MissionOutput:
        inp = self.inputs()
        out = self.mission.step(inp)
        self.trace.append((inp.t_s, inp, out))
        self.out = out
        if out.action == Action.ARM and self.react_to_arm:
            self.armed = self.attitude_mode = self.airborne = True
        if out.action == Action.LAND:
            self._land_at_s = inp.t_s
        if self._land_at_s is not None and self.disarm_after_land_s is not None:
            if inp.t_s - self._land_at_s >= self.disarm_after_land_s:
                self.armed = False
        ref = out.reference
        if out.liftoff_s is not None and out.liftoff_s >= 0.1 and self.pos is not None:
            self.pos = (self.pos[0], self.pos[1], self.pos[2] + 0.05)  # the thrust ramp lifts it off
        if ref is not None:
            self.pos, self.vel = ref.pos_m, ref.vel_m_s
        if ref is not None and ref.in_contact:
            self.force = ref.force_n
        elif self.pos is not None:
            depth = -dot(self.tip(0.0), self.geo.normal)
            self.force = max(0.0, 200.0 * depth)
            if depth > 0.0 and ref is not None and self.block:  # the surface stops the tip; the reference goes on
                n = self.geo.normal
                self.pos = tuple(c + depth * k for c, k in zip(self.pos, n, strict=True))
                vn = dot(self.vel, n)
                self.vel = tuple(c - vn * k for c, k in zip(self.vel, n, strict=True))
        self.k += 1
        return out

    def run_until(self, cond, max_s: float = 200.0) -> MissionOutput:
        while self.t_s < max_s:
            out = self.step()
            if cond(out):
                return out
        raise AssertionError(f"condition not met by {max_s} s; phase {self.mission.phase}")

    def run_to(self, phase: Phase, max_s: float = 200.0) -> MissionOutput:
        return self.run_until(lambda o: o.phase == phase, max_s)

    def phases(self) -> list[Phase]:
        seq: list[Phase] = []
        for _, _, o in self.trace:
            if not seq or seq[-1] != o.phase:
                seq.append(o.phase)
        return seq

    def entered_at(self, phase: Phase) -> float:
        return next(t for t, _, o in self.trace if o.phase == phase)

    def rows(self, phase: Phase):
        return [(t, i, o) for t, i, o in self.trace if o.phase == phase]


def fast_params(**kw) -> MissionParams:
    base = dict(settle_s=0.2, contact_settle_s=0.4, hold_s=1.0, ramp_s=2.0, release_s=1.0, hover_after_s=0.4)
    base.update(kw)
    return MissionParams(**base)


# ---- the happy path ------------------------------------------------------------------------------------


def test_happy_path_visits_every_phase_in_order_with_one_arm_and_one_land():
    p = fast_params()
    v = FakeVehicle(p, geometry(30.0))
    v.run_to(Phase.DONE)
    assert v.phases() == HAPPY_PATH
    actions = [(o.phase, o.action) for _, _, o in v.trace if o.action is not None]
    assert actions == [(Phase.ARM, Action.ARM), (Phase.LAND, Action.LAND)]
    # a message on every phase change, and only there (and the take-off's lift-off)
    prev = None
    for _, _, o in v.trace:
        if prev is not None and not (o.message or "").startswith("lift-off"):
            assert (o.message is not None) == (o.phase != prev), (o.phase, o.message)
        prev = o.phase
    takeoff = [o for _, _, o in v.rows(Phase.TAKEOFF)]
    lift = next(i for i, o in enumerate(takeoff) if o.liftoff_s is None)
    assert lift > 0 and all(o.reference is None and o.stream for o in takeoff[:lift])  # open-loop thrust ramp
    assert takeoff[lift].message.startswith("lift-off") and takeoff[lift].reference is not None
    # the loop is force-controlled exactly in the contact phases, with the profile's force
    for _, _, o in v.trace:
        if o.reference is not None:
            assert o.reference.in_contact == (o.phase in CONTACT_PHASES)
            assert o.reference.force_n == (o.force_ref_n if o.reference.in_contact else 0.0)
        if o.phase not in CONTACT_PHASES:
            assert o.force_ref_n == 0.0
    # no closed-loop control on the ground (idle setpoints), none after handing over to land
    for ph in (Phase.WAIT_LINK, Phase.PREFLIGHT, Phase.ARM, Phase.LAND, Phase.DONE):
        assert all(o.reference is None for _, _, o in v.rows(ph))
    assert v.mission.abort_cause is None and v.mission.failure is None


def test_happy_path_geometry_of_the_waypoints():
    # settle_s long enough that every waypoint is reached only after its segment has ended (exact end points)
    p = fast_params(takeoff_height_m=0.5, settle_s=3.0)
    geo = geometry(30.0)
    n = geo.normal
    pose = geo.arm_joint_rad(p.force_n)
    v = FakeVehicle(p, geo)
    v.run_to(Phase.DONE)
    # take-off: straight up above home to the standoff height + takeoff_height_m
    top = v.rows(Phase.TAKEOFF)[-1][2].reference.pos_m
    assert v.rows(Phase.CALIBRATE)[-1][2].reference.pos_m == top  # calibrating holds there
    standoff = v.rows(Phase.GOTO_STANDOFF)[-1][2].reference.pos_m
    assert top == pytest.approx((HOME[0], HOME[1], standoff[2] + 0.5), abs=1e-9)
    # the standoff tip is standoff_m from the contact point along n (arm at the contact pose, level)
    assert geo.tip_for_centre(standoff, pose, 0.0) == pytest.approx(tuple(p.standoff_m * c for c in n), abs=1e-9)
    # the approach runs along -n from the standoff
    for _, _, o in v.rows(Phase.APPROACH):
        d = sub(o.reference.pos_m, standoff)
        assert math.hypot(d[0] - dot(d, n) * n[0], d[2] - dot(d, n) * n[2]) == pytest.approx(0.0, abs=1e-9)
        assert dot(d, n) <= 1e-12
        assert o.arm_joint_rad == pytest.approx(pose)
    # in contact the tip stays where it touched; the centre swings about it with the force's pitch
    tip0 = v.mission._tip_m
    assert dot(tip0, n) == pytest.approx(0.0, abs=0.02)  # touched within 2 cm of the configured plane
    for _, _, o in v.rows(Phase.RAMP) + v.rows(Phase.HOLD):
        assert geo.tip_for_centre(o.reference.pos_m, pose, o.force_ref_n) == pytest.approx(tip0, abs=1e-9)
        assert o.arm_joint_rad == pytest.approx(pose)
    # take-off, landing: the arm is stowed
    assert all(o.arm_joint_rad == p.stow_joint_rad for _, _, o in v.rows(Phase.TAKEOFF) + v.rows(Phase.RETURN))
    # return: level at the current height, back above home
    ret = v.rows(Phase.RETURN)
    start, end = ret[0][2].reference.pos_m, ret[-1][2].reference.pos_m
    assert end[0] == pytest.approx(HOME[0], abs=1e-6) and end[1] == pytest.approx(HOME[1], abs=1e-6)
    assert all(o.reference.pos_m[2] == pytest.approx(start[2]) for _, _, o in ret)


@pytest.mark.parametrize("scale", [1.25, 0.8])
def test_a_measured_force_scale_swings_the_contact_centre_to_the_pitch_of_the_commanded_force(scale):
    # the loop commands profile / scale: a heavier vehicle (scale > 1) leans less, and the centre follows; a
    # lighter one keeps the profile's pitch (leaning further would need the least collective)
    p = fast_params()
    geo = geometry(30.0)
    pose = geo.arm_joint_rad(p.force_n)
    v = FakeVehicle(p, geo)
    v.force_scale = scale
    v.run_to(Phase.DONE)
    tip0 = v.mission._tip_m
    rows = v.rows(Phase.HOLD)
    assert rows
    for _, _, o in rows:
        f = o.force_ref_n
        lean = f / scale if scale > 1.0 else f
        assert geo.tip_for_centre(o.reference.pos_m, pose, lean) == pytest.approx(tip0, abs=1e-9)
    if scale > 1.0:  # and it is a different centre from the profile's
        assert geo.tip_for_centre(rows[0][2].reference.pos_m, pose, p.force_n)[0] != pytest.approx(tip0[0], abs=1e-3)
    m = Mission(p, geo)
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="force_scale"):
            m.step(dataclasses.replace(v.trace[0][1], force_scale=bad))


def test_ramp_follows_the_quintic_and_its_rate_feedforward_is_its_derivative():
    p = fast_params(ramp_s=2.0, preload_n=1.0, force_n=10.0)
    v = FakeVehicle(p, geometry(30.0))
    v.run_to(Phase.DONE)
    t_ramp = v.entered_at(Phase.RAMP)
    ramp = {round((t - t_ramp) / DT): o for t, _, o in v.rows(Phase.RAMP)}
    span = p.force_n - p.preload_n
    half = round(p.ramp_s / 2 / DT)
    assert ramp[0].force_ref_n == pytest.approx(p.preload_n)
    assert ramp[half].force_ref_n == pytest.approx(p.preload_n + span / 2)
    assert ramp[half].reference.force_rate_n_s == pytest.approx(1.875 * span / p.ramp_s)  # peak of 30 x^2 (1-x)^2
    quarter = round(p.ramp_s / 4 / DT)
    assert ramp[quarter].force_ref_n == pytest.approx(p.preload_n + span * (10 - 15 / 4 + 6 / 16) / 64)
    # the ramp's end is the first HOLD cycle, at force_n exactly
    hold = v.rows(Phase.HOLD)
    assert hold[0][0] - t_ramp == pytest.approx(p.ramp_s, abs=DT / 2)
    assert all(o.force_ref_n == p.force_n and o.reference.force_rate_n_s == 0.0 for _, _, o in hold)
    # monotone, and the rate feed-forward is the derivative of the force reference (central differences)
    keys = sorted(ramp)
    assert all(ramp[a].force_ref_n < ramp[b].force_ref_n for a, b in itertools.pairwise(keys[1:]))
    for k in keys[1:-1]:
        deriv = (ramp[k + 1].force_ref_n - ramp[k - 1].force_ref_n) / (2 * DT)
        assert ramp[k].reference.force_rate_n_s == pytest.approx(deriv, abs=0.02 * span / p.ramp_s)
    # release: the mirror image, rate negative
    t_rel = v.entered_at(Phase.RELEASE)
    rel = {round((t - t_rel) / DT): o for t, _, o in v.rows(Phase.RELEASE)}
    mid = round(p.release_s / 2 / DT)
    assert rel[mid].force_ref_n == pytest.approx(p.force_n - span / 2)
    assert rel[mid].reference.force_rate_n_s == pytest.approx(-1.875 * span / p.release_s)


def test_hold_and_contact_settle_durations():
    p = fast_params(hold_s=1.5, contact_settle_s=0.6)
    v = FakeVehicle(p, geometry(30.0))
    v.run_to(Phase.DONE)
    # the first cycle with hold_s (contact_settle_s) elapsed; on a 20 ms grid that is one cycle late at most
    hold = v.entered_at(Phase.RELEASE) - v.entered_at(Phase.HOLD)
    settle = v.entered_at(Phase.RAMP) - v.entered_at(Phase.CONTACT)
    assert p.hold_s - 1e-9 <= hold <= p.hold_s + DT + 1e-9
    assert p.contact_settle_s - 1e-9 <= settle <= p.contact_settle_s + DT + 1e-9
    assert all(o.force_ref_n == p.preload_n for _, _, o in v.rows(Phase.CONTACT))


@pytest.mark.parametrize("slope_deg", [0.0, 60.0, 90.0])
def test_happy_path_on_a_floor_a_steep_slope_and_a_wall(slope_deg):
    p = fast_params(force_n=5.0)
    home = (-2.0, 0.0, -1.0) if slope_deg > 0.0 else (-1.0, 0.0, -0.6)
    v = FakeVehicle(p, geometry(slope_deg), home=home)
    v.run_to(Phase.DONE)
    assert v.phases() == HAPPY_PATH


# ---- contact detection, approach failures --------------------------------------------------------------


def at_approach(**kw) -> FakeVehicle:
    v = FakeVehicle(fast_params(**kw), geometry(30.0))
    v.run_to(Phase.APPROACH)
    v.force_override = 0.0
    return v


def test_contact_needs_the_force_above_threshold_for_the_confirm_time():
    p_confirm = 0.09
    v = at_approach(contact_force_n=0.8, contact_confirm_s=p_confirm, contact_window_m=1.0)  # geometry: below
    v.step()
    v.force_override = 3.0  # a single spike
    assert v.step().phase == Phase.APPROACH
    v.force_override = 0.0
    assert v.step().phase == Phase.APPROACH
    v.force_override = 0.79  # just under the threshold, held: no contact
    for _ in range(20):
        assert v.step().phase == Phase.APPROACH
    v.force_override = 0.8
    t_first = v.t_s
    out = v.run_to(Phase.CONTACT, max_s=v.t_s + 1.0)
    assert v.trace[-1][0] - t_first == pytest.approx(0.1, abs=1e-9)  # the first sample 0.09 s after the first
    assert out.message == "contact detected at 0.80 N"
    assert out.force_ref_n == v.params.preload_n
    assert out.reference.in_contact and out.reference.force_n == v.params.preload_n


def test_a_gap_in_the_force_restarts_the_confirmation():
    v = at_approach(contact_confirm_s=0.09, contact_window_m=1.0)
    v.force_override = 2.0
    for _ in range(4):  # 0.06 s above the threshold
        assert v.step().phase == Phase.APPROACH
    v.force_missing = True  # no estimate for one cycle: not contact
    assert v.step().phase == Phase.APPROACH
    v.force_missing = False
    for _ in range(4):
        assert v.step().phase == Phase.APPROACH
    v.force_override = 0.3  # below the threshold for one cycle
    assert v.step().phase == Phase.APPROACH
    v.force_override = 2.0
    for _ in range(5):
        assert v.step().phase == Phase.APPROACH
    assert v.step().phase == Phase.CONTACT


def test_a_force_read_while_the_vehicle_moves_along_the_normal_is_not_contact():
    # Mid-bounce the thrust-and-attitude estimate reads the loop's push with the tip in the air (seen at 50 Hz on
    # PX4: >= 0.8 N for 50 ms, the true force 0). Contact needs the vehicle still along n as well.
    v = at_approach(contact_confirm_s=0.09, contact_window_m=1.0)
    n = v.geo.normal
    v.force_override = 2.0
    for vn in (0.05, -0.05, 0.03):  # off the surface, back towards it, slowing at the top of a hop
        v.vel_override = (vn * n[0], 0.2, vn * n[2])  # moving along the surface (y) does not count
        for _ in range(10):
            assert v.step().phase == Phase.APPROACH
    v.vel_override = (0.02 * n[0], 0.0, 0.02 * n[2])  # still: under contact_still_m_s (0.025 m/s)
    for _ in range(4):  # 0.08 s of the 0.09 s
        assert v.step().phase == Phase.APPROACH
    v.vel_override = (0.04 * n[0], 0.0, 0.04 * n[2])  # one moving sample restarts the confirmation
    assert v.step().phase == Phase.APPROACH
    v.vel_override = (0.0, 0.3, 0.0)
    for _ in range(5):
        assert v.step().phase == Phase.APPROACH
    assert v.step().phase == Phase.CONTACT
    v.vel_override = None
    assert v.step().phase == Phase.CONTACT


def test_the_ramp_waits_for_the_vehicle_still_on_the_target_and_a_bounce_that_never_settles_aborts():
    p = fast_params(contact_settle_s=0.4, contact_confirm_s=0.1, contact_settle_timeout_s=1.0)
    v = FakeVehicle(p, geometry(30.0))
    v.run_to(Phase.CONTACT)
    t_contact = v.trace[-1][0]
    n = v.geo.normal
    hop = [0.06, 0.03, 0.0, -0.03, -0.06, -0.02]  # the vehicle's speed along n bouncing on the target
    k = 0
    while v.t_s < t_contact + 0.8:  # twice the settle time: still bouncing, no ramp
        vn = hop[k % len(hop)]
        v.vel_override = (vn * n[0], 0.0, vn * n[2])
        assert v.step().phase == Phase.CONTACT
        k += 1
    v.vel_override = None  # settled: the ramp after contact_confirm_s of stillness
    out = v.run_to(Phase.RAMP, max_s=v.t_s + 0.2)
    assert out.message == "preload settled: ramping"
    assert v.trace[-1][0] - t_contact >= 0.8 + p.contact_confirm_s - 1e-9
    assert all(o.force_ref_n == p.preload_n for _, _, o in v.rows(Phase.CONTACT))
    # a bounce that does not settle: abort (back off, land) once settle + timeout has passed
    w = FakeVehicle(p, geometry(30.0))
    w.run_to(Phase.CONTACT)
    t_contact = w.trace[-1][0]
    w.vel_override = (0.05 * n[0], 0.0, 0.05 * n[2])
    out = w.run_until(lambda o: o.phase != Phase.CONTACT, max_s=t_contact + 3.0)
    assert out.phase == Phase.ABORT and "contact not settling" in out.message, out.message
    assert w.trace[-1][0] - t_contact == pytest.approx(p.contact_settle_s + p.contact_settle_timeout_s, abs=2 * DT)
    w.vel_override = None
    w.run_to(Phase.DONE)
    assert w.phases()[-4:] == [Phase.ABORT, Phase.RETURN, Phase.LAND, Phase.DONE]


def test_a_force_far_from_the_configured_surface_is_not_contact():
    # the real ArduPilot flight: a thrust bias read +0.8 N 0.29 m short of the surface; contact needs both to agree
    v = at_approach(contact_confirm_s=0.05, contact_window_m=0.1)
    v.force_override = 0.9
    notices = []
    for _ in range(20):  # at the standoff, 0.3 m out
        out = v.step()
        assert out.phase == Phase.APPROACH
        if out.message:
            notices.append(out.message)
    assert len(notices) == 1 and "not taken as contact" in notices[0] and "from the configured surface" in notices[0]
    v.force_override = None  # the real force: the fake vehicle pushes once the tip reaches the surface
    out = v.run_to(Phase.CONTACT, max_s=v.t_s + 30.0)
    tip_gap = dot(v.tip(0.0), v.geo.normal)
    assert tip_gap <= 0.1


def test_approach_without_contact_aborts_with_a_message_and_lands():
    p = fast_params()
    v = at_approach()
    v.force_override = 0.0
    t0 = v.trace[-1][0]
    out = v.run_to(Phase.ABORT)
    assert out.message == ("abort in approach: no contact by the end of the approach: is the target where configured?")
    # the approach segment is standoff + overshoot long at a quintic's 1.875 x mean speed; 1 s of grace after it
    duration = 1.875 * (p.standoff_m + p.approach_overshoot_m) / p.approach_speed_m_s
    assert v.trace[-1][0] - t0 == pytest.approx(duration + 1.0, abs=2 * DT)
    assert v.mission.abort_cause.startswith("no contact")
    v.run_to(Phase.DONE)
    assert v.phases()[-4:] == [Phase.ABORT, Phase.RETURN, Phase.LAND, Phase.DONE]
    assert [o.action for _, _, o in v.trace if o.action is not None] == [Action.ARM, Action.LAND]


# ---- aborts --------------------------------------------------------------------------------------------


def test_abort_in_hold_releases_the_force_backs_off_along_n_then_returns_and_lands():
    # an operator's abort: the force is released over abort_release_s (a lost contact, a jump or a limit drop it)
    p = fast_params(hold_s=5.0, abort_release_s=0.4, abort_backoff_m=0.5, hover_after_s=0.4)
    geo = geometry(30.0)
    n = geo.normal
    v = FakeVehicle(p, geo)
    v.run_to(Phase.HOLD)
    for _ in range(10):
        v.step()
    v.abort = "operator: operator abort: SIGTERM"
    start = v.pos
    out = v.step()
    assert out.phase == Phase.ABORT
    assert out.message == "abort in hold: operator: operator abort: SIGTERM"
    assert out.force_ref_n == pytest.approx(p.force_n)  # the release starts from the held force
    v.abort = None
    t_abort = v.trace[-1][0]
    v.run_to(Phase.DONE)
    abort_rows = v.rows(Phase.ABORT)
    by_k = {round((t - t_abort) / DT): o for t, _, o in abort_rows}
    half = round(p.abort_release_s / 2 / DT)
    assert by_k[half].force_ref_n == pytest.approx(p.force_n / 2)
    assert by_k[half].reference.in_contact
    forces = [o.force_ref_n for _, _, o in abort_rows]
    assert all(a >= b for a, b in itertools.pairwise(forces))
    released = [(t, i, o) for t, i, o in abort_rows if t - t_abort >= p.abort_release_s - 1e-9]
    assert released and all(o.force_ref_n == 0.0 and not o.reference.in_contact for _, _, o in released)
    # the arm posed while the tip is near the surface (it holds the body off the target), stowed once clear of it
    gaps = [v.mission.tip_gap_m(i.pos_m) for _, i, _ in released]
    clear = ABORT_STOW_CLEAR_FRACTION * p.abort_backoff_m
    assert min(gaps) < clear < max(gaps)  # both shown
    for gap, (_, _, o) in zip(gaps, released, strict=True):
        assert o.arm_joint_rad == (p.stow_joint_rad if gap >= clear else geo.arm_joint_rad(p.force_n)), gap
    # backing off along +n by abort_backoff_m from where the abort found the vehicle
    last = abort_rows[-1][2].reference.pos_m
    assert sub(last, start) == pytest.approx(tuple(p.abort_backoff_m * c for c in n), abs=1e-6)
    assert v.phases()[-4:] == [Phase.ABORT, Phase.RETURN, Phase.LAND, Phase.DONE]
    assert [o.action for _, _, o in v.trace if o.action is not None] == [Action.ARM, Action.LAND]
    assert v.mission.abort_cause == "operator: operator abort: SIGTERM" and v.mission.failure is None


@pytest.mark.parametrize(
    "cause",
    [
        AbortCause.CONTACT_LOST.value + ": contact lost: the vehicle moved 0.061 m past the surface along -n",
        AbortCause.POSITION_JUMP.value + ": position jumped 0.300 m off its velocity in one sample",
        AbortCause.FORCE_LIMIT.value + ": contact force 11.14 N (load cell) reached the limit 11 N",
        AbortCause.TILT_LIMIT.value + ": tilt 45.0 deg reached the limit 45 deg",
    ],
)
def test_an_abort_for_a_lost_contact_a_position_jump_or_a_limit_drops_the_force_at_once(cause):
    """Pushing on is what endangers after these: into nothing (the surface gone), along the surface (the contact's
    reference in the frame before the jump), harder or more tilted (a limit). The force is not released over
    abort_release_s but dropped (tests/test_faults.py and test_fly_e2e.py show flights that struck the target
    before)."""
    assert cause.startswith(DROP_FORCE_CAUSES) and CONTACT_LOST_CAUSE in DROP_FORCE_CAUSES
    p = fast_params(hold_s=5.0, abort_release_s=0.4)
    v = FakeVehicle(p, geometry(30.0))
    v.run_to(Phase.HOLD)
    v.step()
    v.abort = cause
    out = v.step()
    assert out.phase == Phase.ABORT and out.force_ref_n == 0.0 and not out.reference.in_contact
    v.abort = None
    v.run_to(Phase.DONE)
    assert all(o.force_ref_n == 0.0 for _, _, o in v.rows(Phase.ABORT))
    assert v.phases()[-4:] == [Phase.ABORT, Phase.RETURN, Phase.LAND, Phase.DONE]


def test_later_causes_after_an_abort_change_nothing():
    v = FakeVehicle(fast_params(), geometry(30.0))
    v.run_to(Phase.HOLD)
    v.abort = "operator"
    v.step()
    v.abort = "position_error: 0.7 m"
    v.run_to(Phase.DONE)
    assert v.mission.abort_cause == "operator"
    assert sum(o.phase == Phase.ABORT and o.message is not None for _, _, o in v.trace) == 1


def test_an_attitude_mode_loss_hands_the_vehicle_over_and_streams_nothing_after():
    v = FakeVehicle(fast_params(), geometry(30.0))
    v.run_to(Phase.GOTO_STANDOFF)
    assert v.out.stream
    v.attitude_mode = False  # e.g. the autopilot's own failsafe, or the pilot taking over
    first = v.step()
    assert first.phase == Phase.PILOT and first.reference is None and not first.stream and first.action is None
    assert first.message == "the autopilot left the attitude mode in goto_standoff: the autopilot has the vehicle"
    v.attitude_mode = True  # even back in the attitude mode: the companion never re-takes the vehicle
    for _ in range(round(30.0 / DT)):
        out = v.step()
        assert out.phase == Phase.PILOT and out.reference is None and not out.stream and out.action is None
    assert v.mission.abort_cause == "handed over: the autopilot left the attitude mode (goto_standoff)"
    assert Phase.ABORT not in v.phases()
    v.armed = v.airborne = False  # the pilot landed it
    out = v.step()
    assert out.phase == Phase.DONE and out.message == "landed and disarmed by the autopilot / pilot"


def test_a_disarm_during_the_abort_hands_over_and_ends_once_landed():
    v = FakeVehicle(fast_params(), geometry(30.0))
    v.run_to(Phase.HOLD)
    v.abort = "operator"
    v.step()
    v.abort = None
    v.armed = False
    out = v.step()
    assert out.phase == Phase.PILOT and not out.stream
    assert v.mission.abort_cause == "operator"  # the first cause is kept
    v.airborne = False
    assert v.step().phase == Phase.DONE


def test_pilot_phase_ends_after_the_bounded_wait_if_the_vehicle_stays_up():
    v = FakeVehicle(fast_params(pilot_wait_s=3.0), geometry(30.0))
    v.run_to(Phase.HOLD)
    v.attitude_mode = False
    v.step()
    t0 = v.t_s
    out = v.run_to(Phase.DONE, max_s=100.0)
    assert v.trace[-1][0] - t0 == pytest.approx(3.0, abs=2 * DT)
    assert out.message == "the pilot has the vehicle (waited 3 s)"


@pytest.mark.parametrize("phase", [Phase.WAIT_LINK, Phase.PREFLIGHT, Phase.ARM])
def test_abort_before_takeoff_fails_with_no_action(phase):
    v = FakeVehicle(fast_params(), geometry(30.0))
    v.armed = False
    if phase != Phase.WAIT_LINK:
        v.run_to(phase)
    else:
        v.link_up_at_s = 99.0
        v.step()
    v.failure = "preflight: EKF not healthy"
    out = v.step()
    assert out.phase == Phase.FAILED
    assert out.message == f"failed in {phase.value}: preflight: EKF not healthy"
    for _ in range(20):
        out = v.step()
        assert out.phase == Phase.FAILED and out.reference is None and out.action is None and out.message is None
    assert all(o.action is None for _, _, o in v.trace)
    assert v.mission.failure == "preflight: EKF not healthy"


def test_no_heartbeat_within_the_link_timeout_fails():
    p = fast_params(link_timeout_s=2.0)
    v = FakeVehicle(p, geometry(30.0))
    v.link_up_at_s = 1e9
    out = v.run_to(Phase.FAILED, max_s=10.0)
    assert v.trace[-1][0] == pytest.approx(2.0 + DT, abs=DT / 2 + 1e-9)  # first cycle past the timeout
    assert out.message == "failed in wait_link: no autopilot heartbeat within 2 s"


def test_preflight_waits_for_the_checks_and_a_position():
    v = FakeVehicle(fast_params(), geometry(30.0))
    v.preflight_at_s = 5.0
    v.run_to(Phase.PREFLIGHT)
    for _ in range(100):
        assert v.step().phase == Phase.PREFLIGHT
    v.preflight_at_s = 0.0
    v.pos = None  # type: ignore[assignment]
    for _ in range(10):
        assert v.step().phase == Phase.PREFLIGHT
    v.pos = HOME
    assert v.step().phase == Phase.ARM


def test_disarm_in_flight_hands_over():
    # Disarmed, nothing can be flown: the cause is kept, no setpoint and no landing request.
    v = FakeVehicle(fast_params(), geometry(30.0))
    v.run_to(Phase.GOTO_STANDOFF)
    v.armed = False
    out = v.step()
    assert out.phase == Phase.PILOT and not out.stream and out.reference is None
    assert v.mission.abort_cause == "handed over: disarmed (goto_standoff)"
    assert out.message == "disarmed in goto_standoff: the autopilot has the vehicle"
    assert [o.action for _, _, o in v.trace if o.action is not None] == [Action.ARM]


@pytest.mark.parametrize("phase", [Phase.TAKEOFF, Phase.APPROACH, Phase.RAMP, Phase.ABORT, Phase.RETURN])
def test_leaving_the_attitude_mode_hands_over_in_every_flying_phase(phase):
    v = FakeVehicle(fast_params(), geometry(30.0))
    if phase in (Phase.ABORT, Phase.RETURN):
        v.run_to(Phase.HOLD)
        v.abort = "operator"
    v.run_to(phase)
    v.step()
    v.attitude_mode = False
    out = v.step()
    assert out.phase == Phase.PILOT
    assert out.message == f"the autopilot left the attitude mode in {phase.value}: the autopilot has the vehicle"
    assert out.reference is None and not out.stream and out.action is None


def test_lost_position_in_flight_aborts():
    v = FakeVehicle(fast_params(), geometry(30.0))
    v.run_to(Phase.CALIBRATE)
    v.pos = None  # type: ignore[assignment]
    out = v.step()
    assert out.phase == Phase.ABORT
    assert v.mission.abort_cause == "no valid position (calibrate)"


def test_hover_calibration_timeout_aborts():
    p = fast_params(calibrate_timeout_s=2.0)
    v = FakeVehicle(p, geometry(30.0))
    v.calibrated_after_s = 1e9
    v.run_to(Phase.CALIBRATE)
    t0 = v.trace[-1][0]
    out = v.run_to(Phase.ABORT)
    assert out.message == "abort in calibrate: hover calibration not done within 2 s"
    assert v.trace[-1][0] - t0 == pytest.approx(2.0 + DT, abs=DT / 2 + 1e-9)


# ---- operator flow, landing ----------------------------------------------------------------------------


def test_without_takeoff_waits_for_armed_airborne_attitude_mode_and_never_arms():
    p = fast_params(takeoff=False)
    engaged_at = (-1.0, 0.0, 0.8)
    v = FakeVehicle(p, geometry(30.0), home=engaged_at, takeoff=False)
    v.armed = v.attitude_mode = v.airborne = False
    v.run_to(Phase.ARM)
    for knobs in [(False, False, False), (True, False, True), (True, True, False), (False, True, True)]:
        v.armed, v.attitude_mode, v.airborne = knobs
        for _ in range(10):
            out = v.step()
            assert out.phase == Phase.ARM and out.action is None and out.reference is None
    v.armed = v.attitude_mode = v.airborne = True
    out = v.step()
    assert out.phase == Phase.CALIBRATE
    assert out.message == "engaged by the operator: calibrating"
    assert out.reference.pos_m == engaged_at  # holds where it was engaged
    v.run_to(Phase.DONE)
    assert Phase.TAKEOFF not in v.phases()
    assert [o.action for _, _, o in v.trace if o.action is not None] == [Action.LAND]
    # it lands back where it was engaged (x, y)
    end = v.rows(Phase.RETURN)[-1][2].reference.pos_m
    assert (end[0], end[1]) == pytest.approx((engaged_at[0], engaged_at[1]), abs=1e-6)


def test_arm_is_requested_once_even_if_arming_is_slow():
    v = FakeVehicle(fast_params(), geometry(30.0))
    v.react_to_arm = False  # the autopilot takes its time
    v.run_to(Phase.ARM)
    for _ in range(100):
        v.step()
    assert [o.action for _, _, o in v.trace].count(Action.ARM) == 1
    assert v.mission.phase == Phase.ARM
    v.armed, v.attitude_mode = True, False  # armed but not yet in the attitude mode: still waiting
    for _ in range(10):
        assert v.step().phase == Phase.ARM
    v.attitude_mode = True
    assert v.step().phase == Phase.TAKEOFF
    assert [o.action for _, _, o in v.trace].count(Action.ARM) == 1


def test_the_take_off_flow_streams_from_its_own_arm_request_only():
    v = FakeVehicle(fast_params(), geometry(30.0))
    v.run_to(Phase.TAKEOFF)
    before = [o for _, _, o in v.trace if o.phase in (Phase.WAIT_LINK, Phase.PREFLIGHT)]
    assert before and not any(o.stream for o in before)
    arm = [o for _, _, o in v.trace if o.phase == Phase.ARM]
    assert not arm[0].stream and arm[1].action == Action.ARM and all(o.stream for o in arm[1:])
    assert v.out.stream


def test_a_companion_started_with_the_vehicle_armed_takes_nothing_over_in_the_take_off_flow():
    v = FakeVehicle(fast_params(), geometry(30.0))
    v.armed = v.attitude_mode = v.airborne = True  # restarted in the air
    out = v.run_to(Phase.PILOT, max_s=5.0)
    assert out.message == "found armed at start in arm: the autopilot has the vehicle"
    for _ in range(200):
        out = v.step()
        assert out.phase == Phase.PILOT and not out.stream and out.reference is None
    assert all(o.action is None and not o.stream for _, _, o in v.trace)
    v.armed = v.airborne = False
    assert v.step().phase == Phase.DONE
    assert v.mission.abort_cause == "the vehicle was already armed when the companion started"


def test_the_operator_flow_engages_only_on_a_hand_over_it_saw():
    p = fast_params(takeoff=False)
    v = FakeVehicle(p, geometry(30.0), home=(-1.0, 0.0, 0.8), takeoff=False)  # armed, airborne, attitude mode
    v.run_to(Phase.ARM)
    notices = []
    for _ in range(300):
        out = v.step()
        assert out.phase == Phase.ARM and not out.stream and out.reference is None and out.action is None
        if out.message:
            notices.append(out.message)
    assert len(notices) == 1 and "staying passive until a fresh hand-over" in notices[0]
    v.attitude_mode = False  # the pilot takes it out of the attitude mode ...
    assert v.step().phase == Phase.ARM
    v.attitude_mode = True  # ... and hands it over again: that one counts
    out = v.step()
    assert out.phase == Phase.CALIBRATE and out.stream


def test_the_operator_flow_after_a_completed_task_ends_cleanly_when_the_pilot_takes_over():
    p = fast_params(takeoff=False, land_after=False)
    v = FakeVehicle(p, geometry(30.0), home=(-1.0, 0.0, 0.8), takeoff=False)
    v.armed = v.attitude_mode = v.airborne = False
    v.run_to(Phase.ARM)
    v.step()
    v.armed = v.attitude_mode = v.airborne = True
    v.run_to(Phase.HOVER)
    for _ in range(50):
        v.step()
    v.attitude_mode = False  # LOITER
    assert v.step().phase == Phase.PILOT
    v.armed = v.airborne = False
    assert v.step().phase == Phase.DONE
    assert v.mission.completed and v.mission.abort_cause is None


def _engaged_operator_flow(**params: Any) -> FakeVehicle:
    """The operator flow without land_after, handed over and calibrating."""
    v = FakeVehicle(fast_params(takeoff=False, land_after=False, **params), geometry(30.0), (-1.0, 0.0, 0.8), False)
    v.armed = v.attitude_mode = v.airborne = False
    v.run_to(Phase.ARM)
    v.step()
    v.armed = v.attitude_mode = v.airborne = True
    return v


def test_the_mission_says_when_it_waits_for_the_pilot_after_the_task():
    v = _engaged_operator_flow()
    while v.mission.phase != Phase.HOVER:
        assert not v.mission.waiting_for_pilot, v.mission.phase  # flying the task: not for the pilot yet
        v.step()
        assert v.t_s < 200.0
    assert v.mission.waiting_for_pilot and v.mission.completed


def test_the_mission_waits_for_the_pilot_after_an_abort_only_once_released_and_backed_off():
    v = _engaged_operator_flow()
    v.run_to(Phase.HOLD)
    v.abort = "force_limit"
    v.step()
    assert v.mission.phase == Phase.ABORT and not v.mission.waiting_for_pilot  # dropping the force, backing off
    seen_at = None
    while seen_at is None and v.t_s < 100.0:
        v.step()
        if v.mission.waiting_for_pilot:
            seen_at = v.t_s
    assert seen_at is not None and v.mission.phase == Phase.ABORT
    assert v.mission.params.abort_release_s <= seen_at - v.mission.phase_since_s
    assert v.out is not None and v.out.force_ref_n == 0.0 and v.out.stream  # it still flies the hover meanwhile


def test_a_mission_that_lands_by_itself_never_waits_for_the_pilot():
    v = FakeVehicle(fast_params(), geometry(30.0))
    while v.mission.phase not in (Phase.DONE, Phase.FAILED):
        assert not v.mission.waiting_for_pilot, v.mission.phase
        v.step()
        assert v.t_s < 300.0


def test_a_take_back_on_the_first_cycle_at_standoff_is_still_the_clean_end():
    """The task is complete once the retract reaches the standoff: a pilot who takes back control on the very next
    cycle (seen end to end: the companion descheduled while the pilot's LOITER arrived) ends it cleanly, exit 0,
    not as a hand-over mid-task (exit 3)."""
    p = fast_params(takeoff=False, land_after=False)
    v = FakeVehicle(p, geometry(30.0), home=(-1.0, 0.0, 0.8), takeoff=False)
    v.armed = v.attitude_mode = v.airborne = False
    v.run_to(Phase.ARM)
    v.step()
    v.armed = v.attitude_mode = v.airborne = True
    v.run_to(Phase.HOVER)
    assert v.mission.completed
    v.attitude_mode = False  # LOITER, seen on the first cycle in hover
    assert v.step().phase == Phase.PILOT
    v.armed = v.airborne = False
    assert v.step().phase == Phase.DONE
    assert v.mission.completed and v.mission.abort_cause is None


def test_waits_are_bounded_on_wall_time_when_vehicle_time_stops():
    p = fast_params(land_timeout_s=5.0)
    v = FakeVehicle(p, geometry(30.0))
    v.disarm_after_land_s = None
    v.run_to(Phase.LAND)
    m, t = v.mission, v.t_s

    def frozen(wall_s: float) -> MissionOutput:  # the link died: the same vehicle time, wall time runs on
        return m.step(dataclasses.replace(v.inputs(), t_s=t, wall_s=wall_s))

    assert frozen(100.0).phase == Phase.LAND
    assert frozen(100.0 + 2.0 * 5.0 - 0.1).phase == Phase.LAND
    out = frozen(100.0 + 2.0 * 5.0 + 0.1)
    assert out.phase == Phase.FAILED and out.message == "not landed and disarmed within 5 s"


def test_a_silent_link_ends_the_mission_in_link_lost():
    v = FakeVehicle(fast_params(link_lost_exit_s=4.0), geometry(30.0))
    v.run_to(Phase.HOLD)
    inp = dataclasses.replace(v.inputs(), link_silent_s=3.9)
    assert v.mission.step(inp).phase == Phase.HOLD
    out = v.mission.step(dataclasses.replace(inp, link_silent_s=4.0))
    assert out.phase == Phase.LINK_LOST and not out.stream
    assert "no frame from the autopilot for 4.0 s (limit 4 s) in hold" in out.message


def test_an_abort_without_a_position_hands_over_to_the_autopilots_land():
    v = FakeVehicle(fast_params(blind_handover_s=1.0), geometry(30.0))
    v.run_to(Phase.HOLD)
    v.abort = "telemetry_stale: ..."
    v.step()
    v.pos = None  # type: ignore[assignment]
    t0 = v.t_s
    out = v.run_to(Phase.LAND, max_s=100.0)
    assert v.trace[-1][0] - t0 == pytest.approx(1.0, abs=2 * DT)
    assert out.action == Action.LAND and not out.stream
    assert out.message == "no valid position for 1 s in the abort: handing over to the autopilot's land mode"


def test_land_timeout_fails():
    p = fast_params(land_timeout_s=5.0)
    v = FakeVehicle(p, geometry(30.0))
    v.disarm_after_land_s = None  # never disarms
    v.run_to(Phase.LAND)
    t0 = v.trace[-1][0]
    out = v.run_to(Phase.FAILED)
    assert v.trace[-1][0] - t0 == pytest.approx(5.0 + DT, abs=DT / 2 + 1e-9)
    assert out.message == "not landed and disarmed within 5 s"
    assert v.mission.failure == out.message


def test_without_land_after_it_hovers_at_standoff():
    p = fast_params(land_after=False)
    v = FakeVehicle(p, geometry(30.0))
    v.run_to(Phase.HOVER)
    for _ in range(1000):
        out = v.step()
        assert out.phase == Phase.HOVER and out.action is None and out.reference is not None


# ---- geometry -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("slope_deg", [0.0, 30.0, 60.0, 90.0])
@pytest.mark.parametrize("force_n", [0.0, 5.0, 10.0])
def test_arm_along_minus_n_at_the_equilibrium_pitch(slope_deg, force_n):
    geo = geometry(slope_deg)
    n = geo.normal
    delta, theta = geo.arm_joint_rad(force_n), geo.pitch(force_n)
    # the arm's direction: the tip offset minus that of a zero-length arm on the same base, over the length
    base = Geometry(n, 0.0, ARM_D, W).tip_offset(delta, theta)
    tip = geo.tip_offset(delta, theta)
    direction = tuple((a - b) / ARM_L for a, b in zip(tip, base, strict=True))
    assert direction == pytest.approx(tuple(-c for c in n), abs=1e-12)


@pytest.mark.parametrize("slope_deg", [0.0, 30.0, 60.0, 90.0])
@pytest.mark.parametrize("force_n", [0.0, 4.0, 10.0, 15.0])
def test_pitch_is_spec_section_3(slope_deg, force_n):
    phi = math.radians(slope_deg)
    expected = math.atan2(force_n * math.sin(phi), W - force_n * math.cos(phi))
    assert geometry(slope_deg).pitch(force_n) == pytest.approx(expected, abs=1e-12)


def test_pitch_values():
    assert geometry(0.0).pitch(10.0) == 0.0  # a floor: level
    assert geometry(90.0).pitch(W) == pytest.approx(math.pi / 4)  # a wall, pushing the weight: 45 deg
    assert geometry(30.0).pitch(10.0) > 0.0  # towards the target (+x)


def test_tip_offset_in_body_axes_and_pitch_sign():
    geo = geometry(30.0)
    assert geo.tip_offset(0.0, 0.0) == pytest.approx((ARM_L, 0.0, -ARM_D))  # straight ahead, below the centre
    assert geo.tip_offset(math.pi / 2, 0.0) == pytest.approx((0.0, 0.0, -ARM_D - ARM_L))  # straight down
    # positive pitch tilts +z_B towards +x, so the point below the centre moves towards -x
    assert geo.tip_offset(math.pi / 2, 0.3)[0] == pytest.approx(-(ARM_D + ARM_L) * math.sin(0.3))


@pytest.mark.parametrize("slope_deg", [0.0, 45.0, 90.0])
def test_centre_for_tip_and_tip_for_centre_are_inverses(slope_deg):
    geo = geometry(slope_deg)
    tip = (0.1, -0.2, 0.3)
    for joint, force in [(0.0, 0.0), (0.7, 6.0), (geo.arm_joint_rad(10.0), 10.0)]:
        centre = geo.centre_for_tip(tip, joint, force)
        assert geo.tip_for_centre(centre, joint, force) == pytest.approx(tip, abs=1e-12)
        assert math.dist(centre, tip) == pytest.approx(
            math.hypot(ARM_L * math.cos(joint), ARM_D + ARM_L * math.sin(joint))
        )


def test_thrust_axis_is_the_unit_equilibrium_thrust():
    geo = geometry(30.0)
    n = geo.normal
    b = geo.thrust_axis(10.0)
    t = (-10.0 * n[0], 0.0, W - 10.0 * n[2])
    mag = math.hypot(t[0], t[2])
    assert b == pytest.approx((t[0] / mag, 0.0, t[2] / mag))


# ---- params -------------------------------------------------------------------------------------------


def test_mission_params_validation_names_the_parameter():
    with pytest.raises(ValueError, match=r"preload_n = 3\.0 N must be below force_n = 3\.0 N"):
        MissionParams(force_n=3.0, preload_n=3.0)
    with pytest.raises(ValueError, match="preload_n"):
        MissionParams(force_n=2.0, preload_n=3.0)
    with pytest.raises(ValueError, match="contact_force_n"):
        MissionParams(preload_n=1.0, contact_force_n=1.5)
    with pytest.raises(ValueError, match=r"force_n = 0\.0 is out of range"):
        MissionParams(force_n=0.0)
    with pytest.raises(ValueError, match=r"force_n = 61\.0 is out of range; allowed: \(0, 60\]"):
        MissionParams(force_n=61.0)
    with pytest.raises(ValueError, match="ramp_s"):
        MissionParams(ramp_s=0.0)
    with pytest.raises(ValueError, match="takeoff"):
        MissionParams(takeoff="yes")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="land_after"):
        MissionParams(land_after=1)  # type: ignore[arg-type]
    p = MissionParams()
    assert (p.force_n, p.preload_n, p.contact_force_n, p.standoff_m) == (10.0, 1.0, 0.8, 0.3)


def test_a_preflight_without_a_position_says_so_every_10_s_and_fails_after_its_timeout():
    v = FakeVehicle(fast_params(preflight_timeout_s=35.0), geometry(30.0))
    v.run_to(Phase.PREFLIGHT)
    v.pos = None  # type: ignore[assignment]  # ArduPilot ACKs the stream request and never sends one
    out = v.run_to(Phase.FAILED, max_s=100.0)
    notices = [o.message for _, _, o in v.trace if o.phase == Phase.PREFLIGHT and o.message]
    assert notices[1:] == [f"waiting {k} s for a position (LOCAL_POSITION_NED)" for k in (10, 20, 30)]
    assert (
        out.message
        == "failed in preflight: preflight not done within 35 s (waiting for a position (LOCAL_POSITION_NED))"
    )


def test_the_take_off_flow_fails_when_not_armed_within_its_timeout():
    v = FakeVehicle(fast_params(arm_timeout_s=12.0), geometry(30.0))
    v.react_to_arm = False  # the autopilot refuses (pre-arm checks) for ever
    out = v.run_to(Phase.FAILED, max_s=100.0)
    assert out.message == "failed in arm: not armed in the attitude mode within 12 s"
    assert [o.message for _, _, o in v.trace if o.phase == Phase.ARM and o.message][1:] == [
        "waiting 10 s for arming and the attitude mode"
    ]


def test_no_lift_off_hands_over_to_the_autopilots_land():
    v = FakeVehicle(fast_params(liftoff_timeout_s=3.0), geometry(30.0))
    v.run_to(Phase.TAKEOFF)
    v.pos = HOME  # never leaves the ground (the FakeVehicle's lift is undone every cycle)
    out = None
    for _ in range(round(5.0 / DT)):
        v.pos = HOME
        out = v.step()
        if out.phase != Phase.TAKEOFF:
            break
    assert out.phase == Phase.LAND and out.action == Action.LAND
    assert v.mission.abort_cause == "no lift-off within 3 s"


def test_every_phase_has_exactly_one_handler():
    """Mission.step's table: each phase is an end, handled by step itself (pilot, abort), or has one handler."""
    by_step = {Phase.PILOT, Phase.ABORT}
    for phase in Phase:
        homes = [phase in END_PHASES, phase in by_step, phase in BLIND_PHASES, phase in POSITION_PHASES]
        assert sum(homes) == 1, (phase, homes)
