"""One control period of the closed loop: the loop state, the logged row, and the step.

One control step (dt): sense (encoder noise; velocity true or by differences as in the thesis
code) -> RCM control law on the reference chain (the thesis's loop, `control.feedback =
"reference"`) or on the measured arm ("measured") -> integrate (q_d, lambda) -> computed-torque
joint controller on the nominal model, optionally cancelling the estimated external torque
(`torque.compensation`) -> external force at the tool -> physics (`n_substeps` semi-implicit
Euler steps of `dt / n_substeps`, `rcm_jax.loop.physics`) -> momentum observer -> `f_hat =
pinv(J_c^T) r` in base, world (eq. 5.7) and sensor frame (eq. 4.9) -> reaction moves the trocar
reference. Each stage and each scenario option's branch is written here once.

The step runs on either implementation of the kernels (`impl`, as MJX's functions read
`m.impl`): "array" (`rcm_jax.core.kinematics.Kinematics` passes) or "scalar"
(`rcm_jax.core.scalar`), which a batch takes with its batch axis last (`batched_step`, the
layout `rcm_jax.loop.sim.use_fast_path` chooses). Each configuration's kinematics is computed
once per step: the reference chain q_d (read by the RCM law), the measurement q_meas (one
momentum pass, `momentum_and_derivative`, which the joint controller, the observer and the force
estimate share) and the simulated arm at the step's start (the external force, a single physics
substep). The logged row is computed under a conditional, only in the steps that log it, from
the few values of `RowInputs`.

Holding the RCM under force. On the reference chain the law never sees the real arm: a force
f deflects the arm from q_d by the servo's static compliance, `J_c B^-1 J_c^T f / K_P` at the
RCM point, and the RCM error stays. With `feedback = "measured"` the law reads the measured
joints and q_d integrates its command, so q_d - q becomes the integral action that holds the RCM
point under a constant force; the error decays with the outer loop's K_RCM. In continuous time
the cascade with the PD servo is stable for any K_RCM (Routh), so what limits it is the
one-period delay of the discrete loop and the encoder noise, which enters the command through
K_RCM. `control.windup` bounds q_d - q (a limit below the deflection a force needs caps the
holding torque at about B K_P windup). The compensation (`compensation_torque`) cancels the
estimated external torque within the observer's bandwidth K_0. Reaction ("admittance") moves
the trocar reference with the estimate, and with "measured" the RCM point follows it on the real
arm. `observer.filter_hz` low-passes the residual of the reported estimate; the compensation and
the reaction always read the unfiltered one.

Over 400 lines because it is the one step: the loop state, its stages, every option's branch and
the logged row, which must each exist once and so live together.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from rcm_jax.core import profiles
from rcm_jax.core.dynamics import mass_times, momentum_and_derivative
from rcm_jax.core.integrate import kahan_add
from rcm_jax.core.kinematics import (
    ToolState,
    frame_of,
    in_frame,
    kinematics,
    point_torque,
    rotate,
    tool_jacobians,
    tool_state,
)
from rcm_jax.core.observer import (
    ObserverState,
    force_at_rcm,
    model_torque_update,
    observer_init,
    observer_update,
    scale_moments,
)
from rcm_jax.core.params import ArmParams
from rcm_jax.core.rcm import RCMTarget, p6_target, rcm_control, scheduled_value, singularity_measure
from rcm_jax.core.small import mm
from rcm_jax.core.split import split_forces
from rcm_jax.loop.physics import PHYSICS, Models
from rcm_jax.loop.scenario import Scenario

DIVERGED_Q = 1e3  # rad: a joint beyond this (or any non-finite state) flags divergence
LOCKIN_STAGES = 4  # first-order low-passes in cascade after the demodulation
LOCKIN_HIGHPASS_HZ = 2.0  # Hz: the corner of the high-pass before the demodulation
# the high-pass's state (the force's and the position's x, y), then per stage the force's and
# the position's (re, im)
LOCKIN_SIZE = 4 + 4 * LOCKIN_STAGES


class LoopState(NamedTuple):
    """The closed loop's state between two control steps (world frame unless named).

    q: (7,) rad, qd: (7,) rad/s, the simulated arm. q_d: (7,) rad, the reference from the RCM
    law; lam: () fraction, its lambda; x_comp: (8,) rad and fraction, the compensation of the
    compensated sum of [q_d; lam]. observer: `ObserverState`. model_torque: `ObserverState`, the
    observer run without torque (`observer.fit_scale`; else it stays at its start); scale_fit:
    (2,) (N*m)^2, the low-passed moments of the common scale error (`scale_moments`).
    trocar_ref: (3,) m, the reference that reaction moves; trocar_int: (3,) m/s, the scheduled
    reaction's integral part (the integral of its admittance's velocity). lockin:
    (LOCKIN_SIZE,) the scheduled reaction's demodulated force and position (`lockin_update`;
    zeros in the other modes). q_meas_prev: (7,) rad, for velocity by differences. r_f: (7,)
    N*m, the residual of the reported estimate (low-passed with `residual_filter_hz`, else the
    observer's residual). key: the PRNG key of the encoder noise. t: () s, = k dt. k: () int32
    control steps taken (t from it: summing dt drifts in float32). diverged: () bool.
    """

    q: jax.Array
    qd: jax.Array
    q_d: jax.Array
    lam: jax.Array
    x_comp: jax.Array
    observer: ObserverState
    model_torque: ObserverState
    scale_fit: jax.Array
    trocar_ref: jax.Array
    trocar_int: jax.Array
    lockin: jax.Array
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
    |t_d - P6| of the simulated arm. k_hat: (S,) N/m, the scheduled reaction's estimate of the
    tissue's impedance (`stiffness_estimate`; 0 in the other modes). f_tip: (S, 3) N, the tip
    contact's force on P7 (`[tip]`); f_tip_hat: (S, 3) N its estimate and split_ident: (S,) the
    split's identifiability (`rcm_jax.core.split`; with `observer.split`, which then makes
    f_hat the incision's lateral force; zeros without). sigma_task: (S,) m/rad,
    the RCM law's distance from an algorithmic singularity at the measured posture
    (`rcm_jax.core.rcm.singularity_measure`). diverged: (S,) bool.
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
    k_hat: jax.Array
    f_tip: jax.Array
    f_tip_hat: jax.Array
    split_ident: jax.Array
    sigma_task: jax.Array
    diverged: jax.Array


def external_force(
    sc: Scenario, true: ArmParams, kin, qd: ArrayLike, lam: ArrayLike, t: ArrayLike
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
    p_app_b = st.p6_base + lam_c * (st.p7_base - st.p6_base)
    return f_profile + f_contact, in_frame(kin, 7, p_app_b), st


def tip_force(sc: Scenario, nominal: ArmParams, st: ToolState, t) -> jax.Array:
    """(3,) N world: the tip contact's force on the simulated arm's tip (`st`, its world
    `ToolState`) at t () s, its anchor about the tip's nominal position (the task's references
    at t = 0, `rcm_jax.core.profiles.nominal_tip`)."""
    p_nominal = profiles.nominal_tip(
        sc.trocar_world, sc.schedule_values[0], nominal.tool_offset, sc.gamma_d, sc.psi_d_world
    )
    return profiles.tip_force(sc.tip, t, p_nominal, st.p7, st.v7)


def estimate(sc: Scenario, kin, lam, r) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(f_hat (3,) N, f_tip_hat (3,) N, identifiability ()), base frame, from a residual r (7,)
    N*m: the single-point estimate at the RCM point (eq. 4.7) and zeros, or with
    `observer.split` the incision's lateral force and the tip force (`rcm_jax.core.split`)."""
    if sc.split:
        sp = split_forces(kin, lam, r)
        return sp.f_incision, sp.f_tip, sp.identifiability
    f = force_at_rcm(kin, lam, r)
    return f, jnp.zeros_like(f), jnp.zeros_like(f[0])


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
        model_torque=observer_init(models.nominal, q0, zeros),
        scale_fit=jnp.zeros(2, q0.dtype),
        trocar_ref=sc.trocar_world,
        trocar_int=jnp.zeros_like(sc.trocar_world),
        lockin=jnp.zeros(LOCKIN_SIZE, q0.dtype),
        q_meas_prev=q0,
        r_f=zeros,
        key=jax.random.PRNGKey(sc.seed),
        t=jnp.zeros((), q0.dtype),
        k=jnp.zeros((), jnp.int32),
        diverged=jnp.zeros((), bool),
    )


