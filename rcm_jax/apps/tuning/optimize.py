"""The gradient tuning loop of `rcm-jax tune`: the optimizer, the jitted loss of a tuning file,
and the optimisation with its checkpoint (written after every step) and resume.

The numbers of a tuning checkpoint depend on this module, so it is one of
`rcm_jax.apps.provenance.TUNING_CODE` (the random search and the report are not).
"""

from __future__ import annotations

import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from rcm_jax.apps import cluster, provenance
from rcm_jax.apps.files import DamagedFileError, load_checked_npz, save_checked_npz, set_aside
from rcm_jax.apps.runtime import RunInterruptedError
from rcm_jax.apps.tuning.config import TuneConfig, scenario_set
from rcm_jax.apps.tuning.loss import init, make_loss
from rcm_jax.core.params import lwr4plus
from rcm_jax.loop import sim


def optimizer(cfg: TuneConfig) -> optax.GradientTransformation:
    """`clip_by_global_norm -> adam(schedule)` inside `optax.apply_if_finite`, which skips and
    counts non-finite updates (`skipped_updates`)."""
    if cfg.schedule == "cosine":
        lr = optax.cosine_decay_schedule(cfg.learning_rate, cfg.steps, alpha=0.1)
    else:
        lr = optax.constant_schedule(cfg.learning_rate)
    opt = optax.chain(optax.clip_by_global_norm(cfg.clip_norm), optax.adam(lr))
    # An overflowing gradient norm would make the clip scale every update to 0: turn such
    # gradients into NaN first, so that apply_if_finite skips and counts them.
    return optax.chain(nan_if_norm_overflows(), optax.apply_if_finite(opt, 10**6))


def nan_if_norm_overflows() -> optax.GradientTransformation:
    """Updates all NaN where their global norm is not finite (an overflow), else unchanged."""

    def update(updates, state, params=None):
        bad = ~jnp.isfinite(optax.tree.norm(updates))
        return jax.tree_util.tree_map(lambda u: jnp.where(bad, jnp.nan, u), updates), state

    return optax.GradientTransformation(lambda params: optax.EmptyState(), update)


def skipped_updates(opt_state) -> int:
    """How many non-finite updates `optimizer`'s `apply_if_finite` has skipped in total."""
    return int(optax.tree.get(opt_state, "total_notfinite"))


CHECKPOINT_FORMAT = 2  # an NPZ of arrays and a JSON state with a checksum (no pickle)
_JSON_KEYS = ("step", "history", "best_val", "bad_evals", "wall_s", "hash", "code_hash", "val0")
STATE_KEY = "__state__"


def save_checkpoint(path: Path, state: dict) -> None:
    """The loop's state to `path`, atomically, as an NPZ that loads without pickle: arrays
    `theta.<name>`, `best_theta.<name>`, `opt.<i>` (the optimizer state's leaves in tree
    order), `__state__` (JSON: step, history, best and patience counters, the tuning file's and
    the code's hashes) and `__checksum__` (sha256 of all of them)."""
    arrays = {f"theta.{k}": np.asarray(v) for k, v in state["theta"].items()}
    arrays.update({f"best_theta.{k}": np.asarray(v) for k, v in state["best_theta"].items()})
    for i, leaf in enumerate(jax.tree_util.tree_leaves(state["opt"])):
        arrays[f"opt.{i}"] = np.asarray(leaf)
    doc = {k: state[k] for k in _JSON_KEYS if k in state}
    doc["format"] = CHECKPOINT_FORMAT
    save_checked_npz(path, arrays, doc, STATE_KEY)


