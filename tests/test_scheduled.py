"""The recommended loop of issue 36 (items 3 and 4): the scheduled admittance, its impedance
lock-in, the force estimate that fits a common scale error of the model, and the file
`sweeps/scenarios/rcm_under_force.toml`.

Oracles: a residual built from a known force and scale is split back exactly (x64); the
observer run without torque converges to the model's gravity torque at rest (against
`gravity_torque`, itself checked against Pinocchio in test_dynamics); the lock-in reads back
the impedance of synthetic signals with a physiological remainder; closed-loop rollouts at
both ends of the stiffness range (the fixed admittance's runaway beside the scheduled one)."""

from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rcm_jax.apps import force_study as fs
from rcm_jax.core import kinematics as kin_
from rcm_jax.core.dynamics import gravity_torque, momentum_and_derivative
from rcm_jax.core.kinematics import point_torque, tool_jacobians
from rcm_jax.core.observer import (
    force_at_rcm,
    model_torque_update,
    observer_init,
    scale_moments,
)
from rcm_jax.loop import sim, stability, step
from rcm_jax.loop.scenario import make_scenario, validate

ROOT = Path(__file__).resolve().parents[1]
RECOMMENDED = ROOT / "sweeps" / "scenarios" / "rcm_under_force.toml"
Q_CONV = fs.Q_CONV


@pytest.mark.parametrize("impl", ["array", "scalar"])
def test_a_residual_of_known_force_and_scale_is_split_back(params, rng, impl):
    q = jnp.asarray(Q_CONV)
    kin = kin_.kinematics(params, q, impl)
    lam = jnp.asarray(0.5)
    f = jnp.asarray(rng.normal(size=3) * 4.0)
    D = jnp.asarray(rng.normal(size=7) * 20.0)  # any model torque
    z = D + jnp.asarray(rng.normal(size=7))  # an instrument correlated with D
    beta = -0.2  # the arm 20 % heavier than the model: r carries (1 - s) D
    jac = tool_jacobians(kin_.kinematics(params, q, "array"))
    p_rcm = jac.p6 + lam * (jac.p7 - jac.p6)
    r = point_torque(kin_.kinematics(params, q, "array"), 7, p_rcm, f) + beta * D
    num, den = scale_moments(kin, lam, r, D, z)
    b = float(num / den)
    assert b == pytest.approx(beta, abs=1e-9)
    np.testing.assert_allclose(np.asarray(force_at_rcm(kin, lam, r - b * D)), f, atol=1e-9)
    # without the fit the scale reads as a force
    assert np.max(np.abs(np.asarray(force_at_rcm(kin, lam, r)) - np.asarray(f))) > 0.1


def test_the_torque_free_observer_converges_to_the_gravity_torque_at_rest(params):
    q = jnp.asarray(Q_CONV)
    zeros = jnp.zeros(7)
    m = momentum_and_derivative(params, q, zeros)
    state = observer_init(params, q, zeros)
    K0 = jnp.full(7, 100.0)
    for _ in range(200):  # 0.2 s, 20 time constants
        state = model_torque_update(params, K0, state, m, 1e-3)
    np.testing.assert_allclose(
        np.asarray(state.r), np.asarray(gravity_torque(params, q)), rtol=1e-9, atol=1e-9
    )


def _scheduled(dtype=np.float64, **reaction):
    doc = {"reaction": {"mode": "scheduled", **reaction}, "observer": {"K_0": [150.0] * 7}}
    return make_scenario(doc, dtype=dtype)


def test_the_lock_in_reads_back_the_impedance_beside_a_breathing_remainder():
    sc = _scheduled(dither_amp=1e-4, dither_hz=4.0, lockin_hz=0.6, stiffness_max=5000.0)
    k, d, a = 400.0, 5.0, 1e-4
    w = 2 * math.pi * 4.0
    Z = k + 1j * w * d
    lag = 1.0 / (1.0 + 1j * w / 150.0)  # the observer's first order at the probe
    state = step.init_state(fs_models(sc), sc)
    dt = sc.dt
    for n in range(6000):  # 6 s
        t = n * dt
        probe = a * np.exp(1j * w * t) * 0.8  # what the RCM point did at the probe
        breath = 0.01 * np.exp(1j * 2 * math.pi * 0.5 * t)  # 10 mm at 0.5 Hz, not followed
        p = probe + breath
        f = -(Z * probe) * lag - k * 0.2 * breath  # the estimate: lagged probe + a remainder
        s = state._replace(t=jnp.asarray(t))
        lock = step.lockin_update(
            sc, s, jnp.array([f.real, f.imag, 0.0]), jnp.array([p.real, p.imag, 0.0])
        )
        state = s._replace(lockin=lock)
    k_hat = float(step.stiffness_estimate(sc, state._replace(t=jnp.asarray(6.0))))
    # the remainder leaks by about (corner / distance)^4 of 10 mm against the 0.08 mm probe
    assert k_hat == pytest.approx(abs(Z), rel=0.1)
    # before the lock-in has settled the estimate sits at the stiffest tissue (the safe side)
    start = float(step.stiffness_estimate(sc, step.init_state(fs_models(sc), sc)))
    assert start == pytest.approx(5000.0, rel=1e-12)


