"""The tuning file of `rcm-jax tune` (sections [scenario], [tune], [loss], [set]), validated
with errors that name the key, and the scenario sets its [set] section describes.

The numbers of a tuning checkpoint depend on this module (the sets, the horizon), so it is one
of `rcm_jax.apps.provenance.TUNING_CODE`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import tomllib
from pathlib import Path

import numpy as np

from rcm_jax.apps.tuning.loss import TUNABLE, LossWeights
from rcm_jax.loop import sim
from rcm_jax.loop.scenario import check_value, make_scenario, validate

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
    """A validated tuning file: the [tune] settings, the loss weights, the [set] section and
    the [scenario] the members start from."""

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
    source_hash: str  # 16 hex digits of sha256 of the parsed file: the checkpoint's owner


def _section(doc, name, schema, source):
    """The keys of section `name` of `doc`, checked against `schema`, defaults filled in."""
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
            check_value(where, value, kind, shape, check)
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
    """A batch of n scenarios (a Scenario whose leaves carry a leading axis of n): force kinds,
    frequencies, amplitudes, noise seeds and mismatch drawn from `cfg.set` with a NumPy
    generator seeded by `seed`."""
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
