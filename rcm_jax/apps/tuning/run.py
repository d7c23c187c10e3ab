"""`rcm-jax tune <file.toml>`: the tuning driver (config, scenario sets, optimisation loop,
checkpoint and resume, random-search baseline, report). Numerics: `rcm_jax.apps.tuning.loss`.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import pickle
import time
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from rcm_jax.apps import provenance
from rcm_jax.apps.tuning.loss import SEARCH_BOX, LossWeights, gains_of, init, make_loss
from rcm_jax.core.params import lwr4plus
from rcm_jax.loop import sim
from rcm_jax.loop.metrics import batch_metrics
from rcm_jax.loop.scenario import _check_value, make_scenario, validate

_TUNE_SCHEMA = {
    "params": ("str_list", None, ["K_rcm", "K_t", "K_0"], None),
    "steps": ("int", (), 30, "pos"),
    "learning_rate": ("float", (), 0.1, "pos"),
    "schedule": ("str", (), "cosine", ("cosine", "constant")),
    "clip_norm": ("float", (), 1.0, "pos"),
    "eval_every": ("int", (), 5, "pos"),
    "patience": ("int", (), 4, "pos"),
    "horizon": ("float", (), 2.0, "pos"),
    "seed": ("int", (), 0, "nonneg"),
}
_SET_SCHEMA = {
    "n_train": ("int", (), 8, "pos"),
    "n_val": ("int", (), 8, "pos"),
    "kinds": ("str_list", None, ["sine", "breathing_heartbeat", "constant"], None),
    "frequency_hz": ("float", (2,), [0.2, 1.5], "pos"),
    "amplitude_N": ("float", (2,), [0.5, 3.0], "pos"),
    "noise_std": ("float", (), 2e-5, "nonneg"),
    "mass_error": ("float", (), 0.05, "nonneg"),
    "coulomb_max_Nm": ("float", (), 0.2, "nonneg"),
    "incision_motion_m": ("float", (2,), [0.0, 0.005], "nonneg"),
}
_KINDS = ("constant", "square", "sine", "heartbeat", "breathing_heartbeat")


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    params: tuple[str, ...]
    steps: int
    learning_rate: float
    schedule: str
    clip_norm: float
    eval_every: int
    patience: int
    horizon: float
    seed: int
    weights: LossWeights
    set: dict
    scenario: dict  # validated scenario config (sections) the members start from
    source_hash: str

    @property
    def base_overrides(self) -> dict:
        return self.scenario


def _section(doc, name, schema, source):
    given = doc.get(name, {})
    if not isinstance(given, dict):
        raise ValueError(f"{source}: [{name}] must be a table")
    for key in given:
        if key not in schema:
            raise ValueError(
                f"{source}: unknown key {name}.{key}; expected one of {sorted(schema)}"
            )
    out = {}
    for key, (kind, shape, default, check) in schema.items():
        value = given.get(key, default)
        where = f"{source}: {name}.{key}"
        if kind == "str_list":
            if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
                raise ValueError(f"{where}: expected a list of strings, got {value!r}")
        else:
            _check_value(where, value, kind, shape, check)
        out[key] = value
    return out


def load_tune_config(doc: dict | str | Path, source: str | None = None) -> TuneConfig:
    """Validate a tuning file (path or parsed dict); errors name the key."""
    if not isinstance(doc, dict):
        path = Path(doc)
        source = source or str(path)
        text = path.read_text()
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise ValueError(f"{path}: not valid TOML: {err}") from err
    source = source or "tune"
    for name in doc:
        if name not in ("scenario", "tune", "loss", "set"):
            raise ValueError(
                f"{source}: unknown section [{name}]; expected scenario, tune, loss, set"
            )
    tune = _section(doc, "tune", _TUNE_SCHEMA, source)
    sset = _section(doc, "set", _SET_SCHEMA, source)
    loss_doc = doc.get("loss", {})
    names = {f.name for f in dataclasses.fields(LossWeights)}
    for key in loss_doc:
        if key not in names:
            raise ValueError(f"{source}: unknown key loss.{key}; expected one of {sorted(names)}")
    try:
        weights = LossWeights(**loss_doc)
    except ValueError as err:
        raise ValueError(f"{source}: {err}") from err
    for k in sset["kinds"]:
        if k not in _KINDS:
            raise ValueError(f"{source}: set.kinds: unknown {k!r}; expected from {list(_KINDS)}")
    from rcm_jax.apps.tuning.loss import TUNABLE

    for p in tune["params"]:
        if p not in TUNABLE:
            raise ValueError(f"{source}: tune.params: unknown {p!r}; expected from {list(TUNABLE)}")
    if not tune["params"]:
        raise ValueError(f"{source}: tune.params: expected at least one gain to tune")
    if len(set(tune["params"])) != len(tune["params"]):
        raise ValueError(f"{source}: tune.params: duplicate names in {tune['params']}")
    scen = validate(doc.get("scenario", {}), f"{source} [scenario]")
    dt, every = scen["timing"]["dt"], scen["timing"]["log_every"]
    n_steps = tune["horizon"] / dt
    if abs(n_steps - round(n_steps)) > 1e-6 * max(1.0, n_steps) or round(n_steps) % every:
        raise ValueError(
            f"{source}: tune.horizon ({tune['horizon']} s) must be a multiple of "
            f"scenario.timing.dt * log_every ({dt} s * {every})"
        )
    if tune["horizon"] > scen["timing"]["duration"] + 1e-9:
        raise ValueError(
            f"{source}: tune.horizon ({tune['horizon']} s) is longer than the scenario "
            f"(scenario.timing.duration = {scen['timing']['duration']} s)"
        )
    digest = hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()
    return TuneConfig(
        params=tuple(tune["params"]),
        steps=tune["steps"],
        learning_rate=tune["learning_rate"],
        schedule=tune["schedule"],
        clip_norm=tune["clip_norm"],
        eval_every=tune["eval_every"],
        patience=tune["patience"],
        horizon=tune["horizon"],
        seed=tune["seed"],
        weights=weights,
        set=sset,
        scenario=scen,
        source_hash=digest[:16],
    )


def scenario_set(cfg: TuneConfig, n: int, seed: int):
    """A batch of n scenarios: force kinds, frequencies, amplitudes, noise seeds and mismatch
    drawn from `cfg.set` with a NumPy generator seeded by `seed`."""
    s = cfg.set
    rng = np.random.default_rng(seed)
    members = []
    for i in range(n):
        kind = s["kinds"][i % len(s["kinds"])]
        ang = rng.uniform(0, 2 * np.pi)
        u = [float(np.cos(ang)), float(np.sin(ang)), 0.0]
        m_err = s["mass_error"]
        over = {sec: dict(v) for sec, v in cfg.scenario.items()}
        over["timing"] = dict(over["timing"], duration=cfg.horizon)
        over["force"] = dict(
            over["force"],
            kind=kind,
            direction=u,
            frequency=float(rng.uniform(*s["frequency_hz"])),
            amplitude=float(rng.uniform(*s["amplitude_N"])),
            amplitude2=0.25 * float(rng.uniform(*s["amplitude_N"])),
        )
        over["sensing"] = dict(
            over["sensing"], noise_std=s["noise_std"], seed=int(rng.integers(0, 2**31 - 1))
        )
        over["mismatch"] = dict(
            over["mismatch"],
            mass_scale=rng.uniform(1 - m_err, 1 + m_err, 7).tolist(),
            inertia_scale=rng.uniform(1 - m_err, 1 + m_err, 7).tolist(),
            coulomb=rng.uniform(0, s["coulomb_max_Nm"], 7).tolist(),
        )
        if over["contact"]["stiffness"] > 0:
            amp = float(rng.uniform(*s["incision_motion_m"]))
            over["contact"] = dict(over["contact"], motion_amp=[amp * u[0], amp * u[1], 0.0])
        members.append(make_scenario(over, source=f"set member {i}"))
    return sim.stack(members)


def _optimizer(cfg: TuneConfig):
    if cfg.schedule == "cosine":
        lr = optax.cosine_decay_schedule(cfg.learning_rate, cfg.steps, alpha=0.1)
    else:
        lr = optax.constant_schedule(cfg.learning_rate)
    opt = optax.chain(optax.clip_by_global_norm(cfg.clip_norm), optax.adam(lr))
    # An overflowing gradient norm would make the clip scale every update to 0: turn such
    # gradients into NaN first, so that apply_if_finite skips and counts them.
    return optax.chain(_nan_if_norm_overflows(), optax.apply_if_finite(opt, 10**6))


def _nan_if_norm_overflows() -> optax.GradientTransformation:
    def update(updates, state, params=None):
        bad = ~jnp.isfinite(optax.tree.norm(updates))
        return jax.tree_util.tree_map(lambda u: jnp.where(bad, jnp.nan, u), updates), state

    return optax.GradientTransformation(lambda params: optax.EmptyState(), update)


def _save(path: Path, state: dict):
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as fh:
        pickle.dump(jax.tree_util.tree_map(np.asarray, state), fh)
    tmp.replace(path)


_COMPILED: dict = {}


def compiled_loss(cfg: TuneConfig, batch):
    """(value_and_grad, evaluate, loss) jitted once per (weights, backend, dtype) and reused."""
    key = (cfg.weights, batch.backend, str(batch.K_0.dtype))
    if key not in _COMPILED:
        loss = make_loss(lwr4plus(), cfg.weights, batch)
        _COMPILED[key] = (jax.jit(jax.value_and_grad(loss, has_aux=True)), jax.jit(loss), loss)
    return _COMPILED[key]


def run_tuning(
    cfg: TuneConfig, checkpoint: str | Path | None = None, max_steps: int | None = None, log=print
):
    """Optimise; checkpoint every step to `checkpoint` (resumes from it when present).

    `max_steps` stops early after that many steps of this call (used to test interruption).
    Returns dict(theta, best_theta, history, skipped, steps_done, finished, wall_s).
    """
    train = scenario_set(cfg, cfg.set["n_train"], cfg.seed * 2)
    val = scenario_set(cfg, cfg.set["n_val"], cfg.seed * 2 + 1)
    value_and_grad, evaluate, loss = compiled_loss(cfg, train)
    opt = _optimizer(cfg)
    theta0 = init(jax.tree_util.tree_map(lambda x: x[0], train), cfg.params)
    state = dict(
        theta=theta0,
        opt=opt.init(theta0),
        step=0,
        history=[],
        best_theta=theta0,
        best_val=float("inf"),
        bad_evals=0,
        wall_s=0.0,
        hash=cfg.source_hash,
        code_hash=provenance.code_digest(*provenance.TUNING_CODE),
    )
    ckpt = Path(checkpoint) if checkpoint else None
    if ckpt and ckpt.exists():
        with open(ckpt, "rb") as fh:
            saved = pickle.load(fh)
        if saved["hash"] != cfg.source_hash:
            raise ValueError(f"{ckpt}: checkpoint belongs to another tuning file; remove it")
        if saved.get("code_hash") != (this_code := provenance.code_digest(*provenance.TUNING_CODE)):
            raise ValueError(
                f"{ckpt}: checkpoint was written by other rcm_jax code (code hash "
                f"{saved.get('code_hash')}, this code {this_code}); resuming "
                "would mix two versions of the loss: remove it to start again"
            )
        treedef = jax.tree_util.tree_structure(state["opt"])
        saved["opt"] = jax.tree_util.tree_unflatten(
            treedef, [jnp.asarray(x) for x in jax.tree_util.tree_leaves(saved["opt"])]
        )
        saved["theta"] = {k: jnp.asarray(v) for k, v in saved["theta"].items()}
        saved["best_theta"] = {k: jnp.asarray(v) for k, v in saved["best_theta"].items()}
        state = saved
        log(f"resuming from {ckpt} at step {state['step']}")
    t_start = time.perf_counter() - state["wall_s"]
    if state["step"] == 0:
        v0, _ = evaluate(state["theta"], train)
        if not np.isfinite(float(v0)):
            raise ValueError("tune: the initial loss is not finite; check the scenario and gains")
        # the start competes for "best": tuning never reports a regression as its result
        val0, _ = evaluate(state["theta"], val)
        state["best_val"] = state["val0"] = float(val0)
    done_here = 0
    while state["step"] < cfg.steps and state["bad_evals"] < cfg.patience:
        if max_steps is not None and done_here >= max_steps:
            break
        (value, terms), grad = value_and_grad(state["theta"], train)
        updates, state["opt"] = opt.update(grad, state["opt"], state["theta"])
        state["theta"] = optax.apply_updates(state["theta"], updates)
        step = state["step"] = state["step"] + 1
        row = dict(
            step=step,
            train=float(value),
            **{f"train_{k}": float(v) for k, v in terms._asdict().items()},
        )
        row["skipped_total"] = int(state["opt"][1].total_notfinite)
        if step % cfg.eval_every == 0 or step == cfg.steps:
            val_value, _ = evaluate(state["theta"], val)
            row["val"] = float(val_value)
            if row["val"] < state["best_val"]:
                state["best_val"], state["best_theta"], state["bad_evals"] = (
                    row["val"],
                    state["theta"],
                    0,
                )
            else:
                state["bad_evals"] += 1
        state["history"].append(row)
        state["wall_s"] = time.perf_counter() - t_start
        if ckpt:
            _save(ckpt, state)
        done_here += 1
        bar = "#" * int(30 * step / cfg.steps)
        log(
            f"step {step:3d}/{cfg.steps} [{bar:30s}] train {row['train']:.4f} "
            f"(est {row['train_estimation']:.3f} rcm {row['train_rcm']:.3f} "
            f"contact {row['train_contact']:.3f})"
            + (f" val {row['val']:.4f}" if "val" in row else "")
        )
    finished = state["step"] >= cfg.steps or state["bad_evals"] >= cfg.patience
    return dict(
        theta=state["theta"],
        best_theta=state["best_theta"],
        history=state["history"],
        skipped=int(state["opt"][1].total_notfinite),
        steps_done=state["step"],
        finished=finished,
        wall_s=state["wall_s"],
        train=train,
        val=val,
        loss=loss,
    )


def random_search(cfg: TuneConfig, n_candidates: int, train, loss=None, seed: int = 0):
    """Best of n log-uniform candidates in SEARCH_BOX by training loss (one rollout batch each)."""
    _, evaluate, _ = compiled_loss(cfg, train)
    rng = np.random.default_rng(seed + 12345)
    template = init(jax.tree_util.tree_map(lambda x: x[0], train), cfg.params)
    best, best_v = None, float("inf")
    for _ in range(n_candidates):
        theta = {}
        for n, v in template.items():
            lo, hi = SEARCH_BOX[n]
            x = np.exp(rng.uniform(np.log(lo), np.log(hi), np.shape(v)))
            theta[n] = jnp.asarray(np.log(x / (1 - x)) if n == "K_0" else np.log(x), v.dtype)
        value, _ = evaluate(theta, train)
        if float(value) < best_v:
            best, best_v = theta, float(value)
    return best, best_v


def gains_fragment(theta: dict, dt: float) -> str:
    """The tuned gains as a scenario TOML fragment (accepted by `rcm-jax simulate`)."""
    g = {k: np.asarray(v).tolist() for k, v in gains_of(theta, dt).items()}
    sections = {"control": {}, "observer": {}, "reaction": {}}
    for k, v in g.items():
        if k == "K_0":
            sections["observer"]["K_0"] = v
        elif k == "K_react":
            sections["reaction"]["K_react"] = v
        else:
            sections["control"][k] = v
    lines = ["# tuned by `rcm-jax tune`; merge into a scenario file"]
    for name, body in sections.items():
        if body:
            lines.append(f"[{name}]")
            for k, v in body.items():
                val = (
                    "[" + ", ".join(f"{x:.6g}" for x in v) + "]"
                    if isinstance(v, list)
                    else f"{v:.6g}"
                )
                lines.append(f"{k} = {val}")
    return "\n".join(lines) + "\n"


def write_report(
    cfg: TuneConfig, result: dict, out: str | Path, search_wall: float, search_best, log=print
):
    """Compare thesis gains, the search's best and the tuned gains on the validation set."""
    from rcm_jax.apps.plots import common as plots

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    params = lwr4plus()
    val = result["val"]
    _, evaluate, _ = compiled_loss(cfg, val)
    theta_thesis = init(jax.tree_util.tree_map(lambda x: x[0], val), cfg.params)
    rows = []
    from rcm_jax.apps.tuning.loss import apply_gains

    for name, theta, wall in (
        ("thesis gains", theta_thesis, 0.0),
        (f"random search ({result['steps_done']} candidates)", search_best, search_wall),
        ("gradient tuning", result["best_theta"], result["wall_s"]),
    ):
        value, terms = evaluate(theta, val)
        batch = apply_gains(theta, val)
        traj = sim.simulate_batch(batch)
        m = batch_metrics(traj, batch, params.q_min, params.q_max)
        rows.append(
            dict(
                gains=name,
                val_loss=float(value),
                est_rms_rel=float(terms.estimation),
                rcm_rms_mm=1e3 * float(jnp.mean(m.rcm_error_rms)),
                contact_rms_N=float(jnp.mean(m.contact_force_rms)),
                **{f"term_{k}": float(v) for k, v in terms._asdict().items()},
                wall_s=wall,
            )
        )
    hist = result["history"]
    with open(out / "history.csv", "w", newline="") as fh:
        keys = sorted({k for r in hist for k in r}, key=lambda k: (k != "step", k))
        w = csv.DictWriter(fh, keys)
        w.writeheader()
        w.writerows(hist)
    (out / "tuned_gains.toml").write_text(gains_fragment(result["best_theta"], val.dt))
    fig, ax = plots.plt.subplots(figsize=(7, 3.5))
    ax.plot([r["step"] for r in hist], [r["train"] for r in hist], label="train")
    ev = [r for r in hist if "val" in r]
    ax.plot([r["step"] for r in ev], [r["val"] for r in ev], "o-", label="validation")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.legend()
    plots.save_figure(fig, out / "loss_curves.png")
    keys = list(rows[0])
    lines = [
        "# Gain tuning through closed-loop rollouts",
        "",
        f"Device {jax.devices()[0]}, JAX {jax.__version__}; tuned {list(cfg.params)}; "
        f"{cfg.set['n_train']} training and {cfg.set['n_val']} validation scenarios of "
        f"{cfg.horizon} s; {result['steps_done']} gradient steps ({result['skipped']} skipped as "
        "non-finite); the random search used the same number of training-set rollouts. "
        "est_rms_rel: RMS |f_hat - f_ext| / (force amplitude + contact stiffness * incision "
        "motion) over t >= settle_time, the same window "
        "for every gain set.",
        "",
        "| " + " | ".join(keys) + " |",
        "|" + "---|" * len(keys),
    ]
    lines += [
        "| "
        + " | ".join(f"{r[k]:.4g}" if isinstance(r[k], float) else str(r[k]) for k in keys)
        + " |"
        for r in rows
    ]
    (out / "comparison.md").write_text("\n".join(lines) + "\n")
    log(f"tune: wrote {out}/")
    return rows