def compensation_torque(sc: Scenario, kin, s: LoopState) -> jax.Array:
    """(7,) N*m, the external joint torque that the joint controller cancels
    (`tau -= K_comp * this`), from the observer's residual r of the previous period (never the
    low-passed one of `observer.filter_hz`, whose lag would enter this loop):

    - 'residual': r itself, every external joint torque the observer sees. With an exact model
      and a force that does not depend on the arm, r follows tau_ext through K_0 / (s + K_0)
      whatever the controller commands (the observer is driven by the commanded torque), so a
      constant force is cancelled entirely after the observer's lag. A force that depends on the
      arm's state closes a loop: against tissue of stiffness k the compensation removes up to
      K_comp of the arm's own stiffness, and K_comp > 1 makes it negative, hence K_comp <= 1
      (`rcm-jax force-study`, `results/rcm_under_force/study.md`). A model error D
      (mass mismatch, unmodelled friction) is in r too and is fed back (the study's mismatch
      scan); encoder noise enters the torque through K_0.
    - 'force': J_c^T f_hat with f_hat = pinv(J_c^T) r, the part of r that a force at the RCM
      point explains (at this period's kinematics and the previous lambda): model errors that
      are not such a force are not fed back.
    """
    if sc.compensation == "residual":
        return s.observer.r
    st = tool_jacobians(kin)  # J_c is the linear Jacobian of P_rcm, a point of link 7
    p_rcm = st.p6 + s.lam * (st.p7 - st.p6)
    r = s.observer.r - scale_beta(sc, s.scale_fit) * s.model_torque.r
    f = force_at_rcm(kin, s.lam, r)
    return point_torque(kin, 7, p_rcm, f)


