"""The generalized-momentum observer (thesis chapter 4) driven directly, without the closed loop.

A small `lax.scan` integrates the arm (semi-implicit Euler of `forward_dynamics`, exact model)
under a computed-torque PD + gravity controller that holds the start pose, with an external point
force on link k switched on at `t_on`, and runs `observer_update` at every step.

Oracles: the structure of `J^T` (eq. 4.1: a force on link k produces no torque at joints > k);
the exact discrete recursion of the observer with an exact model,
`r_{n+1} = (1 - K0 dt) r_n + K0 dt tau_ext_n` with `tau_ext_n = J(q_n)^T f_n` (the sampled
first-order filter `r' = K0 (tau_ext - r)`), up to O(dt) terms of the momentum change; its
stability condition `|1 - K0 dt| < 1`; and `r(0) = K0 (B(q0) qd0 - p_hat(0))` at the first sample.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rcm_jax
from rcm_jax.core.observer import (
    ObserverState,
    check_observer_gain,
    force_from_residual,
    force_in_sensor_frame,
    observer_init,
    observer_update,
)

Q_CONV = np.array(rcm_jax.Q_CONV)
DT = 1e-3
N_STEPS = 1500  # 1.5 s: force on at 0.2 s, then 13 observer time constants at K0 = 10
T_ON = 0.2
K0 = 10.0
KP, KD = 400.0, 40.0  # 1/s^2, 1/s: critically damped joint loop (20 rad/s), stable at DT
# A point of link 4 (DH frame 4, m); one compiled scan (link 4, N_STEPS, x64) serves every x64 test.
POINT_LINK4 = np.array([0.0, 0.05, 0.1])
F_BASE = np.array([3.0, -2.0, 1.5])  # N, base frame


@functools.partial(jax.jit, static_argnames=("link", "n_steps"))
def _observe(params, K0, q0, qd0, p_hat0, f_base, point_local, t_on, link, n_steps):
    """Integrate the arm and the observer; per step returns (q_n, qd_n, r_n, J(q_n)^T f_n).

    The torque `tau = B(q) (KP (q0 - q) - KD qd) + g(q)` holds q0; the force `f_base` (3,) N acts
    on link `link` at `point_local` (3,) m of its DH frame for t >= t_on.
    """
    dtype = q0.dtype

    def step(carry, n):
        q, qd, obs = carry
        t = n.astype(dtype) * DT
        B = rcm_jax.crba(params, q)
        tau = B @ (KP * (q0 - q) - KD * qd) + rcm_jax.gravity_torque(params, q)
        obs = observer_update(params, K0, obs, q, qd, tau, DT)
        f = jnp.where(t >= t_on, f_base, jnp.zeros_like(f_base))
        J = rcm_jax.geometric_jacobian(params, q, link, point_local)[:3]
        qdd = rcm_jax.forward_dynamics(params, q, qd, tau, f, link, point_local)
        qd_new = qd + DT * qdd
        return (q + DT * qd_new, qd_new, obs), (q, qd, obs.r, J.T @ f)

    obs0 = ObserverState(p_hat0, jnp.zeros_like(q0))
    _, out = jax.lax.scan(step, (q0, qd0, obs0), jnp.arange(n_steps))
    return out


def _run(
    params,
    *,
    f_base=F_BASE,
    qd0=None,
    p_hat0=None,
    K0=K0,
    link=4,
    point=POINT_LINK4,
    t_on=T_ON,
    n_steps=N_STEPS,
):
    dtype = params.mass.dtype
    q0 = jnp.asarray(Q_CONV, dtype)
    qd0 = jnp.zeros(7, dtype) if qd0 is None else jnp.asarray(qd0, dtype)
    if p_hat0 is None:
        p_hat0 = observer_init(params, q0, qd0).p_hat
    out = _observe(
        params,
        jnp.full(7, K0, dtype),
        q0,
        qd0,
        jnp.asarray(p_hat0, dtype),
        jnp.asarray(f_base, dtype),
        jnp.asarray(point, dtype),
        jnp.asarray(t_on, dtype),
        link,
        n_steps,
    )
    return [np.asarray(x, np.float64) for x in out]


def _discrete_filter(u, a):
    """r_{n+1} = (1 - a) r_n + a u_n, r_0 = 0: the observer's recursion with an exact model."""
    r = np.zeros_like(u)
    for n in range(len(u) - 1):
        r[n + 1] = (1 - a) * r[n] + a * u[n]
    return r