def load_checkpoint(path: Path, template: dict) -> dict:
    """The state saved by `save_checkpoint`, its arrays laid out as `template`'s (the fresh
    state of the same tuning file, `initial_state`); DamagedFileError saying why it
    cannot be trusted; ValueError if it is sound but belongs to another tuning file (its hash)
    or other code."""
    arrays, doc = load_checked_npz(path, STATE_KEY)
    # whose it is, before its layout: another tuning file's checkpoint is refused, not repaired
    if doc.get("hash") != template["hash"]:
        raise ValueError(f"{path}: checkpoint belongs to another tuning file; remove it")
    if doc.get("code_hash") != template["code_hash"]:
        raise ValueError(
            f"{path}: checkpoint was written by other rcm_jax code (code hash "
            f"{doc.get('code_hash')}, this code {template['code_hash']}); resuming "
            "would mix two versions of the loss: remove it to start again"
        )
    state = dict(doc)
    leaves, treedef = jax.tree_util.tree_flatten(template["opt"])
    for key in ("theta", "best_theta"):
        names = sorted(template[key])
        if sorted(k.partition(".")[2] for k in arrays if k.startswith(key + ".")) != names:
            raise DamagedFileError(f"its {key} holds other gains than {names}")
        state[key] = {n: jnp.asarray(arrays[f"{key}.{n}"]) for n in template[key]}
    opt = []
    for i, leaf in enumerate(leaves):
        a = arrays.get(f"opt.{i}")
        if a is None or a.shape != np.shape(leaf) or a.dtype != np.asarray(leaf).dtype:
            raise DamagedFileError("its optimizer state does not fit this tuning file")
        opt.append(jnp.asarray(a))
    state["opt"] = jax.tree_util.tree_unflatten(treedef, opt)
    return state


def initial_state(cfg: TuneConfig, train=None) -> dict:
    """The loop's state before its first step: the gains of the training set's first member
    (`train`, default: the tuning file's training set), a fresh optimizer state, no history;
    also the layout that `load_checkpoint` reads a checkpoint into."""
    if train is None:
        train = scenario_set(cfg, cfg.set["n_train"], cfg.seed * 2)
    theta0 = init(jax.tree_util.tree_map(lambda x: x[0], train), cfg.params)
    return dict(
        theta=theta0,
        opt=optimizer(cfg).init(theta0),
        step=0,
        history=[],
        best_theta=theta0,
        best_val=float("inf"),
        bad_evals=0,
        wall_s=0.0,
        hash=cfg.source_hash,
        code_hash=provenance.code_digest(*provenance.TUNING_CODE),
    )


_COMPILED: dict = {}


def compiled_loss(cfg: TuneConfig, batch):
    """(value_and_grad, evaluate, loss) jitted once per (weights, backend, dtype) and reused."""
    key = (cfg.weights, batch.backend, str(batch.K_0.dtype))
    if key not in _COMPILED:
        loss = make_loss(lwr4plus(), cfg.weights, batch)
        grad = jax.value_and_grad(loss, has_aux=True)
        _COMPILED[key] = (sim.compiled(grad, gradient=True), sim.compiled(loss), loss)
    return _COMPILED[key]


