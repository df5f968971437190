"""Position/attitude loops and the full controller: equilibrium consistency, safety, convergence."""

import math
import subprocess
import sys

import pytest

from companion.control.model import RbfParams, VehicleParams
from companion.control.planner import ContactSurface, ForcePlanner, ForceProfile
from companion.control.state import VehicleState
from companion.paper.controller import (
    ContactForceController,
    ControllerConfig,
    InvalidStateError,
    contact_torque_body,
)
from companion.paper.plant import PaperPlant, PlaneContact, PlantInputs

DEG = math.pi / 180.0
V = VehicleParams()


def make(method="ngftsmc", incl_deg=30.0, reaction=True, **cfg):
    pl = ForcePlanner(V, ContactSurface(incl_deg * DEG), ForceProfile(10.0, 2.0, 2.0))
    return ContactForceController(V, pl, ControllerConfig(method=method, reaction_in_model=reaction, **cfg))


def at_setpoint(ctrl, t):
    sp = ctrl.planner.setpoint(t)
    return sp, VehicleState(sp.pos_m, sp.vel_m_s, (0.0, sp.pitch_rad, 0.0), (0.0, sp.pitch_rate_rad_s, 0.0))


@pytest.mark.parametrize("incl_deg", [0.0, 30.0, 60.0, 90.0])
def test_model_based_thrust_at_equilibrium_is_the_planners(incl_deg):
    """On the reference, the altitude loop's equivalent control with the planned reaction gives
    exactly |T_d|: the planner's and the loop's signs of the reaction agree."""
    ctrl = make(incl_deg=incl_deg)
    sp, st = at_setpoint(ctrl, 3.0)
    out = ctrl.step(3.0, st, 0.01)
    assert out.thrust_n == pytest.approx(sp.thrust_n, rel=1e-12)
    assert out.position.virtual_force_x_n == pytest.approx(sp.thrust_vec_n[0], abs=1e-9)
    assert out.attitude_target_rad == pytest.approx((0.0, sp.pitch_rad, 0.0), abs=1e-12)


def test_contact_torque_slope_closed_form():
    """Reaction f n at the tip, joint d below the centre: pitch torque d f sin(theta + varphi)."""
    theta, phi, f = 0.4, 30 * DEG, 10.0
    n = (-math.sin(phi), 0.0, math.cos(phi))
    delta = math.pi / 2 - phi - theta
    tq = contact_torque_body((0.0, theta, 0.0), delta, (f * n[0], f * n[1], f * n[2]), V)
    assert tq[1] == pytest.approx(V.arm_base_offset_m * f * math.sin(theta + phi))
    assert tq[0] == pytest.approx(0.0, abs=1e-12) and tq[2] == pytest.approx(0.0, abs=1e-12)


def test_plant_contact_torque_matches_controller_model():
    phi = 30 * DEG
    sp = make().planner.setpoint(3.0)
    n = (-math.sin(phi), 0.0, math.cos(phi))
    # push the vehicle 1 mm into the surface along -n
    pos = tuple(p - 1e-3 * k for p, k in zip(sp.pos_m, n, strict=True))
    plant = PaperPlant(
        V, PlaneContact(n, stiffness_n_m=1e4, damping_n_s_m=0.0), [*pos, 0, 0, 0, 0, sp.pitch_rad, 0, 0, 0, 0]
    )
    f, tq, pen = plant._reaction(plant.state, sp.arm_joint_rad)
    assert pen == pytest.approx(1e-3) and f == pytest.approx(10.0)
    model = contact_torque_body((0.0, sp.pitch_rad, 0.0), sp.arm_joint_rad, (f * n[0], 0.0, f * n[2]), V)
    assert tq == pytest.approx(model, abs=1e-12)