def sense(sc: Scenario, s: LoopState) -> tuple[jax.Array, jax.Array, jax.Array]:
    """This period's measurement: (the next PRNG key, q_meas (7,) rad with the encoder noise,
    qd_meas (7,) rad/s: true, or by differences as in the thesis code)."""
    key, k_noise = jax.random.split(s.key)
    q_meas = s.q + sc.noise_std * jax.random.normal(k_noise, (7,), s.q.dtype)
    qd_meas = (q_meas - s.q_meas_prev) / sc.dt if sc.velocity == "difference" else s.qd
    return key, q_meas, qd_meas


def task_target(nominal: ArmParams, sc: Scenario, s: LoopState, like=None) -> RCMTarget:
    """The RCM law's references at the period's start, base frame: the trocar reference, the
    scheduled lambda_d, gamma_d and the azimuth; in the formulas of the pass `like`'s
    implementation (`rcm_jax.core.kinematics.rotate`)."""
    R, t = nominal.T_world_base[:3, :3], nominal.T_world_base[:3, 3]
    psi = sc.psi_d_world
    p_ref = s.trocar_ref + dither(sc, s.t) if sc.reaction == "scheduled" else s.trocar_ref
    d = rotate(R.T, jnp.stack([jnp.cos(psi), jnp.sin(psi), jnp.zeros_like(psi)]), like)
    return RCMTarget(
        rotate(R.T, p_ref - t, like),  # eq. 5.8
        scheduled_value(sc.schedule_times, sc.schedule_values, s.t),
        sc.gamma_d,
        jnp.arctan2(d[1], d[0]),  # the azimuth about the world z, about the base z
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


SCALE_FIT_HZ = 0.5  # Hz: the low-pass of the scale error's moments (the scale is constant)


def scale_beta(sc: Scenario, scale_fit) -> jax.Array:
    """() the common scale error beta = 1 - s of the model (`scale_moments`) from its low-passed
    moments `scale_fit` (2,), where `observer.fit_scale` is on; else 0."""
    if not sc.fit_scale:
        return jnp.zeros_like(scale_fit[0])
    num, den = scale_fit[0], scale_fit[1]
    return num / jnp.where(jnp.abs(den) > 1e-9, den, 1e-9)


def dither(sc: Scenario, t) -> jax.Array:
    """(3,) m world: the scheduled reaction's probe added to the trocar reference that the RCM
    law tracks, a circle of radius `dither_amp` in the world xy plane at `dither_hz`."""
    w = 2.0 * math.pi * sc.dither_hz * t
    return sc.dither_amp * jnp.stack([jnp.cos(w), jnp.sin(w), jnp.zeros_like(w)])


def _lowpass_gain(sc: Scenario):
    """The lock-in's per-period low-pass gain and the cascade's response to a unit step at t."""
    wl = 2.0 * math.pi * sc.lockin_hz
    return -jnp.expm1(-wl * sc.dt), wl


def lockin_update(sc: Scenario, s: LoopState, f_world, p_rel) -> jax.Array:
    """The lock-in of the scheduled reaction: the world xy force estimate f_world (3,) N and the
    RCM point's position p_rel (3,) m about the trocar's start (not about the reference, which
    the reaction moves at the dither's frequency too), each high-passed (first order, corner
    LOCKIN_HIGHPASS_HZ), taken as a complex number `x + i y`, turned by `exp(-i w t)` (w the
    dither's) and low-passed by LOCKIN_STAGES first-order stages of corner `lockin_hz`. What
    the probe moves comes out as a constant; the incision's motion (up to 1.5 Hz) and the noise
    as a remainder attenuated by the high-pass and by about (corner / distance to the dither's
    frequency) ** LOCKIN_STAGES. Force and position pass the same filters, so their ratio at
    the probe is kept."""
    w = 2.0 * math.pi * sc.dither_hz * s.t
    c, sn = jnp.cos(w), jnp.sin(w)

    def turned(v):
        return jnp.stack([v[0] * c + v[1] * sn, v[1] * c - v[0] * sn])

    alpha, _ = _lowpass_gain(sc)
    beta = -math.expm1(-2.0 * math.pi * LOCKIN_HIGHPASS_HZ * sc.dt)
    slow = s.lockin[:4]
    raw = jnp.concatenate([f_world[:2], p_rel[:2]])
    slow = slow + beta * (raw - slow)
    fast = raw - slow
    stages = s.lockin[4:].reshape(LOCKIN_STAGES, 4)
    x = jnp.concatenate([turned(fast[:2]), turned(fast[2:])])
    out = [slow]
    for i in range(LOCKIN_STAGES):
        x = stages[i] + alpha * (x - stages[i])
        out.append(x)
    return jnp.concatenate(out)


def lockin_ratio(sc: Scenario, s: LoopState) -> jax.Array:
    """() N/m: the lock-in's raw impedance reading (`lockin_update`), |demodulated force| /
    |demodulated position|, the force corrected for the observer's lag (its smallest K_0:
    over-corrected on the other joints, which overestimates, the safe side). Noise and the
    incision's remainder add to the force's magnitude, so they err high as well. With
    `lockin_hz` 0 (the stability analysis's static case) it reads `stiffness_max`."""
    last = s.lockin[-4:]
    # the floors keep the gradient finite at the zero start (sqrt'(0) is infinite)
    f = jnp.sqrt(last[0] ** 2 + last[1] ** 2 + 1e-18)
    p = jnp.sqrt(last[2] ** 2 + last[3] ** 2 + (1e-6 * sc.dither_amp) ** 2 + 1e-30)
    w = 2.0 * math.pi * sc.dither_hz
    lag = jnp.sqrt(1.0 + (w / jnp.min(sc.K_0)) ** 2)
    ratio = f * lag / (p + 1e-3 * sc.dither_amp + 1e-12)
    return jnp.where(sc.lockin_hz > 0, ratio, sc.stiffness_max)


def stiffness_estimate(sc: Scenario, s: LoopState) -> jax.Array:
    """() N/m: the tissue's impedance magnitude |k + i w d| at the dither's frequency w, the
    lock-in's reading (`lockin_ratio`) blended on a log scale from `stiffness_max` while the
    lock-in settles (the cascade's unit step response). It is the impedance that the xy
    admittance sees: the contact acts across the shaft, which is inclined, so a world xy probe
    meets about 0.87 |k + i w d| at the thesis's penetration angle (measured in
    `results/rcm_under_force/study.md`, the held-out table's k_hat). With `lockin_hz` 0 the
    estimate stays at `stiffness_max`."""
    ratio = lockin_ratio(sc, s)
    _, wl = _lowpass_gain(sc)
    x = wl * s.t
    term, total = jnp.ones_like(x), jnp.ones_like(x)
    for n in range(1, LOCKIN_STAGES):
        term = term * x / n
        total = total + term
    settled = 1.0 - jnp.exp(-x) * total
    return jnp.exp(settled * jnp.log(ratio + 1e-9) + (1.0 - settled) * jnp.log(sc.stiffness_max))


def frozen_estimates(sc: Scenario) -> Scenario:
    """`sc` with the scheduled reaction's probe off and its impedance estimate frozen at the
    value its lock-in converges to, `|k + i w d|` at the probe's frequency (the linearisation's
    static case, `rcm_jax.loop.stability.static_case`); other modes unchanged."""
    if sc.reaction != "scheduled":
        return sc
    w = 2.0 * math.pi * sc.dither_hz
    z = jnp.sqrt(sc.contact.stiffness**2 + (w * sc.contact.damping) ** 2)
    zero = jnp.zeros_like
    return sc.replace(
        dither_amp=zero(sc.dither_amp),
        lockin_hz=zero(sc.lockin_hz),
        stiffness_max=jnp.maximum(z, 1e-6),
    )


def robust_bandwidth(sc: Scenario, k_hat) -> jax.Array:
    """() 1/s: the scheduled admittance's crossover against tissue of impedance k_hat () N/m,
    `reaction.bandwidth`, or with `reaction.inertia_error` m_e > 0 kg at most
    `sqrt(k_hat / m_e) / 2`: half the resonance of the tissue against a mass error m_e.

    Why: the force estimate reads an error of the arm's inertia as a force, m_e times the RCM
    point's acceleration, and the admittance turns that force into the reference's motion, which
    the arm follows: a second loop, closed through the mass error, whose phase turns at the
    tissue's resonance against it, `sqrt(k / m_e)`. With the crossover above it (a fixed
    `bandwidth` on soft tissue) arms whose links are each mis-modelled by up to 20 % ran away;
    with it at half the resonance for an m_e several times their error they did not, in closed
    loop or linearised (`rcm_jax.stability`): `results/rcm_under_force/study.md`, "Over random
    draws of the envelope". Soft tissue is then followed more slowly (at 50 N/m and
    m_e = 1.2 kg the crossover is 3.2 /s instead of 50)."""
    bandwidth = sc.reaction_bandwidth
    m_e = sc.inertia_error
    limit = 0.5 * jnp.sqrt(k_hat / jnp.where(m_e > 0, m_e, 1.0))
    return jnp.where(m_e > 0, jnp.minimum(bandwidth, limit), bandwidth)


def scheduled_gain(sc: Scenario, s: LoopState) -> jax.Array:
    """() m/(N s): the scheduled admittance's gain `min(K_react, bandwidth / k_hat)` with k_hat
    the impedance estimate (`stiffness_estimate`) and the bandwidth `robust_bandwidth`'s.
    Against tissue of impedance Z the admittance's loop gain is `K_a |Z| / w`; holding
    `K_a |Z(i w_d)|` at `bandwidth` keeps the outer loop's crossover near `bandwidth` whatever
    the tissue, where `rcm_jax.stability` puts a fixed gain's boundary at a fixed product
    K_react k (and K_react d for damping).

    With no tissue (free space: k_hat falls towards 0) the gain rises to K_react and a tool
    force drives the reference until `reaction.max_offset` stops it (`react`): the
    admittance cannot tell the tissue's force from the tool's."""
    k_hat = stiffness_estimate(sc, s)
    return jnp.minimum(sc.K_react, robust_bandwidth(sc, k_hat) / jnp.maximum(k_hat, 1e-9))


def react(sc: Scenario, s: LoopState, f_react) -> tuple[jax.Array, jax.Array]:
    """(The trocar reference (3,) m world, its integral part (3,) m/s) moved (x, y) with the
    estimated world force f_react (3,) N: the thesis code's fixed step per reaction period
    above a threshold, or the admittance `dt K_react f`, or the scheduled admittance with
    integral action `dt (v + integral * sum dt v)`, `v = scheduled_gain f`, its reference kept
    within `max_offset` of the trocar's start (`reaction.max_offset`), or not at all.

    The integral makes the outer loop type 2: a breathing incision is followed with an error
    that falls as (w / bandwidth)^2 instead of w / bandwidth, for a phase loss of about
    atan(integral / bandwidth) at the crossover. Its equilibrium is still a zero estimated
    force, as the pure admittance's."""
    t, dt = s.t, sc.dt
    xy = jnp.array([1.0, 1.0, 0.0], f_react.dtype)
    if sc.reaction == "threshold":
        # thesis code: a fixed step per control cycle of its simulator (reaction_period)
        tick = jnp.floor((t + dt) / sc.reaction_period) > jnp.floor(t / sc.reaction_period)
        move = sc.reaction_step * jnp.sign(f_react) * (jnp.abs(f_react) > sc.reaction_threshold)
        return s.trocar_ref + xy * jnp.where(tick, move, 0.0), s.trocar_int
    if sc.reaction == "admittance":
        return s.trocar_ref + dt * sc.K_react * xy * f_react, s.trocar_int
    if sc.reaction == "scheduled":
        v = scheduled_gain(sc, s) * xy * f_react
        ref = s.trocar_ref + dt * (v + sc.reaction_integral * s.trocar_int)
        # at most max_offset from the trocar's start; the integral held while at the bound
        offset = ref - sc.trocar_world
        reach = jnp.sqrt(jnp.sum(offset * offset) + 1e-30)
        scale = jnp.minimum(1.0, sc.max_offset / reach)
        held = scale < 1.0
        integral = jnp.where(held, s.trocar_int, s.trocar_int + dt * v)
        return sc.trocar_world + scale * offset, integral
    return s.trocar_ref, s.trocar_int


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
    k_hat=None,
    f_tip=3,
    f_tip_hat=3,
    split_ident=None,
    sigma_task=None,
    diverged=None,
)


