"""The public API that a JAX user imports (issue 16): what `help(rcm_jax)` lists, type hints and
docstrings with shapes and units, and option objects that work under `jax.jit` both as static
arguments and as pytrees whose fields are all static.

The names and the array arguments are spelled out here, not read from `rcm_jax.__all__` or the
signatures, so a name that leaves the API, an array argument without `ArrayLike`, or a docstring
that stops naming an argument's shape fails.
"""

from __future__ import annotations

import dataclasses
import inspect
import re
import subprocess
import sys
import typing

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.typing import ArrayLike

import rcm_jax
from rcm_jax.apps.tuning.loss import LossTerms, LossWeights

# The names issue 16 asks `rcm_jax` to export, beside the RCM law they feed.
REQUIRED_CLASSES = (
    "ObserverState",
    "ForceProfile",
    "TrocarContact",
    "Scenario",
    "Trajectory",
    "Metrics",
    "ControlOptions",
)
REQUIRED_FUNCTIONS = (
    "observer_init",
    "observer_update",
    "force_from_residual",
    "force_at",
    "no_force",
    "constant",
    "square",
    "sine",
    "breathing_heartbeat",
    "ramp",
    "no_contact",
    "contact_force",
    "make_scenario",
    "load_scenario",
    "simulate",
    "simulate_batch",
    "rollout",
    "trajectory_metrics",
    "batch_metrics",
    "rcm_control",
)

# Exported function -> (its array arguments, annotated ArrayLike and named in the docstring with
# their shape; text the docstring gives for the result: its shape and unit, or its pytree class).
SIGNATURES = {
    # observer
    "observer_init": (("q0", "qd0"), "ObserverState"),
    "observer_update": (("K0", "q", "qd", "tau", "dt", "B", "n"), "ObserverState"),
    "force_from_residual": (("J_c", "r"), "(k,)"),
    # force profiles and trocar contact
    "force_at": (("t",), "(3,) N"),
    "no_force": ((), "ForceProfile"),
    "constant": (("amplitude", "t_on"), "ForceProfile"),
    "square": (("amplitude", "hz", "t_on"), "ForceProfile"),
    "sine": (("amplitude", "hz", "t_on"), "ForceProfile"),
    "breathing_heartbeat": (
        ("breathing_amp", "breathing_hz", "heartbeat_amp", "heartbeat_hz", "t_on"),
        "ForceProfile",
    ),
    "ramp": (("rate", "duration", "t_on"), "ForceProfile"),
    "no_contact": (("p_inc0",), "TrocarContact"),
    "contact_force": (("t", "p6", "p7", "v6", "v7"), "(3,) N"),
    # closed loop and metrics
    "make_scenario": ((), "Scenario"),
    "load_scenario": ((), "Scenario"),
    "rollout": ((), "Trajectory"),
    "trajectory_metrics": (("q_min", "q_max"), "Metrics"),
    "batch_metrics": (("q_min", "q_max"), "Metrics"),
    # RCM law
    "rcm_control": (("q", "lam"), "(8,)"),
    "rcm_point": (("p6", "p7", "lam"), "(3,) m"),
    "rcm_jacobian": (("p6", "p7", "J6", "J7", "lam"), "(3, 8)"),
    "rcm_point_of": (("q", "lam"), "(3,) m"),
    "rcm_jacobian_of": (("q", "lam"), "(3, 8)"),
    "penetration_angle": (("p6", "p_rcm"), "() rad"),
    "p6_target": (("p_trocar", "lambda_d", "tool_offset", "gamma", "psi"), "(3,) m"),
    "scheduled_value": (("times", "values", "t"), "()"),
    "pinv_dls": (("J", "damping", "weights"), "(n, k)"),
    "pinv_exact": (("J", "weights"), "(n, k)"),
    "joint_range_cost": (("q", "q_min", "q_max"), "() dimensionless"),
    "thesis_gains": ((), "1/s"),
    # kinematics
    "dh_transform": (("a", "alpha", "d", "theta"), "(4, 4)"),
    "forward_kinematics": (("q",), "(8, 4, 4)"),
    "world_to_base": (("p_world",), "(3,) m, base"),
    "base_to_world": (("p_base",), "(3,) m, world"),
    "azimuth_world_to_base": (("psi_world",), "() rad, base"),
    "p6_p7": (("q",), "(3,) m"),
    "p6_p7_jacobians": (("q",), "(3, 7) m/rad"),
    "geometric_jacobian": (("q", "point_local"), "(6, 7)"),
    "tool_jacobians": ((), "(3, 7) m/rad"),
    # dynamics
    "rnea": (("q", "qd", "qdd", "gravity"), "(7,) N*m"),
    "gravity_torque": (("q", "gravity"), "(7,) N*m"),
    "coriolis_torque": (("q", "qd"), "(7,) N*m"),
    "mass_matrix_ne": (("q",), "(7, 7) kg*m^2"),
    "crba": (("q",), "(7, 7) kg*m^2"),
    "mass_matrix_and_derivative": (("q", "qd"), "MassMatrixPass"),
    "mass_matrix_dot_qd": (("q", "qd"), "(7,) N*m"),
    "mass_times": (("q", "v"), "(7,)"),
    "momentum_and_derivative": (("q", "qd"), "MomentumPass"),
    "coriolis_matrix": (("q", "qd"), "(7, 7) kg*m^2/s"),
    "beta": (("q", "qd"), "(7,) N*m"),
    "forward_dynamics": (
        ("q", "qd", "tau", "f_ext", "point_local", "gravity", "implicit_damping"),
        "(7,) rad/s^2",
    ),
    # parameters
    "load_params": ((), "ArmParams"),
    "lwr4plus": ((), "ArmParams"),
    "inertia_consistency": ((), "kg*m^2"),
    "require_consistent": ((), "ValueError"),
}
# The closed loop's entry points in rcm_jax.loop.sim, tested apart (another module's docstrings).
SIM_SIGNATURES = {
    "simulate": ((), "Trajectory"),
    "simulate_batch": ((), "Trajectory"),
}
_SHAPE = r"\((?:\)|[\w]+(?:, ?\w+)*,?\))"  # (), (7,), (3, 8), (S, 7), (k,)


