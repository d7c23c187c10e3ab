"""Closed-loop scenario: a frozen pytree of everything one rollout needs, and its TOML loader.

Array fields are traced leaves (any may carry a batch axis under `simulate_batch`); sizes, modes
and timing that fix the program's shape are static metadata. Defaults reproduce the thesis's own
run (`[thesis_scenario]` of the packaged `lwr4plus.toml`). Validation happens here, at the edge,
with messages that name the TOML key.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rcm_jax.core import profiles
from rcm_jax.core.params import thesis_scenario_table
from rcm_jax.core.rcm import ControlOptions, RCMGains


def _static(default):
    return dataclasses.field(default=default, metadata=dict(static=True))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Scenario:
    """One closed-loop run. Units SI; world frame unless named otherwise.

    Task: trocar_world (3,) m; q0 (7,) rad; lambda0 (); schedule_times (K,) s and
    schedule_values (K,) the lambda_d schedule; gamma_d () rad penetration angle; psi_d_world ()
    rad azimuth of P6 around the trocar. Control: gains (RCMGains); K_P (7,) 1/s^2 and K_D (7,) 1/s
    of the computed-torque joint controller; K_0 (7,) 1/s observer gains. Environment: force
    (ForceProfile, N at the RCM point); contact (TrocarContact). Reaction: K_react () m/(N*s)
    (admittance), reaction_threshold () N, reaction_step () m and reaction_period () s (thesis
    threshold-step: one step per period, 50 ms being V-REP's default simulation step).
    Sensing: noise_std () rad encoder noise, seed () int. Mismatch of the simulated arm against
    the controller's model: mass_scale, com_scale, inertia_scale (7,) factors; joint_damping (7,)
    N*m*s/rad and coulomb (7,) N*m unmodelled friction. settle_time () s: metrics start here.
    Static: dt s, n_substeps, duration s, log_every, reaction ('off'|'threshold'|'admittance'),
    velocity ('true'|'difference'), options (ControlOptions), backend ('model'|'mjx').
    """

    trocar_world: jax.Array
    q0: jax.Array
    lambda0: jax.Array
    schedule_times: jax.Array
    schedule_values: jax.Array
    gamma_d: jax.Array
    psi_d_world: jax.Array
    gains: RCMGains
    K_P: jax.Array
    K_D: jax.Array
    K_0: jax.Array
    force: profiles.ForceProfile
    contact: profiles.TrocarContact
    K_react: jax.Array
    reaction_threshold: jax.Array
    reaction_step: jax.Array
    reaction_period: jax.Array
    noise_std: jax.Array
    seed: jax.Array
    mass_scale: jax.Array
    com_scale: jax.Array
    inertia_scale: jax.Array
    joint_damping: jax.Array
    coulomb: jax.Array
    settle_time: jax.Array
    dt: float = _static(1e-3)
    n_substeps: int = _static(1)
    duration: float = _static(10.0)
    log_every: int = _static(10)
    reaction: str = _static("off")
    velocity: str = _static("true")
    options: ControlOptions = _static(ControlOptions())
    backend: str = _static("model")

    @property
    def n_steps(self) -> int:
        return int(round(self.duration / self.dt))

    def replace(self, **changes) -> Scenario:
        return dataclasses.replace(self, **changes)


# --------------------------------------------------------------------------------------------
# The TOML schema: section -> key -> (kind, shape or None, default from the thesis, check)
# kinds: "float", "int", "str", "bool"; shape () scalar, (n,) vector, None any length.
_T = thesis_scenario_table()
_SCHEMA: dict[str, dict[str, tuple]] = {
    "task": {
        "trocar_world": ("float", (3,), _T["trocar_world"], None),
        "q0": ("float", (7,), _T["q0"], None),
        "lambda0": ("float", (), _T["lambda0"], "unit"),
        "lambda_schedule": ("float", None, [_T["lambda0"]], "unit"),
        "lambda_schedule_times": ("float", None, [0.0], "nonneg"),
        "gamma_deg": ("float", (), 60.0, None),
        "psi_world_deg": ("float", (), -135.0, None),
    },
    "control": {
        "K_rcm": ("float", (3,), _T["K_rcm"], "nonneg"),
        "K_t": ("float", (3,), _T["K_t"], "nonneg"),
        "K_lambda": ("float", (), _T["K_lambda"], "nonneg"),
        "K_range": ("float", (), 0.0, "nonneg"),
        "damping": ("float", (), 1e-3, "nonneg"),
        "clamp": ("float", (), _T["command_clamp"], "pos"),
        "lambda_margin": ("float", (), 0.1, "pos"),
        "extended": ("bool", (), True, None),
        "pinv": ("str", (), "dls", ("dls", "svd")),
        "weight_lambda": ("bool", (), True, None),
    },
    "torque": {
        "K_P": ("float", (7,), [2500.0] * 7, "nonneg"),
        "K_D": ("float", (7,), [100.0] * 7, "nonneg"),
    },
    "observer": {"K_0": ("float", (7,), _T["K_0"], "pos")},
    "timing": {
        "dt": ("float", (), 1e-3, "pos"),
        "substeps": ("int", (), 1, "pos"),
        "duration": ("float", (), 10.0, "pos"),
        "log_every": ("int", (), 10, "pos"),
        "settle_time": ("float", (), 2.0, "nonneg"),
    },
    "force": {
        "kind": (
            "str",
            (),
            "none",
            (
                "none",
                "constant",
                "square",
                "sine",
                "breathing",
                "heartbeat",
                "breathing_heartbeat",
                "ramp",
            ),
        ),
        "amplitude": ("float", (), 2.0, "nonneg"),
        "frequency": ("float", (), 0.25, "nonneg"),
        "amplitude2": ("float", (), profiles.DEFAULT_AMPLITUDES["heartbeat_N"], "nonneg"),
        "frequency2": ("float", (), profiles.DEFAULT_AMPLITUDES["heartbeat_Hz"], "nonneg"),
        "ramp_duration": ("float", (), 5.0, "nonneg"),
        "direction": ("float", (3,), [1.0, 0.0, 0.0], "unitvec"),
        "t_on": ("float", (), 1.0, "nonneg"),
    },
    "contact": {
        "stiffness": ("float", (), 0.0, "nonneg"),
        "damping": ("float", (), 0.0, "nonneg"),
        "motion_amp": ("float", (3,), [0.0, 0.0, 0.0], None),
        "motion_hz": ("float", (), 0.25, "nonneg"),
    },
    "reaction": {
        "mode": ("str", (), "off", ("off", "threshold", "admittance")),
        "K_react": ("float", (), 0.0, "nonneg"),
        "threshold": ("float", (), _T["reaction_threshold_N"], "nonneg"),
        "step": ("float", (), _T["reaction_step_m"], "nonneg"),
        "period": ("float", (), 0.05, "pos"),
    },
    "sensing": {
        "noise_std": ("float", (), 0.0, "nonneg"),
        "velocity": ("str", (), "true", ("true", "difference")),
        "seed": ("int", (), 0, "nonneg"),
    },
    "mismatch": {
        "mass_scale": ("float", (7,), [1.0] * 7, "pos"),
        "com_scale": ("float", (7,), [1.0] * 7, None),
        "inertia_scale": ("float", (7,), [1.0] * 7, "pos"),
        "joint_damping": ("float", (7,), [0.0] * 7, "nonneg"),
        "coulomb": ("float", (7,), [0.0] * 7, "nonneg"),
    },
    "sim": {"backend": ("str", (), "model", ("model", "mjx"))},
}

REACH_M = 0.4 + 0.39  # shoulder to wrist of the LWR 4+ (d3 + d5)


def _check_value(where: str, value: Any, kind: str, shape, check):
    if kind == "str":
        if not isinstance(value, str):
            raise ValueError(f"{where}: expected a string, got {type(value).__name__}")
        if isinstance(check, tuple) and value not in check:
            raise ValueError(f"{where}: expected one of {list(check)}, got {value!r}")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise ValueError(f"{where}: expected true or false, got {value!r}")
        return value
    if kind == "int" and (isinstance(value, bool) or not isinstance(value, int)):
        raise ValueError(f"{where}: expected an integer, got {value!r}")
    flat = value if isinstance(value, list) else [value]
    for v in flat:
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ValueError(f"{where}: expected numbers, got {value!r}")
    arr = np.asarray(value, dtype=np.float64)
    if shape is not None and arr.shape != shape:
        want = "a number" if shape == () else f"a list of {shape[0]} numbers"
        raise ValueError(f"{where}: expected {want}, got {value!r}")
    if shape is None and arr.ndim != 1:
        raise ValueError(f"{where}: expected a list of numbers, got {value!r}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{where}: values must be finite, got {value!r}")
    if check == "nonneg" and np.any(arr < 0):
        raise ValueError(f"{where}: expected values >= 0, got {value!r}")
    if check == "pos" and np.any(arr <= 0):
        raise ValueError(f"{where}: expected values > 0, got {value!r}")
    if check == "unit" and np.any((arr < 0) | (arr > 1)):
        raise ValueError(f"{where}: lambda must lie in [0, 1], got {value!r}")
    if check == "unitvec" and not np.isclose(np.linalg.norm(arr), 1.0, atol=1e-6):
        raise ValueError(f"{where}: expected a unit vector, got {value!r}")
    return value


def validate(doc: dict, source: str = "scenario") -> dict:
    """Check a scenario document (parsed TOML) and fill defaults; returns {section: {key: value}}.

    Raises ValueError naming `section.key` for unknown keys, wrong types and out-of-range values.
    """
    if not isinstance(doc, dict):
        raise ValueError(f"{source}: expected a table of sections")
    out: dict[str, dict[str, Any]] = {}
    for section in doc:
        if section not in _SCHEMA:
            raise ValueError(
                f"{source}: unknown section [{section}]; expected one of {sorted(_SCHEMA)}"
            )
        if not isinstance(doc[section], dict):
            raise ValueError(f"{source}: [{section}] must be a table")
        for key in doc[section]:
            if key not in _SCHEMA[section]:
                raise ValueError(
                    f"{source}: unknown key {section}.{key}; "
                    f"expected one of {sorted(_SCHEMA[section])}"
                )
    for section, keys in _SCHEMA.items():
        out[section] = {}
        given = doc.get(section, {})
        for key, (kind, shape, default, check) in keys.items():
            value = given.get(key, default)
            out[section][key] = _check_value(
                f"{source}: {section}.{key}", value, kind, shape, check
            )
    _cross_checks(out, source)
    return out


def _cross_checks(cfg: dict, source: str):
    task, timing = cfg["task"], cfg["timing"]
    if len(task["lambda_schedule"]) != len(task["lambda_schedule_times"]):
        raise ValueError(
            f"{source}: task.lambda_schedule and task.lambda_schedule_times must have equal "
            f"lengths ({len(task['lambda_schedule'])} != {len(task['lambda_schedule_times'])})"
        )
    times = task["lambda_schedule_times"]
    if times[0] != 0 or any(b <= a for a, b in zip(times, times[1:], strict=False)):
        raise ValueError(f"{source}: task.lambda_schedule_times must start at 0 and increase")
    dt = timing["dt"]
    k0dt = np.asarray(cfg["observer"]["K_0"]) * dt
    if np.any(k0dt >= 2):
        i = int(np.argmax(k0dt >= 2))
        raise ValueError(
            f"{source}: observer.K_0[{i}] * timing.dt = {k0dt[i]:.3g}; the discrete observer "
            "needs K_0 dt < 2 (stable) and < 1 (no ringing)"
        )
    n = timing["duration"] / dt
    if abs(n - round(n)) > 1e-6 * max(1.0, n):
        raise ValueError(f"{source}: timing.duration must be a multiple of timing.dt")
    if round(n) % timing["log_every"]:
        raise ValueError(
            f"{source}: timing.log_every ({timing['log_every']}) must divide the number of "
            f"steps ({round(n)})"
        )
    # Reachability: P6 at the largest lambda_d must lie within the arm's shoulder-wrist reach.
    trocar_base_z = task["trocar_world"][2] - 0.3105  # base height of eq. 5.8
    horiz = math.hypot(task["trocar_world"][0], task["trocar_world"][1])
    g = math.radians(task["gamma_deg"])
    L = 0.078 + 0.23
    for lam in task["lambda_schedule"] + [task["lambda0"]]:
        # P6 on the side toward the base (psi default): conservative distance estimate
        dx = horiz - lam * L * math.cos(g)
        dz = trocar_base_z + lam * L * math.sin(g)
        if math.hypot(dx, dz) > REACH_M:
            raise ValueError(
                f"{source}: task.trocar_world {task['trocar_world']} is unreachable: P6 would lie "
                f"{math.hypot(dx, dz):.3f} m from the shoulder at lambda_d = {lam} "
                f"(reach {REACH_M} m)"
            )


def scenario_from_config(cfg: dict, dtype=None) -> Scenario:
    """Build a `Scenario` from a validated config (see `validate`)."""
    dtype = dtype or jnp.zeros(()).dtype

    def f(x):
        return jnp.asarray(x, dtype)

    task, ctl, tq, tim = cfg["task"], cfg["control"], cfg["torque"], cfg["timing"]
    fc, ct, re, se, mm = (cfg[k] for k in ("force", "contact", "reaction", "sensing", "mismatch"))
    u = np.asarray(fc["direction"], np.float64)
    kind, amp, hz, t_on = fc["kind"], fc["amplitude"], fc["frequency"], fc["t_on"]
    if kind == "none":
        force = profiles.no_force(dtype)
    elif kind == "constant":
        force = profiles.constant(amp, u, t_on, dtype)
    elif kind == "square":
        force = profiles.square(amp, hz, u, t_on, dtype)
    elif kind in ("sine", "breathing", "heartbeat"):
        force = profiles.sine(amp, hz, u, t_on, dtype)
    elif kind == "breathing_heartbeat":
        force = profiles.breathing_heartbeat(
            amp, hz, fc["amplitude2"], fc["frequency2"], u, t_on, dtype
        )
    else:  # ramp: amplitude reached after ramp_duration
        rate = amp / max(fc["ramp_duration"], 1e-9)
        force = profiles.ramp(rate, fc["ramp_duration"], u, t_on, dtype)
    force = jax.tree_util.tree_map(f, force)
    contact = profiles.TrocarContact(
        stiffness=f(ct["stiffness"]),
        damping=f(ct["damping"]),
        p_inc0=f(task["trocar_world"]),
        motion_amp=f(ct["motion_amp"]),
        motion_hz=f(ct["motion_hz"]),
    )
    gains = RCMGains(
        K_rcm=f(ctl["K_rcm"]),
        K_t=f(ctl["K_t"]),
        K_lambda=f(ctl["K_lambda"]),
        K_range=f(ctl["K_range"]),
        damping=f(ctl["damping"]),
        clamp=f(ctl["clamp"]),
        lambda_margin=f(ctl["lambda_margin"]),
    )
    return Scenario(
        trocar_world=f(task["trocar_world"]),
        q0=f(task["q0"]),
        lambda0=f(task["lambda0"]),
        schedule_times=f(task["lambda_schedule_times"]),
        schedule_values=f(task["lambda_schedule"]),
        gamma_d=f(math.radians(task["gamma_deg"])),
        psi_d_world=f(math.radians(task["psi_world_deg"])),
        gains=gains,
        K_P=f(tq["K_P"]),
        K_D=f(tq["K_D"]),
        K_0=f(cfg["observer"]["K_0"]),
        force=force,
        contact=contact,
        K_react=f(re["K_react"]),
        reaction_threshold=f(re["threshold"]),
        reaction_step=f(re["step"]),
        reaction_period=f(re["period"]),
        noise_std=f(se["noise_std"]),
        seed=jnp.asarray(se["seed"], jnp.uint32),
        mass_scale=f(mm["mass_scale"]),
        com_scale=f(mm["com_scale"]),
        inertia_scale=f(mm["inertia_scale"]),
        joint_damping=f(mm["joint_damping"]),
        coulomb=f(mm["coulomb"]),
        settle_time=f(tim["settle_time"]),
        dt=float(tim["dt"]),
        n_substeps=int(tim["substeps"]),
        duration=float(tim["duration"]),
        log_every=int(tim["log_every"]),
        reaction=re["mode"],
        velocity=se["velocity"],
        options=ControlOptions(
            extended=ctl["extended"], pinv=ctl["pinv"], weight_lambda=ctl["weight_lambda"]
        ),
        backend=cfg["sim"]["backend"],
    )


def make_scenario(overrides: dict | None = None, dtype=None, source: str = "scenario") -> Scenario:
    """A scenario from thesis defaults plus `overrides` ({section: {key: value}}), validated."""
    return scenario_from_config(validate(overrides or {}, source), dtype)


def load_fragment(path: str | Path) -> dict:
    """A scenario TOML fragment ({section: {key: value}}, e.g. `rcm-jax tune`'s tuned_gains.toml)
    whose sections and keys are checked against the scenario schema (values are checked when
    the fragment is merged into a scenario)."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: not valid TOML: {err}") from err
    for section, body in doc.items():
        if section not in _SCHEMA:
            raise ValueError(
                f"{path}: unknown section [{section}]; expected one of {sorted(_SCHEMA)}"
            )
        if not isinstance(body, dict):
            raise ValueError(f"{path}: [{section}] must be a table")
        for key in body:
            if key not in _SCHEMA[section]:
                known = sorted(_SCHEMA[section])
                raise ValueError(f"{path}: unknown key {section}.{key}; expected one of {known}")
    return doc


def merge_config(base: dict, over: dict) -> dict:
    """{section: {key: value}} of `base` with `over`'s keys replacing base's, section by section."""
    out = {k: dict(v) for k, v in base.items()}
    for section, body in over.items():
        out.setdefault(section, {}).update(body)
    return out


def load_scenario(path: str | Path, dtype=None) -> Scenario:
    """Read and validate a scenario TOML file (errors name the file and the key)."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: not valid TOML: {err}") from err
    return make_scenario(doc, dtype, source=str(path))