def zero_row(s: LoopState, axis: int = 0) -> Trajectory:
    """A logged row of zeros (False for `diverged`), shaped as the rows of a step from `s`: one
    member's state, or a batch's with the batch on `axis` (0 or -1; rows then carry it there)."""
    batch = jnp.shape(s.t)

    def zero(name, size):
        dtype = bool if name == "diverged" else s.t.dtype if name == "t" else s.q.dtype
        shape = batch if size is None else (*batch, size) if axis == 0 else (size, *batch)
        return jnp.zeros(shape, dtype)

    return Trajectory(**{name: zero(name, size) for name, size in _ROW_SIZES.items()})


def logged_row(
    log: bool | jax.Array,
    row: Callable[[], Trajectory],
    s: LoopState,
    otherwise: Trajectory | None = None,
    axis: int = 0,
) -> Trajectory:
    """`row()`, the log row of a step from `s`, where `log` holds, else `otherwise` (None:
    `zero_row(s, axis)`).

    log: a Python bool (the row is computed or not, as it is traced), or a traced boolean
    scalar without a batch axis, such as the test of a rollout's loop index: the row is then
    computed under `lax.cond`, only in the steps that log it. The rollout runs one copy of the
    step for its logged and unlogged steps this way, passing the row it carries as `otherwise`:
    two copies double the program that XLA compiles, and a `jnp.where` of the carried row
    against zeros moves the whole row through memory in every step."""

    def other():
        return zero_row(s, axis) if otherwise is None else otherwise

    if isinstance(log, bool):
        return row() if log else other()
    return jax.lax.cond(log, row, other)