def _documents_shape(doc: str, name: str) -> bool:
    """True when `doc` names `name` followed by a shape, as in "q: (7,) rad", "p6, p7: (3,) m",
    "`point_local` (3,) m" or "K_0 (7,) 1/s"."""
    pattern = rf"(?<![\w.`])`?{re.escape(name)}`?(?:, `?\w+`?)*:? {_SHAPE}"
    return re.search(pattern, doc) is not None


def _is_array_like(hint) -> bool:
    """`ArrayLike` or `ArrayLike | None` (not a wider union such as `str | ArrayLike`)."""
    members = set(typing.get_args(hint)) - {type(None)}
    return hint == ArrayLike or members == set(typing.get_args(ArrayLike))


def test_help_lists_the_required_names():
    # a fresh process, as `python -c "import rcm_jax; help(rcm_jax)"`: the lazily loaded names
    # (closed loop, metrics) must appear without anything imported before
    code = "import pydoc, rcm_jax; print(pydoc.render_doc(rcm_jax, renderer=pydoc.plaintext))"
    text = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    ).stdout
    missing = [n for n in REQUIRED_CLASSES if not re.search(rf"^    class {n}\b", text, re.M)]
    missing += [n for n in REQUIRED_FUNCTIONS if not re.search(rf"^    {n}\(", text, re.M)]
    assert not missing, f"help(rcm_jax) does not list {missing}"
    # and with each name its docstring (the first line of it)
    for name in REQUIRED_CLASSES + REQUIRED_FUNCTIONS:
        first = inspect.getdoc(getattr(rcm_jax, name)).splitlines()[0]
        assert first in text, f"help(rcm_jax) does not show the docstring of {name}"