def fs_models(sc):
    from rcm_jax.loop.arm import inputs_for, models_for

    batch = jax.tree_util.tree_map(lambda v: jnp.asarray(v)[None], sc)
    return models_for(*inputs_for(batch, None), sc)


def test_the_linearisation_freezes_the_estimate_at_its_converged_value():
    sc = make_scenario(
        {
            "reaction": {"mode": "scheduled", "dither_hz": 4.0},
            "contact": {"stiffness": 500.0, "damping": 10.0},
        },
        dtype=np.float64,
    )
    still = stability.static_case(sc)
    assert float(still.dither_amp) == 0.0 and float(still.lockin_hz) == 0.0
    w = 2 * math.pi * 4.0
    assert float(still.stiffness_max) == pytest.approx(math.hypot(500.0, w * 10.0))
    s = step.init_state(fs_models(still), still)
    assert float(step.stiffness_estimate(still, s._replace(t=jnp.asarray(3.0)))) == (
        pytest.approx(math.hypot(500.0, w * 10.0))
    )


def test_the_recommended_file_is_a_scenario_and_its_loop_is_the_study_row():
    from rcm_jax.loop.inputs import read_toml

    doc, _ = read_toml(RECOMMENDED, "recommended")
    cfg = validate(doc, str(RECOMMENDED))
    assert cfg["reaction"]["mode"] == "scheduled" and cfg["observer"]["fit_scale"] is True
    row = fs.row_doc("recommended", "loop", None, fs.load_recommended(RECOMMENDED))
    assert "contact" not in row and row["reaction"] == doc["reaction"]
    assert row["control"] == doc["control"] and row["torque"] == doc["torque"]
    # every key of the loop's tables carries a comment or a header comment in the file
    text = RECOMMENDED.read_text()
    for section in fs.LOOP_SECTIONS:
        for key in doc[section]:
            line = next(ln for ln in text.splitlines() if ln.startswith(f"{key} ="))
            assert "#" in line, f"{section}.{key} has no comment"


def _loop(overrides):
    base = fs.row_doc("recommended", "loop", None, fs.load_recommended(RECOMMENDED))
    base = fs._merge(base, {"timing": {"duration": 5.0}})
    return fs._merge(base, overrides)


MOTION = fs.ENVELOPE_MOTIONS["15 mm y, 0.5 Hz + 2 mm x, 1.2 Hz"]


def _contact(k, mass=1.0, mode="on"):
    contact = {"contact": {"stiffness": k, "damping": 5.0} | MOTION}
    mis = {"mismatch": {"mass_scale": [mass] * 7, "inertia_scale": [mass] * 7}}
    return contact, mis


PER_LINK = {
    "contact": {
        "stiffness": 1035.2,
        "damping": 12.2,
        "motion_amp": [0.00892, 0.00119, 0.0],
        "motion_hz": 0.1765,
        "motion2_amp": [-0.00029, 0.000725, 0.001423],
        "motion2_hz": 1.287,
    },
    "mismatch": {
        "mass_scale": [0.8159, 1.1207, 1.184, 1.1416, 0.8203, 0.9355, 0.9272],
        "inertia_scale": [0.8451, 1.0506, 1.119, 0.9255, 1.1451, 1.1189, 0.8517],
    },
}


@pytest.fixture(scope="module")
def ends():
    """The recommended loop at 50 N/m with a 20 % lighter arm and at 5000 N/m, with and
    without reaction; the fixed admittance (the scheduled gain at 50 N/m) at 5000 N/m; the
    recommended loop without the scale fit at 50 N/m with the lighter arm."""
    with jax.enable_x64(False):
        docs = {}
        for k, mass in ((50.0, 0.8), (5000.0, 1.0)):
            docs[f"on {k:g}"] = _loop(fs._merge(*_contact(k, mass)))
            off = fs._merge(*_contact(k, mass), fs.NO_REACTION)
            docs[f"off {k:g}"] = _loop(off)
        free = {"force": {"kind": "constant", "amplitude": 5.0, "t_on": 0.5}}
        docs["free"] = _loop(free)  # a tool force, no tissue: nothing to comply with
        # one draw of `rcm_jax.apps.force_draws` (seed 7, member 8): every link mis-modelled by
        # its own factor, stiff tissue; with the inertia error's limit and without it
        for name, m_e in (("per link", None), ("per link, m_e 0", 0.0)):
            over = fs._merge(PER_LINK, {} if m_e is None else {"reaction": {"inertia_error": m_e}})
            docs[name] = _loop(over)
        runs = fs._run(docs)
        fixed = {"reaction": {"mode": "admittance", "K_react": 50.0 / math.hypot(50, 125)}}
        runs |= {"fixed 5000": fs._run({"x": _loop(fs._merge(*_contact(5000.0), fixed))})["x"]}
        unfit = {"observer": {"fit_scale": False}}
        runs |= {"unfit 50": fs._run({"x": _loop(fs._merge(*_contact(50.0, 0.8), unfit))})["x"]}
    return runs


