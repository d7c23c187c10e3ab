"""The closed-loop step on the scalar kernels: the fast path of batched `model` rollouts.

`fast_control_step` is `rcm_jax.loop.step.control_step` (the reference: same state, same row,
same options) computed with `rcm_jax.core.scalar`: the DH chain, RNEA, CRBA and its tangent
written out as scalar formulas, the linear systems by unrolled LDL^T. `rcm_jax.loop.sim.run_batch`
runs it as `batched_fast_step`, with the batch axis last (every scalar one contiguous row of the
batch), for the `model` backend at `FAST_MIN_BATCH` members or more. It runs several times the
reference step's throughput on the CPU and the GPU for about twice its compile time on the CPU
(more on the GPU), which is why single runs, small batches and gradients keep the reference
step: `results/bench/cpu.md` and `gpu.md` hold the measured ratios. XLA's CPU backend fuses the
scalar formulas into loops over the batch; without multi-output fusion
(`rcm_jax.configure_xla_cpu` turns it on) each output's loop recomputes what it reads. Tests
check the two steps equal in float64 for every option and the two rollouts equal to float32
rounding.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from rcm_jax.core import profiles
from rcm_jax.core import scalar as sk
from rcm_jax.core.observer import ObserverState
from rcm_jax.core.params import ArmParams
from rcm_jax.loop import step
from rcm_jax.loop.physics import Models, substeps, unmodelled_slope, unmodelled_torque
from rcm_jax.loop.scenario import Scenario
from rcm_jax.loop.step import LoopState, Trajectory

# members from which `run_batch` takes the fast path (below it the reference step's shorter
# compile wins: measured, `rcm-jax bench`)
FAST_MIN_BATCH = 256


def _tool_state(params: ArmParams, ch: sk.Chain, qd, lam) -> tuple:
    """World-frame P6, P7, their velocities and P_rcm (3-tuples) from a scalar pass, with the
    base-frame Jacobians (J6, J7) they came from."""
    J6, J7 = sk.tool_jacobians(ch)
    R = params.T_world_base[:3, :3]
    t = params.T_world_base[:3, 3]
    cols = (sk.vec(R[:, 0]), sk.vec(R[:, 1]), sk.vec(R[:, 2]))

    def world(p):
        return sk.add(sk.rotate(cols, p), sk.vec(t))

    def jv(J):
        return sk.rotate(cols, sk.add_all([sk.scale(qd[j], J[j]) for j in range(7)]))

    p_rcm = sk.add(ch.p6, sk.scale(lam, sk.sub(ch.p7, ch.p6)))
    return (J6, J7), world(ch.p6), world(ch.p7), jv(J6), jv(J7), world(p_rcm)


def _external_force(sc: Scenario, true: ArmParams, ch: sk.Chain, qd, lam, t):
    """`external_force` on a scalar pass: (world force (3,) N, its point in DH frame 7 (3,) m,
    the world P_rcm (3,) m, P6 (3,) m base frame)."""
    _, p6, p7, v6, v7, p_rcm = _tool_state(true, ch, qd, lam)
    st = [sk.stack3(v) for v in (p6, p7, v6, v7)]
    f_contact, _, s_c = profiles.contact_force(sc.contact, t, *st)
    f_profile = profiles.force_at(sc.force, t)
    # One point for the sum: the incision point with contact (the profile then acts there too,
    # a few mm from the RCM point once the RCM holds), else the RCM point.
    lam_c = jnp.where(sc.contact.stiffness > 0, s_c, lam)
    p_app_b = sk.add(ch.p6, sk.scale(lam_c, sk.sub(ch.p7, ch.p6)))
    p_local = sk.rotate_t(ch.R[6], sk.sub(p_app_b, ch.o[6]))
    return f_profile + f_contact, sk.stack3(p_local), sk.stack3(p_rcm), p_app_b


def _contact_columns(ch: sk.Chain, lam) -> tuple:
    """J_c = J6 + lam (J7 - J6) (eq. 3.6, linear part): 7 columns."""
    J6, J7 = sk.tool_jacobians(ch)
    return tuple(sk.add(J6[j], sk.scale(lam, sk.sub(J7[j], J6[j]))) for j in range(7))


def _compensation(sc: Scenario, ch: sk.Chain, s: LoopState) -> jax.Array:
    """`rcm_jax.loop.step.compensation_torque` on a scalar pass."""
    if sc.compensation == "residual":
        return s.observer.r
    cols = _contact_columns(ch, s.lam)
    f = sk.force_from_residual(sk.rows_of(cols), s.observer.r)
    return jnp.stack(sk.matT_vec(cols, f))


def _physics(models: Models, sc: Scenario, q, qd, tau, f_world, p_local, kin=None):
    """`rcm_jax.loop.physics.physics_model` on the scalar kernels (the first substep reads the
    caller's scalar pass `kin` of `models.true` at q)."""
    h = sc.dt / sc.n_substeps
    true = models.true
    R = true.T_world_base[:3, :3]
    f_base = sk.vec(R.T @ f_world)
    p_loc = sk.vec(p_local)

    def sub(q, qd, ch):
        ch = sk.chain(true, q) if ch is None else ch
        point = sk.add(sk.rotate(ch.R[6], p_loc), ch.o[6])
        qdd = sk.forward_dynamics(
            true,
            ch,
            qd,
            tau + unmodelled_torque(sc, qd),
            f_base,
            point,
            implicit_damping=h * unmodelled_slope(sc, qd),
        )
        qd = qd + h * jnp.stack(qdd)
        return q + h * qd, qd

    return substeps(sub, q, qd, kin, sc.n_substeps)


class _RowInputs(NamedTuple):
    """What the log row of a step reads beside the step's start state and scenario: the
    measurement q_meas, the commanded torque, this period's residuals (raw, reported), the world
    force, the world P_rcm and the point of the force (P6 base frame)."""

    q_meas: jax.Array
    tau: jax.Array
    r: jax.Array
    r_f: jax.Array
    f_world: jax.Array
    p_rcm: jax.Array
    p_app_b: tuple


def _force_estimate(ch: sk.Chain, lam, r) -> tuple:
    """(rows of J_c, eq. 3.6 linear part; f = pinv(J_c^T) r base, 3 scalars)."""
    rows_c = sk.rows_of(_contact_columns(ch, lam))
    return rows_c, sk.force_from_residual(rows_c, r)


def _advance(models: Models, sc: Scenario, s: LoopState):
    """The state at t + dt, the `_RowInputs` of the period, and its two scalar passes (the
    measurement's on the nominal arm, the true arm's at s.q)."""
    nominal, dt = models.nominal, sc.dt
    key, q_meas, qd_meas = step.sense(sc, s)
    # --- the measurement's kinematics, B and Bdot in one forward-mode pass
    with jax.named_scope("joint_controller"):
        ch_m, B, Bdot = sk.mass_and_derivative(nominal, q_meas, qd_meas)
    # --- RCM control law (base frame) on the reference chain (the thesis) or on the measured arm
    target = step.task_target(nominal, sc, s)
    on_arm = sc.rcm_feedback == "measured"
    with jax.named_scope("rcm_control"):
        q_law = q_meas if on_arm else s.q_d
        ch_law = ch_m if on_arm else sk.chain(nominal, s.q_d)
        xdot, _ = sk.rcm_law(nominal, sc.gains, ch_law, q_law, s.lam, target, sc.options)
    q_d, lam, x_comp = step.integrate_reference(sc, s, xdot, q_meas)
    # --- computed-torque joint controller on the nominal model
    with jax.named_scope("joint_controller"):
        n = jnp.stack(sk.rnea(nominal, ch_m, qd_meas, None))
        u = sc.K_P * (q_d - q_meas) + sc.K_D * (xdot[:7] - qd_meas)
        tau = jnp.stack(sk.matvec(B, u)) + n
        if sc.compensation != "none":
            tau = tau - sc.K_comp * _compensation(sc, ch_m, s)
    # --- environment and physics
    ch_true = sk.chain(models.true, s.q)
    f_world, p_local, p_rcm_true, p_app_b = _external_force(
        sc, models.true, ch_true, s.qd, s.lam, s.t
    )
    q, qd = _physics(models, sc, s.q, s.qd, tau, f_world, p_local, kin=ch_true)
    # --- observer on this period's measurement and torque (eq. 4.10), and force estimate
    with jax.named_scope("momentum_observer"):
        r = sc.K_0 * (jnp.stack(sk.matvec(B, qd_meas)) - s.observer.p_hat)
        beta_q = n - jnp.stack(sk.matvec(Bdot, qd_meas))
        obs = ObserverState(s.observer.p_hat + dt * (tau - beta_q + r), r)
    r_f = step.reported_residual(sc, s, obs.r)
    R_wb = nominal.T_world_base[:3, :3]
    # --- reaction (on the unfiltered estimate, as the reference step)
    f_react = R_wb @ sk.stack3(_force_estimate(ch_m, s.lam, obs.r)[1])
    new = step.next_state(
        s,
        q,
        qd,
        q_d=q_d,
        x_comp=x_comp,
        lam=lam,
        observer=obs,
        trocar_ref=step.react(sc, s, f_react),
        q_meas_prev=q_meas,
        r_f=r_f,
        key=key,
        dt=dt,
    )
    row_inputs = _RowInputs(q_meas, tau, obs.r, r_f, f_world, p_rcm_true, p_app_b)
    return new, row_inputs, ch_m, ch_true


def _row(models: Models, sc: Scenario, s: LoopState, ri: _RowInputs, ch_m=None, ch_true=None):
    """The log row of the period from `s` (state at its start, estimates of the period); the
    two scalar passes are recomputed where not given (under the row's conditional: its operands
    are then the few `_RowInputs`, not the passes' 130-odd scalars)."""
    nominal = models.nominal
    ch_m = sk.chain(nominal, ri.q_meas) if ch_m is None else ch_m
    ch_true = sk.chain(models.true, s.q) if ch_true is None else ch_true
    R_wb = nominal.T_world_base[:3, :3]
    rows_c, f_hat_b = _force_estimate(ch_m, s.lam, ri.r_f)
    # 6-D: force and moment about the RCM point (angular rows: the axes up to link 7)
    rows_w = rows_c + sk.rows_of(sk.angular_jacobian(ch_m, 7))
    wrench_b = jnp.stack(sk.force_from_residual(rows_w, ri.r_f))
    J_app = sk.point_jacobian(ch_true, 7, ri.p_app_b)
    return step.log_row(
        sc,
        nominal,
        s,
        step.task_target(nominal, sc, s),
        sk.stack3(ch_true.p6),
        p_rcm=ri.p_rcm,
        f_ext=ri.f_world,
        f_hat=R_wb @ sk.stack3(f_hat_b),  # eq. 5.7
        f_hat_sensor=sk.stack3(sk.rotate_t(ch_m.R[6], f_hat_b)),  # eq. 4.9 (at the sensor)
        wrench_hat=jnp.concatenate([R_wb @ wrench_b[:3], R_wb @ wrench_b[3:]]),
        tau_ext=jnp.stack(sk.matT_vec(J_app, sk.vec(R_wb.T @ ri.f_world))),
        residual=ri.r,
        tau_cmd=ri.tau,
    )


def fast_control_step(
    models: Models,
    sc: Scenario,
    s: LoopState,
    log: bool | jax.Array = True,
    otherwise: Trajectory | None = None,
) -> tuple[LoopState, Trajectory]:
    """`rcm_jax.loop.step.control_step` on the scalar kernels (backend 'model' only).

    Returns (the `LoopState` at t + dt, the logged row: a `Trajectory` without the sample axis,
    the state at the period's start with this period's estimates); log and otherwise as in
    `control_step`. Batches: `batched_fast_step`."""
    new, ri, ch_m, ch_true = _advance(models, sc, s)
    if not isinstance(log, bool):  # the row under a conditional recomputes the two passes
        ch_m = ch_true = None
    return new, step.logged_row(log, lambda: _row(models, sc, s, ri, ch_m, ch_true), s, otherwise)


def batched_fast_step(
    models_of: Callable[[Scenario], Models],
    batch: Scenario,
    s: LoopState,
    log: bool | jax.Array = True,
    otherwise: Trajectory | None = None,
) -> tuple[LoopState, Trajectory]:
    """`fast_control_step` over a batch with the batch axis last: the leaves of `batch`, `s`,
    `otherwise` and of the returned state and row end in it. models_of(sc): one member's
    `Models` from its scenario.

    A traced `log` (the rollout's loop index) keeps the row's `lax.cond` outside the vmap:
    `lax.cond` under vmap moves its batched operands to axis 0, transposing the carried row in
    and out of the conditional in every step."""

    def vmapped(f):
        return jax.vmap(f, in_axes=-1, out_axes=-1)

    if isinstance(log, bool):
        return vmapped(lambda sc, s, o: fast_control_step(models_of(sc), sc, s, log, o))(
            batch, s, otherwise
        )
    new, ri = vmapped(lambda sc, s: _advance(models_of(sc), sc, s)[:2])(batch, s)

    def row():
        return vmapped(lambda sc, s, ri: _row(models_of(sc), sc, s, ri))(batch, s, ri)

    return new, step.logged_row(log, row, s, otherwise)