def _check_signature(name: str, array_params: tuple[str, ...], result: str):
    fn = getattr(rcm_jax, name)
    hints = typing.get_type_hints(fn)
    sig = inspect.signature(fn)
    unannotated = [p for p in sig.parameters if p not in hints]
    assert not unannotated, f"{name}: arguments without a type hint: {unannotated}"
    assert "return" in hints, f"{name}: no return type hint"
    annotated = {p for p in sig.parameters if _is_array_like(hints[p])}
    assert annotated == set(array_params), (
        f"{name}: arguments annotated ArrayLike {sorted(annotated)}, expected {list(array_params)}"
    )
    doc = inspect.getdoc(fn) or ""
    undocumented = [p for p in array_params if not _documents_shape(doc, p)]
    assert not undocumented, f"{name}: docstring gives no shape for {undocumented}"
    assert result in doc, f"{name}: docstring does not give the result as {result!r}"


@pytest.mark.parametrize("name", sorted(SIGNATURES))
def test_array_arguments_are_array_like_and_documented_with_shapes(name):
    _check_signature(name, *SIGNATURES[name])


@pytest.mark.parametrize("name", sorted(SIM_SIGNATURES))
def test_simulate_signatures_are_documented(name):
    _check_signature(name, *SIM_SIGNATURES[name])


def test_the_issue_list_is_checked():
    # every required function has its signature row (the table above cannot skip one)
    assert set(REQUIRED_FUNCTIONS) <= set(SIGNATURES) | set(SIM_SIGNATURES)


@pytest.mark.parametrize("name", ["ObserverState", "ForceProfile", "TrocarContact", "Scenario",
                                  "Trajectory", "Metrics", "RCMInfo", "Kinematics"])  # fmt: skip
def test_array_fields_are_documented_with_shapes(name):
    cls = getattr(rcm_jax, name)
    hints = typing.get_type_hints(cls)
    arrays = [f for f, h in hints.items() if h is jax.Array]
    assert arrays, f"{name}: no array fields found"
    doc = inspect.getdoc(cls)
    undocumented = [f for f in arrays if not _documents_shape(doc, f)]
    assert not undocumented, f"{name}: docstring gives no shape for {undocumented}"


# ----------------------------------------------------------------------------------------------
# option objects under jax.jit

OPTIONS = (
    rcm_jax.ControlOptions(),
    rcm_jax.ControlOptions(extended=False),
    rcm_jax.ControlOptions(pinv="svd", weight_lambda=False),
)


def _fresh(obj):
    """An equal, distinct instance of a frozen dataclass."""
    return type(obj)(**{f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)})


@pytest.fixture(scope="module")
def control_case():
    """The RCM law's arguments 3 cm off the converged pose, with lam off lambda_d."""
    with jax.enable_x64(True):
        params = rcm_jax.lwr4plus()
        q_conv = jnp.asarray(rcm_jax.Q_CONV)
        p6, p7 = rcm_jax.p6_p7(params, q_conv)
        p_rcm = rcm_jax.rcm_point(p6, p7, 0.5)
        v = p6 - p_rcm
        target = rcm_jax.RCMTarget(
            p_trocar=p_rcm + jnp.array([0.01, -0.02, 0.01]),
            lambda_d=jnp.asarray(0.5),
            gamma_d=rcm_jax.penetration_angle(p6, p_rcm) + 0.1,
            psi_d=jnp.arctan2(v[1], v[0]),
        )
        q = q_conv + 0.05 * jnp.sin(jnp.arange(7.0))
        return params, rcm_jax.thesis_gains(), q, jnp.asarray(0.4), target


