"""The closed loop, one `lax.scan` per rollout, with two physics backends behind one interface.

One control step (dt): sense (encoder noise; velocity true or by differences as in the thesis
code) -> RCM control law on the reference chain -> integrate (q_d, lambda) -> computed-torque
joint controller on the nominal model -> external force at the tool's RCM point -> physics
(`n_substeps` semi-implicit Euler steps of `dt / n_substeps`: `mjx.step` or rcm_jax's own forward
dynamics) -> momentum observer (`Bdot qd` by `jax.jvp`) -> `f_hat = pinv(J_c^T) r` in base, world
(eq. 5.7) and sensor frame (eq. 4.9) -> reaction moves the trocar reference.

The controller and observer use the nominal (table) parameters; the simulated arm uses the MJCF's
physically consistent parameters (same joint-space dynamics) scaled by the scenario's mismatch,
plus unmodelled joint damping and Coulomb friction.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from rcm_jax.core import profiles
from rcm_jax.core.dynamics import crba, forward_dynamics, rnea
from rcm_jax.core.kinematics import forward_kinematics, point_jacobian, tool_points, world_to_base
from rcm_jax.core.observer import (
    ObserverState,
    force_from_residual,
    observer_init,
    observer_update,
)
from rcm_jax.core.params import ArmParams
from rcm_jax.core.rcm import RCMTarget, p6_target, rcm_control, rcm_point
from rcm_jax.loop import progress as _progress
from rcm_jax.loop.kinematic_sim import kahan_add
from rcm_jax.loop.scenario import Scenario

COULOMB_SMOOTHING = 0.01  # rad/s: Coulomb friction -c tanh(qd / 0.01), smooth for gradients
DIVERGED_Q = 1e3  # rad: a joint beyond this (or any non-finite state) flags divergence


class Models(NamedTuple):
    """The arm models of a rollout: `nominal` (controller/observer) and `true` (simulated)."""

    nominal: ArmParams
    true: ArmParams
    mjx_model: Any = None  # mujoco.mjx.Model for backend 'mjx'


class LoopState(NamedTuple):
    q: jax.Array  # (7,) rad, simulated arm
    qd: jax.Array  # (7,) rad/s
    q_d: jax.Array  # (7,) rad, reference from the RCM law
    lam: jax.Array  # ()
    x_comp: jax.Array  # (8,) compensation of the compensated sum of [q_d; lam]
    observer: ObserverState
    trocar_ref: jax.Array  # (3,) m world, the reference that reaction moves
    q_meas_prev: jax.Array  # (7,) rad, for velocity by differences
    key: jax.Array
    t: jax.Array  # () s, = k dt
    k: jax.Array  # () int32 control steps taken (t from it: summing dt drifts in float32)
    diverged: jax.Array  # () bool


class Trajectory(NamedTuple):
    """Logged every `log_every` steps; leading axis = sample. World frame unless named."""

    t: jax.Array  # (S,) s
    q: jax.Array  # (S, 7) rad
    qd: jax.Array  # (S, 7) rad/s
    lam: jax.Array  # (S,)
    lambda_d: jax.Array  # (S,)
    p_rcm: jax.Array  # (S, 3) m, RCM point of the simulated arm
    trocar_ref: jax.Array  # (S, 3) m
    trocar_true: jax.Array  # (S, 3) m, the true incision point
    f_ext: jax.Array  # (S, 3) N applied
    f_hat: jax.Array  # (S, 3) N estimated, world (eq. 5.7)
    f_hat_sensor: jax.Array  # (S, 3) N estimated, sensor frame 7 (eq. 4.9)
    wrench_hat: jax.Array  # (S, 6) N, N*m 6-D estimate [f; m about the RCM point], world
    tau_ext: jax.Array  # (S, 7) N*m true external joint torque J_c^T f_ext
    residual: jax.Array  # (S, 7) N*m observer residual r
    tau_cmd: jax.Array  # (S, 7) N*m commanded joint torque
    e_rcm: jax.Array  # (S,) m, |trocar_ref - P_rcm| of the simulated arm
    e_task: jax.Array  # (S,) m, |t_d - P6| of the simulated arm
    diverged: jax.Array  # (S,) bool


def simulated_params(nominal_consistent: ArmParams, sc: Scenario) -> ArmParams:
    """The simulated arm: consistent parameters with the scenario's mass/COM/inertia scalings."""
    p = nominal_consistent
    return p.replace(
        mass=p.mass * sc.mass_scale,
        com=p.com * sc.com_scale[:, None],
        inertia=p.inertia * sc.inertia_scale[:, None, None],
    )