class RowInputs(NamedTuple):
    """What the log row of a period reads beside its start state and scenario: the measurement
    q_meas (7,) rad, the commanded torque tau (7,) N*m, this period's residuals r and r_f (7,)
    N*m (raw, reported), the common scale error's torque r_scale (7,) N*m (`scale_beta`), the
    world force f_world (3,) N and its point p_local (3,) m of the simulated arm's DH frame 7,
    the tip contact's world force f_tip (3,) N."""

    q_meas: jax.Array
    tau: jax.Array
    r: jax.Array
    r_f: jax.Array
    r_scale: jax.Array
    f_world: jax.Array
    p_local: jax.Array
    f_tip: jax.Array


def advance(models: Models, sc: Scenario, s: LoopState, impl: str = "array"):
    """(The state at t + dt, the period's `RowInputs`, its two kinematics passes: the
    measurement's on the nominal arm and the simulated arm's at s.q); see the module
    docstring."""
    nominal, true, dt = models.nominal, models.true, sc.dt
    key, q_meas, qd_meas = sense(sc, s)
    # --- the measurement's momentum pass, shared by the law, the controller and the observer
    with jax.named_scope("joint_controller"):
        meas = momentum_and_derivative(
            nominal, q_meas, qd_meas, kin=kinematics(nominal, q_meas, impl)
        )
    target = task_target(nominal, sc, s, meas.kin)
    # --- RCM control law (base frame) on the reference chain (the thesis) or on the measured arm
    if sc.rcm_feedback == "measured":
        q_law, kin_law = q_meas, meas.kin
    else:
        q_law, kin_law = s.q_d, kinematics(nominal, s.q_d, impl)
    xdot, _ = rcm_control(nominal, sc.gains, q_law, s.lam, target, sc.options, kin=kin_law)
    q_d, lam, x_comp = integrate_reference(sc, s, xdot, q_meas)
    # --- computed-torque joint controller on the nominal model
    with jax.named_scope("joint_controller"):
        u = sc.K_P * (q_d - q_meas) + sc.K_D * (xdot[:7] - qd_meas)
        tau = mass_times(nominal, q_meas, u, kin=meas.kin) + meas.n
        if sc.compensation != "none":
            tau = tau - sc.K_comp * compensation_torque(sc, meas.kin, s)
    # --- environment and physics
    kin_true = kinematics(true, s.q, impl)
    f_world, p_local, st_true = external_force(sc, true, kin_true, s.qd, s.lam, s.t)
    # the tip contact enters the physics as its joint torque J_7^T f_tip (both backends); the
    # P7 Jacobian as arrays: the scalar pass's own point Jacobian here made the batch-last
    # program compile four times slower (60 s against 15 s at 1024 members)
    R_wb = nominal.T_world_base[:3, :3]
    tau_phys = tau  # the commanded torque, plus the tip contact's for the physics only
    if sc.tip_contact:
        f_tip = tip_force(sc, nominal, st_true, s.t)
        tau_phys = tau + mm(tool_jacobians(kin_true).J7.T, rotate(R_wb.T, f_tip, kin_true))
    else:
        f_tip = jnp.zeros_like(f_world)
    q, qd = PHYSICS[sc.backend](models, sc, s.q, s.qd, tau_phys, f_world, p_local, kin=kin_true)
    # --- observer on this period's measurement and torque (eq. 4.10)
    obs = observer_update(nominal, sc.K_0, s.observer, q_meas, qd_meas, tau, dt, momentum=meas)
    model = (
        model_torque_update(nominal, sc.K_0, s.model_torque, meas, dt)
        if sc.fit_scale
        else s.model_torque
    )
    r_f = reported_residual(sc, s, obs.r)
    # --- reaction: move the trocar reference (x, y) with the estimated world force; it reads
    # the unfiltered estimate: a low-pass's lag inside this loop makes the admittance oscillate
    scale_fit = s.scale_fit
    if sc.fit_scale:
        moments = jnp.stack(scale_moments(meas.kin, s.lam, obs.r, model.r, meas.n, sc.split))
        alpha = -math.expm1(-2.0 * math.pi * SCALE_FIT_HZ * dt)
        scale_fit = scale_fit + alpha * (moments - scale_fit)
    r_scale = scale_beta(sc, scale_fit) * model.r  # zeros without the fit
    f_b, _, _ = estimate(sc, meas.kin, s.lam, obs.r - r_scale)  # split: the incision's part
    f_react = rotate(R_wb, f_b, meas.kin)
    trocar_ref, trocar_int = react(sc, s, f_react)
    lockin = s.lockin
    if sc.reaction == "scheduled":
        p_meas = tool_state(nominal, meas.kin, qd_meas, s.lam).p_rcm
        lockin = lockin_update(sc, s, f_react, p_meas - sc.trocar_world)
    new = next_state(
        s,
        q,
        qd,
        q_d=q_d,
        x_comp=x_comp,
        lam=lam,
        observer=obs,
        model_torque=model,
        scale_fit=scale_fit,
        trocar_ref=trocar_ref,
        trocar_int=trocar_int,
        lockin=lockin,
        q_meas_prev=q_meas,
        r_f=r_f,
        key=key,
        dt=dt,
    )
    ri = RowInputs(q_meas, tau, obs.r, r_f, r_scale, f_world, p_local, f_tip)
    return new, ri, (meas.kin, kin_true)


