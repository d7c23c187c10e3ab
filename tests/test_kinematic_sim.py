"""Closed-loop kinematic simulation of the RCM control law (thesis section 5.2).

The thesis scenario: trocar at (0.5, 0.5, 0) m world, start at the singular q0 = 0 with lam0 = 0.5,
gamma_d = 60 deg, psi_d = 45 deg (base frame), lambda_d = 0.5 / 1.0 / 0.8 / 0.5 from 0 / 30 / 50 /
70 s, dt = 0.02 s, 4500 steps. Each full rollout is run once per module (cached) and shared.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rcm_jax
from rcm_jax import ControlOptions, KinematicLog, LambdaSchedule

SIM = jax.jit(
    rcm_jax.simulate_kinematic, static_argnames=("n_steps", "log_every", "options", "bound_lambda")
)

DT = 0.02
N_FULL = 4500  # 90 s
SWITCHES = (30.0, 50.0, 70.0)
GAMMA_D = np.deg2rad(60.0)


def thesis_schedule(params) -> LambdaSchedule:
    T = params.T_world_base  # traceable: params may be a jit argument
    dt = T.dtype
    p_trocar = T[:3, :3].T @ (jnp.asarray([0.5, 0.5, 0.0], dt) - T[:3, 3])  # base frame
    return LambdaSchedule(
        times=jnp.asarray([0.0, 30.0, 50.0, 70.0], dt),
        values=jnp.asarray([0.5, 1.0, 0.8, 0.5], dt),
        p_trocar=p_trocar,
        gamma_d=jnp.asarray(GAMMA_D, dt),
        psi_d=jnp.asarray(np.deg2rad(45.0), dt),
    )


@functools.cache
def full_run(K_range: float = 0.0, weight_lambda: bool = True, bound_lambda: bool = False):
    """The 90 s thesis run (log_every = 1) as NumPy float64; must be called under x64."""
    assert jnp.zeros(()).dtype == jnp.float64
    params = rcm_jax.lwr4plus()
    log = SIM(
        params,
        rcm_jax.thesis_gains(K_range=K_range),
        jnp.zeros(7),
        jnp.asarray(0.5),
        thesis_schedule(params),
        DT,
        n_steps=N_FULL,
        options=ControlOptions(weight_lambda=weight_lambda),
        bound_lambda=bound_lambda,
    )
    return KinematicLog(*(np.asarray(v) for v in log))


def trocar_base(params):
    return np.asarray(thesis_schedule(params).p_trocar)


# ----------------------------------------------------------------------------------------------
# the thesis scenario


def test_log_layout(params):
    log = full_run()
    assert log.q.shape == (N_FULL, 7) and log.p_rcm.shape == (N_FULL, 3)
    # Samples at t = dt, 2 dt, ..., n dt; lambda_d is the schedule at the sample time.
    np.testing.assert_allclose(log.t, DT * np.arange(1, N_FULL + 1), rtol=1e-12)
    expected_ld = np.select(
        [log.t < 30.0, log.t < 50.0, log.t < 70.0], [0.5, 1.0, 0.8], default=0.5
    )
    # Float t accumulated by t += dt may sit a hair before or after a switch time.
    off_switch = np.min(np.abs(log.t[:, None] - np.array(SWITCHES)), axis=1) > DT / 2
    np.testing.assert_array_equal(log.lambda_d[off_switch], expected_ld[off_switch])
    # e_rcm in the log is |P_trocar - P_rcm| of the logged P_rcm.
    np.testing.assert_allclose(
        log.e_rcm, np.linalg.norm(trocar_base(params) - log.p_rcm, axis=1), rtol=1e-9, atol=1e-15
    )


def test_converges_from_singular_start_before_first_switch(params):
    log = full_run()
    t = log.t
    assert log.e_rcm[0] > 0.1  # it really starts far away (~1 m)
    approach_end = (t >= 25.0) & (t < 30.0)
    # Thesis requirement: the trocar point held to 0.1 mm; measured 2e-4 at 20 s, 1.5e-6 at 30 s.
    assert log.e_rcm[approach_end].max() < 1e-4
    # Penetration angle reached (1e-3 rad ~ 0.06 deg; measured 1e-7 rad at 29.9 s).
    np.testing.assert_allclose(log.gamma[approach_end], GAMMA_D, rtol=0, atol=1e-3)
    # And the P_rcm really is the base-frame trocar point.
    i = np.searchsorted(t, 29.9)
    np.testing.assert_allclose(log.p_rcm[i], trocar_base(params), atol=1e-4)


def test_lambda_tracks_schedule_with_trocar_held(params):
    log = full_run()
    t = log.t
    insertion = t >= 30.0
    # The primary task is undisturbed while the tool slides through the trocar (measured < 2e-6).
    assert log.e_rcm[insertion].max() < 1e-4
    np.testing.assert_allclose(log.gamma[insertion], GAMMA_D, rtol=0, atol=1e-3)
    ends = (*SWITCHES[1:], 90.0 + DT)
    for start, end, lambda_d in zip(SWITCHES, ends, (1.0, 0.8, 0.5), strict=True):
        phase = (t >= start + 0.5 * DT) & (t < end - 0.5 * DT)
        assert np.all(log.lambda_d[phase] == lambda_d)
        # lam started elsewhere and moved (|step| >= 0.2), then settles to lambda_d: within 1e-3
        # after 15 s (measured: 12.4 s for the phase lambda_d = 1).
        assert abs(log.lam[phase][0] - lambda_d) > 0.1
        settled = phase & (t >= start + 15.0)
        np.testing.assert_allclose(log.lam[settled], lambda_d, rtol=0, atol=1e-3)
        # Linear closed loop: e_t' = -K_t e_t, and with P6 and P_rcm both on target lam is tied
        # to |P6 - P_trocar| / L, so |lam - lambda_d| decays as exp(-K_t t) with K_t = 0.5/s
        # (fitted over 5..15 s after the switch, when the clamp no longer acts; measured -0.49999).
        fit = (t >= start + 5.0) & (t <= start + 15.0)
        slope = np.polyfit(t[fit], np.log(np.abs(log.lam[fit] - lambda_d)), 1)[0]
        np.testing.assert_allclose(slope, -0.5, rtol=1e-3)


def test_lambda_stays_in_unit_interval_without_projection():
    """Weighted inverse (weight_lambda=True) and no projection (bound_lambda=False): lam stays
    in [0, 1] at every step of the 90 s, although it passes within 1e-2 of the bound 0 during
    the approach (so the check is not vacuous)."""
    log = full_run(weight_lambda=True, bound_lambda=False)
    assert log.lam.min() >= 0.0 and log.lam.max() <= 1.0
    assert log.lam.min() < 1e-2


def test_unweighted_law_lets_lambda_leave_unit_interval():
    """The thesis's unweighted law (and no projection): lam leaves [0, 1] during the approach
    (the thesis measured about -0.36; here it falls below -0.1 before the first switch)."""
    log = full_run(weight_lambda=False, bound_lambda=False)
    approach = log.t < 30.0
    assert log.lam[approach].min() < -0.1


def test_joint_range_task_lowers_cost_without_disturbing_rcm():
    off, on = full_run(K_range=0.0), full_run(K_range=5.0)
    # Measured h_end 0.0389 (off) vs 0.0367 (on); demand at least 2 % less.
    assert on.h_range[-1] < 0.98 * off.h_range[-1]
    # Primary task untouched in the null space (measured < 1e-6 with K_range = 5).
    insertion = on.t >= 30.0
    assert on.e_rcm[insertion].max() < 1e-4
    np.testing.assert_allclose(on.gamma[insertion], GAMMA_D, rtol=0, atol=1e-3)
    np.testing.assert_allclose(on.lam[-1], 0.5, atol=1e-3)


# ----------------------------------------------------------------------------------------------
# gradients through rollouts

N_SHORT = 150  # 3 s of the approach from q0 = 0
GRAD_FIELDS = ("K_rcm", "K_t", "K_range", "K_lambda")


def short_run(params, gains, options=ControlOptions(), log_every=1):
    """3 s from q0 = 0 without projection of lam (shares SIM's compiled code across tests)."""
    return SIM(
        params,
        gains,
        jnp.zeros(7, params.a.dtype),
        jnp.asarray(0.5, params.a.dtype),
        thesis_schedule(params),
        DT,
        n_steps=N_SHORT,
        log_every=log_every,
        options=options,
        bound_lambda=False,
    )


def short_loss(params, gains, options):
    log = short_run(params, gains, options)
    # Every tuned gain enters: RCM and P6 errors, lambda tracking, joint-range cost.
    return (
        jnp.mean(log.e_rcm**2)
        + jnp.mean(log.e_t**2)
        + jnp.mean((log.lam - log.lambda_d) ** 2)
        + jnp.mean(log.h_range)
    )


# Compiled once per options for the whole module; FD calls short_loss eagerly (SIM is jitted).
GRAD = jax.jit(jax.grad(short_loss, argnums=1), static_argnames=("options",))


def _fd_grad(params, gains, options, name, h):
    base = np.array(getattr(gains, name), np.float64)
    out = np.zeros_like(np.atleast_1d(base))
    for i in range(out.size):
        bump = np.zeros_like(out)
        bump[i] = h
        bump = bump.reshape(base.shape)
        plus = dataclasses.replace(gains, **{name: jnp.asarray(base + bump)})
        minus = dataclasses.replace(gains, **{name: jnp.asarray(base - bump)})
        f_plus = float(short_loss(params, plus, options))
        f_minus = float(short_loss(params, minus, options))
        out[i] = (f_plus - f_minus) / (2 * h)
    return out


@pytest.mark.parametrize(
    ("extended", "clamp"),
    [(True, np.inf), (False, np.inf), (False, 0.5)],
    ids=["eq3.10-noclamp", "eq3.8-noclamp", "eq3.8-clamp"],
)
def test_rollout_gradient_matches_finite_differences(params, extended, clamp):
    options = ControlOptions(extended=extended)
    gains = rcm_jax.thesis_gains(K_range=1.0)
    gains = dataclasses.replace(gains, clamp=jnp.asarray(clamp, gains.clamp.dtype))
    grad = GRAD(params, gains, options=options)
    loss = float(short_loss(params, gains, options))
    for name in GRAD_FIELDS:
        ad = np.atleast_1d(np.asarray(getattr(grad, name)))
        assert np.all(np.isfinite(ad)), name
        fd = _fd_grad(params, gains, options, name, 1e-5)
        # Central FD with h = 1e-5: truncation ~1e-8 relative (measured), round-off
        # eps |loss| / h ~ 2e-11 absolute, hence the small atol for near-zero components.
        np.testing.assert_allclose(ad, fd, rtol=1e-4, atol=1e-9 * max(loss, 1.0), err_msg=name)
    if not extended:
        # Eq. 3.8 has no P6 task: K_t must have exactly no influence.
        np.testing.assert_array_equal(np.asarray(grad.K_t), 0.0)
    else:
        assert np.abs(np.asarray(grad.K_rcm)).max() > 1e-2


def test_rollout_gradient_with_saturated_clamp(params):
    """Eq. 3.10 with the thesis clamp 0.5: from q0 = 0 the velocities saturate on and off, so the
    loss is only piecewise smooth in the gains. The gradient is finite, and a central difference
    with a step below the distance between kinks (h = 1e-7) agrees with it (measured: <1e-4 rel.;
    at h = 1e-5 FD is off by up to 190 %, which is why the FD test above uses clamp = inf).
    K_range is left out: its gradient here (3e-5) is below the FD noise of this kinked loss."""
    options = ControlOptions(extended=True)
    gains = rcm_jax.thesis_gains(K_range=1.0)
    grad = GRAD(params, gains, options=options)
    for leaf in jax.tree.leaves(grad):
        assert np.all(np.isfinite(np.asarray(leaf)))
    for name in ("K_rcm", "K_t", "K_lambda"):
        ad = np.atleast_1d(np.asarray(getattr(grad, name)))
        fd = _fd_grad(params, gains, options, name, 1e-7)
        np.testing.assert_allclose(ad, fd, rtol=1e-3, err_msg=name)


# ----------------------------------------------------------------------------------------------
# batching and logging


def test_vmap_over_gains_equals_one_by_one(params):
    base = rcm_jax.thesis_gains()
    members = [
        dataclasses.replace(
            base,
            K_rcm=jnp.full(3, k),
            K_t=jnp.full(3, 1.5 * k),
            K_range=jnp.asarray(r),
            K_lambda=jnp.asarray(kl),
        )
        for k, r, kl in [(0.5, 0.0, 0.5), (1.0, 2.0, 0.2), (2.0, 5.0, 1.0)]
    ]
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *members)
    batched = jax.jit(jax.vmap(lambda g: short_run(params, g)))(stacked)
    assert batched.q.shape == (3, N_SHORT, 7)
    singles = [short_run(params, g) for g in members]
    for i, one in enumerate(singles):
        for field, b, s in zip(KinematicLog._fields, batched, one, strict=True):
            # Same arithmetic, batched kernels: round-off differences only, grown at most
            # mildly over 150 steps.
            np.testing.assert_allclose(
                np.asarray(b[i]), np.asarray(s), rtol=1e-9, atol=1e-12, err_msg=field
            )
    assert np.abs(singles[0].q[-1] - singles[2].q[-1]).max() > 1e-2  # members differ


def test_log_every_subsamples_the_same_trajectory(params):
    gains = rcm_jax.thesis_gains(K_range=1.0)
    every1 = short_run(params, gains, log_every=1)
    every5 = short_run(params, gains, log_every=5)
    assert every5.q.shape == (N_SHORT // 5, 7)
    for field, a, b in zip(KinematicLog._fields, every1, every5, strict=True):
        # Identical steps in a different loop nesting: equal up to compiler round-off.
        np.testing.assert_allclose(
            np.asarray(a)[4::5], np.asarray(b), rtol=1e-12, atol=1e-14, err_msg=field
        )
    np.testing.assert_allclose(
        np.asarray(every5.t), DT * 5 * np.arange(1, N_SHORT // 5 + 1), rtol=1e-12
    )


def test_n_steps_not_multiple_of_log_every_raises(params):
    args = (params, rcm_jax.thesis_gains(), jnp.zeros(7), jnp.asarray(0.5), thesis_schedule(params))
    with pytest.raises(ValueError, match=r"n_steps \(101\) must be a multiple of log_every \(5\)"):
        SIM(*args, DT, n_steps=101, log_every=5)