def test_contact_never_pulls():
    phi = 30 * DEG
    n = (-math.sin(phi), 0.0, math.cos(phi))
    sp = make().planner.setpoint(0.0)
    # touching, moving away fast: damping would pull; the contact must give zero
    state = [*sp.pos_m, 5 * n[0], 0.0, 5 * n[2], 0, 0, 0, 0, 0, 0]
    state[0] -= 1e-5 * n[0]
    state[2] -= 1e-5 * n[2]
    plant = PaperPlant(V, PlaneContact(n), state)
    f, tq, pen = plant._reaction(plant.state, sp.arm_joint_rad)
    assert pen > 0.0 and f == 0.0 and tq == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_state_is_refused_and_changes_nothing(bad):
    ctrl = make("rbfnn")
    _, st = at_setpoint(ctrl, 0.5)
    ctrl.step(0.5, st, 0.01)
    before = [list(ch.rbf.weights) for ch in (ctrl.position_loop.z, ctrl.attitude_loop.pitch)]
    nan_state = VehicleState(st.pos_m, st.vel_m_s, (bad, st.euler_rad[1], 0.0), st.euler_rate_rad_s)
    with pytest.raises(InvalidStateError, match="not finite"):
        ctrl.step(0.51, nan_state, 0.01)
    with pytest.raises(InvalidStateError, match="dt_s"):
        ctrl.step(0.51, st, bad)
    with pytest.raises(InvalidStateError, match="dt_s"):
        ctrl.step(0.51, st, 0.0)
    after = [list(ch.rbf.weights) for ch in (ctrl.position_loop.z, ctrl.attitude_loop.pitch)]
    assert before == after


def test_rbf_weights_bounded_in_the_full_controller_under_saturation():
    v = VehicleParams(thrust_max_n=25.0)
    pl = ForcePlanner(v, ContactSurface(), ForceProfile())
    ctrl = ContactForceController(v, pl, ControllerConfig(method="rbfnn", rbf=RbfParams(weight_bound=5.0)))
    _, st = at_setpoint(ctrl, 0.0)
    low = VehicleState((st.pos_m[0], 0.0, st.pos_m[2] - 1.0), (0.0, 0.0, -2.0), st.euler_rad, st.euler_rate_rad_s)
    for k in range(500):
        out = ctrl.step(k * 0.01, low, 0.01)
        assert out.thrust_n <= 25.0
        assert out.position.z.saturated and not out.position.z.adapted
        assert out.position.z.weight_norm <= 5.0


def run_altitude(method, dz0=-0.01, t_end=1.5):
    """Closed loop on the paper plant without disturbance, starting below the reference."""
    ctrl = make(method, reaction=False)
    sp = ctrl.planner.setpoint(0.0)
    plant = PaperPlant(V, None, [sp.pos_m[0], sp.pos_m[1], sp.pos_m[2] + dz0, 0, 0, 0, 0, 0, 0, 0, 0, 0])
    inputs = PlantInputs()
    dt = 1e-4
    errs = []
    for k in range(int(t_end / dt)):
        s = plant.state
        st = VehicleState(tuple(s[0:3]), tuple(s[3:6]), tuple(s[6:9]), tuple(s[9:12]))
        out = ctrl.step(k * dt, st, dt)
        errs.append(s[2] - out.setpoint.pos_m[2])
        inputs.u1, inputs.u2, inputs.u3, inputs.u4 = out.thrust_n, out.u2, out.u3, out.u4
        plant.step(inputs, dt)
    return errs


@pytest.mark.parametrize("method", ["ngftsmc", "rbfnn"])
def test_closed_loop_altitude_converges(method):
    errs = run_altitude(method)
    assert abs(errs[0]) == pytest.approx(0.01)
    assert max(abs(e) for e in errs[-2000:]) < 1e-4  # last 0.2 s within 0.1 mm


def test_control_core_imports_no_io():
    code = (
        "import sys, companion.control.flight, companion.control.force_estimate, companion.control.frames,"
        " companion.control.equilibrium, companion.control.planner, companion.control.cycle,"
        " companion.paper.controller;"
        "bad = [m for m in ('asyncio', 'pymavlink', 'mcap', 'socket', 'yaml', 'numpy') if m in sys.modules];"
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