def row(
    models: Models, sc: Scenario, s: LoopState, ri: RowInputs, impl: str = "array", passes=None
):
    """The log row of the period from `s` (state at its start, estimates of the period).
    passes: the period's two kinematics passes (`advance`); None: computed again here (under
    the row's conditional, whose operands are then the few `RowInputs`, not the passes)."""
    nominal, true = models.nominal, models.true
    if passes is None:
        passes = kinematics(nominal, ri.q_meas, impl), kinematics(true, s.q, impl)
    kin_m, kin_true = passes
    st_true = tool_state(true, kin_true, s.qd, s.lam)
    R_wb = nominal.T_world_base[:3, :3]
    r_rep = ri.r_f - ri.r_scale
    f_hat_b, f_tip_hat_b, split_ident = estimate(sc, kin_m, s.lam, r_rep)
    wrench_b = force_at_rcm(kin_m, s.lam, r_rep, wrench=True)  # force, moment about the RCM
    R7_m, _ = frame_of(kin_m, 7)
    R7, o7 = frame_of(kin_true, 7)
    p_app_b = rotate(R7, ri.p_local, kin_true) + o7
    f_b = rotate(R_wb.T, ri.f_world, kin_true)

    def world(v):
        return rotate(R_wb, v, kin_m)

    target = task_target(nominal, sc, s, kin_m)
    # the scalar pass itself: the measure's scalar formulas stack no Jacobian into arrays
    tool_m = kin_m if impl == "scalar" else tool_jacobians(kin_m)
    tau_ext = point_torque(kin_true, 7, p_app_b, f_b)
    if sc.tip_contact:
        tau_ext = tau_ext + mm(tool_jacobians(kin_true).J7.T, rotate(R_wb.T, ri.f_tip, kin_true))
    return log_row(
        sc,
        nominal,
        s,
        target,
        st_true.p6_base,
        p_rcm=st_true.p_rcm,
        f_ext=ri.f_world,
        f_hat=world(f_hat_b),  # eq. 5.7
        f_hat_sensor=rotate(R7_m.T, f_hat_b, kin_m),  # eq. 4.9 (the force at the flange sensor)
        wrench_hat=jnp.concatenate([world(wrench_b[:3]), world(wrench_b[3:])]),
        tau_ext=tau_ext,
        residual=ri.r,
        tau_cmd=ri.tau,
        k_hat=stiffness_estimate(sc, s) if sc.reaction == "scheduled" else jnp.zeros_like(s.t),
        f_tip=ri.f_tip,
        f_tip_hat=world(f_tip_hat_b),
        split_ident=split_ident,
        sigma_task=singularity_measure(nominal, sc.gains, tool_m, s.lam, target, sc.options),
    )