def _lambda_d(sc: Scenario, t):
    k = jnp.searchsorted(sc.schedule_times, t, side="right") - 1
    return sc.schedule_values[jnp.clip(k, 0, sc.schedule_values.shape[0] - 1)]


def _psi_base(params: ArmParams, psi_world):
    d = jnp.stack([jnp.cos(psi_world), jnp.sin(psi_world), jnp.zeros_like(psi_world)])
    d = params.T_world_base[:3, :3].T @ d
    return jnp.arctan2(d[1], d[0])


def _tool_state(params: ArmParams, q, qd, lam):
    """World-frame P6, P7, their velocities, P_rcm, frames (base) and the point Jacobians."""
    frames = forward_kinematics(params, q)
    p6, p7 = tool_points(params, frames)
    J6 = point_jacobian(frames, 6, p6)[:3]
    J7 = point_jacobian(frames, 7, p7)[:3]
    R = params.T_world_base[:3, :3]
    t = params.T_world_base[:3, 3]
    return dict(
        frames=frames,
        p6_b=p6,
        p7_b=p7,
        J6=J6,
        J7=J7,
        p6=R @ p6 + t,
        p7=R @ p7 + t,
        v6=R @ (J6 @ qd),
        v7=R @ (J7 @ qd),
        p_rcm=R @ rcm_point(p6, p7, lam) + t,
    )


def _external_force(sc: Scenario, true: ArmParams, q, qd, lam, t):
    """World force (3,) N on the tool, its point in DH frame 7 (3,) m, and the tool state."""
    st = _tool_state(true, q, qd, lam)
    f_contact, _, s_c = profiles.contact_force(
        sc.contact, t, st["p6"], st["p7"], st["v6"], st["v7"]
    )
    f_profile = profiles.force_at(sc.force, t)
    # The profile acts at the RCM point, the tissue at the incision point of the tool.
    lam_c = jnp.where(sc.contact.stiffness > 0, s_c, lam)
    p_app_b = st["p6_b"] + lam_c * (st["p7_b"] - st["p6_b"])
    T7 = st["frames"][7]
    p_local = T7[:3, :3].T @ (p_app_b - T7[:3, 3])
    return f_profile + f_contact, p_local, st


def _unmodelled(sc: Scenario, qd):
    return -sc.joint_damping * qd - sc.coulomb * jnp.tanh(qd / COULOMB_SMOOTHING)


def _unmodelled_slope(sc: Scenario, qd):
    """-d(unmodelled torque)/d qd >= 0: (7,) N*m*s/rad, the friction's damping."""
    sech2 = 1.0 - jnp.tanh(qd / COULOMB_SMOOTHING) ** 2
    return sc.joint_damping + sc.coulomb * sech2 / COULOMB_SMOOTHING


def _physics_model(models: Models, sc: Scenario, q, qd, tau, f_world, p_local):
    """Semi-implicit Euler substeps with rcm_jax's forward dynamics (the `model` backend).

    The unmodelled friction is integrated linearly-implicitly, `(B + h D) qdd = rhs` with D its
    damping: smoothed Coulomb friction on a wrist joint (B ~ 1e-3 kg*m^2) is far too stiff for an
    explicit step, whose linearisation then explodes (gradients of 1e28 over 2 s were seen).
    """
    h = sc.dt / sc.n_substeps
    R = models.true.T_world_base[:3, :3]
    f_base = R.T @ f_world

    def sub(carry, _):
        q, qd = carry
        qdd = forward_dynamics(
            models.true,
            q,
            qd,
            tau + _unmodelled(sc, qd),
            f_base,
            7,
            p_local,
            implicit_damping=h * _unmodelled_slope(sc, qd),
        )
        qd = qd + h * qdd
        return (q + h * qd, qd), None

    (q, qd), _ = jax.lax.scan(sub, (q, qd), None, length=sc.n_substeps)
    return q, qd


