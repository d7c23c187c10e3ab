"""The trocar-frame RCM law and the measure of algorithmic singularity (`rcm_jax.core.trocar`,
`rcm_jax.core.rcm`): their rows against finite differences of the forward kinematics, the
measure against an SVD on an explicit null-space basis, the law's gradient against finite
differences, its agreement with the thesis's law where both are regular, and the experiment
through the world law's singularity (`rcm-jax singularity`)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import test_util as jtu

from rcm_jax.core import trocar
from rcm_jax.core.kinematics import kinematics, tool_jacobians
from rcm_jax.core.params import lwr4plus, thesis_scenario_table
from rcm_jax.core.rcm import ControlOptions, RCMTarget, rcm_control, singularity_measure
from rcm_jax.loop.kinematic_sim import simulate_kinematic, thesis_kinematic_scenario

WORLD, TROCAR = ControlOptions(), ControlOptions(formulation="trocar")


@pytest.fixture(scope="module")
def setting():
    """The thesis's arm, gains and targets in x64, and the world law's converged pose."""
    with jax.enable_x64(True):
        params = lwr4plus()
        ks = thesis_kinematic_scenario(params, thesis_scenario_table())
        lg = jax.jit(
            simulate_kinematic,
            static_argnames=("n_steps", "log_every", "options", "bound_lambda"),
        )(params, ks.gains, ks.q0, ks.lam0, ks.schedule, ks.dt, 1500, 1500)
        yield params, ks, np.asarray(lg.q[-1]), float(lg.lam[-1])


def _target(ks, lambda_d=0.5, gamma=None):
    tg = ks.schedule.target(0.0)
    return RCMTarget(
        tg.p_trocar,
        jnp.asarray(lambda_d),
        tg.gamma_d if gamma is None else jnp.asarray(gamma),
        tg.psi_d,
    )


def _shaft(params, q, p_trocar):
    """(foot point, unit axis, depth s) of the trocar on the shaft, from the forward kinematics."""
    tool = tool_jacobians(kinematics(params, q))
    d = tool.p7 - tool.p6
    u = d / jnp.linalg.norm(d)
    s = jnp.dot(u, p_trocar - tool.p6)
    return tool.p6 + s * u, u, s


def test_trocar_frame_is_a_rotation_with_z_along_the_desired_shaft():
    for g, psi in [(1.0, -2.3), (np.pi / 2, 0.4), (-0.3, 3.0)]:
        R = np.asarray(trocar.trocar_frame(jnp.asarray(g), jnp.asarray(psi)))
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
        d = np.array([np.cos(g) * np.cos(psi), np.cos(g) * np.sin(psi), np.sin(g)])
        np.testing.assert_allclose(R[:, 2], -d, atol=1e-14)


def test_rows_are_the_derivatives_of_the_shaft_geometry(setting, rng):
    """Lateral rows: the trocar's foot point's velocity on b1, b2; angle rows: L u x udot on
    b1, b2; depth row: ds/dq; each against central differences of the forward kinematics."""
    params, ks, q1, _ = setting
    target = _target(ks)
    L = float(params.tool_offset)
    for q in (q1, q1 + 0.2 * rng.standard_normal(7)):
        q = jnp.asarray(q)
        tool = tool_jacobians(kinematics(params, q))
        _, J, s = trocar.trocar_rows(params, tool, target)
        frame = trocar.trocar_frame(target.gamma_d, target.psi_d)
        _, u, _ = _shaft(params, q, target.p_trocar)
        b = np.asarray(trocar._transported(frame, u)).T
        dq = rng.standard_normal(7)
        h = 1e-6
        fp, up, sp = _shaft(params, q + h * dq, target.p_trocar)
        fm, um, sm = _shaft(params, q - h * dq, target.p_trocar)
        v_foot, udot, sdot = (
            np.asarray(a - c) / (2 * h) for a, c in ((fp, fm), (up, um), (sp, sm))
        )
        got = np.asarray(J) @ dq
        np.testing.assert_allclose(got[:2], b @ v_foot, atol=1e-8)
        np.testing.assert_allclose(got[2:4], L * b @ np.cross(np.asarray(u), udot), atol=1e-8)
        np.testing.assert_allclose(got[4], sdot, atol=1e-8)
        assert float(s) == pytest.approx(float(_shaft(params, q, target.p_trocar)[2]))


def _measure_by_svd(C, T):
    """sigma_min of T on null(C), from an orthonormal basis of null(C) (numpy SVD)."""
    _, sv, Vt = np.linalg.svd(C)
    N = Vt[np.sum(sv > 1e-12 * sv[0]) :].T
    return np.linalg.svd(T @ N, compute_uv=False).min()


@pytest.mark.parametrize("options", [WORLD, ControlOptions(weight_lambda=False), TROCAR])
def test_the_measure_is_the_restricted_smallest_singular_value(setting, rng, options):
    params, ks, q1, lam1 = setting
    target = _target(ks)
    for k in range(3):
        q = jnp.asarray(q1 + 0.3 * k * rng.standard_normal(7))
        lam = jnp.asarray(0.3 + 0.2 * k)
        tool = tool_jacobians(kinematics(params, q))
        got = float(singularity_measure(params, ks.gains, tool, lam, target, options))
        # the scalar pass (the batch-last rollout's log row): the same value, entry by entry
        scalar = kinematics(params, q, "scalar")
        got_scalar = float(singularity_measure(params, ks.gains, scalar, lam, target, options))
        np.testing.assert_allclose(got_scalar, got, rtol=1e-9)
        if options.formulation == "trocar":
            _, J, _ = trocar.trocar_rows(params, tool, target)
            C, T = np.asarray(J[:2]), np.asarray(J[2:])
        else:
            J6, J7 = np.asarray(tool.J6), np.asarray(tool.J7)
            d = np.asarray(tool.p7 - tool.p6)
            l = float(lam)
            C = np.hstack([J6 + l * (J7 - J6), d[:, None]])
            T = np.hstack([J6, np.zeros((3, 1))])
            if options.weight_lambda:  # lam in [0.1, 0.9]: its weight is 1
                assert 0.1 <= l <= 0.9
        assert got == pytest.approx(_measure_by_svd(C, T), rel=1e-7)


def test_the_world_law_is_singular_with_the_rcm_at_p6_and_the_trocar_law_is_not(setting):
    """At lam = 0 the world law's task rows [J6, 0] and RCM rows [J6, d] share their joint
    columns: on the RCM's null space the task keeps rank 1 of 3 (measure 0); the trocar law's
    rows at the same posture keep full rank."""
    params, ks, q1, _ = setting
    tool = tool_jacobians(kinematics(params, jnp.asarray(q1)))
    target = _target(ks, lambda_d=0.0)
    thesis = ControlOptions(weight_lambda=False)
    world = float(singularity_measure(params, ks.gains, tool, jnp.asarray(0.0), target, thesis))
    trocar_m = float(singularity_measure(params, ks.gains, tool, jnp.asarray(0.0), target, TROCAR))
    assert world < 1e-6
    assert trocar_m > 0.05
    # and the world law is regular at lam = 0.5 (the thesis's operating point)
    half = float(singularity_measure(params, ks.gains, tool, jnp.asarray(0.5), target, thesis))
    assert half > 0.05


def test_the_law_accepts_either_kinematics_pass(setting):
    params, ks, q1, lam1 = setting
    target = _target(ks, lambda_d=0.4)
    q = jnp.asarray(q1) + 0.01
    a, _ = rcm_control(params, ks.gains, q, lam1, target, TROCAR)
    b, _ = rcm_control(
        params, ks.gains, q, lam1, target, TROCAR, kin=kinematics(params, q, "scalar")
    )
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-13)
    assert float(jnp.max(jnp.abs(a))) > 1e-4  # the law acts on the insertion step


def test_the_law_and_the_measure_differentiate_as_finite_differences(setting, rng):
    """d xdot / d (q, K_t, K_rcm, damping) and d measure / d q of the trocar law, forward mode
    against central differences (x64)."""
    params, ks, q1, lam1 = setting
    target = _target(ks, lambda_d=0.4, gamma=0.9)
    q0 = jnp.asarray(q1 + 0.02 * rng.standard_normal(7))

    def law(q, K_t, K_rcm, damping):
        g = dataclasses.replace(ks.gains, K_t=K_t, K_rcm=K_rcm, damping=damping)
        return rcm_control(params, g, q, jnp.asarray(lam1), target, TROCAR)[0]

    args = (q0, ks.gains.K_t * 3.0, ks.gains.K_rcm * 2.0, jnp.asarray(0.01))
    jtu.check_grads(law, args, order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-5)

    def measure(q):
        tool = tool_jacobians(kinematics(params, q))
        return singularity_measure(params, ks.gains, tool, jnp.asarray(lam1), target, TROCAR)

    jtu.check_grads(measure, (q0,), order=1, modes=("rev",), atol=1e-6, rtol=1e-5)


def test_both_laws_agree_on_the_thesis_insertion_where_both_are_regular(setting):
    """From the converged pose, the thesis's insertion schedule (lambda_d 1 -> 0.8 -> 0.5): the
    two laws reach the same tool pose (the RCM point and lambda) and both hold the RCM."""
    params, ks, q1, lam1 = setting
    sch = dataclasses.replace(
        ks.schedule,
        times=jnp.asarray([0.0, 20.0, 40.0]),
        values=jnp.asarray([1.0, 0.8, 0.5]),
    )
    run = jax.jit(
        simulate_kinematic, static_argnames=("n_steps", "log_every", "options", "bound_lambda")
    )
    logs = [
        run(params, ks.gains, q1, lam1, sch, ks.dt, 3000, 500, options=o) for o in (WORLD, TROCAR)
    ]
    world, troc = (jax.tree_util.tree_map(np.asarray, lg) for lg in logs)
    for lg in (world, troc):
        assert np.max(lg.e_rcm[1:]) < 2e-3  # m, the insertion steps included
        assert lg.e_rcm[-1] < 1e-5
    np.testing.assert_allclose(troc.p_rcm[-1], world.p_rcm[-1], atol=1e-5)
    np.testing.assert_allclose(troc.lam[-1], world.lam[-1], atol=1e-4)
    assert np.all(troc.sigma_task > 0.05)
    # at lambda_d = 1 (t = 20 s, lam near 1) the weighted world law sits at its singularity:
    # lam's weight vanishes at the bound, and with the tip at the trocar P6 cannot slide along
    # the shaft
    assert world.sigma_task[1] < 1e-3 and np.all(world.sigma_task[2:] > 0.05)


@pytest.mark.float32
def test_the_singularity_experiment_shows_the_world_law_failing(tmp_path):
    """`rcm-jax singularity`: at full insertion the world law cannot turn the penetration angle
    (its measure is 0, the angle error the whole 20 deg turn) and leaves the wrist with a jump of
    the joint speeds; the trocar law turns with its ramp's lag, its measure stays above 0.05."""
    from rcm_jax.apps.singularity import run_singularity

    rows = {
        (r["law"], r["phase"].split(" (")[0]): r
        for r in run_singularity(tmp_path, log=lambda *_: None)
    }
    world, troc = "world (thesis), damped", "trocar frame"
    assert rows[world, "turn"]["angle error max (deg)"] > 19.0
    assert rows[world, "turn"]["measure min (m/rad)"] < 1e-6
    assert (
        rows[world, "withdraw"]["joint speed max (rad/s)"]
        > 4 * rows[troc, "withdraw"]["joint speed max (rad/s)"]
    )
    for phase in ("insert", "at the wrist", "turn", "withdraw"):
        r = rows[troc, phase]
        assert r["angle error max (deg)"] < 3.0
        assert r["measure min (m/rad)"] > 0.05
        assert r["shaft-trocar max (mm)"] < 0.01
    assert (tmp_path / "singularity.png").stat().st_size > 0
    assert (tmp_path / "table.md").read_text().count("trocar frame") == 4


