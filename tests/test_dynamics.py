"""Rigid-body dynamics against Pinocchio (built from the DH table, table inertias as they are),
structural identities of the joint-space model, autodiff and finite differences."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pinocchio as pin
import pytest
from conftest import pinocchio_model, random_states
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import rcm_jax

N_STATES = 16


def _batched(fn, n_state_args):
    # Eager vmap, not jit: on a 2-core CPU each XLA compile of a 7-link recursion costs ~2 s,
    # while eager dispatch reuses the per-primitive cache across all tests (~0.1 s a call).
    return jax.vmap(fn, in_axes=(None,) + (0,) * n_state_args)


_rnea = _batched(rcm_jax.rnea, 3)
_crba = _batched(rcm_jax.crba, 1)
_mass_ne = _batched(rcm_jax.mass_matrix_ne, 1)
_coriolis = _batched(rcm_jax.coriolis_torque, 2)
_C = _batched(rcm_jax.coriolis_matrix, 2)
_gravity = _batched(rcm_jax.gravity_torque, 1)
_beta = _batched(rcm_jax.beta, 2)
_bdot_qd = _batched(lambda p, q, qd: rcm_jax.momentum_and_derivative(p, q, qd).p_dot, 2)
_fd = _batched(rcm_jax.forward_dynamics, 3)


def _bdot(params, q, qd):
    """Bdot(q, qd) by forward-mode differentiation of crba along qd (one arm)."""
    return jax.jvp(lambda x: rcm_jax.crba(params, x), (q,), (qd,))[1]


_Bdot = jax.vmap(_bdot, in_axes=(None, 0, 0))


def assert_rel(actual, desired, rtol, what=""):
    """|actual - desired| <= rtol * max|desired| (relative to the scale of the quantity)."""
    actual, desired = np.asarray(actual), np.asarray(desired)
    scale = np.abs(desired).max()
    assert scale > 0, what
    err = np.abs(actual - desired).max()
    assert err <= rtol * scale, f"{what}: max error {err:.3e} vs scale {scale:.3e}"


# Pinocchio and rcm_jax run different recursions in float64: torques of ~50 N*m agree to ~1e-14
# relative; 1e-9 is the brief's bound and leaves a wide margin.
RTOL_PIN = 1e-9


@pytest.fixture
def states(params, rng):
    return random_states(rng, params, N_STATES)


@pytest.fixture
def pin_model(params):
    model = pinocchio_model(params)
    return model, model.createData()


def _full_from_upper(M):
    return np.triu(M) + np.triu(M, 1).T


# --------------------------------------------------------------------------- vs Pinocchio


def test_rnea_matches_pinocchio(params, states, pin_model):
    model, data = pin_model
    q, qd, qdd = states
    tau = np.asarray(_rnea(params, q, qd, qdd))
    ref = np.stack([pin.rnea(model, data, q[k], qd[k], qdd[k]) for k in range(len(q))])
    assert np.abs(ref).max() > 10  # the states exercise torques of tens of N*m
    assert_rel(tau, ref, RTOL_PIN, "rnea")


def test_mass_matrices_match_pinocchio_crba(params, states, pin_model):
    model, data = pin_model
    q = states[0]
    ref = np.stack([_full_from_upper(pin.crba(model, data, x)) for x in q])
    assert_rel(_crba(params, q), ref, RTOL_PIN, "crba")
    assert_rel(_mass_ne(params, q), ref, RTOL_PIN, "mass_matrix_ne")


def test_coriolis_matches_pinocchio(params, states, pin_model):
    model, data = pin_model
    q, qd, _ = states
    C_ref = np.stack([pin.computeCoriolisMatrix(model, data, q[k], qd[k]) for k in range(len(q))])
    zero = np.zeros(7)
    model.gravity.linear = np.zeros(3)
    c_ref = np.stack([pin.rnea(model, data, q[k], qd[k], zero) for k in range(len(q))])
    # Pinocchio's C is the Christoffel-symbol one for this chain (checked to 1e-15), so the
    # matrices themselves must agree, not only C qd.
    assert_rel(_C(params, q, qd), C_ref, RTOL_PIN, "coriolis_matrix")
    assert_rel(_coriolis(params, q, qd), c_ref, RTOL_PIN, "coriolis_torque")


def test_momentum_pass_matches_pinocchio(params, states, pin_model):
    """`momentum_and_derivative` (the links' spatial momenta, no differentiation): p = B qd
    against Pinocchio's CRBA, p_dot = Bdot qd = (C + C^T) qd against its Coriolis matrix
    (`Bdot = C + C^T` for the Christoffel C); with the caller's kinematics pass the same."""
    model, data = pin_model
    q, qd, _ = states
    for k in range(len(q)):
        m = rcm_jax.momentum_and_derivative(params, q[k], qd[k])
        B = _full_from_upper(pin.crba(model, data, q[k]))
        C = pin.computeCoriolisMatrix(model, data, q[k], qd[k])
        qdk = np.asarray(qd[k])
        assert_rel(m.p, B @ qdk, RTOL_PIN, "B qd")
        assert_rel(m.p_dot, (C + C.T) @ qdk, RTOL_PIN, "Bdot qd")
        assert np.abs(C.T @ qdk).max() > 1e-2  # C^T qd is not negligible at these states
        given = rcm_jax.momentum_and_derivative(params, q[k], qd[k], kin=m.kin)
        np.testing.assert_array_equal(np.asarray(given.p_dot), np.asarray(m.p_dot))


def test_gravity_matches_pinocchio(params, states, pin_model):
    model, data = pin_model
    q = states[0]
    ref = np.stack([pin.computeGeneralizedGravity(model, data, x) for x in q])
    assert np.abs(ref).max() > 10
    assert_rel(_gravity(params, q), ref, RTOL_PIN, "gravity_torque")


def test_forward_dynamics_matches_pinocchio_aba_with_external_force(params, states, pin_model):
    """A point force on link 7 enters as J^T f; Pinocchio gets it as a spatial force on joint 7
    (the joint frame sits at DH frame 6 turned by q7), expressed in that frame about its origin."""
    model, data = pin_model
    q, qd, _ = states
    rng = np.random.default_rng(7)
    tau = rng.uniform(-20, 20, q.shape)
    f_base = np.array([3.0, -2.0, 5.0])  # N, base frame
    point7 = np.array([0.01, -0.02, 0.308])  # m, DH frame 7 (near the tool tip)
    qdd = np.asarray(
        jax.vmap(
            lambda a, b, c: rcm_jax.forward_dynamics(
                params, a, b, c, f_ext=f_base, link=7, point_local=jnp.asarray(point7)
            )
        )(q, qd, tau)
    )
    fid = model.getFrameId("dh7")
    for k in range(len(q)):
        pin.forwardKinematics(model, data, q[k])
        pin.updateFramePlacements(model, data)
        T7 = data.oMf[fid].homogeneous
        p_base = T7[:3, :3] @ point7 + T7[:3, 3]
        oMi = data.oMi[7]
        R, o = oMi.rotation, oMi.translation
        fext = [pin.Force.Zero() for _ in range(model.njoints)]
        fext[7] = pin.Force(R.T @ f_base, R.T @ np.cross(p_base - o, f_base))
        ref = pin.aba(model, data, q[k], qd[k], tau[k], fext)
        assert_rel(qdd[k], ref, RTOL_PIN, f"aba state {k}")


def test_forward_dynamics_derivatives_match_pinocchio_aba_derivatives(params, states, pin_model):
    """d qdd / d(q, qd, tau) of forward_dynamics (its implicit derivative through Newton-Euler,
    forward and reverse mode) against Pinocchio's computeABADerivatives."""
    model, data = pin_model
    q, qd, _ = states
    tau = np.random.default_rng(8).uniform(-20, 20, q.shape)

    def fd(a, b, c):
        return rcm_jax.forward_dynamics(params, a, b, c)

    jf = jax.jit(jax.vmap(jax.jacfwd(fd, argnums=(0, 1, 2))))
    # reverse mode eagerly: jitted, its program took ~50 s to compile on the 2-core CPU
    # (results/bench/test_suite_cpu.md), its eager evaluation ~12 s
    jr = jax.vmap(jax.jacrev(fd, argnums=(0, 1, 2)))
    n = 6
    ours_f = [np.asarray(x) for x in jf(q[:n], qd[:n], tau[:n])]
    ours_r = [np.asarray(x) for x in jr(q[:n], qd[:n], tau[:n])]
    for k in range(n):
        ref = pin.computeABADerivatives(model, data, q[k], qd[k], tau[k])
        for name, a, b, r in zip(("q", "qd", "tau"), ours_f, ours_r, ref, strict=True):
            r = np.asarray(r)
            assert np.abs(r).max() > 1.0, name
            assert_rel(a[k], r, RTOL_PIN, f"jacfwd d qdd / d {name}, state {k}")
            assert_rel(b[k], r, RTOL_PIN, f"jacrev d qdd / d {name}, state {k}")


def _explicit_forward_dynamics(params, q, qd, tau, f, point, damping):
    """The forward dynamics written out (CRBA, LAPACK's solve, J^T f), differentiated by JAX
    through every operation: the oracle of forward_dynamics's implicit derivative."""
    J = rcm_jax.geometric_jacobian(params, q, link=7, point_local=point)[:3]
    rhs = tau - rcm_jax.rnea(params, q, qd, jnp.zeros(7)) + J.T @ f
    return jnp.linalg.solve(rcm_jax.crba(params, q) + jnp.diag(damping), rhs)


def test_forward_dynamics_implicit_derivative_equals_the_explicit_one(params, states):
    """Every input's derivative (the state, the torque, the force and its point, the implicit
    damping and every parameter; an inertia's by its symmetric part, the only physical
    directions) equals JAX's derivative of the written-out forward dynamics, in forward and
    reverse mode, second order included (along a random direction); and a central difference
    along all inputs at once."""
    q, qd, _ = (np.asarray(x[3]) for x in states)
    rng = np.random.default_rng(9)
    tau, f = rng.uniform(-20, 20, 7), np.array([3.0, -2.0, 5.0])
    point, damping = np.array([0.01, -0.02, 0.308]), rng.uniform(1e-3, 1e-2, 7)
    pf = params.replace(viscous_friction=jnp.asarray(rng.uniform(0.1, 1.0, 7)))
    args = (pf, *(jnp.asarray(x) for x in (q, qd, tau, f, point, damping)))

    def ours(p, q, qd, tau, f, point, damping):
        return rcm_jax.forward_dynamics(p, q, qd, tau, f, 7, point, implicit_damping=damping)

    np.testing.assert_allclose(ours(*args), _explicit_forward_dynamics(*args), atol=1e-11)
    argnums = tuple(range(7))
    sym = lambda x: 0.5 * (x + np.swapaxes(x, -1, -2))  # noqa: E731
    names = ("q", "qd", "tau", "f", "point", "damping")
    for mode in (jax.jacfwd, jax.jacrev):
        mine = jax.jit(mode(ours, argnums=argnums))(*args)  # 18 s op by op, 12 s jitted
        ref = mode(_explicit_forward_dynamics, argnums=argnums)(*args)
        # the parameters' cotangents come in the (7, ...) layout of jacfwd/jacrev: last axes
        mine_p, ref_p = mine[0], ref[0]
        for name in ("a", "alpha", "d", "mass", "com", "viscous_friction", "T_world_base"):
            a, b = np.asarray(getattr(mine_p, name)), np.asarray(getattr(ref_p, name))
            assert np.abs(b).max() > 1e-3, name
            assert_rel(a, b, 1e-10, f"{mode.__name__} d qdd / d params.{name}")
        a, b = np.asarray(mine_p.inertia), np.asarray(ref_p.inertia)
        assert_rel(sym(a), sym(b), 1e-10, f"{mode.__name__} d qdd / d params.inertia (symmetric)")
        if mode is jax.jacrev:  # a gradient with respect to an inertia is symmetric
            np.testing.assert_allclose(a, sym(a), atol=1e-9 * np.abs(a).max())
        for name, a, b in zip(names, mine[1:], ref[1:], strict=True):
            assert_rel(a, b, 1e-10, f"{mode.__name__} d qdd / d {name}")
    # second order: the Hessian of qdd . tau in q along one direction (forward over reverse, as
    # jax.hessian computes it column by column; the full 7 columns took 28 s op by op)
    v = jnp.asarray(rng.normal(size=7))

    def second(dynamics):
        grad = jax.grad(lambda x: dynamics(args[0], x, *args[2:]) @ tau)
        return jax.jvp(grad, (args[1],), (v,))[1]

    assert_rel(second(ours), second(_explicit_forward_dynamics), 1e-9, "second derivative in q")
    # central difference along one direction of all state-like inputs together
    dirs = [jnp.asarray(rng.normal(size=np.shape(x))) for x in args[1:]]
    w = jnp.asarray(rng.normal(size=7))

    def along(t):
        return ours(args[0], *(x + t * d for x, d in zip(args[1:], dirs, strict=True))) @ w

    g = jax.grad(along)(0.0)
    h = 1e-6
    assert abs(g) > 1.0
    np.testing.assert_allclose(g, (along(h) - along(-h)) / (2 * h), rtol=1e-6)


# --------------------------------------------------------------------------- structure


@settings(
    max_examples=25,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(u=arrays(np.float64, 7, elements=st.floats(0.0, 1.0)))
def test_mass_matrix_symmetric_positive_definite(params, u):
    q = np.asarray(params.q_min) + u * (np.asarray(params.q_max) - np.asarray(params.q_min))
    B = np.asarray(rcm_jax.crba(params, q))
    np.testing.assert_array_equal(B, B.T)  # built symmetric by construction
    # Smallest eigenvalue of the LWR's B is ~1e-3 kg*m^2 (wrist links); require a clear margin
    # over float64 round-off of the ~1 kg*m^2 entries.
    assert np.linalg.eigvalsh(B).min() > 1e-6
    np.testing.assert_allclose(rcm_jax.mass_matrix_ne(params, q), B, rtol=0, atol=1e-13)


def test_coriolis_matrix_times_qd_is_coriolis_torque(params, states):
    q, qd, _ = states
    Cqd = np.einsum("kij,kj->ki", _C(params, q, qd), qd)
    assert_rel(Cqd, _coriolis(params, q, qd), 1e-12, "C qd")  # two algorithms, round-off


def test_bdot_minus_2c_skew_symmetric(params, states):
    q, qd, _ = states
    N = np.asarray(_Bdot(params, q, qd)) - 2 * np.asarray(_C(params, q, qd))
    scale = np.abs(np.asarray(_Bdot(params, q, qd))).max()
    # Exact identity; only round-off of the autodiff sums remains (~1e-16 relative).
    np.testing.assert_allclose(N + np.swapaxes(N, 1, 2), 0, atol=1e-12 * scale)


def test_momentum_pass_bdot_qd_matches_central_differences(params, states):
    q, qd, _ = states
    h = 1e-6
    fd = (_crba(params, q + h * qd) - _crba(params, q - h * qd)) / (2 * h)
    ref = np.einsum("kij,kj->ki", fd, qd)
    # truncation h^2 |B'''| qd^3 ~ 1e-11, round-off 1e-16/h ~ 1e-10 (relative to ~1 kg*m^2/s)
    assert_rel(_bdot_qd(params, q, qd), ref, 1e-7, "Bdot qd")


def test_beta_equals_g_minus_ct_qd(params, states):
    q, qd, _ = states
    ref = np.asarray(_gravity(params, q)) - np.einsum("kji,kj->ki", _C(params, q, qd), qd)
    assert_rel(_beta(params, q, qd), ref, 1e-12, "beta")
    # With friction, beta = n - Bdot qd keeps eta*qd (eq. 4.2: n includes friction).
    eta = jnp.linspace(0.5, 2.0, 7)
    pf = params.replace(viscous_friction=eta)
    assert_rel(_beta(pf, q, qd), ref + np.asarray(eta) * qd, 1e-12, "beta with friction")


def test_forward_dynamics_inverts_rnea(params, states):
    q, qd, qdd = states
    tau = _rnea(params, q, qd, qdd)
    # B is well conditioned (cond ~1e3 within the limits): qdd recovered to ~1e-12 relative.
    assert_rel(_fd(params, q, qd, tau), qdd, 1e-10, "forward_dynamics(rnea)")


def test_forward_dynamics_with_external_force_balances(params, states):
    """B qdd + c + g = tau + J^T f for a point force at a point of link 7."""
    q, qd, _ = states
    rng = np.random.default_rng(3)
    tau = rng.uniform(-20, 20, q.shape)
    f = jnp.array([-4.0, 1.5, 2.5])
    point = jnp.array([0.0, 0.0, 0.2])

    def residual(q, qd, tau):
        qdd = rcm_jax.forward_dynamics(params, q, qd, tau, f_ext=f, link=7, point_local=point)
        J = rcm_jax.geometric_jacobian(params, q, link=7, point_local=point)[:3]
        lhs = rcm_jax.crba(params, q) @ qdd + rcm_jax.rnea(params, q, qd, jnp.zeros(7))
        return lhs, tau + J.T @ f

    lhs, rhs = jax.vmap(residual)(q, qd, tau)
    assert_rel(lhs, rhs, 1e-12, "external force balance")
    # and the force does change the motion (J^T f is not lost)
    qdd_free = _fd(params, q, qd, tau)
    qdd_f = jax.vmap(lambda a, b, c: rcm_jax.forward_dynamics(params, a, b, c, f, 7, point))(
        q, qd, tau
    )
    assert np.abs(np.asarray(qdd_f - qdd_free)).max() > 1e-2


def test_viscous_friction_enters_as_eta_qd(params, states):
    q, qd, qdd = states
    eta = jnp.array([1.0, 2.0, 0.5, 0.7, 0.3, 0.2, 0.1])
    pf = params.replace(viscous_friction=eta)
    diff = np.asarray(_rnea(pf, q, qd, qdd)) - np.asarray(_rnea(params, q, qd, qdd))
    np.testing.assert_allclose(diff, np.asarray(eta) * qd, atol=1e-12)  # 50 N*m round-off
    no_fric = jax.vmap(lambda a, b, c: rcm_jax.rnea(pf, a, b, c, friction=False))(q, qd, qdd)
    np.testing.assert_allclose(no_fric, _rnea(params, q, qd, qdd), atol=1e-12)
    # forward dynamics sees the friction: B qdd = tau - c - g - eta qd
    tau = _rnea(pf, q, qd, qdd)
    assert_rel(_fd(pf, q, qd, tau), qdd, 1e-10, "forward_dynamics with friction")


def test_repeated_calls_recompute_from_state(params, states, pin_model):
    """The thesis's C++ kept the first call's rotations; each call here must use its own state."""
    model, data = pin_model
    q, qd, qdd = (x[:2] for x in states)
    first = np.asarray(rcm_jax.rnea(params, q[0], qd[0], qdd[0]))
    second = np.asarray(rcm_jax.rnea(params, q[1], qd[1], qdd[1]))
    again = np.asarray(rcm_jax.rnea(params, q[0], qd[0], qdd[0]))
    np.testing.assert_array_equal(again, first)
    assert_rel(second, pin.rnea(model, data, q[1], qd[1], qdd[1]), RTOL_PIN, "second call")
    assert np.abs(second - first).max() > 1.0
    jitted = jax.jit(rcm_jax.rnea)
    np.testing.assert_allclose(jitted(params, q[0], qd[0], qdd[0]), first, rtol=0, atol=1e-12)
    np.testing.assert_allclose(jitted(params, q[1], qd[1], qdd[1]), second, rtol=0, atol=1e-12)


def test_wrong_shapes_raise_naming_argument(params):
    z7 = jnp.zeros(7)
    with pytest.raises(ValueError, match="^q:"):
        rcm_jax.rnea(params, jnp.zeros(6), z7, z7)
    with pytest.raises(ValueError, match="^qd:"):
        rcm_jax.rnea(params, z7, jnp.zeros(8), z7)
    with pytest.raises(ValueError, match="^qdd:"):
        rcm_jax.rnea(params, z7, z7, jnp.zeros((7, 1)))
    with pytest.raises(ValueError, match="^tau:"):
        rcm_jax.forward_dynamics(params, z7, z7, jnp.zeros(6))
    with pytest.raises(ValueError, match="^f_ext:"):
        rcm_jax.forward_dynamics(params, z7, z7, z7, f_ext=jnp.zeros(6))


def test_forward_dynamics_bad_point_local_raises_value_error(params):
    z7 = jnp.zeros(7)
    with pytest.raises(ValueError, match="point_local"):
        rcm_jax.forward_dynamics(params, z7, z7, z7, f_ext=jnp.ones(3), point_local=jnp.ones(2))


def test_momentum_pass_wrong_shape_names_argument(params):
    with pytest.raises(ValueError, match="^qd:"):
        rcm_jax.momentum_and_derivative(params, jnp.zeros(7), jnp.zeros(6))


# --------------------------------------------------------------------------- precision, gradients


@pytest.mark.float32
def test_float32_rnea_and_mass_matrix_agree_with_x64(rng):
    p32 = rcm_jax.lwr4plus()
    q, qd, qdd = random_states(rng, p32, N_STATES)
    tau32 = np.asarray(_rnea(p32, *(jnp.asarray(x, jnp.float32) for x in (q, qd, qdd))))
    B32 = np.asarray(_crba(p32, jnp.asarray(q, jnp.float32)))
    assert tau32.dtype == np.float32
    with jax.enable_x64(True):
        p64 = rcm_jax.lwr4plus()
        tau64 = np.asarray(_rnea(p64, q, qd, qdd))
        B64 = np.asarray(_crba(p64, q))
    # float32 eps 1.2e-7 times ~50 N*m torques through a 7-link recursion: measured ~2e-6 N*m;
    # 1e-5 relative to the largest torque (~5e-4 N*m) is the float32 contract.
    assert_rel(tau32, tau64, 1e-5, "float32 rnea")
    assert_rel(B32, B64, 1e-5, "float32 crba")


def test_grad_of_rnea_scalar_matches_central_differences(params, states):
    q, qd, qdd = (jnp.asarray(x[0]) for x in states)
    w = jnp.linspace(-1.0, 1.0, 7)

    def scalar(x):  # x = [q; qd]
        tau = rcm_jax.rnea(params, x[:7], x[7:], qdd)
        return jnp.dot(w, tau) + 0.01 * jnp.sum(tau**2)

    x = jnp.concatenate([q, qd])
    grad = np.asarray(jax.grad(scalar)(x))
    assert np.all(np.isfinite(grad))
    h = 1e-6
    E = h * jnp.eye(14)
    # one arm at a time: reuses the eager per-primitive cache of the other tests (a vmapped or
    # jitted batch would compile anew, seconds on a small CPU)
    fd = np.array([(scalar(x + e) - scalar(x - e)) / (2 * h) for e in E])
    # central differences: h^2 truncation ~1e-10, round-off eps*|s|/h ~ 1e-9 for |s| ~ 10
    scale = max(np.abs(grad).max(), 1.0)
    np.testing.assert_allclose(grad, fd, atol=1e-6 * scale)
    assert np.abs(grad).max() > 1.0  # a non-trivial gradient


def test_spd_solve_equals_a_dense_solve_reading_the_lower_triangle_only():
    """core.small.spd_solve (the step's linear systems) against LAPACK's solve, for the sizes of
    the step (3, 6, 7) with one and several right-hand sides; the upper triangle is ignored."""
    from rcm_jax.core.small import spd_solve

    rng = np.random.default_rng(3)
    solve = jax.jit(spd_solve)
    for n, k in ((3, None), (6, 8), (7, None), (7, 2)):
        X = rng.normal(size=(n, n))
        A = X @ X.T + 0.1 * np.eye(n)
        b = rng.normal(size=(n,) if k is None else (n, k))
        garbage = np.tril(A) + np.triu(rng.normal(size=(n, n)), 1)
        x = np.asarray(solve(jnp.asarray(garbage), jnp.asarray(b)))
        assert x.shape == b.shape
        np.testing.assert_allclose(x, np.linalg.solve(A, b), rtol=0, atol=1e-12 * np.abs(x).max())
    with pytest.raises(ValueError, match="spd_solve: expected A"):
        spd_solve(jnp.eye(3), jnp.ones(4))


def test_running_sum_forms_equal_cumsum_values_and_derivatives():
    """core.small.running_sum (the links' sums of crba, mass_times and the momentum pass): the
    platform's form and both of its forms (the CPU's cumsum, the GPU's triangular
    multiply-and-sum, callable on any platform) equal NumPy's cumsum, forward and reverse, for
    the step's shapes; their Jacobians equal the constant triangular matrix."""
    from rcm_jax.core import small

    rng = np.random.default_rng(5)
    for shape in ((7, 3), (7, 6, 6), (7,)):
        x = rng.normal(size=shape)
        for reverse in (False, True):
            ref = np.cumsum(x[::-1], axis=0)[::-1] if reverse else np.cumsum(x, axis=0)
            for f in (small.running_sum, small._running_sum_cumsum, small._running_sum_triangular):
                got = np.asarray(jax.jit(f, static_argnames="reverse")(jnp.asarray(x), reverse))
                np.testing.assert_allclose(got, ref, rtol=0, atol=1e-13)
    T = np.tril(np.ones((7, 7)))
    for reverse, M in ((False, T), (True, T.T)):
        for f in (small._running_sum_cumsum, small._running_sum_triangular, small.running_sum):
            for mode in (jax.jacfwd, jax.jacrev):
                J = np.asarray(mode(lambda v, f=f, r=reverse: f(v, reverse=r))(jnp.ones(7)))
                np.testing.assert_array_equal(J, M)


def test_grad_of_spd_solve_matches_central_differences():
    """Reverse mode through the unrolled factorisation (the tuning gradient goes through it)
    against central differences of a symmetric A(t) and b(t)."""
    from rcm_jax.core.small import spd_solve

    rng = np.random.default_rng(4)
    X, Y = rng.normal(size=(2, 7, 7))
    b0, b1, w = rng.normal(size=(3, 7))

    def f(t):
        M = X + t[0] * Y
        A = M @ M.T + (0.5 + t[1] ** 2) * jnp.eye(7)
        return jnp.dot(w, spd_solve(A, b0 + t[2] * b1))

    t = jnp.array([0.3, -0.7, 1.1])
    grad = np.asarray(jax.grad(f)(t))
    # and its Jacobians (implicit: one more substitution) equal LAPACK's solve differentiated,
    # A's upper triangle ignored in the derivative as in the value
    A = jnp.asarray(X @ X.T + np.eye(7))
    garbage = jnp.tril(A) + jnp.triu(jnp.asarray(Y), 1)
    B = jnp.asarray(rng.normal(size=(7, 3)))

    def lapack(M, b):
        return jnp.linalg.solve(jnp.tril(M) + jnp.tril(M, -1).T, b)

    for mode in (jax.jacfwd, jax.jacrev):
        for b in (B, B[:, 0]):
            ours, ref = mode(spd_solve, (0, 1))(garbage, b), mode(lapack, (0, 1))(garbage, b)
            for a, r in zip(ours, ref, strict=True):
                np.testing.assert_allclose(a, r, rtol=0, atol=1e-12 * np.abs(r).max())
                assert np.abs(r).max() > 1e-3
    h = 1e-6
    fd = np.array([(f(t + h * e) - f(t - h * e)) / (2 * h) for e in np.eye(3)])
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-8)
    assert np.abs(grad).max() > 1e-3