def _physics_mjx(models: Models, sc: Scenario, q, qd, tau, f_world, p_local):
    """`mjx.step` substeps on the MJCF (the `mjx` backend); force via xfrc_applied on link 7.

    Unmodelled friction is integrated linearly-implicitly, as in the `model` backend: its
    damping D(qd) becomes the substep's `dof_damping`, which MuJoCo's Euler integrator treats
    implicitly, `(M + h D) qacc = ...`, and qfrc_applied carries the friction torque plus D qd
    (cancelling the passive -D qd MuJoCo adds). Explicit friction made gradients explode.
    """
    from mujoco import mjx

    m = models.mjx_model
    body7 = 8  # bodies: world, base, link1..link7
    true = models.true

    def sub(d, _):
        q = d.qpos
        frames = forward_kinematics(true, q, world=True)
        T7 = frames[7]
        p_app = T7[:3, :3] @ p_local + T7[:3, 3]
        com7 = T7[:3, :3] @ true.com[6] + T7[:3, 3]
        xfrc = (
            jnp.zeros_like(d.xfrc_applied)
            .at[body7]
            .set(jnp.concatenate([f_world, jnp.cross(p_app - com7, f_world)]))
        )
        slope = _unmodelled_slope(sc, d.qvel)
        d = d.replace(
            ctrl=tau, qfrc_applied=_unmodelled(sc, d.qvel) + slope * d.qvel, xfrc_applied=xfrc
        )
        # the MJCF's own joint damping stays (MuJoCo applies it, passive and implicit)
        return mjx.step(m.replace(dof_damping=m.dof_damping + slope), d), None

    # mjx.Data (1364 numbers here) is rebuilt from (q, qd) every control step rather than
    # carried: the constraint-free model keeps no other state between steps (no warm start, no
    # activations), and a small carry is what rematerialised gradients store per step.
    data = mjx.make_data(m).replace(qpos=q, qvel=qd)
    data, _ = jax.lax.scan(sub, data, None, length=sc.n_substeps)
    return data.qpos, data.qvel


def mjx_model_for(sc: Scenario, base_model):
    """The MJX model with the scenario's mismatch and timestep applied (traced-leaf friendly)."""
    idx = slice(2, 9)
    return base_model.replace(
        body_mass=base_model.body_mass.at[idx].multiply(sc.mass_scale),
        body_ipos=base_model.body_ipos.at[idx].multiply(sc.com_scale[:, None]),
        body_inertia=base_model.body_inertia.at[idx].multiply(sc.inertia_scale[:, None]),
        opt=base_model.opt.replace(timestep=jnp.asarray(sc.dt / sc.n_substeps)),
    )


def init_state(models: Models, sc: Scenario) -> LoopState:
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
        key=jax.random.PRNGKey(sc.seed),
        t=jnp.zeros((), q0.dtype),
        k=jnp.zeros((), jnp.int32),
        diverged=jnp.zeros((), bool),
    )


