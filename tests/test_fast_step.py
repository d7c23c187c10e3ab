"""The fast path: the scalar kernels (`rcm_jax.core.scalar`) against the reference kernels and
Pinocchio in float64, the scalar step (`rcm_jax.loop.fast_step`) against the reference step for
every option, and the batch-last rollout (`sim.run_batch(fast=True)`) against the vmapped
reference rollout."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rcm_jax
from rcm_jax.apps.bench.kernels import SINGLE_LOOPS
from rcm_jax.core import dynamics as dyn
from rcm_jax.core import kinematics as kin_
from rcm_jax.core import observer as obs
from rcm_jax.core import rcm as law
from rcm_jax.core import scalar as sk
from rcm_jax.loop import sim
from rcm_jax.loop.fast_step import fast_control_step
from rcm_jax.loop.step import control_step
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


def _scalar_kernels(p, q, qd, qdd, tau, f, point_local, damping):
    ch = sk.chain(p, q)
    T7 = sk.frames_array(ch)[7]
    point = T7[:3, :3] @ point_local + T7[:3, 3]
    _, B, Bdot = sk.mass_and_derivative(p, q, qd)
    return dict(
        kin=sk.to_kinematics(ch),
        back=sk.to_kinematics(sk.from_kinematics(kin_.kinematics(p, q))),
        rnea=jnp.stack(sk.rnea(p, ch, qd, qdd)),
        rnea_g=jnp.stack(sk.rnea(p, ch, qd, None, gravity=jnp.array([1.0, -2.0, 3.0]))),
        rnea_nf=jnp.stack(sk.rnea(p, ch, qd, qdd, friction=False)),
        crba=jnp.array(sk.crba(p, ch)),
        B=jnp.array(B),
        Bdot=jnp.array(Bdot),
        fd=jnp.stack(sk.forward_dynamics(p, ch, qd, tau, sk.vec(f), sk.vec(point), damping)),
        jac=sk.cols_array(sk.point_jacobian(ch, 5, sk.vec(point))),
        jac_w=sk.cols_array(sk.angular_jacobian(ch, 4)),
    )


def _reference_kernels(p, q, qd, qdd, tau, f, point_local, damping):
    kin = kin_.kinematics(p, q)
    T7 = kin.frames[7]
    point = T7[:3, :3] @ point_local + T7[:3, 3]
    mp = dyn.mass_matrix_and_derivative(p, q, qd)
    J = kin_.point_jacobian(kin.frames, 5, point)
    return dict(
        kin=kin,
        back=kin,
        rnea=dyn.rnea(p, q, qd, qdd),
        rnea_g=dyn.rnea(p, q, qd, jnp.zeros(7), gravity=jnp.array([1.0, -2.0, 3.0])),
        rnea_nf=dyn.rnea(p, q, qd, qdd, friction=False),
        crba=dyn.crba(p, q),
        B=mp.B,
        Bdot=mp.Bdot,
        fd=dyn.forward_dynamics(p, q, qd, tau, f, 7, point_local, implicit_damping=damping),
        jac=J[:3],
        jac_w=kin_.point_jacobian(kin.frames, 4, point)[3:],
    )


def test_scalar_kernels_equal_the_reference_kernels(params, states, rng):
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
            new, ref = _scalar_kernels(*args), _reference_kernels(*args)
        for name in ref:
            if name in ("kin", "back"):
                for field in kin_.Kinematics._fields:
                    _close(getattr(new[name], field), getattr(ref[name], field), what=field)
            else:
                _close(new[name], ref[name], what=name)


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


def test_ldl_solve_equals_a_dense_solve(rng):
    solve = jax.jit(lambda A, b: jnp.stack(sk.ldl_solve(tuple(tuple(r) for r in A), tuple(b))))
    for n in (3, 6, 7):
        X = rng.normal(size=(n, n))
        A = X @ X.T + 0.1 * np.eye(n)
        b = rng.normal(size=n)
        _close(solve(jnp.asarray(A), jnp.asarray(b)), np.linalg.solve(A, b), 1e-10, f"n={n}")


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
def test_scalar_rcm_law_equals_rcm_control(params, states, options):
    gains = law.thesis_gains(K_range=0.3)
    target = law.RCMTarget(
        jnp.array([0.1, -0.45, 0.2]), jnp.asarray(0.4), jnp.asarray(0.6), jnp.asarray(-1.2)
    )

    @jax.jit
    def both(q, lam):
        new, info = sk.rcm_law(params, gains, sk.chain(params, q), q, lam, target, options)
        ref, info_ref = law.rcm_control(params, gains, q, lam, target, options)
        return new, ref, info, info_ref

    for (q, _, _), lam in zip(states, (0.5, 0.02, 0.97, 0.3, 0.6, 0.5), strict=False):
        new, ref, info, info_ref = both(q, jnp.asarray(lam))
        _close(new, ref, 1e-9, "xdot")
        for a, b in zip(info, info_ref, strict=True):
            _close(a, b, what="RCMInfo")


def test_scalar_force_estimate_equals_force_from_residual(params, states, rng):
    @jax.jit
    def both(q, r, lam):
        ch = sk.chain(params, q)
        J6, J7 = sk.tool_jacobians(ch)
        cols = [sk.add(J6[j], sk.scale(lam, sk.sub(J7[j], J6[j]))) for j in range(7)]
        rows = sk.rows_of(cols)
        rows6 = rows + sk.rows_of(sk.angular_jacobian(ch, 7))
        J_c = sk.cols_array(cols)
        J_w = jnp.concatenate([J_c, sk.cols_array(sk.angular_jacobian(ch, 7))])
        return (
            jnp.stack(sk.force_from_residual(rows, r)),
            obs.force_from_residual(J_c, r),
            jnp.stack(sk.force_from_residual(rows6, r)),
            obs.force_from_residual(J_w, r),
        )

    for q, _, _ in states:
        f, f_ref, w, w_ref = both(q, jnp.asarray(rng.normal(size=7)), jnp.asarray(0.4))
        _close(f, f_ref, 1e-9, "force")
        _close(w, w_ref, 1e-9, "wrench")


_CONFIGS = {
    "thesis": {"force": {"kind": "sine", "amplitude": 2.0, "frequency": 0.5, "t_on": 0.0}},
    "measured-compensated": {
        "force": {"kind": "constant", "amplitude": 1.5, "t_on": 0.0},
        "control": {"feedback": "measured", "windup": 0.01},
        "torque": {"compensation": "force", "K_comp": 0.7},
        "observer": {"filter_hz": 5.0},
        "reaction": {"mode": "admittance", "K_react": 0.05},
        "sensing": {"noise_std": 1e-4, "velocity": "difference"},
    },
    "contact-threshold": {
        "contact": {"stiffness": 300.0, "motion_amp": [0.003, 0.0, 0.0], "motion_hz": 0.25},
        "torque": {"compensation": "residual", "K_comp": 0.5},
        "reaction": {"mode": "threshold"},
        "sensing": {"velocity": "true"},
        "timing": {"substeps": 2},
    },
}


@pytest.mark.parametrize("name", sorted(_CONFIGS))
def test_fast_step_equals_the_reference_step(name, rng):
    cfg = {"task": {"q0": list(rcm_jax.Q_CONV)}, **_CONFIGS[name]}
    cfg["timing"] = {"duration": 0.01, **cfg.get("timing", {})}
    sc = rcm_jax.make_scenario(cfg)
    inputs = sim.inputs_for(sc)
    models = sim.models_for(*inputs, sc)
    s = sim.init_state(models, sc)
    # a state away from rest: moving, with an observer and a reference that have history
    s = s._replace(
        qd=jnp.asarray(rng.normal(size=7) * 0.2),
        q_d=s.q + jnp.asarray(rng.normal(size=7) * 1e-3),
        q_meas_prev=s.q - jnp.asarray(rng.normal(size=7) * 1e-4),
        observer=s.observer._replace(p_hat=jnp.asarray(rng.normal(size=7) * 0.1)),
        r_f=jnp.asarray(rng.normal(size=7) * 0.1),
        t=jnp.asarray(0.35),
        k=jnp.asarray(350, jnp.int32),
    )

    # op by op (no compile: ~1.5 s a configuration against ~20 s jitted); the compiled fast
    # step is checked against the compiled reference in the rollout test below
    with jax.disable_jit():
        (new, row), (new_ref, row_ref) = (
            fast_control_step(models, sc, s),
            control_step(models, sc, s),
        )
        # a non-Python switch: the row under `lax.cond`, its two scalar passes recomputed
        _, row_cond = fast_control_step(models, sc, s, jnp.asarray(True))
    for (path, a), b in zip(
        jax.tree_util.tree_leaves_with_path(new), jax.tree_util.tree_leaves(new_ref), strict=True
    ):
        _close(a, b, 1e-9, f"{name} state {jax.tree_util.keystr(path)}")
    for field in row_ref._fields:
        _close(getattr(row, field), getattr(row_ref, field), 1e-9, f"{name} row {field}")
        _close(getattr(row_cond, field), getattr(row_ref, field), 1e-9, f"{name} cond {field}")


@pytest.mark.float32
def test_fast_batched_rollout_equals_the_vmapped_reference():
    """float32, 4 members with their own forces and gains, 200 steps: the batch-last loop of the
    fast path against `jax.vmap` of the reference rollout, to float32 rounding. Both log every
    5th step (the row under `lax.cond`, `rcm_jax.loop.step.logged_row`) and are compared with
    every 5th row of the reference rollout that logs every step (no conditional)."""
    from rcm_jax.apps.bench.members import thesis_members

    every = thesis_members(4, 0.2, "model", log_every=1)
    inputs = sim.inputs_for(every)
    batch = every.replace(log_every=5)
    ref_all = jax.jit(lambda b: sim.run_batch(inputs, b, fast=False))(every)
    want = jax.tree_util.tree_map(lambda x: x[:, ::5], ref_all)
    for name, got in (
        ("fast", jax.jit(lambda b: sim.run_batch(inputs, b, fast=True))(batch)),
        ("reference", jax.jit(lambda b: sim.run_batch(inputs, b, fast=False))(batch)),
    ):
        for field in want._fields:
            a, b = np.asarray(getattr(got, field)), np.asarray(getattr(want, field))
            assert a.shape == b.shape == (4, 40, *b.shape[2:]), (name, field)
            if a.dtype == bool:
                assert np.array_equal(a, b), (name, field)
                continue
            scale = max(1.0, float(np.max(np.abs(b))))
            # float32 rounding grows through 200 closed-loop steps: measured 1e-6 on q, 2e-4 on qd
            tol = 5e-3 if field in ("tau_cmd", "qd") else 1e-4
            err = float(np.max(np.abs(a - b))) / scale
            assert err < tol, (name, field, err)
        # the rows are those of the sampled steps, not of a neighbour (t and k are exact)
        np.testing.assert_array_equal(np.asarray(got.t), np.asarray(want.t), name)


def test_run_batch_refuses_the_fast_path_for_mjx():
    sc = rcm_jax.make_scenario({"timing": {"duration": 0.01}, "sim": {"backend": "mjx"}})
    batch = sim.tile(sc, 2)
    with pytest.raises(ValueError, match="fast=True needs backend 'model'"):
        sim.run_batch(sim.inputs_for(batch), batch, fast=True)