def test_rcm_control_jits_with_options_as_ordinary_and_static_argument(control_case):
    eager = [rcm_jax.rcm_control(*control_case, opt)[0] for opt in OPTIONS]
    # the options change the law here (else the comparison below would not see a lost option)
    for i in range(len(OPTIONS)):
        for j in range(i):
            assert not np.allclose(eager[i], eager[j], rtol=1e-6, atol=1e-9)
    ordinary = jax.jit(rcm_jax.rcm_control)
    static = jax.jit(rcm_jax.rcm_control, static_argnums=5)
    for opt, ref in zip(OPTIONS, eager, strict=True):
        # jit may fuse and reorder float64 operations: rounding-level differences only
        np.testing.assert_allclose(ordinary(*control_case, opt)[0], ref, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(static(*control_case, opt)[0], ref, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("static", [False, True], ids=["ordinary", "static"])
def test_rcm_control_retraces_only_when_an_option_changes(control_case, static):
    traces = []

    def law(params, gains, q, lam, target, options):
        traces.append(options)  # runs once per trace
        return rcm_jax.rcm_control(params, gains, q, lam, target, options)[0]

    f = jax.jit(law, static_argnums=5 if static else ())
    f(*control_case, OPTIONS[0])
    f(*control_case, _fresh(OPTIONS[0]))  # equal options, a new object
    assert traces == [OPTIONS[0]]
    f(*control_case, OPTIONS[1])
    assert traces == [OPTIONS[0], OPTIONS[1]]
    f(*control_case, _fresh(OPTIONS[1]))
    assert len(traces) == 2


@pytest.mark.parametrize("static", [False, True], ids=["ordinary", "static"])
def test_loss_weights_jit_with_the_weighted_total_and_retrace_only_when_changed(static):
    terms = LossTerms(*(jnp.asarray(x) for x in (0.5, 2.0, 3.0, 0.25, 0.0, 1.5)))
    traces = []

    def total(terms, weights):
        traces.append(weights)
        return terms.total(weights)

    f = jax.jit(total, static_argnums=1 if static else ())
    w0, w1 = LossWeights(), LossWeights(rcm=1.0, contact=0.0)
    for w in (w0, w1):
        np.testing.assert_allclose(f(terms, w), terms.total(w), rtol=1e-6)
    # 0.5 + 0.1 * 2 + 0.02 * 3 + 0.1 * 0.25 + 0 + 0.5 * 1.5 and 0.5 + 2 + 0.06 + 0.025
    np.testing.assert_allclose(f(terms, w0), 1.535, rtol=1e-6)
    np.testing.assert_allclose(f(terms, w1), 2.585, rtol=1e-6)
    assert traces == [w0, w1]
    f(terms, _fresh(w0))
    f(terms, _fresh(w1))
    assert len(traces) == 2


@pytest.mark.parametrize(
    "options, changed",
    [
        (rcm_jax.ControlOptions(), rcm_jax.ControlOptions(weight_lambda=False)),
        (LossWeights(), LossWeights(task=0.5)),
    ],
    ids=["ControlOptions", "LossWeights"],
)
def test_options_are_pytrees_without_leaves_whose_treedef_carries_them(options, changed):
    leaves, treedef = jax.tree_util.tree_flatten(changed)
    assert leaves == []
    assert treedef.unflatten([]) == changed  # the values live in the treedef
    same = jax.tree_util.tree_structure(_fresh(options))
    assert jax.tree_util.tree_structure(options) == same
    assert hash(jax.tree_util.tree_structure(options)) == hash(same)
    assert jax.tree_util.tree_structure(options) != treedef
    assert hash(options) == hash(_fresh(options)) and options != changed


def test_scenarios_with_equal_options_share_a_treedef():
    over = {"control": {"extended": True}}
    a, b = rcm_jax.make_scenario(over), rcm_jax.make_scenario(over)
    assert a.options is not b.options
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    c = rcm_jax.make_scenario({"control": {"extended": False}})
    assert jax.tree_util.tree_structure(a) != jax.tree_util.tree_structure(c)
    assert jax.tree_util.tree_structure(a.replace(options=c.options)) == (
        jax.tree_util.tree_structure(c)
    )


TRACE_EVENT = "/jax/core/compile/jaxpr_trace_duration"  # JAX records one per jaxpr traced


def test_simulate_does_not_retrace_for_an_equal_scenario():
    over = {"timing": {"duration": 0.02, "dt": 1e-3, "log_every": 10}}
    first = rcm_jax.make_scenario(over)
    rcm_jax.simulate(first)  # compiles (or finds the program of an earlier test)
    again = rcm_jax.make_scenario(over)
    again = again.replace(options=_fresh(again.options))
    assert again.options is not first.options
    events = []

    def listen(event, duration, **kwargs):
        events.append(event)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        traj = rcm_jax.simulate(again)
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert events.count(TRACE_EVENT) == 0, f"simulate traced again: {events}"
    assert traj.q.shape == (2, 7)  # the listener saw a real run: S = 0.02 / (1e-3 * 10)
