"""The logged rows of a rollout: one copy of the control step serves the logged and the unlogged
steps (`rcm_jax.loop.step.logged_row`), for the reference step and the fast path.

Oracles: a count of the step's traces while a rollout is traced (a logged copy beside an
unlogged one, as before, traced it twice), the shapes of the step's own row (`jax.eval_shape`),
and `lax.cond` against computing the row or not in Python. That the sampled rows are the rows of
every `log_every`-th step is checked on whole rollouts in `test_fast_step.py`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rcm_jax
from rcm_jax.loop import sim, step
from rcm_jax.loop.scenario import make_scenario

TIMING = {"duration": 0.02, "log_every": 10, "settle_time": 0.0}


def _scenario(**over):
    return make_scenario({"task": {"q0": list(rcm_jax.Q_CONV)}, "timing": TIMING, **over})


@pytest.mark.parametrize("fast", [False, True], ids=["reference", "fast"])
def test_a_rollout_traces_the_control_step_once(monkeypatch, fast):
    name = "fast_control_step" if fast else "control_step"
    real = getattr(sim, name)
    calls = []

    def counting(*args, **kwargs):
        calls.append(kwargs.get("log", args[3] if len(args) > 3 else True))
        return real(*args, **kwargs)

    monkeypatch.setattr(sim, name, counting)
    batch = sim.tile(_scenario(), 2)
    jax.make_jaxpr(lambda b: sim.run_batch(sim.inputs_for(b), b, fast=fast))(batch)
    assert len(calls) == 1, calls
    assert isinstance(calls[0], jax.core.Tracer), "the row's switch must be the traced loop index"


@pytest.mark.parametrize("batch_last", [False, True], ids=["one member", "batch last"])
def test_zero_row_has_the_shapes_and_dtypes_of_the_steps_row(batch_last):
    sc = _scenario()
    models = sim.models_for(*sim.inputs_for(sc), sc)
    state = sim.init_state(models, sc)
    _, row = jax.eval_shape(lambda s: sim.control_step(models, sc, s), state)
    if batch_last:  # a batch of 3, as the fast path's loop carries it
        state = jax.tree_util.tree_map(lambda x: jnp.stack([x] * 3, axis=-1), state)
        row = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct((*x.shape, 3), x.dtype), row)
    zero = step.zero_row(state)
    assert zero._fields == row._fields
    for field in row._fields:
        a, b = getattr(zero, field), getattr(row, field)
        assert (a.shape, a.dtype) == (b.shape, b.dtype), field
        assert not np.any(np.asarray(a)), field


def test_logged_row_computes_the_row_only_where_log_holds():
    """Python and traced switches, the row handed in where it is off, and a batched switch."""
    sc = _scenario()
    models = sim.models_for(*sim.inputs_for(sc), sc)
    s = sim.init_state(models, sc)
    s = s._replace(t=jnp.asarray(0.25), k=jnp.asarray(250, jnp.int32))
    _, row = sim.control_step(models, sc, s)
    ran = []

    def row_fn():
        ran.append(True)
        return row

    zero = step.zero_row(s)
    for log, want in ((True, row), (False, zero)):
        # Python bools: computed as traced (or not at all)
        ran.clear()
        got = step.logged_row(log, row_fn, s)
        assert bool(ran) == log
        for field in row._fields:
            np.testing.assert_array_equal(getattr(got, field), getattr(want, field), field)
        # a traced switch: the same values through lax.cond
        got = jax.jit(lambda flag: step.logged_row(flag, row_fn, s))(jnp.asarray(log))
        for field in row._fields:
            np.testing.assert_array_equal(getattr(got, field), getattr(want, field), field)
    # where it is false, the row handed in as `otherwise` passes through (the rollout's carry)
    carried = jax.tree_util.tree_map(lambda x: x + 1 if x.dtype != bool else ~x, row)
    for got in (
        step.logged_row(False, row_fn, s, carried),
        jax.jit(lambda flag: step.logged_row(flag, row_fn, s, carried))(jnp.asarray(False)),
    ):
        for field in row._fields:
            np.testing.assert_array_equal(getattr(got, field), getattr(carried, field), field)
    # a batched switch (vmapped over): each member gets its own
    flags = jnp.asarray([True, False, True])
    got = jax.vmap(lambda flag: step.logged_row(flag, row_fn, s))(flags)
    for field in row._fields:
        for k, flag in enumerate(np.asarray(flags)):
            want = getattr(row if flag else zero, field)
            np.testing.assert_array_equal(getattr(got, field)[k], want, field)