@pytest.mark.float32
def test_the_trocar_law_runs_batched_on_both_backends():
    """Two members (constant 3 N and 1 N along y) of the measured-feedback loop with the
    trocar-frame law, 0.5 s, batched on the model backend and on MJX: the same motion, the RCM
    held, and the logged measure of both."""
    import rcm_jax
    from rcm_jax.apps.reproduce import converged_pose
    from rcm_jax.loop import sim

    def batch(backend):
        def one(amp):
            return rcm_jax.make_scenario(
                {
                    "task": {"q0": converged_pose(lwr4plus())},
                    "control": {"formulation": "trocar", "feedback": "measured"},
                    "force": {
                        "kind": "constant",
                        "amplitude": amp,
                        "direction": [0.0, 1.0, 0.0],
                        "t_on": 0.1,
                    },
                    "timing": {"duration": 0.5, "log_every": 10, "settle_time": 0.2},
                    "sim": {"backend": backend},
                }
            )

        return jax.tree_util.tree_map(
            np.asarray, sim.simulate_batch(sim.stack([one(3.0), one(1.0)]), warn=False)
        )

    model, mjx = batch("model"), batch("mjx")
    np.testing.assert_allclose(mjx.q, model.q, atol=1e-4)
    assert np.max(model.e_rcm) < 1e-2 and np.all(model.sigma_task > 0.05)
    np.testing.assert_allclose(mjx.sigma_task, model.sigma_task, rtol=1e-3)
