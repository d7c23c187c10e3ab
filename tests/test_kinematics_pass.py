"""One kinematics pass per configuration (`rcm_jax.core.kinematics.kinematics`).

Every kernel that reads the arm's geometry takes `kin=`, the typed result of one pass; given it,
it must return what it returns when it computes the pass itself (exactly: the same operations),
and the closed-loop step must evaluate the chain once per configuration. Oracles: each kernel
without `kin`, the frames of `forward_kinematics`, finite differences for Bdot, and a count of
the chain evaluations while the step is traced. x64 throughout (conftest).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rcm_jax
from rcm_jax.core import dynamics, kinematics, observer, rcm
from rcm_jax.loop import physics, sim, step
from rcm_jax.loop.scenario import make_scenario

N = 8


@pytest.fixture
def states(params, rng):
    from conftest import random_states

    return [jnp.asarray(x) for x in random_states(rng, params, N)]


def test_pass_holds_the_frames_axes_origins_and_tool_points(params, states):
    q = states[0][0]
    kin = kinematics.kinematics(params, q)
    frames = rcm_jax.forward_kinematics(params, q)
    np.testing.assert_array_equal(np.asarray(kin.frames), np.asarray(frames))
    np.testing.assert_array_equal(np.asarray(kin.axes), np.asarray(frames[:7, :3, 2]))
    np.testing.assert_array_equal(np.asarray(kin.joint_origins), np.asarray(frames[:7, :3, 3]))
    np.testing.assert_array_equal(np.asarray(kin.link_origins), np.asarray(frames[1:, :3, 3]))
    p6, p7 = rcm_jax.p6_p7(params, q)
    np.testing.assert_allclose(np.asarray(kin.p6), np.asarray(p6), rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(kin.p7), np.asarray(p7), rtol=0, atol=1e-15)
    # link COMs and inertias: the table's local values moved into the base frame, one by one
    for i in range(7):
        R, o = np.asarray(frames[i + 1, :3, :3]), np.asarray(frames[i + 1, :3, 3])
        com = R @ np.asarray(params.com[i]) + o
        inertia = R @ np.asarray(params.inertia[i]) @ R.T
        np.testing.assert_allclose(np.asarray(kin.coms[i]), com, rtol=0, atol=1e-15)
        np.testing.assert_allclose(np.asarray(kin.inertias[i]), inertia, rtol=0, atol=1e-15)


def test_kernels_given_the_pass_equal_the_kernels_without_it(params, states):
    q, qd, qdd = states
    f = jnp.array([1.0, -2.0, 0.5])
    p_local = jnp.array([0.0, 0.01, 0.1])
    target = rcm.RCMTarget(jnp.array([-0.5, -0.5, -0.31]), jnp.array(0.5), 1.0, 0.8)
    gains = rcm_jax.thesis_gains()
    for i in range(N):
        kin = kinematics.kinematics(params, q[i])
        pairs = {
            "rnea": (
                rcm_jax.rnea(params, q[i], qd[i], qdd[i], kin=kin),
                rcm_jax.rnea(params, q[i], qd[i], qdd[i]),
            ),
            "crba": (rcm_jax.crba(params, q[i], kin=kin), rcm_jax.crba(params, q[i])),
            "forward_dynamics": (
                rcm_jax.forward_dynamics(
                    params, q[i], qd[i], qdd[i], f, link=7, point_local=p_local, kin=kin
                ),
                rcm_jax.forward_dynamics(params, q[i], qd[i], qdd[i], f, 7, p_local),
            ),
            "geometric_jacobian": (
                rcm_jax.geometric_jacobian(params, q[i], 5, p_local, kin=kin),
                rcm_jax.geometric_jacobian(params, q[i], 5, p_local),
            ),
            "p6_p7_jacobians": (
                jnp.concatenate(
                    [x.ravel() for x in rcm_jax.p6_p7_jacobians(params, q[i], kin=kin)]
                ),
                jnp.concatenate([x.ravel() for x in rcm_jax.p6_p7_jacobians(params, q[i])]),
            ),
            "rcm_control": (
                rcm_jax.rcm_control(params, gains, q[i], jnp.array(0.4), target, kin=kin)[0],
                rcm_jax.rcm_control(params, gains, q[i], jnp.array(0.4), target)[0],
            ),
        }
        for name, (with_kin, without) in pairs.items():
            np.testing.assert_array_equal(np.asarray(with_kin), np.asarray(without), err_msg=name)


def test_a_world_frame_request_with_a_base_frame_pass_is_refused(params, states):
    kin = kinematics.kinematics(params, states[0][0])
    with pytest.raises(ValueError, match="base-frame pass"):
        rcm_jax.geometric_jacobian(params, states[0][0], world=True, kin=kin)
    with pytest.raises(ValueError, match="base-frame pass"):
        rcm_jax.p6_p7_jacobians(params, states[0][0], world=True, kin=kin)


def test_momentum_pass_gives_b_qd_and_its_derivative(params, states):
    """p = B qd against CRBA; p_dot = Bdot qd against the central difference of B along qd
    times qd (h = 1e-6 s) and against the forward-mode derivative of CRBA; n against RNEA;
    B u by `mass_times` against CRBA and against Newton-Euler without velocity, gravity and
    friction."""
    q, qd, u = states
    h = 1e-6
    zero, g0 = jnp.zeros(7), jnp.zeros(3)
    for i in range(N):
        m = dynamics.momentum_and_derivative(params, q[i], qd[i])
        B = np.asarray(rcm_jax.crba(params, q[i]))
        np.testing.assert_allclose(np.asarray(m.p), B @ np.asarray(qd[i]), rtol=0, atol=1e-13)
        fd = (rcm_jax.crba(params, q[i] + h * qd[i]) - rcm_jax.crba(params, q[i] - h * qd[i])) / (
            2 * h
        )
        np.testing.assert_allclose(np.asarray(m.p_dot), np.asarray(fd @ qd[i]), rtol=0, atol=1e-7)
        Bdot = jax.jvp(lambda x: rcm_jax.crba(params, x), (q[i],), (qd[i],))[1]
        np.testing.assert_allclose(
            np.asarray(m.p_dot), np.asarray(Bdot @ qd[i]), rtol=0, atol=1e-12
        )
        np.testing.assert_allclose(
            np.asarray(m.n), np.asarray(rcm_jax.rnea(params, q[i], qd[i], zero)), rtol=0, atol=1e-12
        )
        Bu = dynamics.mass_times(params, q[i], u[i], kin=m.kin)
        np.testing.assert_allclose(np.asarray(Bu), B @ np.asarray(u[i]), rtol=0, atol=1e-12)
        ne = rcm_jax.rnea(params, q[i], zero, u[i], g0, friction=False)
        np.testing.assert_allclose(np.asarray(Bu), np.asarray(ne), rtol=0, atol=1e-12)
        np.testing.assert_array_equal(
            np.asarray(Bu), np.asarray(dynamics.mass_times(params, q[i], u[i]))
        )
    with pytest.raises(ValueError, match="v"):
        dynamics.mass_times(params, q[0], jnp.zeros(6))


@pytest.mark.parametrize("impl", ["array", "scalar"])
def test_observer_given_a_pass_equals_the_observer_without_it(params, states, impl):
    """The observer reading the caller's momentum pass (of either implementation) equals the
    observer computing its own."""
    q, qd, tau = states
    K0 = jnp.full(7, 20.0)
    state = observer.observer_init(params, q[0], qd[0])
    for i in range(N):
        kin = kinematics.kinematics(params, q[i], impl)
        given = dynamics.momentum_and_derivative(params, q[i], qd[i], kin=kin)
        shared = observer.observer_update(
            params, K0, state, q[i], qd[i], tau[i], 1e-3, momentum=given
        )
        alone = observer.observer_update(params, K0, state, q[i], qd[i], tau[i], 1e-3)
        for a, b in zip(shared, alone, strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-12)
        state = alone


def test_law_info_is_typed(params):
    target = rcm.RCMTarget(jnp.array([-0.5, -0.5, -0.31]), jnp.array(0.5), 1.0, 0.8)
    _, info = rcm_jax.rcm_control(
        params, rcm_jax.thesis_gains(), jnp.full(7, 0.3), jnp.array(0.5), target
    )
    assert isinstance(info, rcm.RCMInfo)
    np.testing.assert_array_equal(np.asarray(info[0]), np.asarray(info.e_rcm))
    np.testing.assert_allclose(
        np.asarray(info.e_rcm), np.asarray(target.p_trocar - info.p_rcm), rtol=0, atol=1e-15
    )


def test_scheduled_value_is_piecewise_constant_and_holds_after_the_end():
    times, values = jnp.array([0.0, 1.0, 3.0]), jnp.array([0.5, 1.0, 0.8])
    got = [float(rcm.scheduled_value(times, values, t)) for t in (0.0, 0.99, 1.0, 2.5, 3.0, 9.0)]
    assert got == [0.5, 0.5, 1.0, 1.0, 0.8, 0.8]


def test_azimuth_world_to_base_rotates_a_horizontal_direction(params):
    """The base azimuth points along the world direction expressed in the base frame."""
    for psi in (-2.4, -0.3, 0.0, 1.1, 3.0):
        psi_b = kinematics.azimuth_world_to_base(params, jnp.asarray(psi))
        d_world = np.array([np.cos(psi), np.sin(psi), 0.0])
        d_base = np.asarray(params.T_world_base)[:3, :3].T @ d_world
        want = np.arctan2(d_base[1], d_base[0])
        assert abs(np.angle(np.exp(1j * (float(psi_b) - want)))) < 1e-12


@pytest.mark.parametrize(("backend", "substeps"), [("model", 1), ("model", 3), ("mjx", 1)])
def test_control_step_evaluates_each_configuration_once(monkeypatch, backend, substeps):
    """Tracing one control step calls the chain (`forward_kinematics`, under every pass) once
    for each configuration the step sees: the reference q_d (RCM law), the measurement (one
    momentum pass for the joint controller, the observer and the force estimate) and the
    simulated arm at the step's start (external force, a single physics substep, log row);
    several substeps of the `model` backend add their own (one trace of the substep scan). The
    `mjx` backend's substeps evaluate the chain in the world frame for the applied force (one
    more), besides MJX's own kinematics."""
    calls = []
    real = kinematics.forward_kinematics

    def counting(params, q, world=False):
        calls.append(world)
        return real(params, q, world)

    monkeypatch.setattr(kinematics, "forward_kinematics", counting)
    monkeypatch.setattr(physics, "forward_kinematics", counting)
    sc = make_scenario(
        {
            "task": {"q0": list(rcm_jax.Q_CONV)},
            "timing": {"duration": 0.002, "log_every": 1, "substeps": substeps},
            "sim": {"backend": backend},
        }
    )
    models = sim.models_for(*sim.inputs_for(sc), sc)
    state = step.init_state(models, sc)
    calls.clear()
    jax.make_jaxpr(lambda s: step.control_step(models, sc, s))(state)
    base_frame = 3 + (substeps - 1 > 0) * (backend == "model")
    assert calls.count(False) == base_frame, calls
    assert calls.count(True) == (1 if backend == "mjx" else 0), calls