@pytest.fixture(scope="module")
def link4_run():
    with jax.enable_x64(True):
        return _run(rcm_jax.lwr4plus())


# ----------------------------------------------------------------------------------------------


def test_force_on_link4_leaves_wrist_residuals_zero(link4_run):
    q, qd, r, tau_ext = link4_run
    on = np.arange(N_STEPS) * DT >= T_ON + 5 / K0
    # The force does move the wrist (dynamic coupling through B^-1), so the zero residual of
    # joints 5..7 is the observer's isolation property, not a wrist at rest.
    assert np.abs(qd[:, 4:]).max() > 1e-3
    assert np.abs(r[on, :4]).min(axis=0).min() > 0.05  # N*m: joints 1..4 all respond
    # Eq. 4.1: joints beyond link 4 see no external torque. The exact-model residual there is
    # made of O(dt) integration terms only: measured 3e-8 N*m against 1.5 N*m on joints 1..4.
    assert np.abs(tau_ext[:, 4:]).max() == 0.0
    assert np.abs(r[:, 4:]).max() < 1e-4 * np.abs(r[:, :4]).max()


def test_residual_is_first_order_filter_of_external_torque(link4_run):
    _, _, r, tau_ext = link4_run
    scale = np.abs(tau_ext).max()
    # The exact discrete recursion, driven by the true J(q_n)^T f_n along the trajectory: what
    # remains is the O(dt) mismatch between B_{n+1} qd_{n+1} - B_n qd_n and dt Bdot qd (measured
    # 2e-6 relative); 1e-4 leaves room and still fails for a wrong gain (1% off K0 gives ~4e-3)
    # or a one-sample shift (~1e-2).
    pred = _discrete_filter(tau_ext, K0 * DT)
    err = np.abs(r - pred).max()
    assert err < 1e-4 * scale, f"{err:.2e} vs {scale:.2e}"
    # and a wrong gain would be caught:
    assert np.abs(r - _discrete_filter(tau_ext, 1.01 * K0 * DT)).max() > 1e-3 * scale


def test_residual_converges_to_jacobian_transpose_force(link4_run):
    _, _, r, tau_ext = link4_run
    t = np.arange(N_STEPS) * DT
    scale = np.linalg.norm(tau_ext[-1])
    err = np.linalg.norm(r - tau_ext, axis=1) / scale
    # First-order convergence: exp(-K0 (t - t_on)) of the step (e^-1 = 0.368 at one time
    # constant; the sampled filter gives (1 - K0 dt)^100 = 0.366 and the step lands within one
    # sample, measured 0.362): 3% tolerance.
    i1 = np.searchsorted(t, T_ON + 1 / K0)
    assert err[i1] == pytest.approx(np.exp(-1.0), rel=0.03)
    # After 6 time constants e^-6 = 0.25% remains of the step; the thesis's "5/K0" leaves
    # e^-5 = 0.67% in a first-order filter, so 0.5% is reached at 6/K0, not at 5/K0.
    settled = t >= T_ON + 6 / K0
    assert err[settled].max() < 5e-3
    # At the end (13 time constants) only the discretisation error is left.
    assert err[-1] < 1e-5


def test_momentum_initialisation_gives_no_false_residual_in_motion():
    with jax.enable_x64(True):
        params = rcm_jax.lwr4plus()
        qd0 = np.array([0.4, -0.3, 0.5, 0.3, -0.6, 0.5, 0.8])  # rad/s, a start in motion
        zero_f = np.zeros(3)
        q, qd, r_init, _ = _run(params, f_base=zero_f, qd0=qd0, n_steps=N_STEPS)
        _, _, r_zero, _ = _run(params, f_base=zero_f, qd0=qd0, p_hat0=np.zeros(7), n_steps=N_STEPS)
        B0 = np.asarray(rcm_jax.crba(params, jnp.asarray(Q_CONV)))
    assert np.abs(qd).max() > 0.3  # the arm really moves (and is braked by the controller)
    # Thesis convention p_hat(0) = 0: the first residual is K0 B(q0) qd0 (exactly), a false
    # external torque of several N*m that decays with exp(-K0 t).
    np.testing.assert_allclose(r_zero[0], K0 * B0 @ qd0, rtol=1e-12, atol=1e-12)
    false_peak = np.abs(r_zero).max()
    assert false_peak > 0.5
    # p_hat(0) = B(q0) qd0: no external force, so the residual is only the O(dt) discretisation
    # of the momentum derivative during the braking (measured 1e-4 of the false peak). The first
    # residual is B qd0 - p_hat(0) of one B computed twice (in the observer's update and in its
    # initialisation): zero to rounding (2.8e-15 N*m measured; exactly 0 while both products
    # were dots, whose rounding does not depend on what XLA fuses around them).
    assert np.abs(r_init[0]).max() <= 1e-13
    assert np.abs(r_init).max() < 1e-2 * false_peak