def run_tuning(
    cfg: TuneConfig, checkpoint: str | Path | None = None, max_steps: int | None = None, log=print
):
    """Optimise; checkpoint every step to `checkpoint` (resumes from it when present).

    `max_steps` stops early after that many steps of this call (used to test interruption).
    A damaged checkpoint is set aside (`rcm_jax.apps.files.set_aside`) and the run starts
    again; one of another tuning file or other code is refused (ValueError). Ctrl-C raises
    `rcm_jax.apps.runtime.RunInterruptedError` naming the step kept.
    Returns dict(theta, best_theta, history, skipped, steps_done, finished, wall_s, and the
    train and val batches with their `loss`).

    Over several devices or processes (`rcm_jax.apps.cluster`) the training and validation
    members are sharded over all of them and every process takes the same steps on the union
    (the loss and the gradient are their means); process 0 alone writes the checkpoint. The
    returned gains are then host arrays and `val` the unsharded batch.
    """
    train_host = scenario_set(cfg, cfg.set["n_train"], cfg.seed * 2)
    val_host = scenario_set(cfg, cfg.set["n_val"], cfg.seed * 2 + 1)
    # over several devices or processes: one program over the union of the members
    train = cluster.global_batch(train_host, "set.n_train")
    val = cluster.global_batch(val_host, "set.n_val")
    value_and_grad, evaluate, loss = compiled_loss(cfg, train)
    opt = optimizer(cfg)
    state = initial_state(cfg, train_host)
    ckpt = Path(checkpoint) if checkpoint else None
    writer = jax.process_index() == 0  # in a group, process 0 repairs and writes the checkpoint
    saved = None
    for turn in (True, False):  # process 0 first, then the others read what it left
        if turn == writer and ckpt and ckpt.exists():
            try:
                state = saved = load_checkpoint(ckpt, state)
                log(f"resuming from {ckpt} at step {state['step']}")
            except DamagedFileError as err:
                if not writer:
                    raise ValueError(f"{ckpt}: {err} (after process 0 read it)") from None
                set_aside(ckpt, str(err), then="tuning starts again from step 0", log=log)
        cluster.wait_for_all(f"checkpoint read {turn}")
    for key in ("theta", "best_theta", "opt"):
        state[key] = cluster.replicated(state[key])
    t_start = time.perf_counter() - state["wall_s"]
    if state["step"] == 0:
        v0, _ = evaluate(state["theta"], train)
        if not np.isfinite(float(v0)):
            raise ValueError("tune: the initial loss is not finite; check the scenario and gains")
        # the start competes for "best": tuning never reports a regression as its result
        val0, _ = evaluate(state["theta"], val)
        state["best_val"] = state["val0"] = float(val0)
    first = state["step"]
    kept = first if saved is not None else None
    try:
        while state["step"] < cfg.steps and state["bad_evals"] < cfg.patience:
            if max_steps is not None and state["step"] - first >= max_steps:
                break
            (value, terms), grad = value_and_grad(state["theta"], train)
            updates, state["opt"] = opt.update(grad, state["opt"], state["theta"])
            state["theta"] = optax.apply_updates(state["theta"], updates)
            step = state["step"] = state["step"] + 1
            row = dict(step=step, train=float(value))
            row.update({f"train_{k}": float(v) for k, v in terms._asdict().items()})
            row["skipped_total"] = skipped_updates(state["opt"])
            if step % cfg.eval_every == 0 or step == cfg.steps:
                val_value, _ = evaluate(state["theta"], val)
                row["val"] = float(val_value)
                if row["val"] < state["best_val"]:
                    state.update(best_val=row["val"], best_theta=state["theta"], bad_evals=0)
                else:
                    state["bad_evals"] += 1
            state["history"].append(row)
            state["wall_s"] = time.perf_counter() - t_start
            if ckpt and writer:
                save_checkpoint(ckpt, state)
            if ckpt:
                kept = step
            bar = "#" * int(30 * step / cfg.steps)
            log(
                f"step {step:3d}/{cfg.steps} [{bar:30s}] train {row['train']:.4f} "
                f"(est {row['train_estimation']:.3f} rcm {row['train_rcm']:.3f} "
                f"contact {row['train_contact']:.3f})"
                + (f" val {row['val']:.4f}" if "val" in row else "")
            )
    except KeyboardInterrupt:
        where = (
            f"the checkpoint {ckpt} keeps step {kept}; run the same command again to resume"
            if ckpt and kept is not None
            else "no step was kept"
        )
        raise RunInterruptedError(f"tune: interrupted; {where}") from None
    sharded = train is not train_host  # the gains as host arrays, the report's val unsharded
    gains = {k: state[k] for k in ("theta", "best_theta")}
    if sharded:
        gains = jax.tree_util.tree_map(np.asarray, gains)
    return dict(
        gains,
        history=state["history"],
        wall_s=state["wall_s"],
        skipped=skipped_updates(state["opt"]),
        steps_done=state["step"],
        finished=state["step"] >= cfg.steps or state["bad_evals"] >= cfg.patience,
        train=train,
        val=val_host if sharded else val,
        loss=loss,
    )
