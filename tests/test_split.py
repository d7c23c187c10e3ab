"""Two-point force estimation and the tool-tip contact (`rcm_jax.core.split`,
`rcm_jax.core.profiles.TipContact`): a residual built from known forces is split back exactly
where identifiable, the identifiability's rank, the graceful limit with the tip at the incision,
gradients against finite differences, and in closed loop on both backends the true forces
against their estimates and the reaction that follows the incision while the tip presses."""

from __future__ import annotations

import copy
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import test_util as jtu

import rcm_jax
from rcm_jax.core.kinematics import kinematics, tool_jacobians
from rcm_jax.core.observer import force_at_rcm
from rcm_jax.core.params import lwr4plus
from rcm_jax.core.split import split_forces, split_system
from rcm_jax.loop import sim


@pytest.fixture(scope="module")
def arm():
    with jax.enable_x64(True):
        yield lwr4plus()


def _residual(kin, lam, f_c, f_t):
    tool = tool_jacobians(kin)
    J_c = tool.J6 + lam * (tool.J7 - tool.J6)
    return J_c.T @ f_c + tool.J7.T @ f_t


@pytest.mark.parametrize("lam", [0.2, 0.5, 0.8])
def test_a_residual_of_known_forces_is_split_back_exactly(arm, rng, lam):
    for _ in range(3):
        q = jnp.asarray(rcm_jax.Q_CONV) + 0.3 * rng.standard_normal(7)
        kin = kinematics(arm, q)
        _, b, u = split_system(kin, lam)
        f_c = jnp.asarray(rng.standard_normal(2)) @ b  # the incision's force is lateral
        f_t = jnp.asarray(rng.standard_normal(3))
        sp = split_forces(kin, lam, _residual(kin, lam, f_c, f_t))
        np.testing.assert_allclose(np.asarray(sp.f_incision), np.asarray(f_c), atol=1e-9)
        np.testing.assert_allclose(np.asarray(sp.f_tip), np.asarray(f_t), atol=1e-9)
        # weights change nothing where the data are exact
        w = jnp.asarray(rng.uniform(0.5, 2.0, 7))
        sw = split_forces(kin, lam, _residual(kin, lam, f_c, f_t), weights=w)
        np.testing.assert_allclose(np.asarray(sw.f_tip), np.asarray(f_t), atol=1e-9)


def test_the_identifiability_rank(arm):
    """Five unknowns: rank 5 with the tip beyond the incision, 3 with the tip at it (the lateral
    columns of the two points coincide); the identifiability falls to 0 with the lever."""
    kin = kinematics(arm, jnp.asarray(rcm_jax.Q_CONV))
    ranks, idents = [], []
    for lam in (0.3, 0.9, 1.0):
        A, _, _ = split_system(kin, lam)
        ranks.append(int(np.linalg.matrix_rank(np.asarray(A), tol=1e-10)))
        idents.append(float(split_forces(kin, lam, jnp.zeros(7)).identifiability))
    assert ranks == [5, 5, 3]
    assert idents[0] > idents[1] > 0.01 > 1e-6 > idents[2]


def test_with_the_tip_at_the_incision_the_split_gives_the_single_point_estimate(arm, rng):
    """Graceful: at lam = 1 the tip's lateral part is damped to zero and the whole force is the
    incision's (the lateral part) and the tip's axial sum, the single-point estimate's force."""
    kin = kinematics(arm, jnp.asarray(rcm_jax.Q_CONV) + 0.1)
    f = jnp.asarray(rng.standard_normal(3))
    r = _residual(kin, 1.0, f, jnp.zeros(3))
    sp = split_forces(kin, 1.0, r)
    single = force_at_rcm(kin, 1.0, r)
    np.testing.assert_allclose(np.asarray(sp.f_incision + sp.f_tip), np.asarray(single), atol=1e-7)
    _, b, _ = split_system(kin, 1.0)
    assert float(jnp.max(jnp.abs(b @ sp.f_tip))) < 1e-7


def test_the_split_differentiates_as_finite_differences(arm, rng):
    q0 = jnp.asarray(rcm_jax.Q_CONV) + 0.1 * rng.standard_normal(7)
    r0 = jnp.asarray(rng.standard_normal(7))

    def f(q, r, lam):
        sp = split_forces(kinematics(arm, q), lam, r)
        return jnp.concatenate([sp.f_incision, sp.f_tip, sp.identifiability[None]])

    jtu.check_grads(f, (q0, r0, jnp.asarray(0.5)), order=1, modes=("fwd", "rev"), atol=1e-6)