@pytest.mark.parametrize("k0dt", [2.0, 2.5, 1e3, 0.0, -0.1, np.inf, np.nan])
def test_check_observer_gain_rejects_unstable_gains(k0dt):
    K = np.full(7, 10.0)
    K[3] = k0dt / DT
    with pytest.raises(ValueError, match=r"K_0\[3\] \* dt"):
        check_observer_gain(K, DT)


@pytest.mark.parametrize("k0dt", [1.5, 1.999, 0.01, 1.0])
def test_check_observer_gain_accepts_stable_gains(k0dt):
    check_observer_gain(np.full(7, k0dt / DT), DT)  # no exception


def test_gain_bound_is_the_discrete_stability_limit():
    """K0 dt = 1.5 converges (with sign-alternating ringing), K0 dt = 2.1 blows up."""
    with jax.enable_x64(True):
        params = rcm_jax.lwr4plus()
        _, _, r_ok, tau_ok = _run(params, K0=1.5 / DT, n_steps=N_STEPS)
        _, _, r_bad, tau_bad = _run(params, K0=2.1 / DT, n_steps=N_STEPS)
    on = int(T_ON / DT) + 1
    e_ok = (r_ok - tau_ok)[on : on + 6, 0]
    # error factor per step 1 - K0 dt = -0.5: alternating sign, halving
    assert np.all(np.sign(e_ok[1:]) == -np.sign(e_ok[:-1]))
    assert np.abs(r_ok[-1] - tau_ok[-1]).max() < 1e-6 * np.abs(tau_ok).max()
    # factor -1.1 per step: 200 steps after the force step the error has grown by 1.1^200 ~ 2e8
    assert np.abs(r_bad[on + 200] - tau_bad[on + 200]).max() > 1e3 * np.abs(tau_bad).max()


@pytest.mark.float32
def test_float32_observer_stays_accurate_over_a_long_run():
    params = rcm_jax.lwr4plus()
    assert params.mass.dtype == jnp.float32
    point = np.array([0.0, 0.0, 0.5 * float(params.tool_offset)])
    n = 20000  # 20 s of constant force at 1 kHz
    _, _, r, tau_ext = _run(params, link=7, point=point, n_steps=n)
    scale = np.linalg.norm(tau_ext[-1])
    # The momentum-estimate form keeps p_hat ~ B qd (bounded), so float32 round-off stays at
    # ~eps * |tau| per step and does not accumulate into a drifting integral: measured 3e-6
    # relative, the same after 5000, 10000 and 20000 steps; 1e-3 is the bound asked for.
    err_end = np.linalg.norm(r[-1000:] - tau_ext[-1000:], axis=1).max() / scale
    assert err_end < 1e-3


def test_force_from_residual_inverts_jacobian_transpose(params, rng):
    q = jnp.asarray(Q_CONV)
    J = rcm_jax.geometric_jacobian(params, q, 7, jnp.array([0.0, 0.0, 0.15]))
    f = rng.normal(size=3)
    w = rng.normal(size=6)
    np.testing.assert_allclose(force_from_residual(J[:3], J[:3].T @ f), f, rtol=1e-10)
    np.testing.assert_allclose(force_from_residual(J, J.T @ w), w, rtol=1e-9)


def test_force_in_sensor_frame_moment_about_flange(params):
    frames = rcm_jax.forward_kinematics(params, jnp.asarray(Q_CONV))
    R7 = frames[7, :3, :3]
    p_flange = frames[7, :3, 3] + float(params.flange_length) * R7[:, 2]
    p_rcm = frames[7, :3, 3] + 0.2 * R7[:, 2]  # on the tool axis, 0.2 m from P6
    f_base = jnp.array([1.0, -2.0, 0.5])
    f7, m7 = force_in_sensor_frame(R7, f_base, p_rcm, p_flange)
    np.testing.assert_allclose(R7 @ f7, f_base, rtol=1e-12)
    # a force at distance d along z7 makes the moment d * (z7 x f), whose z7 part is zero
    d = 0.2 - float(params.flange_length)
    np.testing.assert_allclose(m7, d * np.cross([0, 0, 1.0], np.asarray(f7)), atol=1e-12)
