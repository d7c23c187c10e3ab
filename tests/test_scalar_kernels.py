"""The scalar kernels (`rcm_jax.core.scalar`, selected by a scalar kinematics pass) against the
array kernels and Pinocchio in float64, and their implicit derivatives against central
differences. The two layouts of the closed loop are compared in `test_layouts.py`."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rcm_jax.apps.bench.kernels import SINGLE_LOOPS
from rcm_jax.core import dynamics as dyn
from rcm_jax.core import kinematics as kin_
from rcm_jax.core import observer as obs
from rcm_jax.core import rcm as law
from rcm_jax.core import scalar as sk
from tests.conftest import pinocchio_model, random_states

TOL = 1e-11


def _close(a, b, tol=TOL, what=""):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    scale = max(1.0, float(np.max(np.abs(b))))
    err = float(np.max(np.abs(a - b))) / scale
    assert err < tol, f"{what}: relative difference {err:.3g} >= {tol}"


@pytest.fixture
def states(rng, params):
    q, qd, qdd = random_states(rng, params, 6)
    return [tuple(jnp.asarray(x[k]) for x in (q, qd, qdd)) for k in range(len(q))]


def _kernels(impl, p, q, qd, qdd, tau, f, point_local, damping):
    """The public kernels on a pass of `impl`: what the closed loop reads."""
    kin = kin_.kinematics(p, q, impl)
    R7, o7 = kin_.frame_of(kin, 7)
    point = R7 @ point_local + o7
    m = dyn.momentum_and_derivative(p, q, qd, kin=kin)
    jac = kin_.tool_jacobians(kin)
    return dict(
        kin=kin_.to_kinematics(kin) if impl == "scalar" else kin,
        rnea=dyn.rnea(p, q, qd, qdd, kin=kin),
        rnea_g=dyn.rnea(p, q, qd, jnp.zeros(7), gravity=jnp.array([1.0, -2.0, 3.0]), kin=kin),
        rnea_nf=dyn.rnea(p, q, qd, qdd, friction=False, kin=kin),
        crba=dyn.crba(p, q, kin=kin),
        mass_times=dyn.mass_times(p, q, qdd, kin=kin),
        p=m.p,
        p_dot=m.p_dot,
        n=m.n,
        fd=dyn.forward_dynamics(
            p, q, qd, tau, f, 7, point_local, implicit_damping=damping, kin=kin
        ),
        jac=kin_.linear_jacobian(kin, 5, point),
        tool=jnp.concatenate([jac.J6, jac.J7]),
        force=obs.force_at_rcm(kin, 0.4, tau),
        wrench=obs.force_at_rcm(kin, 0.4, tau, wrench=True),
    )


def test_scalar_kernels_equal_the_array_kernels(params, states, rng):
    for q, qd, qdd in states[:3]:  # op by op, ~2.5 s a state (Pinocchio's test takes all 6)
        args = (
            params,
            q,
            qd,
            qdd,
            jnp.asarray(rng.normal(size=7) * 5),
            jnp.asarray(rng.normal(size=3) * 4),
            jnp.asarray(rng.normal(size=3) * 0.1),
            jnp.asarray(np.abs(rng.normal(size=7)) * 1e-3),
        )
        with jax.disable_jit():  # op by op: the formulas, without two ~10 s compiles
            new, ref = _kernels("scalar", *args), _kernels("array", *args)
        for name in ref:
            if name == "kin":
                for field in kin_.Kinematics._fields:
                    _close(getattr(new[name], field), getattr(ref[name], field), what=field)
            else:
                _close(new[name], ref[name], 1e-9 if name in ("force", "wrench") else TOL, name)


def test_scalar_rnea_and_crba_equal_pinocchio(params, states):
    pin = pytest.importorskip("pinocchio")
    model = pinocchio_model(params)
    data = model.createData()
    rnea = jax.jit(lambda q, qd, qdd: jnp.stack(sk.rnea(params, sk.chain(params, q), qd, qdd)))
    crba = jax.jit(lambda q: jnp.array(sk.crba(params, sk.chain(params, q))))
    eta = np.asarray(params.viscous_friction)
    for q, qd, qdd in states:
        qn, qdn, qddn = (np.asarray(x) for x in (q, qd, qdd))
        tau_pin = pin.rnea(model, data, qn, qdn, qddn) + eta * qdn
        _close(rnea(q, qd, qdd), tau_pin, what="rnea vs Pinocchio")
        M = pin.crba(model, data, qn)
        M = np.triu(M) + np.triu(M, 1).T
        _close(crba(q), M, what="crba vs Pinocchio")


def test_scalar_momentum_pass_equals_pinocchios_coriolis_matrix(params, states):
    """B qd and Bdot qd = C qd + C^T qd (Pinocchio's computeCoriolisMatrix and CRBA)."""
    pin = pytest.importorskip("pinocchio")
    model = pinocchio_model(params)
    data = model.createData()
    mom = jax.jit(lambda q, qd: sk.momentum(params, sk.chain(params, q), qd))
    for q, qd, _ in states:
        qn, qdn = np.asarray(q), np.asarray(qd)
        M = pin.crba(model, data, qn)
        M = np.triu(M) + np.triu(M, 1).T
        C = pin.computeCoriolisMatrix(model, data, qn, qdn)
        p, p_dot = mom(q, qd)
        _close(jnp.stack(p), M @ qdn, what="B qd")
        _close(jnp.stack(p_dot), C @ qdn + C.T @ qdn, 1e-10, "Bdot qd")


def test_grad_of_the_scalar_forward_dynamics_matches_central_differences(params, states, rng):
    """The implicit derivative (written once, `core.small.implicit_linear`) through the scalar
    pass: with respect to q, qd, tau, the force and the damping, against central differences."""
    q, qd, _ = states[1]
    tau, f = jnp.asarray(rng.normal(size=7) * 3), jnp.asarray(rng.normal(size=3))
    point, w = jnp.array([0.0, 0.01, 0.1]), jnp.linspace(-1.0, 1.0, 7)

    def scalar(x):  # x = [q; qd; tau; f; damping]
        qq, damping = x[:7], jnp.abs(x[24:31]) * 1e-3
        kin = kin_.kinematics(params, qq, "scalar")
        qdd = dyn.forward_dynamics(
            params, qq, x[7:14], x[14:21], x[21:24], 7, point, implicit_damping=damping, kin=kin
        )
        return jnp.dot(w, qdd) + 1e-3 * jnp.sum(qdd**2)

    x = jnp.concatenate([q, qd, tau, f, jnp.ones(7)])
    # eagerly: the same derivative rules; jitted, this gradient's program took ~55 s to compile on
    # the 2-core CPU (results/bench/test_suite_cpu.md), its eager evaluation ~3 s
    grad = np.asarray(jax.grad(scalar)(x))
    h = 1e-6
    fd = np.asarray(jax.vmap(lambda e: (scalar(x + e) - scalar(x - e)) / (2 * h))(h * jnp.eye(31)))
    np.testing.assert_allclose(grad, fd, atol=1e-5 * max(np.abs(grad).max(), 1.0))
    assert np.abs(grad).max() > 1.0  # a non-trivial gradient


def test_link_frame_rnea_equals_pinocchio_and_the_reference_rnea(params, states):
    """`rnea_links` with the parameters as trace-time constants (zeros and +-1 folded away),
    with them traced (every product kept), with friction, another gravity and qdd None."""
    pin = pytest.importorskip("pinocchio")
    model = pinocchio_model(params)
    data = model.createData()
    eta = jnp.array([1.0, 2.0, 0.5, 0.7, 0.3, 0.2, 0.1])
    pf = params.replace(viscous_friction=eta)
    g = jnp.array([1.0, -2.0, 3.0])

    def both(p, q, qd, qdd):
        return (
            jnp.stack(sk.rnea_links(p, q, qd, qdd)),
            jnp.stack(sk.rnea_links(p, q, qd, None, gravity=g, friction=False)),
        )

    constant = jax.jit(lambda q, qd, qdd: both(pf, q, qd, qdd))
    traced = jax.jit(both)
    for q, qd, qdd in states:
        qn, qdn, qddn = (np.asarray(x) for x in (q, qd, qdd))
        tau_pin = pin.rnea(model, data, qn, qdn, qddn) + np.asarray(eta) * qdn
        tau_ref = dyn.rnea(pf, q, qd, qdd)
        tau_g = dyn.rnea(params, q, qd, jnp.zeros(7), gravity=g, friction=False)
        for what, (tau, tau_g_new) in (
            ("constant", constant(q, qd, qdd)),
            ("traced", traced(pf, q, qd, qdd)),
        ):
            _close(tau, tau_pin, what=f"rnea_links ({what} parameters) vs Pinocchio")
            _close(tau, tau_ref, what=f"rnea_links ({what} parameters) vs dynamics.rnea")
            _close(tau_g_new, tau_g, what=f"rnea_links ({what}), other gravity, no friction")
    # the constants fold: fewer operations than with the same parameters traced
    q, qd, qdd = states[0]
    n_constant = len(jax.make_jaxpr(lambda *x: both(pf, *x))(q, qd, qdd).eqns)
    n_traced = len(jax.make_jaxpr(both)(pf, q, qd, qdd).eqns)
    assert n_constant < 0.7 * n_traced, (n_constant, n_traced)


def test_grad_of_the_link_frame_rnea_matches_central_differences(params, states):
    q, qd, qdd = states[0]
    w = jnp.linspace(-1.0, 1.0, 7)

    def scalar(x):  # x = [q; qd]
        tau = jnp.stack(sk.rnea_links(params, x[:7], x[7:], qdd))
        return jnp.dot(w, tau) + 0.01 * jnp.sum(tau**2)

    x = jnp.concatenate([q, qd])
    # without multi-output fusion (on in this suite's process, conftest): with it, XLA took more
    # than 2 minutes to compile this gradient (the same for `rnea` on a `chain`), 1.7 s without
    grad = np.asarray(jax.jit(jax.grad(scalar), compiler_options=SINGLE_LOOPS)(x))
    h = 1e-6
    fd = np.asarray(
        jax.jit(jax.vmap(lambda e: (scalar(x + e) - scalar(x - e)) / (2 * h)))(h * jnp.eye(14))
    )
    scale = max(np.abs(grad).max(), 1.0)
    np.testing.assert_allclose(grad, fd, atol=1e-6 * scale)
    assert np.abs(grad).max() > 1.0  # a non-trivial gradient


def test_ldl_solve_equals_a_dense_solve_and_its_gradient_central_differences(rng):
    solve = jax.jit(lambda A, b: jnp.stack(sk.ldl_solve(tuple(tuple(r) for r in A), tuple(b))))
    for n in (3, 6, 7):
        X = rng.normal(size=(n, n))
        A = X @ X.T + 0.1 * np.eye(n)
        b = rng.normal(size=n)
        _close(solve(jnp.asarray(A), jnp.asarray(b)), np.linalg.solve(A, b), 1e-10, f"n={n}")
    # the implicit derivative (`core.small.implicit_solve`) along A's and b's entries
    X = rng.normal(size=(6, 6))
    A0, b0, w = (
        jnp.asarray(X @ X.T + 0.1 * np.eye(6)),
        jnp.asarray(rng.normal(size=6)),
        jnp.arange(6.0),
    )

    def loss(t):
        A = A0 + t[0] * jnp.outer(b0, b0) + t[1] * jnp.eye(6)
        return jnp.dot(w, solve(A, b0 + t[2] * w))

    t0, h = jnp.zeros(3), 1e-6
    fd = [(loss(t0 + h * e) - loss(t0 - h * e)) / (2 * h) for e in jnp.eye(3)]
    np.testing.assert_allclose(jax.grad(loss)(t0), fd, rtol=1e-6)


@pytest.mark.parametrize(
    "options",
    [
        law.ControlOptions(),
        law.ControlOptions(extended=False),
        law.ControlOptions(weight_lambda=False),
        law.ControlOptions(pinv="svd"),
    ],
    ids=["default", "not-extended", "unweighted", "svd"],
)
def test_scalar_rcm_law_equals_the_array_law(params, states, options):
    gains = law.thesis_gains(K_range=0.3)
    target = law.RCMTarget(
        jnp.array([0.1, -0.45, 0.2]), jnp.asarray(0.4), jnp.asarray(0.6), jnp.asarray(-1.2)
    )

    @jax.jit
    def both(q, lam):
        kin = sk.chain(params, q)
        new, info = law.rcm_control(params, gains, q, lam, target, options, kin=kin)
        ref, info_ref = law.rcm_control(params, gains, q, lam, target, options)
        return new, ref, info, info_ref

    for (q, _, _), lam in zip(states, (0.5, 0.02, 0.97, 0.3, 0.6, 0.5), strict=False):
        new, ref, info, info_ref = both(q, jnp.asarray(lam))
        _close(new, ref, 1e-9, "xdot")
        for a, b in zip(info, info_ref, strict=True):
            _close(a, b, what="RCMInfo")
