"""The simulated arm and its two physics backends: rcm_jax's own forward dynamics (`model`) and
MuJoCo MJX on the MJCF (`mjx`), both semi-implicit Euler substeps with the unmodelled friction
integrated linearly-implicitly.

The controller and observer use the nominal parameters (default: the thesis table); the simulated
arm is the same arm with physically consistent inertias of the same joint-space dynamics (for the
table, the packaged MJCF's; see `rcm_jax.loop.arm.simulated_arm`) scaled by the scenario's
mismatch, plus unmodelled joint damping and Coulomb friction.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rcm_jax.core.dynamics import forward_dynamics
from rcm_jax.core.kinematics import forward_kinematics, impl_of, kinematics, rotate
from rcm_jax.core.params import ArmParams
from rcm_jax.core.small import mm
from rcm_jax.loop.scenario import Scenario

COULOMB_SMOOTHING = 0.01  # rad/s: Coulomb friction -c tanh(qd / 0.01), smooth for gradients


class Models(NamedTuple):
    """The arm models of a rollout: `nominal` (controller/observer) and `true` (simulated)."""

    nominal: ArmParams
    true: ArmParams
    mjx_model: Any = None  # mujoco.mjx.Model for backend 'mjx'


def simulated_params(nominal_consistent: ArmParams, sc: Scenario) -> ArmParams:
    """The simulated arm: consistent parameters with the scenario's mass/COM/inertia scalings."""
    p = nominal_consistent
    return p.replace(
        mass=p.mass * sc.mass_scale,
        com=p.com * sc.com_scale[:, None],
        inertia=p.inertia * sc.inertia_scale[:, None, None],
    )


def unmodelled_torque(sc: Scenario, qd) -> jax.Array:
    """(7,) N*m joint friction the controller's model does not know: viscous and smoothed
    Coulomb, `-D qd - c tanh(qd / 0.01)`."""
    return -sc.joint_damping * qd - sc.coulomb * jnp.tanh(qd / COULOMB_SMOOTHING)


def unmodelled_slope(sc: Scenario, qd) -> jax.Array:
    """-d(unmodelled torque)/d qd >= 0: (7,) N*m*s/rad, the friction's damping."""
    sech2 = 1.0 - jnp.tanh(qd / COULOMB_SMOOTHING) ** 2
    return sc.joint_damping + sc.coulomb * sech2 / COULOMB_SMOOTHING


def physics_model(models: Models, sc: Scenario, q, qd, tau, f_world, p_local, kin):
    """Semi-implicit Euler substeps with rcm_jax's forward dynamics (the `model` backend).

    Args: q (7,) rad, qd (7,) rad/s, tau (7,) N*m, f_world (3,) N at `p_local` (3,) m of DH
    frame 7; kin: the kinematics pass of `models.true` at q, which a single substep reads;
    several substeps each compute their own pass in one scan body (the first one written beside
    the scan made the batch-last program's compile several times slower).
    The unmodelled friction is integrated linearly-implicitly, `(B + h D) qdd = rhs` with D its
    damping: smoothed Coulomb friction on a wrist joint (B ~ 1e-3 kg*m^2) is far too stiff for an
    explicit step, whose linearisation (and so a gradient through it) then explodes.
    """
    h = sc.dt / sc.n_substeps
    f_base = rotate(models.true.T_world_base[:3, :3].T, f_world, kin)
    impl = impl_of(kin)

    def sub(q, qd, kin=None):
        kin = kinematics(models.true, q, impl) if kin is None else kin
        qdd = forward_dynamics(
            models.true,
            q,
            qd,
            tau + unmodelled_torque(sc, qd),
            f_base,
            link=7,
            point_local=p_local,
            implicit_damping=h * unmodelled_slope(sc, qd),
            kin=kin,
        )
        qd = qd + h * qdd
        return q + h * qd, qd

    if sc.n_substeps == 1:
        return sub(q, qd, kin)
    (q, qd), _ = jax.lax.scan(lambda c, _: (sub(*c), None), (q, qd), None, length=sc.n_substeps)
    return q, qd


@functools.lru_cache(maxsize=1)
def link_body_ids() -> tuple[int, ...]:
    """MuJoCo body ids of link1..link7 in the packaged MJCF (static ints; every MJCF that
    `mjcf_xml` writes has the same bodies in the same order)."""
    import mujoco

    from rcm_jax.loop.mjcf import load_model

    m = load_model()
    ids = tuple(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"link{i}") for i in range(1, 8))
    if min(ids) < 0:
        raise ValueError(f"the MJCF lacks a body link1..link7 (ids {ids})")
    return ids


def physics_mjx(models: Models, sc: Scenario, q, qd, tau, f_world, p_local, kin=None):
    """`mjx.step` substeps on the MJCF (the `mjx` backend); force via xfrc_applied on link 7.

    Arguments as `physics_model` (`kin` is accepted for the common signature and not used).
    Unmodelled friction is integrated linearly-implicitly, as in
    the `model` backend: its damping D(qd) becomes the substep's `dof_damping`, which MuJoCo's
    Euler integrator treats implicitly, `(M + h D) qacc = ...`, and qfrc_applied carries the
    friction torque plus D qd (cancelling the passive -D qd MuJoCo adds). Explicit friction made
    gradients explode.
    """
    from mujoco import mjx

    m = models.mjx_model
    body7 = link_body_ids()[6]
    true = models.true

    def sub(d):
        # world frame as MuJoCo's xfrc_applied wants it; MJX computes its own kinematics too, so
        # the caller's base-frame pass is not used here (its conversion would only add rounding)
        T7 = forward_kinematics(true, d.qpos, world=True)[7]
        p_app = mm(T7[:3, :3], p_local) + T7[:3, 3]
        com7 = mm(T7[:3, :3], true.com[6]) + T7[:3, 3]
        xfrc = (
            jnp.zeros_like(d.xfrc_applied)
            .at[body7]
            .set(jnp.concatenate([f_world, jnp.cross(p_app - com7, f_world)]))
        )
        slope = unmodelled_slope(sc, d.qvel)
        d = d.replace(
            ctrl=tau, qfrc_applied=unmodelled_torque(sc, d.qvel) + slope * d.qvel, xfrc_applied=xfrc
        )
        # the MJCF's own joint damping stays (MuJoCo applies it, passive and implicit)
        return mjx.step(m.replace(dof_damping=m.dof_damping + slope), d)

    # mjx.Data (1364 numbers here) is rebuilt from (q, qd) every control step rather than
    # carried: the constraint-free model keeps no other state between steps (no warm start, no
    # activations), and a small carry is what rematerialised gradients store per step.
    data = mjx.make_data(m).replace(qpos=q, qvel=qd)
    data, _ = jax.lax.scan(lambda d, _: (sub(d), None), data, None, length=sc.n_substeps)
    return data.qpos, data.qvel


PHYSICS = {"model": physics_model, "mjx": physics_mjx}


def mjx_model_for(sc: Scenario, base_model):
    """The MJX model with the scenario's mismatch and timestep applied (traced-leaf friendly)."""
    idx = np.asarray(link_body_ids())
    return base_model.replace(
        body_mass=base_model.body_mass.at[idx].multiply(sc.mass_scale),
        body_ipos=base_model.body_ipos.at[idx].multiply(sc.com_scale[:, None]),
        body_inertia=base_model.body_inertia.at[idx].multiply(sc.inertia_scale[:, None]),
        opt=base_model.opt.replace(timestep=jnp.asarray(sc.dt / sc.n_substeps)),
    )