def control_step(models: Models, sc: Scenario, s: LoopState):
    """One control period. Returns (new state, logged row)."""
    nominal, dt = models.nominal, sc.dt
    t = s.t
    # --- sensing
    key, k_noise = jax.random.split(s.key)
    q_meas = s.q + sc.noise_std * jax.random.normal(k_noise, (7,), s.q.dtype)
    qd_meas = (q_meas - s.q_meas_prev) / dt if sc.velocity == "difference" else s.qd
    # --- RCM control law on the reference chain (base frame)
    lambda_d = _lambda_d(sc, t)
    target = RCMTarget(
        world_to_base(nominal, s.trocar_ref),
        lambda_d,
        sc.gamma_d,
        _psi_base(nominal, sc.psi_d_world),
    )
    xdot, _ = rcm_control(nominal, sc.gains, s.q_d, s.lam, target, sc.options)
    x_d, x_comp = kahan_add(jnp.concatenate([s.q_d, s.lam[None]]), s.x_comp, dt * xdot)
    q_d, lam = x_d[:7], jnp.clip(x_d[7], 0.0, 1.0)
    # --- computed-torque joint controller on the nominal model
    with jax.named_scope("joint_controller"):
        B = crba(nominal, q_meas)
        n = rnea(nominal, q_meas, qd_meas, jnp.zeros_like(q_meas))
        tau = B @ (sc.K_P * (q_d - q_meas) + sc.K_D * (xdot[:7] - qd_meas)) + n
    # --- environment and physics
    f_world, p_local, st_true = _external_force(sc, models.true, s.q, s.qd, s.lam, t)
    physics = _physics_mjx if sc.backend == "mjx" else _physics_model
    q, qd = physics(models, sc, s.q, s.qd, tau, f_world, p_local)
    # --- observer on this period's measurement and torque, and force estimate
    obs = observer_update(nominal, sc.K_0, s.observer, q_meas, qd_meas, tau, dt, B=B, n=n)
    st_meas = _tool_state(nominal, q_meas, qd_meas, s.lam)
    J_c = st_meas["J6"] + s.lam * (st_meas["J7"] - st_meas["J6"])  # (3, 7), eq. 3.6 linear part
    f_hat_b = force_from_residual(J_c, obs.r)
    R_wb = nominal.T_world_base[:3, :3]
    f_hat = R_wb @ f_hat_b  # eq. 5.7
    frames = st_meas["frames"]
    p_rcm_b = rcm_point(st_meas["p6_b"], st_meas["p7_b"], s.lam)
    J_w = point_jacobian(frames, 7, p_rcm_b)  # 6-D: force and moment about the RCM point
    J_w = J_w.at[:3].set(J_c)
    wrench_b = force_from_residual(J_w, obs.r)
    wrench = jnp.concatenate([R_wb @ wrench_b[:3], R_wb @ wrench_b[3:]])
    f_hat_sensor = frames[7][:3, :3].T @ f_hat_b  # eq. 4.9 (force part at the flange sensor)
    # --- reaction: move the trocar reference (x, y) with the estimated world force
    xy = jnp.array([1.0, 1.0, 0.0], f_hat.dtype)
    if sc.reaction == "threshold":
        # thesis code: a fixed step per control cycle of its simulator (reaction_period)
        tick = jnp.floor((t + dt) / sc.reaction_period) > jnp.floor(t / sc.reaction_period)
        move = sc.reaction_step * jnp.sign(f_hat) * (jnp.abs(f_hat) > sc.reaction_threshold)
        trocar_ref = s.trocar_ref + xy * jnp.where(tick, move, 0.0)
    elif sc.reaction == "admittance":
        trocar_ref = s.trocar_ref + dt * sc.K_react * xy * f_hat
    else:
        trocar_ref = s.trocar_ref
    # --- bookkeeping and divergence (a diverged member keeps NaN in its own row only)
    finite = jnp.all(jnp.isfinite(q)) & jnp.all(jnp.isfinite(qd))
    diverged = s.diverged | ~finite | jnp.any(jnp.abs(q) > DIVERGED_Q)
    nan = jnp.asarray(jnp.nan, q.dtype)
    q = jnp.where(diverged, nan, q)
    qd = jnp.where(diverged, nan, qd)
    new = LoopState(
        q=q,
        qd=qd,
        q_d=q_d,
        x_comp=x_comp,
        lam=lam,
        observer=obs,
        trocar_ref=trocar_ref,
        q_meas_prev=q_meas,
        key=key,
        t=(s.k + 1).astype(t.dtype) * dt,
        k=s.k + 1,
        diverged=diverged,
    )
    # --- log row (state at the start of this period, estimates of this period)
    T7 = st_true["frames"][7]
    p_app_b = T7[:3, :3] @ p_local + T7[:3, 3]
    J_app = point_jacobian(st_true["frames"], 7, p_app_b)[:3]
    p_inc, _ = sc.contact.incision(t)
    trocar_true = jnp.where(sc.contact.stiffness > 0, p_inc, sc.trocar_world)
    row = Trajectory(
        t=t,
        q=s.q,
        qd=s.qd,
        lam=s.lam,
        lambda_d=lambda_d,
        p_rcm=st_true["p_rcm"],
        trocar_ref=s.trocar_ref,
        trocar_true=trocar_true,
        f_ext=f_world,
        f_hat=f_hat,
        f_hat_sensor=f_hat_sensor,
        wrench_hat=wrench,
        tau_ext=J_app.T @ (R_wb.T @ f_world),
        residual=obs.r,
        tau_cmd=tau,
        e_rcm=jnp.linalg.norm(s.trocar_ref - st_true["p_rcm"]),
        e_task=jnp.linalg.norm(
            p6_target(target.p_trocar, lambda_d, nominal.tool_offset, sc.gamma_d, target.psi_d)
            - st_true["p6_b"]
        ),
        diverged=s.diverged,
    )
    return new, row


