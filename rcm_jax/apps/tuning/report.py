"""The report of `rcm-jax tune`: the tuned gains as a scenario TOML fragment, and the thesis
gains, the random search's best and the tuned gains compared on the validation set (table,
history, loss curves)."""

from __future__ import annotations

import csv
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from rcm_jax.apps.tuning.config import TuneConfig
from rcm_jax.apps.tuning.loss import apply_gains, gains_of, init
from rcm_jax.apps.tuning.run import compiled_loss
from rcm_jax.core.params import lwr4plus
from rcm_jax.loop import sim
from rcm_jax.loop.metrics import batch_metrics


def gains_fragment(theta: dict, dt: float) -> str:
    """The tuned gains as a scenario TOML fragment (accepted by `rcm-jax simulate`)."""
    g = {k: np.asarray(v).tolist() for k, v in gains_of(theta, dt).items()}
    sections = {"control": {}, "torque": {}, "observer": {}, "reaction": {}}
    for k, v in g.items():
        if k == "K_0":
            sections["observer"]["K_0"] = v
        elif k == "K_react":
            sections["reaction"]["K_react"] = v
        elif k == "K_comp":
            sections["torque"]["K_comp"] = v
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
    """Compare thesis gains, the search's best and the tuned gains on the validation set.

    Writes `out`/comparison.md, history.csv, tuned_gains.toml and loss_curves.png; returns the
    comparison's rows."""
    from rcm_jax.apps.plots import common as plots  # matplotlib only where a figure is drawn

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    params = lwr4plus()
    val = result["val"]
    _, evaluate, _ = compiled_loss(cfg, val)
    theta_thesis = init(jax.tree_util.tree_map(lambda x: x[0], val), cfg.params)
    rows = []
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
        "for every gain set. contact_rms_N: RMS |f_ext|, the applied profile included; "
        "term_contact: the tissue's force alone (what the loss weighs).",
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