# the estimation case of issue 38: the incision breathes (5 mm at 0.25 Hz and 1 mm at 1.2 Hz)
# against tissue of 300 N/m, and from t = 1 s a 2 N tip contact presses (500 N/m, 4 mm)
SCENARIO = {
    "control": {"feedback": "measured", "K_rcm": [20.0] * 3, "K_t": [20.0] * 3},
    "observer": {"K_0": [50.0] * 7, "split": True},
    "torque": {"compensation": "residual", "K_comp": 0.5},
    "contact": {
        "stiffness": 300.0,
        "damping": 5.0,
        "motion_amp": [0.005, 0.0, 0.0],
        "motion2_amp": [0.0, 0.001, 0.0],
        "motion2_hz": 1.2,
    },
    "tip": {
        "enabled": True,
        "stiffness": 500.0,
        "damping": 2.0,
        "offset": [0.0, 0.0, 0.004],
        "t_on": 1.0,
    },
    "timing": {"duration": 5.0, "log_every": 10, "settle_time": 2.0},
}


def _scenario(backend, reaction, split=True, scale=None):
    """scale: the arm's links all `scale` times the model's, the observer fitting that common
    scale (`observer.fit_scale`); None: the exact arm, no fit."""
    from rcm_jax.apps.reproduce import converged_pose

    cfg = copy.deepcopy(SCENARIO)
    cfg["task"] = {"q0": converged_pose(lwr4plus())}
    cfg["sim"] = {"backend": backend}
    cfg["observer"]["split"] = split
    cfg["reaction"] = {"mode": reaction, "K_react": 0.1}
    if scale is not None:
        cfg["observer"]["fit_scale"] = True
        cfg["mismatch"] = {"mass_scale": [scale] * 7, "inertia_scale": [scale] * 7}
    return rcm_jax.make_scenario(cfg)


def _rms_rel(est, true, w):
    return float(
        np.sqrt(np.mean(np.sum((est[w] - true[w]) ** 2, -1)) / np.mean(np.sum(true[w] ** 2, -1)))
    )


def _incision_error_max(tr, m=0):
    w = tr.t[m] >= 2.0
    return float(np.max(np.linalg.norm(tr.trocar_true[m][w] - tr.p_rcm[m][w], axis=-1)))


def _batch(backend, reaction, split, scale=None):
    """Two members: the tip pressing 2 N and 1 N."""
    sc = _scenario(backend, reaction, split, scale)
    half = dataclasses.replace(sc.tip, offset=sc.tip.offset * 0.5)
    return jax.tree_util.tree_map(
        np.asarray, sim.simulate_batch(sim.stack([sc, sc.replace(tip=half)]))
    )


@pytest.mark.float32
def test_in_closed_loop_the_tip_and_incision_forces_are_estimated_and_held():
    """Batched, no noise, from 1 s after the onset: each force within 5 % RMS of the
    simulation's true one with the reaction off; with the admittance reacting to the incision's
    part only, the RCM point stays within 1 mm of the moving incision, where the single-point
    estimate lets the tip's force drag it several mm."""
    tr = _batch("model", "off", True)
    for m in range(2):
        w = tr.t[m] >= 2.0
        assert np.mean(np.linalg.norm(tr.f_tip[m][w], axis=-1)) > 0.8 * (2.0 - m)
        assert _rms_rel(tr.f_tip_hat[m], tr.f_tip[m], w) < 0.05
        assert _rms_rel(tr.f_hat[m], tr.f_ext[m], w) < 0.05
        assert np.min(tr.split_ident[m][w]) > 0.05
    held = _batch("model", "admittance", True)
    assert _incision_error_max(held) < 1e-3
    assert _incision_error_max(_batch("model", "admittance", False)) > 2e-3
    # MJX, the same loop: the tip contact applied by MuJoCo's physics, the same estimates
    mjx = _batch("mjx", "admittance", True)
    assert _incision_error_max(mjx) < 1e-3
    for m in range(2):
        w = mjx.t[m] >= 2.0
        assert _rms_rel(mjx.f_tip_hat[m], mjx.f_tip[m], w) < 0.05
        np.testing.assert_allclose(mjx.q[m], held.q[m], atol=1e-4)


@pytest.mark.float32
def test_the_scale_fit_reads_what_neither_force_explains():
    """With `observer.fit_scale` and the arm 10 % heavier than its model, the split still gives
    both forces within 5 % RMS: the fit reads the residual that the two forces leave (a tip
    force's moment about the incision lies outside the single-point Jacobian's range; a fit
    against that range reads it as a scale error and fails both bounds)."""
    tr = _batch("model", "off", True, scale=1.1)
    for m in range(2):
        w = tr.t[m] >= 2.0
        assert _rms_rel(tr.f_tip_hat[m], tr.f_tip[m], w) < 0.05
        assert _rms_rel(tr.f_hat[m], tr.f_ext[m], w) < 0.05