def control_step(
    models: Models,
    sc: Scenario,
    s: LoopState,
    log: bool | jax.Array = True,
    otherwise: Trajectory | None = None,
    impl: str = "array",
) -> tuple[LoopState, Trajectory]:
    """One control period of `sc.dt` s (see the module docstring) for one arm.

    Returns (the `LoopState` at t + dt, the logged row: a `Trajectory` without the sample axis,
    the state at the period's start with this period's estimates). log: whether to compute the
    row, a Python bool or a traced boolean scalar; where it is false the step returns
    `otherwise` (None: zeros) as its row (see `logged_row`). impl: the kernels' implementation,
    "array" or "scalar" (`rcm_jax.core.kinematics.kinematics`)."""
    new, ri, passes = advance(models, sc, s, impl)
    passes = passes if isinstance(log, bool) else None  # a conditional recomputes them
    return new, logged_row(log, lambda: row(models, sc, s, ri, impl, passes), s, otherwise)


def batched_step(
    models_of: Callable[[Scenario], Models],
    batch: Scenario,
    s: LoopState,
    log: bool | jax.Array = True,
    otherwise: Trajectory | None = None,
    impl: str = "array",
    axis: int = 0,
) -> tuple[LoopState, Trajectory]:
    """`control_step` over a batch whose leaves (of `batch`, `s`, `otherwise` and of the returned
    state and row) carry the batch on `axis` (0, or -1: the batch axis last, each scalar of the
    scalar kernels one contiguous row of the batch). models_of(sc): one member's `Models`.

    The row's conditional stays outside the vmap: `lax.cond` under vmap moves its batched
    operands to axis 0, which for axis -1 would transpose the carried row in every step."""

    def vmapped(f):
        return jax.vmap(f, in_axes=axis, out_axes=axis)

    if isinstance(log, bool):  # no conditional: the row reads the step's passes
        return vmapped(lambda sc, s, o: control_step(models_of(sc), sc, s, log, o, impl))(
            batch, s, otherwise
        )
    new, ri, _ = vmapped(lambda sc, s: advance(models_of(sc), sc, s, impl))(batch, s)

    def rows():
        return vmapped(lambda sc, s, ri: row(models_of(sc), sc, s, ri, impl))(batch, s, ri)

    return new, logged_row(log, rows, s, otherwise, axis)
