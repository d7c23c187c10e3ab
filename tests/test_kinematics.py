"""Forward kinematics and geometric Jacobians against Pinocchio, MuJoCo C, autodiff and finite
differences. Pinocchio's chain is built from the DH table in conftest (independent of rcm_jax's
FK); MuJoCo runs on the committed MJCF, whose bodies sit at the DH frames (body k+1 = frame k)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pinocchio as pin
import pytest
from conftest import pinocchio_model, random_states

import rcm_jax
from rcm_jax.loop.mjcf import load_model

N_STATES = 16

# Batched, jitted versions (one compile per dtype, shared by the tests of this module).
_fk = jax.jit(jax.vmap(rcm_jax.forward_kinematics, in_axes=(None, 0, None)), static_argnums=2)
_p6p7 = jax.jit(jax.vmap(rcm_jax.p6_p7, in_axes=(None, 0, None)), static_argnums=2)
_jac = jax.jit(
    jax.vmap(rcm_jax.geometric_jacobian, in_axes=(None, 0, None, None, None)),
    static_argnums=(2, 4),
)

# Geometry round-off: a 7-link chain of ~1 m with float64 trigonometry is exact to ~1e-15 m;
# 1e-12 leaves room for the different operation order of each library.
TOL_POS = 1e-12


@pytest.fixture(scope="module")
def mj_model():
    return load_model()


def _mj_data(model, q):
    data = mujoco.MjData(model)
    data.qpos[:] = q
    mujoco.mj_forward(model, data)
    return data


def _states(rng, params, n=N_STATES):
    return random_states(rng, params, n)[0]


def _tool_tip_local(params):
    return jnp.array([0.0, 0.0, 1.0]) * params.tool_offset


# --------------------------------------------------------------------------- forward kinematics


def test_fk_frames_match_pinocchio(params, rng):
    q = _states(rng, params)
    frames = np.asarray(_fk(params, q, False))
    model = pinocchio_model(params)
    data = model.createData()
    fids = [model.getFrameId(f"dh{i}") for i in range(1, 8)]
    for k in range(len(q)):
        pin.forwardKinematics(model, data, q[k])
        pin.updateFramePlacements(model, data)
        np.testing.assert_allclose(frames[k, 0], np.eye(4), atol=0)  # frame 0 is the base
        for i, fid in enumerate(fids, start=1):
            np.testing.assert_allclose(frames[k, i], data.oMf[fid].homogeneous, atol=TOL_POS)


def test_fk_world_frames_match_mujoco_bodies(params, rng, mj_model):
    q = _states(rng, params)
    frames = np.asarray(_fk(params, q, True))
    for k in range(len(q)):
        data = _mj_data(mj_model, q[k])
        for i in range(8):  # body i+1 is frame i (body 1 = base = frame 0)
            np.testing.assert_allclose(frames[k, i, :3, 3], data.xpos[i + 1], atol=TOL_POS)
            # MJCF quaternions are written with 16-17 significant digits: ~1e-15 rotation error.
            np.testing.assert_allclose(
                frames[k, i, :3, :3], data.xmat[i + 1].reshape(3, 3), atol=TOL_POS
            )


def test_p6_p7_match_mujoco_sites(params, rng, mj_model):
    q = _states(rng, params)
    p6, p7 = (np.asarray(x) for x in _p6p7(params, q, True))
    sid6 = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, "p6")
    sid7 = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, "tool_tip")
    for k in range(len(q)):
        data = _mj_data(mj_model, q[k])
        np.testing.assert_allclose(p6[k], data.site_xpos[sid6], atol=TOL_POS)
        np.testing.assert_allclose(p7[k], data.site_xpos[sid7], atol=TOL_POS)


def test_p6_p7_match_pinocchio_and_tool_offset(params, rng):
    q = _states(rng, params)
    p6, p7 = (np.asarray(x) for x in _p6p7(params, q, False))
    model = pinocchio_model(params)
    data = model.createData()
    fid = model.getFrameId("dh7")
    for k in range(len(q)):
        pin.forwardKinematics(model, data, q[k])
        pin.updateFramePlacements(model, data)
        T7 = data.oMf[fid].homogeneous
        np.testing.assert_allclose(p6[k], T7[:3, 3], atol=TOL_POS)
        np.testing.assert_allclose(p7[k], T7[:3, 3] + (0.078 + 0.23) * T7[:3, 2], atol=TOL_POS)


def test_straight_up_pose_q0(params):
    """q = 0: the arm points straight up; P6 at base height d3 + d5 = 0.79 m, P7 0.308 m above,
    and in the world frame the base sits 0.3105 m up (eq. 5.8), so P6_z = 1.1005 m."""
    p6, p7 = rcm_jax.p6_p7(params, jnp.zeros(7))
    np.testing.assert_allclose(p6, [0, 0, 0.79], atol=1e-15)
    np.testing.assert_allclose(p7, [0, 0, 0.79 + 0.308], atol=1e-15)
    p6w, p7w = rcm_jax.p6_p7(params, jnp.zeros(7), world=True)
    np.testing.assert_allclose(p6w, [-0.0000807, 0.0001082, 1.1005], atol=1e-15)
    np.testing.assert_allclose(p7w, [-0.0000807, 0.0001082, 1.1005 + 0.308], atol=1e-15)


# --------------------------------------------------------------------------- Jacobians vs oracles


def test_tool_tip_jacobian_matches_mujoco_jac_site(params, rng, mj_model):
    q = _states(rng, params)
    J = np.asarray(_jac(params, q, 7, _tool_tip_local(params), True))
    sid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, "tool_tip")
    jacp, jacr = np.zeros((3, 7)), np.zeros((3, 7))
    for k in range(len(q)):
        data = _mj_data(mj_model, q[k])
        mujoco.mj_jacSite(mj_model, data, jacp, jacr, sid)
        np.testing.assert_allclose(J[k, :3], jacp, atol=TOL_POS)
        np.testing.assert_allclose(J[k, 3:], jacr, atol=TOL_POS)


def test_link6_origin_and_link4_point_jacobians_match_mujoco_jac(params, rng, mj_model):
    q = _states(rng, params)
    point4 = rng.uniform(-0.1, 0.1, 3)  # a point fixed to link 4, in DH frame 4
    J6 = np.asarray(_jac(params, q, 6, None, True))
    J4 = np.asarray(_jac(params, q, 4, jnp.asarray(point4), True))
    jacp, jacr = np.zeros((3, 7)), np.zeros((3, 7))
    for k in range(len(q)):
        data = _mj_data(mj_model, q[k])
        mujoco.mj_jac(mj_model, data, jacp, jacr, data.xpos[7], 7)  # body 7 = link 6
        np.testing.assert_allclose(J6[k], np.vstack([jacp, jacr]), atol=TOL_POS)
        R4, o4 = data.xmat[5].reshape(3, 3), data.xpos[5]  # body 5 = link 4
        mujoco.mj_jac(mj_model, data, jacp, jacr, R4 @ point4 + o4, 5)
        np.testing.assert_allclose(J4[k], np.vstack([jacp, jacr]), atol=TOL_POS)


def test_jacobians_match_pinocchio_local_world_aligned(params, rng):
    q = _states(rng, params)
    point4 = rng.uniform(-0.1, 0.1, 3)
    model = pinocchio_model(params)
    # Extra operational frames at the tool tip (link 7) and at point4 of link 4.
    for name, link, p in (("tip", 7, _tool_tip_local(params)), ("pt4", 4, point4)):
        parent = model.frames[model.getFrameId(f"dh{link}")]
        placement = parent.placement * pin.SE3(np.eye(3), np.asarray(p, np.float64))
        model.addFrame(pin.Frame(name, parent.parentJoint, 0, placement, pin.FrameType.OP_FRAME))
    data = model.createData()
    cases = {
        "tip": _jac(params, q, 7, _tool_tip_local(params), False),
        "dh6": _jac(params, q, 6, None, False),
        "pt4": _jac(params, q, 4, jnp.asarray(point4), False),
    }
    for name, J in cases.items():
        fid = model.getFrameId(name)
        for k in range(len(q)):
            J_pin = pin.computeFrameJacobian(
                model, data, q[k], fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
            )
            np.testing.assert_allclose(np.asarray(J[k]), J_pin, atol=TOL_POS, err_msg=name)


def _vee(S):
    return jnp.array([S[2, 1], S[0, 2], S[1, 0]])


@pytest.mark.parametrize("link", [2, 4, 7])
def test_jacobian_equals_autodiff_of_pose(params, rng, link):
    """Linear part = d(point)/dq by jacfwd; angular part = vee(dR/dq_j R^T): an analytic check
    free of finite differences (agreement to round-off)."""
    q = jnp.asarray(_states(rng, params, 1)[0])
    p_local = jnp.asarray(rng.uniform(-0.2, 0.2, 3))

    def pose(x):
        T = rcm_jax.forward_kinematics(params, x)[link]
        return T[:3, :3] @ p_local + T[:3, 3], T[:3, :3]

    J = rcm_jax.geometric_jacobian(params, q, link=link, point_local=p_local)
    dp, dR = jax.jacfwd(pose)(q)  # (3, 7), (3, 3, 7)
    R = pose(q)[1]
    omega = jnp.stack([_vee(dR[:, :, j] @ R.T) for j in range(7)], axis=1)
    np.testing.assert_allclose(J[:3], dp, atol=1e-13)
    np.testing.assert_allclose(J[3:], omega, atol=1e-13)
    assert np.all(np.asarray(J[:, link:]) == 0)  # joints beyond the link do not move it


def test_tool_tip_jacobian_equals_central_differences(params, rng):
    q = _states(rng, params, 1)[0]
    h = 1e-6
    J7 = np.asarray(rcm_jax.p6_p7_jacobians(params, q)[3])
    fd = np.stack(
        [
            (
                np.asarray(rcm_jax.p6_p7(params, q + h * e)[1])
                - np.asarray(rcm_jax.p6_p7(params, q - h * e)[1])
            )
            / (2 * h)
            for e in np.eye(7)
        ],
        axis=1,
    )
    # Central differences: truncation ~h^2 |p'''| ~ 1e-12, round-off ~1e-16/h ~ 1e-10.
    np.testing.assert_allclose(J7, fd, atol=1e-8)


def test_p6_p7_jacobians_consistent_and_j6_last_column_zero(params, rng):
    q = jnp.asarray(_states(rng, params, 1)[0])
    p6, p7, J6, J7 = rcm_jax.p6_p7_jacobians(params, q)
    # P6 lies on the axis of joint 7 (origin o6, axis z6): J6's last column is exactly zero
    # (eq. 3.15), by the link mask, not by round-off.
    assert np.all(np.asarray(J6[:, 6]) == 0.0)
    assert np.any(np.asarray(J6[:, :6]) != 0.0)
    np.testing.assert_allclose(J6, rcm_jax.geometric_jacobian(params, q, link=6)[:3], atol=1e-15)
    tip = rcm_jax.geometric_jacobian(params, q, link=7, point_local=_tool_tip_local(params))
    np.testing.assert_allclose(J7, tip[:3], atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(p7 - p6)), 0.308, rtol=1e-14)


def test_world_jacobian_is_rotated_base_jacobian(params, rng):
    q = _states(rng, params)
    p_local = jnp.asarray(rng.uniform(-0.2, 0.2, 3))
    Jb = np.asarray(_jac(params, q, 5, p_local, False))
    Jw = np.asarray(_jac(params, q, 5, p_local, True))
    R = np.asarray(params.T_world_base)[:3, :3]
    np.testing.assert_allclose(Jw[:, :3], np.einsum("ab,kbj->kaj", R, Jb[:, :3]), atol=1e-15)
    np.testing.assert_allclose(Jw[:, 3:], np.einsum("ab,kbj->kaj", R, Jb[:, 3:]), atol=1e-15)


# --------------------------------------------------------------------------- validation, batching


@pytest.mark.parametrize(
    "fn",
    [
        rcm_jax.forward_kinematics,
        rcm_jax.geometric_jacobian,
        rcm_jax.p6_p7,
        rcm_jax.p6_p7_jacobians,
    ],
)
def test_wrong_q_shape_raises_naming_q(params, fn):
    with pytest.raises(ValueError, match=r"^q: expected shape \(7,\)"):
        fn(params, jnp.zeros(6))


def test_bad_link_and_point_raise(params):
    with pytest.raises(ValueError, match="link"):
        rcm_jax.geometric_jacobian(params, jnp.zeros(7), link=0)
    with pytest.raises(ValueError, match="point_local"):
        rcm_jax.geometric_jacobian(params, jnp.zeros(7), link=3, point_local=jnp.zeros(2))


def test_vmap_equals_one_by_one(params, rng):
    q = _states(rng, params, 8)
    p_local = jnp.array([0.01, -0.02, 0.05])
    frames = _fk(params, q, True)
    J = _jac(params, q, 7, p_local, False)
    for k in range(len(q)):
        one = rcm_jax.forward_kinematics(params, q[k], world=True)
        np.testing.assert_allclose(frames[k], one, atol=1e-15)  # same ops, batched
        Jk = rcm_jax.geometric_jacobian(params, q[k], link=7, point_local=p_local)
        np.testing.assert_allclose(J[k], Jk, atol=1e-15)


@pytest.mark.float32
def test_float32_agrees_with_x64(rng):
    q = rng.uniform(-2.0, 2.0, (N_STATES, 7))
    p32 = rcm_jax.lwr4plus()
    assert p32.a.dtype == jnp.float32
    frames32 = np.asarray(_fk(p32, jnp.asarray(q, jnp.float32), True))
    J32 = np.asarray(_jac(p32, jnp.asarray(q, jnp.float32), 7, _tool_tip_local(p32), True))
    assert frames32.dtype == np.float32
    with jax.enable_x64(True):
        p64 = rcm_jax.lwr4plus()
        frames64 = np.asarray(_fk(p64, jnp.asarray(q), True))
        J64 = np.asarray(_jac(p64, jnp.asarray(q), 7, _tool_tip_local(p64), True))
    # float32 eps 6e-8 over 7 chained transforms of ~1 m: ~1e-6 m at worst; 1e-5 m is the
    # accuracy users of the float32 default are promised.
    np.testing.assert_allclose(frames32, frames64, atol=1e-5)
    np.testing.assert_allclose(J32, J64, atol=1e-5)
