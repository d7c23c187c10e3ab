"""One control period of the closed loop: the loop state, the logged row, and the step.

One control step (dt): sense (encoder noise; velocity true or by differences as in the thesis
code) -> RCM control law on the reference chain (the thesis's loop, `control.feedback =
"reference"`) or on the measured arm ("measured") -> integrate (q_d, lambda) -> computed-torque
joint controller on the nominal model, optionally cancelling the estimated external torque
(`torque.compensation`) -> external force at the tool's RCM point -> physics
(`n_substeps` semi-implicit Euler steps of `dt / n_substeps`, `rcm_jax.loop.physics`) -> momentum
observer (`Bdot qd` from the links' momenta) -> `f_hat = pinv(J_c^T) r` in base, world (eq. 5.7)
and sensor frame (eq. 4.9) -> reaction moves the trocar reference.

Holding the RCM under force. On the reference chain the law never sees the real arm: a force
f deflects the arm from q_d by the servo's static compliance, `J_c B^-1 J_c^T f / K_P` at the
RCM point (about 2 mm/N here), and the RCM error stays. With `feedback = "measured"` the law
reads the measured joints and q_d integrates its command, so q_d - q becomes the integral
action that holds the RCM point under a constant force; the error decays with the outer loop's
K_RCM. In continuous time the cascade with the PD servo is stable for any K_RCM (Routh), so
what limits it is the one-period delay of the discrete loop and the encoder noise, which
enters the command through K_RCM (`rcm-jax force-study` scans it). `control.windup` bounds
q_d - q (no wind-up when the arm is held; a limit below the deflection a force needs caps the
holding torque at about B K_P windup, and the arm then yields to the force). The compensation
(`compensation_torque`) cancels the estimated external torque within the observer's bandwidth
K_0, so a force barely deflects the arm in the first place; the two act together. Reaction
("admittance") moves the trocar reference with the estimate, and with "measured" the RCM point
follows the moved reference on the real arm. `observer.filter_hz` low-passes the residual of
the reported estimate (f_hat, the wrench, the sensor-frame force: encoder noise with velocities
by differences); the compensation and the reaction always read the unfiltered one.

Each configuration's kinematics is computed once per step (`rcm_jax.core.kinematics.kinematics`):
the reference chain q_d (read by the RCM law), the measurement q_meas (one pass gives its
kinematics, B qd and Bdot qd, `momentum_and_derivative`, which the joint controller, the observer
and the force estimate share; the controller's B u comes from `mass_times` on the same pass, so
the step forms no mass matrix but the simulated arm's), and the simulated arm at the step's start
(read by the external force, the first physics substep and the log row).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from rcm_jax.core import profiles
from rcm_jax.core.dynamics import mass_times, momentum_and_derivative, rnea
from rcm_jax.core.integrate import kahan_add
from rcm_jax.core.kinematics import (
    Kinematics,
    ToolJacobians,
    azimuth_world_to_base,
    kinematics,
    point_jacobian,
    tool_jacobians,
    world_to_base,
)
from rcm_jax.core.observer import ObserverState, force_from_residual, observer_init, observer_update
from rcm_jax.core.params import ArmParams
from rcm_jax.core.rcm import RCMTarget, p6_target, rcm_control, rcm_point, scheduled_value
from rcm_jax.core.small import mm
from rcm_jax.loop.physics import PHYSICS, Models
from rcm_jax.loop.scenario import Scenario

DIVERGED_Q = 1e3  # rad: a joint beyond this (or any non-finite state) flags divergence


class LoopState(NamedTuple):
    """The closed loop's state between two control steps (world frame unless named).

    q: (7,) rad, qd: (7,) rad/s, the simulated arm. q_d: (7,) rad, the reference from the RCM
    law; lam: () fraction, its lambda; x_comp: (8,) rad and fraction, the compensation of the
    compensated sum of [q_d; lam]. observer: `ObserverState`. trocar_ref: (3,) m, the reference
    that reaction moves. q_meas_prev: (7,) rad, for velocity by differences. r_f: (7,) N*m,
    the residual of the reported estimate (low-passed with `residual_filter_hz`, else the
    observer's residual). key: the PRNG key
    of the encoder noise. t: () s, = k dt. k: () int32 control steps taken (t from it: summing
    dt drifts in float32). diverged: () bool.
    """

    q: jax.Array
    qd: jax.Array
    q_d: jax.Array
    lam: jax.Array
    x_comp: jax.Array
    observer: ObserverState
    trocar_ref: jax.Array
    q_meas_prev: jax.Array
    r_f: jax.Array
    key: jax.Array
    t: jax.Array
    k: jax.Array
    diverged: jax.Array


class Trajectory(NamedTuple):
    """Logged every `log_every` steps; leading axis = sample, S = n_steps / log_every (a batch
    adds a leading (B,) axis). World frame unless named.

    t: (S,) s. q: (S, 7) rad; qd: (S, 7) rad/s. lam, lambda_d: (S,) fraction, lambda and its
    reference. p_rcm: (S, 3) m, RCM point of the simulated arm. trocar_ref: (S, 3) m, the
    reference; trocar_true: (S, 3) m, the true incision point. f_ext: (S, 3) N applied.
    f_hat: (S, 3) N estimated (eq. 5.7). f_hat_sensor: (S, 3) N estimated, sensor frame 7
    (eq. 4.9). wrench_hat: (S, 6) [N x3, N*m x3] 6-D estimate [f; m about the RCM point]. The
    three are low-passed when `observer.filter_hz` > 0 (the reaction and the compensation read
    the unfiltered estimate). tau_ext: (S, 7) N*m true external joint torque J_c^T f_ext.
    residual: (S, 7) N*m observer residual r (unfiltered). tau_cmd: (S, 7) N*m commanded joint
    torque. e_rcm: (S,) m, |trocar_ref - P_rcm| of the simulated arm. e_task: (S,) m,
    |t_d - P6| of the simulated arm. diverged: (S,) bool.
    """

    t: jax.Array
    q: jax.Array
    qd: jax.Array
    lam: jax.Array
    lambda_d: jax.Array
    p_rcm: jax.Array
    trocar_ref: jax.Array
    trocar_true: jax.Array
    f_ext: jax.Array
    f_hat: jax.Array
    f_hat_sensor: jax.Array
    wrench_hat: jax.Array
    tau_ext: jax.Array
    residual: jax.Array
    tau_cmd: jax.Array
    e_rcm: jax.Array
    e_task: jax.Array
    diverged: jax.Array


class ToolState(NamedTuple):
    """The tool of one arm in the world frame, with the base-frame pass it came from.

    jac: `ToolJacobians`, base frame: P6, P7 (3,) m and their linear Jacobians (3, 7) m/rad.
    p6, p7: (3,) m world. v6, v7: (3,) m/s world. p_rcm: (3,) m world, P6 + lam (P7 - P6).
    """

    jac: ToolJacobians
    p6: jax.Array
    p7: jax.Array
    v6: jax.Array
    v7: jax.Array
    p_rcm: jax.Array


def tool_state(params: ArmParams, kin: Kinematics, qd: ArrayLike, lam: ArrayLike) -> ToolState:
    """World-frame P6, P7, their velocities and P_rcm from a kinematics pass (eq. 3.5, 5.8).

    kin: the base-frame pass at q; qd: (7,) rad/s; lam: () fraction. Returns `ToolState`.
    """
    jac = tool_jacobians(kin)
    R = params.T_world_base[:3, :3]
    t = params.T_world_base[:3, 3]
    return ToolState(
        jac=jac,
        p6=mm(R, jac.p6) + t,
        p7=mm(R, jac.p7) + t,
        v6=mm(R, mm(jac.J6, qd)),
        v7=mm(R, mm(jac.J7, qd)),
        p_rcm=mm(R, rcm_point(jac.p6, jac.p7, lam)) + t,
    )


def external_force(
    sc: Scenario, true: ArmParams, kin: Kinematics, qd: ArrayLike, lam: ArrayLike, t: ArrayLike
) -> tuple[jax.Array, jax.Array, ToolState]:
    """The force on the tool of the simulated arm `true` (kinematics pass `kin` at its q):
    the scenario's profile plus the trocar contact, summed and applied at one point of the tool:
    the incision point when the scenario has contact (stiffness > 0), else the RCM point.

    qd: (7,) rad/s; lam: () fraction; t: () s.
    Returns (world force (3,) N, its point in DH frame 7 (3,) m, the world `ToolState`)."""
    st = tool_state(true, kin, qd, lam)
    f_contact, _, s_c = profiles.contact_force(sc.contact, t, st.p6, st.p7, st.v6, st.v7)
    f_profile = profiles.force_at(sc.force, t)
    # One point for the sum: the incision point with contact (the profile then acts there too,
    # a few mm from the RCM point once the RCM holds), else the RCM point.
    lam_c = jnp.where(sc.contact.stiffness > 0, s_c, lam)
    p_app_b = st.jac.p6 + lam_c * (st.jac.p7 - st.jac.p6)
    T7 = kin.frames[7]
    p_local = mm(T7[:3, :3].T, p_app_b - T7[:3, 3])
    return f_profile + f_contact, p_local, st


def init_state(models: Models, sc: Scenario) -> LoopState:
    """The loop state at t = 0: the arm at rest at `sc.q0` (7,) rad, lambda `sc.lambda0`, the
    observer matched to it, the trocar reference at `sc.trocar_world` (3,) m world."""
    q0 = sc.q0
    zeros = jnp.zeros_like(q0)
    return LoopState(
        q=q0,
        qd=zeros,
        q_d=q0,
        x_comp=jnp.zeros(8, q0.dtype),
        lam=sc.lambda0,
        observer=observer_init(models.nominal, q0, zeros),
        trocar_ref=sc.trocar_world,
        q_meas_prev=q0,
        r_f=zeros,
        key=jax.random.PRNGKey(sc.seed),
        t=jnp.zeros((), q0.dtype),
        k=jnp.zeros((), jnp.int32),
        diverged=jnp.zeros((), bool),
    )


def compensation_torque(sc: Scenario, kin: Kinematics, s: LoopState) -> jax.Array:
    """(7,) N*m, the external joint torque that the joint controller cancels
    (`tau -= K_comp * this`), from the observer's residual r of the previous period (never the
    low-passed one of `observer.filter_hz`, whose lag would enter this loop):

    - 'residual': r itself, every external joint torque the observer sees. With an exact model
      and a force that does not depend on the arm, r follows tau_ext through K_0 / (s + K_0)
      whatever the controller commands (the observer is driven by the commanded torque), so a
      constant force is cancelled entirely after the observer's lag. A force that depends on the
      arm's state closes a loop: against tissue of stiffness k the compensation removes up to
      K_comp of the arm's own stiffness, and K_comp > 1 makes it negative (measured with contact
      at 300 N/m and no reaction: contact RMS 0.99 N at K_comp = 1, 2.8 N at 2 and 39 N at 4),
      hence K_comp <= 1. A model error D (mass mismatch, unmodelled friction) is in r too and is
      fed back (the study's mismatch scan); encoder noise enters the torque through K_0.
    - 'force': J_c^T f_hat with f_hat = pinv(J_c^T) r, the part of r that a force at the RCM
      point explains (at this period's kinematics and the previous lambda): model errors that
      are not such a force are not fed back.
    """
    if sc.compensation == "residual":
        return s.observer.r
    jac = tool_jacobians(kin)
    J_c = jac.J6 + s.lam * (jac.J7 - jac.J6)
    return mm(J_c.T, force_from_residual(J_c, s.observer.r))


def sense(sc: Scenario, s: LoopState) -> tuple[jax.Array, jax.Array, jax.Array]:
    """This period's measurement: (the next PRNG key, q_meas (7,) rad with the encoder noise,
    qd_meas (7,) rad/s: true, or by differences as in the thesis code)."""
    key, k_noise = jax.random.split(s.key)
    q_meas = s.q + sc.noise_std * jax.random.normal(k_noise, (7,), s.q.dtype)
    qd_meas = (q_meas - s.q_meas_prev) / sc.dt if sc.velocity == "difference" else s.qd
    return key, q_meas, qd_meas


def task_target(nominal: ArmParams, sc: Scenario, s: LoopState) -> RCMTarget:
    """The RCM law's references at the period's start, base frame: the trocar reference, the
    scheduled lambda_d, gamma_d and the azimuth."""
    return RCMTarget(
        world_to_base(nominal, s.trocar_ref),
        scheduled_value(sc.schedule_times, sc.schedule_values, s.t),
        sc.gamma_d,
        azimuth_world_to_base(nominal, sc.psi_d_world),
    )


def integrate_reference(sc: Scenario, s: LoopState, xdot, q_meas):
    """[q_d; lam] += dt xdot (compensated sum), lam kept in [0, 1], and with measured feedback no
    wind-up: q_d stays within `windup` rad of the measured arm. Returns (q_d, lam, x_comp)."""
    x_d, x_comp = kahan_add(jnp.concatenate([s.q_d, s.lam[None]]), s.x_comp, sc.dt * xdot)
    q_d, lam = x_d[:7], jnp.clip(x_d[7], 0.0, 1.0)
    if sc.rcm_feedback == "measured":
        gap = q_d - q_meas
        held = jnp.abs(gap) > sc.windup
        q_d = q_meas + jnp.clip(gap, -sc.windup, sc.windup)
        x_comp = x_comp.at[:7].set(jnp.where(held, 0.0, x_comp[:7]))
    return q_d, lam, x_comp


def reported_residual(sc: Scenario, s: LoopState, r) -> jax.Array:
    """The residual of the reported estimate: r through a first-order low-pass (corner
    `observer.filter_hz`), or r itself. With velocities by differences r carries
    K_0 B (encoder noise / dt), white; a constant force's estimate stays unbiased, a varying one
    lags by a further 1 / (2 pi f_c)."""
    if sc.residual_filter_hz > 0:
        alpha = 1.0 - math.exp(-2.0 * math.pi * sc.residual_filter_hz * sc.dt)
        return s.r_f + alpha * (r - s.r_f)
    return r


def react(sc: Scenario, s: LoopState, f_react) -> jax.Array:
    """The trocar reference (3,) m world moved (x, y) with the estimated world force f_react
    (3,) N: the thesis code's fixed step per reaction period above a threshold, or the
    admittance `dt K_react f`, or not at all."""
    t, dt = s.t, sc.dt
    xy = jnp.array([1.0, 1.0, 0.0], f_react.dtype)
    if sc.reaction == "threshold":
        # thesis code: a fixed step per control cycle of its simulator (reaction_period)
        tick = jnp.floor((t + dt) / sc.reaction_period) > jnp.floor(t / sc.reaction_period)
        move = sc.reaction_step * jnp.sign(f_react) * (jnp.abs(f_react) > sc.reaction_threshold)
        return s.trocar_ref + xy * jnp.where(tick, move, 0.0)
    if sc.reaction == "admittance":
        return s.trocar_ref + dt * sc.K_react * xy * f_react
    return s.trocar_ref


def next_state(s: LoopState, q, qd, **fields) -> LoopState:
    """The loop state at t + dt from the physics' (q, qd) and the other fields; a diverged
    member (non-finite, or a joint beyond DIVERGED_Q) keeps NaN in its own state only."""
    finite = jnp.all(jnp.isfinite(q)) & jnp.all(jnp.isfinite(qd))
    diverged = s.diverged | ~finite | jnp.any(jnp.abs(q) > DIVERGED_Q)
    nan = jnp.asarray(jnp.nan, q.dtype)
    return LoopState(
        q=jnp.where(diverged, nan, q),
        qd=jnp.where(diverged, nan, qd),
        t=(s.k + 1).astype(s.t.dtype) * fields.pop("dt"),
        k=s.k + 1,
        diverged=diverged,
        **fields,
    )


def log_row(sc: Scenario, nominal: ArmParams, s: LoopState, target: RCMTarget, p6_true, **rows):
    """The logged row: the state at the period's start, the true incision, the task error of the
    simulated arm's P6 (3,) m base frame, and this period's `rows` (f_ext, f_hat, ...)."""
    p_inc, _ = sc.contact.incision(s.t)
    p6_d = p6_target(
        target.p_trocar, target.lambda_d, nominal.tool_offset, sc.gamma_d, target.psi_d
    )
    return Trajectory(
        t=s.t,
        q=s.q,
        qd=s.qd,
        lam=s.lam,
        lambda_d=target.lambda_d,
        trocar_ref=s.trocar_ref,
        trocar_true=jnp.where(sc.contact.stiffness > 0, p_inc, sc.trocar_world),
        e_rcm=jnp.linalg.norm(s.trocar_ref - rows["p_rcm"]),
        e_task=jnp.linalg.norm(p6_d - p6_true),
        diverged=s.diverged,
        **rows,
    )


# (size of the vector, or None for a scalar) of each `Trajectory` field in a logged row
_ROW_SIZES = dict(
    t=None,
    q=7,
    qd=7,
    lam=None,
    lambda_d=None,
    p_rcm=3,
    trocar_ref=3,
    trocar_true=3,
    f_ext=3,
    f_hat=3,
    f_hat_sensor=3,
    wrench_hat=6,
    tau_ext=7,
    residual=7,
    tau_cmd=7,
    e_rcm=None,
    e_task=None,
    diverged=None,
)


def zero_row(s: LoopState) -> Trajectory:
    """A logged row of zeros (False for `diverged`), shaped as the rows of a step from `s`: one
    member's state, or a batch's with the batch axis last (rows then end in it too)."""
    batch = jnp.shape(s.t)

    def zero(name, size):
        dtype = bool if name == "diverged" else s.t.dtype if name == "t" else s.q.dtype
        return jnp.zeros(batch if size is None else (size, *batch), dtype)

    return Trajectory(**{name: zero(name, size) for name, size in _ROW_SIZES.items()})


def logged_row(
    log: bool | jax.Array,
    row: Callable[[], Trajectory],
    s: LoopState,
    otherwise: Trajectory | None = None,
) -> Trajectory:
    """`row()`, the log row of a step from `s`, where `log` holds, else `otherwise` (None:
    `zero_row(s)`).

    log: a Python bool (the row is computed or not, as it is traced), or a traced boolean
    scalar without a batch axis, such as the test of a rollout's loop index: the row is then
    computed under `lax.cond`, only in the steps that log it. The rollout (`rcm_jax.loop.sim`)
    runs one copy of the step for its logged and unlogged steps this way, passing the row it
    carries as `otherwise`: a logged copy beside an unlogged one doubled the program that XLA
    compiles (measured: the fast step of 1024 members compiled in 17 s with one copy, 36 s with
    two, on the 2-core CPU), and a `jnp.where` of the carried row against zeros moved the whole
    row through memory in every step (on the CPU 4x slower per step than passing it through,
    for a large row). A batched `log` (vmapped over) computes the row everywhere and selects;
    under a vmap with the batch on another axis than 0, an unbatched `log` moves the conditional's
    batched operands to axis 0 and back, which is why the batch-last fast path calls this outside
    its vmap (`rcm_jax.loop.fast_step.batched_fast_step`)."""
    if isinstance(log, bool):
        return row() if log else zero_row(s) if otherwise is None else otherwise
    return jax.lax.cond(log, row, lambda: zero_row(s) if otherwise is None else otherwise)


def control_step(
    models: Models,
    sc: Scenario,
    s: LoopState,
    log: bool | jax.Array = True,
    otherwise: Trajectory | None = None,
) -> tuple[LoopState, Trajectory]:
    """One control period of `sc.dt` s (see the module docstring).

    Returns (the `LoopState` at t + dt, the logged row: a `Trajectory` without the sample axis,
    the state at the period's start with this period's estimates). log: whether to compute the
    row, a Python bool or a traced boolean scalar; where it is false the step returns
    `otherwise` (None: zeros) as its row (see `logged_row`)."""
    nominal, dt = models.nominal, sc.dt
    t = s.t
    key, q_meas, qd_meas = sense(sc, s)
    # --- RCM control law (base frame) on the reference chain (the thesis) or on the measured arm
    target = task_target(nominal, sc, s)
    on_arm = sc.rcm_feedback == "measured"
    if on_arm:
        with jax.named_scope("joint_controller"):
            meas = momentum_and_derivative(nominal, q_meas, qd_meas)  # kin, B qd, Bdot qd
        xdot, _ = rcm_control(nominal, sc.gains, q_meas, s.lam, target, sc.options, kin=meas.kin)
    else:
        xdot, _ = rcm_control(nominal, sc.gains, s.q_d, s.lam, target, sc.options)
    q_d, lam, x_comp = integrate_reference(sc, s, xdot, q_meas)
    # --- computed-torque joint controller on the nominal model
    with jax.named_scope("joint_controller"):
        if not on_arm:
            meas = momentum_and_derivative(nominal, q_meas, qd_meas)  # kin, B qd, Bdot qd
        n = rnea(nominal, q_meas, qd_meas, jnp.zeros_like(q_meas), kin=meas.kin)
        u = sc.K_P * (q_d - q_meas) + sc.K_D * (xdot[:7] - qd_meas)
        tau = mass_times(nominal, q_meas, u, kin=meas.kin) + n
        if sc.compensation != "none":
            tau = tau - sc.K_comp * compensation_torque(sc, meas.kin, s)
    # --- environment and physics
    kin_true = kinematics(models.true, s.q)
    f_world, p_local, st_true = external_force(sc, models.true, kin_true, s.qd, s.lam, t)
    q, qd = PHYSICS[sc.backend](models, sc, s.q, s.qd, tau, f_world, p_local, kin=kin_true)
    # --- observer on this period's measurement and torque, and force estimate
    obs = observer_update(nominal, sc.K_0, s.observer, q_meas, qd_meas, tau, dt, n=n, momentum=meas)
    r_f = reported_residual(sc, s, obs.r)
    R_wb = nominal.T_world_base[:3, :3]

    def force_estimate(r):
        """(tool Jacobians, J_c (3, 7) of eq. 3.6's linear part, f = pinv(J_c^T) r base)."""
        jac = tool_jacobians(meas.kin)
        J_c = jac.J6 + s.lam * (jac.J7 - jac.J6)
        return jac, J_c, force_from_residual(J_c, r)

    # --- reaction: move the trocar reference (x, y) with the estimated world force; it reads
    # the unfiltered estimate: a low-pass inside this loop (0.5 Hz against a 0.25 Hz incision)
    # made the admittance oscillate, contact force 28 N RMS instead of 0.06 N
    f_react = mm(R_wb, force_estimate(obs.r)[2])
    new = next_state(
        s,
        q,
        qd,
        q_d=q_d,
        x_comp=x_comp,
        lam=lam,
        observer=obs,
        trocar_ref=react(sc, s, f_react),
        q_meas_prev=q_meas,
        r_f=r_f,
        key=key,
        dt=dt,
    )

    # --- log row (state at the start of this period, estimates of this period)
    def row() -> Trajectory:
        jac, J_c, f_hat_b = force_estimate(r_f)
        frames = meas.kin.frames
        p_rcm_b = rcm_point(jac.p6, jac.p7, s.lam)
        J_w = point_jacobian(frames, 7, p_rcm_b)  # 6-D: force and moment about the RCM point
        J_w = J_w.at[:3].set(J_c)
        wrench_b = force_from_residual(J_w, r_f)
        T7 = kin_true.frames[7]
        p_app_b = mm(T7[:3, :3], p_local) + T7[:3, 3]
        J_app = point_jacobian(kin_true.frames, 7, p_app_b)[:3]
        return log_row(
            sc,
            nominal,
            s,
            target,
            st_true.jac.p6,
            p_rcm=st_true.p_rcm,
            f_ext=f_world,
            f_hat=mm(R_wb, f_hat_b),  # eq. 5.7
            f_hat_sensor=mm(frames[7][:3, :3].T, f_hat_b),  # eq. 4.9 (force at the flange sensor)
            wrench_hat=jnp.concatenate([mm(R_wb, wrench_b[:3]), mm(R_wb, wrench_b[3:])]),
            tau_ext=mm(J_app.T, mm(R_wb.T, f_world)),
            residual=obs.r,
            tau_cmd=tau,
        )

    return new, logged_row(log, row, s, otherwise)