@pytest.mark.float32
@pytest.mark.parametrize("k", [50.0, 5000.0])
def test_the_recommended_loop_holds_at_both_ends_of_the_stiffness_range(ends, k):
    on, off = ends[f"on {k:g}"], ends[f"off {k:g}"]
    assert not fs.unstable(on)
    w = on["t"] >= fs.SETTLE
    distance = np.linalg.norm(on["p_rcm"][w] - on["trocar_true"][w], axis=1)
    if k > 1000:  # stiff tissue: every target of the issue
        assert fs.contact_ok(fs._contact_rms(off), fs._contact_rms(on))
        assert float(np.max(distance)) <= 1e-3
    else:  # soft tissue: the inertia error's limit leaves a slow crossover (3.2 /s at 50 N/m)
        assert fs._contact_rms(on) < 0.8 * fs._contact_rms(off)
        assert float(np.max(distance)) <= 15e-3
    # the estimate has left its start and lies within 25 % of the tissue's |Z| at 4 Hz
    z = math.hypot(k, 2 * math.pi * 4.0 * 5.0)
    assert float(np.median(on["k_hat"][w])) == pytest.approx(z, rel=0.25)


@pytest.mark.float32
def test_a_fixed_gain_that_holds_soft_tissue_runs_away_on_stiff_tissue(ends):
    assert fs.unstable(ends["fixed 5000"])


@pytest.mark.float32
def test_in_free_space_a_tool_force_moves_the_reference_no_further_than_its_bound(ends):
    ref = ends["free"]["trocar_ref"]
    reach = np.linalg.norm(ref - ref[0], axis=1)
    assert float(reach.max()) <= 0.04 + 1e-6  # reaction.max_offset of the file
    assert float(reach[-1]) > 0.03  # the admittance follows the tool's force: it cannot tell
    assert not fs.unstable(ends["free"])


@pytest.mark.float32
def test_without_the_scale_fit_a_lighter_arm_drags_the_reference_off(ends):
    assert fs.unstable(ends["unfit 50"]) and not fs.unstable(ends["on 50"])
    assert (
        np.max(np.abs(ends["unfit 50"]["trocar_ref"][-1] - ends["unfit 50"]["trocar_ref"][0]))
        > 0.02
    )


@pytest.mark.float32
def test_an_arm_mis_modelled_link_by_link_holds_only_with_the_inertia_error_limit(ends):
    assert fs.unstable(ends["per link, m_e 0"])
    held = ends["per link"]
    assert not fs.unstable(held)
    assert float(np.max(held["e_rcm"][held["t"] >= fs.SETTLE])) < 2e-3


def test_the_bandwidth_is_limited_to_half_the_resonance_against_the_inertia_error():
    sc = _scheduled(dither_amp=1e-4)
    for m_e, k in ((0.0, 50.0), (1.2, 50.0), (1.2, 5000.0), (0.3, 700.0)):
        dtype = sc.reaction_bandwidth.dtype
        s = sc.replace(inertia_error=jnp.asarray(m_e, dtype))
        got = float(step.robust_bandwidth(s, jnp.asarray(k, dtype)))
        bw = float(sc.reaction_bandwidth)
        want = bw if m_e == 0 else min(bw, 0.5 * math.sqrt(k / m_e))
        assert got == pytest.approx(want, rel=1e-6)


def test_the_force_study_refuses_a_bad_recommended_file_before_any_run(tmp_path):
    bad = tmp_path / "rec.toml"
    bad.write_text('[reaction]\nmode = "scheduled"\nbandwidth = -1.0\n')
    with pytest.raises(ValueError, match="reaction.bandwidth"):
        fs.run_study(tmp_path / "out", None, log=lambda _: None, recommended_path=bad)
    assert not (tmp_path / "out" / "study.md").exists()


def test_simulate_batch_of_the_recommended_file_logs_the_estimate():
    from rcm_jax.loop.inputs import read_toml

    doc, _ = read_toml(RECOMMENDED, "recommended")
    with jax.enable_x64(False):
        sc = make_scenario(fs._merge(doc, {"timing": {"duration": 0.1}}))
        traj = sim.simulate(sc)
    assert float(traj.k_hat[0]) == pytest.approx(5000.0, rel=1e-5)
    assert np.all(np.isfinite(np.asarray(traj.k_hat)))


@pytest.mark.float32
def test_the_schedule_has_a_finite_gradient_from_the_zero_start():
    sc = _scheduled(np.float32, dither_amp=1e-4)
    s = step.init_state(fs_models(sc), sc)

    def gain(lock, t):
        return step.scheduled_gain(sc, s._replace(lockin=lock, t=t))

    for t in (0.0, 3.0):
        g = jax.grad(gain)(jnp.zeros(step.LOCKIN_SIZE), jnp.asarray(t, jnp.float32))
        assert np.all(np.isfinite(np.asarray(g)))