def rollout(
    models: Models, sc: Scenario, progress: bool = False, remat: bool | str = False
) -> Trajectory:
    """Simulate `sc` with given models; the trajectory holds every `sc.log_every`-th step.

    One `lax.scan` over logged samples, each an inner scan over the unlogged steps, so memory is
    bounded by the number of samples. Pure: jit it, vmap it, differentiate it. With `progress`,
    about 50 updates are sent to `rcm_jax.loop.progress` through `jax.debug.callback`. With `remat`,
    each control step is wrapped in `jax.checkpoint`, so reverse-mode memory grows with the
    horizon by one loop state per step instead of all the step's intermediates (`remat=True`
    or "step"). `remat="sample"` also checkpoints each logged sample (nested checkpointing):
    memory then grows by one state per logged sample, for one more forward pass in the gradient.
    """
    if remat not in (False, True, "step", "sample"):
        raise ValueError(f"remat: expected False, True, 'step' or 'sample', got {remat!r}")
    if sc.n_steps % sc.log_every:
        raise ValueError(f"log_every ({sc.log_every}) must divide n_steps ({sc.n_steps})")
    state = init_state(models, sc)

    def step_fn(s):
        return control_step(models, sc, s)

    if remat:
        step_fn = jax.checkpoint(step_fn)

    def unlogged(s, _):
        s, _ = step_fn(s)
        return s, None

    n_samples = sc.n_steps // sc.log_every
    every = max(1, n_samples // 50)

    def advance(s):
        s, row = step_fn(s)
        if sc.log_every > 1:
            s, _ = jax.lax.scan(unlogged, s, None, length=sc.log_every - 1)
        return s, row

    if remat == "sample":
        advance = jax.checkpoint(advance)

    def sample(s, i):
        s, row = advance(s)
        if progress:
            jax.lax.cond(
                (i % every == every - 1) | (i == n_samples - 1),
                lambda: jax.debug.callback(_progress._report, i, n_samples),
                lambda: None,
            )
        return s, row

    _, traj = jax.lax.scan(sample, state, jnp.arange(n_samples))
    return traj


def base_mjx_model():
    """The constraint-free MJX model of the committed MJCF (impl='jax', differentiable), in the
    default float dtype of the caller (float64 under x64)."""
    return base_mjx_model_of(str(jnp.zeros(()).dtype))


def _constant_cache(maxsize: int):
    """`functools.lru_cache` for builders of constant arrays. The body runs eagerly even when the
    first call comes from inside someone's `jax.jit` (`jax.ensure_compile_time_eval`): the cache
    then holds arrays, never that trace's tracers, which a later trace would find leaked."""

    def wrap(build):
        @functools.lru_cache(maxsize=maxsize)
        @functools.wraps(build)
        def cached(*args):
            with jax.ensure_compile_time_eval():
                return build(*args)

        return cached

    return wrap


@_constant_cache(maxsize=2)
def base_mjx_model_of(dtype_name: str):
    """`base_mjx_model()` for a dtype name ('float32', 'float64'); cached."""
    from mujoco import mjx

    from rcm_jax.loop.mjcf import load_model

    return mjx.put_model(load_model(constraint_free=True), impl="jax")


@_constant_cache(maxsize=8)
def consistent_inertials(dtype_name: str) -> dict:
    """The MJCF's physically consistent inertials {mass, com, inertia} as arrays; cached."""
    from rcm_jax.loop.mjcf import read_inertials

    return {k: jnp.asarray(v, dtype_name) for k, v in read_inertials().items()}


def models_for(nominal: ArmParams, consistent: dict, mjx_base, sc: Scenario) -> Models:
    """Nominal and simulated arm for `sc`; traceable in sc's leaves (mismatch, timestep)."""
    true = simulated_params(nominal.replace(**consistent), sc)
    mjx_model = mjx_model_for(sc, mjx_base) if sc.backend == "mjx" else None
    return Models(nominal, true, mjx_model)


class SimInputs(NamedTuple):
    """The constants a rollout program takes besides the scenario (see `inputs_for`)."""

    nominal: ArmParams  # controller and observer model
    consistent: dict  # {mass, com, inertia} of the simulated arm (the MJCF's consistent set)
    mjx_base: Any  # mjx.Model of the MJCF for backend 'mjx', else None


def run(inputs: SimInputs, sc: Scenario, progress: bool = False) -> Trajectory:
    """The rollout program that `simulate` compiles: pure in `inputs` and `sc` (vmap over sc)."""
    nominal, consistent, mjx_base = inputs
    return rollout(models_for(nominal, consistent, mjx_base, sc), sc, progress)


run_jit = jax.jit(run, static_argnums=2)
run_batch_jit = jax.jit(jax.vmap(run, in_axes=(None, 0, None)), static_argnums=2)


@_constant_cache(maxsize=4)
def default_params(dtype_name: str) -> ArmParams:
    """`lwr4plus()` in a dtype ('float32', 'float64'); cached."""
    from rcm_jax.core.params import lwr4plus

    return lwr4plus()


def inputs_for(sc: Scenario, params: ArmParams | None = None) -> SimInputs:
    """The constants of `run` for `sc`: `params` (default: the thesis table) as the nominal
    model, the MJCF's consistent inertials, and the MJX model if `sc.backend == 'mjx'`."""
    nominal = default_params(str(jnp.zeros(()).dtype)) if params is None else params
    consistent = consistent_inertials(str(nominal.mass.dtype))
    mjx_base = base_mjx_model() if sc.backend == "mjx" else None
    return SimInputs(nominal, consistent, mjx_base)


def simulate(sc: Scenario, params: ArmParams | None = None, progress: bool = False) -> Trajectory:
    """Run one scenario (jit-compiled once per static configuration)."""
    return run_jit(inputs_for(sc, params), sc, progress)


def simulate_batch(
    scenarios: Scenario, params: ArmParams | None = None, progress: bool = False
) -> Trajectory:
    """Run a batch: every leaf of `scenarios` carries a leading batch axis (see `tile`).

    One compiled, vmapped rollout; a diverging member is flagged in its own row and leaves the
    others untouched.
    """
    return run_batch_jit(inputs_for(scenarios, params), scenarios, progress)


def tile(sc: Scenario, n: int) -> Scenario:
    """Broadcast every leaf of `sc` to a leading batch axis of size n (then `.replace` fields)."""
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n, *jnp.shape(x))), sc)


def stack(scenarios: list[Scenario]) -> Scenario:
    """Stack scenarios of one static configuration into a batch."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *scenarios)
