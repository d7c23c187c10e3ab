"""The RCM under tool-tissue force: the thesis's loop against the loops that hold it.

`rcm-jax force-study` (`run_study`) runs, for each row of `ROWS` (a gain set and a loop
structure: where the RCM law reads its joints, `control.feedback`, and which estimated external
torque the joint controller cancels, `torque.compensation`), one batch of scenarios at the
converged pose `Q_CONV` (`family`, `noisy_family`), and writes to `results/rcm_under_force/`
each row's numbers (`row_metrics`) in `study.csv` and `study.md` (with the issue's targets, a
stability scan of the reaction loop, the residual compensation with model mismatch and a check
of the tuned row on the `mjx` backend) and the traces behind them in `fig_*.png`.

All runs are float32 on the `model` backend (as the CLI runs), 8 s at 1 kHz, with the thesis
table as the controller's model and its consistent twin as the simulated arm (no mismatch). The
tuned row reads the gains `rcm-jax tune sweeps/tune_force.toml` wrote (`tuned_gains.toml`).

Over 400 lines because it is one study: its rows, its scans and its report, which read as one.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from rcm_jax.core.params import Q_CONV, lwr4plus
from rcm_jax.loop import safety, sim
from rcm_jax.loop.scenario import make_scenario, merge_config

DURATION = 8.0  # s of every run
T_ON = 0.5  # s, onset of the constant and periodic forces
STEADY = 4.0  # s: steady-state windows start here
SETTLE = 2.0  # s: the periodic and contact windows start here
FORCE_N = 5.0  # N, the constant force
NOISE = 1e-5  # rad, encoder noise of the estimation runs
DEFAULT_TUNED = Path("results/rcm_under_force/tuning/tuned_gains.toml")
DEFAULT_RECOMMENDED = Path("sweeps/scenarios/rcm_under_force.toml")
# the tables of the recommended file that make the loop (its other tables are its example run)
LOOP_SECTIONS = ("control", "torque", "observer", "reaction")

_ARM = {"control": {"feedback": "measured"}}  # the RCM law reads the measured joints
_RESIDUAL, _FORCE = ({"torque": {"compensation": c}} for c in ("residual", "force"))
STRUCTURES = {  # name -> scenario overrides of the loop's structure
    "thesis loop": {},
    "RCM on the arm": _ARM,
    "residual comp.": _RESIDUAL,
    "force comp.": _FORCE,
    "arm + residual": _ARM | _RESIDUAL,
    "arm + force": _ARM | _FORCE,
    "arm + residual, threshold": _ARM | _RESIDUAL | {"reaction": {"mode": "threshold"}},
    "arm + residual, filtered": _ARM | _RESIDUAL | {"observer": {"filter_hz": 0.5}},
}
GAINS = {  # name -> scenario overrides of the gains (K_react: of the reaction runs)
    "thesis": {"reaction": {"K_react": 0.02}},
    "fast": {
        "control": {"K_rcm": [20.0] * 3, "K_t": [20.0] * 3},
        "observer": {"K_0": [50.0] * 7},
        "reaction": {"K_react": 0.1},
    },
}
ROWS = (
    ("thesis", "thesis loop"),
    ("thesis", "arm + residual"),
    *(("fast", s) for s in STRUCTURES),
    ("tuned", "arm + residual"),
    ("tuned", "arm + residual, filtered"),
    ("recommended", "loop"),
    ("recommended", "trocar frame"),
    ("recommended", "split estimate"),
)
# the recommended loop's variants beyond the thesis (issue 38): its RCM law in the trocar frame
# (`control.formulation`), its estimate split into the incision's and the tip's force, the
# reaction reading the incision's (`observer.split`)
RECOMMENDED_VARIANTS = {
    "loop": {},
    "trocar frame": {"control": {"formulation": "trocar"}},
    "split estimate": {"observer": {"split": True}},
}
# a 2 N press of the tool tip on tissue (500 N/m, 4 mm), from T_ON, beside the moving incision
TIP_PRESS = {"enabled": True, "stiffness": 500.0, "damping": 2.0, "offset": [0.0, 0.0, 0.004]}
SCAN = {"K_rcm": (0.5, 5.0, 20.0, 100.0), "K_0": (10.0, 50.0), "K_react": (0.05, 0.1, 0.2)}
# reaction off inside a row's program (its mode is static): no admittance gain, and a threshold
# no estimate reaches, and the scheduled reaction's probe still
NO_REACTION = {"reaction": {"K_react": 0.0, "threshold": 1e9, "dither_amp": 0.0}}
COMP_SCAN = {"K_comp": (0.5, 1.0), "mass_scale": (0.8, 1.2)}  # with mismatch, fast gains
FIGURE_STRUCTURES = ("thesis loop", "RCM on the arm", "residual comp.", "arm + residual")


def _merge(*docs: dict) -> dict:
    out: dict = {}
    for d in docs:
        out = merge_config(out, d)
    return out


def base_doc() -> dict:
    """The document every row starts from: the converged pose, DURATION s, admittance on, and
    the tip contact in the program (pressing only in the family's "contact on, tip press": one
    static configuration for every run of a row)."""
    return {
        "task": {"q0": list(Q_CONV)},
        "timing": {"duration": DURATION, "log_every": 10, "settle_time": SETTLE},
        "reaction": {"mode": "admittance"},
        "tip": {"enabled": True},
    }


def family(row_doc: dict) -> dict[str, dict]:
    """The scenarios of one row (one compiled program: equal static fields): name -> document.
    K_react stays as the row sets it only in the reaction run; elsewhere it is 0 (no reaction)."""
    k_react = row_doc.get("reaction", {}).get("K_react", 0.0)
    out = {}
    for axis, d in zip("xyz", np.eye(3), strict=True):
        force = {"kind": "constant", "amplitude": FORCE_N, "t_on": T_ON, "direction": d.tolist()}
        out[f"constant {axis}"] = _merge(row_doc, NO_REACTION, {"force": force})
    bh = {"kind": "breathing_heartbeat", "amplitude": 2.0, "frequency": 0.25}
    bh |= {"amplitude2": 0.5, "frequency2": 1.2, "t_on": T_ON}
    out["breathing"] = _merge(row_doc, NO_REACTION, {"force": bh})
    contact = {"stiffness": 300.0, "damping": 5.0, "motion_amp": [0.005, 0.0, 0.0]}
    contact |= {"motion_hz": 0.25}
    out["contact off"] = _merge(row_doc, NO_REACTION, {"contact": contact})
    react = {"reaction": {"K_react": k_react}}
    out["contact on"] = _merge(row_doc, react, {"contact": contact})
    # the tool also pushes (breathing 2 N): the admittance reacts to the estimate's sum and
    # settles where the tissue's force balances the tool's, away from the incision
    out["contact on, tool force"] = _merge(row_doc, react, {"contact": contact}, {"force": bh})
    # the tip presses tissue (2 N): the single-point estimate sums it with the incision's force
    tip = {"tip": TIP_PRESS | {"t_on": T_ON}}
    out["contact on, tip press"] = _merge(row_doc, react, {"contact": contact}, tip)
    return out


def noisy_family(row_doc: dict) -> dict[str, dict]:
    """Constant forces of 1, 3, 5 N along x with encoder noise and velocities by differences."""
    out = {}
    for i, f in enumerate((1.0, 3.0, 5.0)):
        force = {"kind": "constant", "amplitude": f, "t_on": T_ON, "direction": [1.0, 0.0, 0.0]}
        sensing = {"noise_std": NOISE, "velocity": "difference", "seed": i}
        out[f"noisy {f:g} N"] = _merge(row_doc, NO_REACTION, {"force": force}, {"sensing": sensing})
    return out


def _run(docs: dict[str, dict], backend: str = "model") -> dict[str, dict[str, np.ndarray]]:
    """One batch of the documents `docs` (name -> scenario document): name -> {Trajectory field:
    NumPy array (S, ...)} plus `lost_reasons` (`rcm_jax.loop.safety`; the study reports lost
    runs itself, so `simulate_batch` does not warn)."""
    names = list(docs)
    batch = sim.stack(
        [make_scenario(_merge(docs[n], {"sim": {"backend": backend}}), source=n) for n in names]
    )
    traj = sim.simulate_batch(batch, warn=False)
    p = lwr4plus()
    reasons = np.asarray(safety.batch_safety(traj, batch, p.q_min, p.q_max)["lost_reasons"])
    arrays = {k: np.asarray(v, np.float64) for k, v in traj._asdict().items()}
    arrays["lost_reasons"] = reasons
    return {n: {k: v[i] for k, v in arrays.items()} for i, n in enumerate(names)}


def _rms(x) -> float:
    return float(np.sqrt(np.mean(x**2)))


def _contact_rms(tr: dict) -> float:
    """RMS |f_ext| over t >= SETTLE, N."""
    return float(np.sqrt(np.mean(np.sum(tr["f_ext"][tr["t"] >= SETTLE] ** 2, axis=1))))


def _incision_max_mm(tr: dict) -> float:
    """The RCM point's largest distance from the true incision over t >= SETTLE, mm."""
    w = tr["t"] >= SETTLE
    return float(np.max(np.linalg.norm(tr["p_rcm"][w] - tr["trocar_true"][w], axis=1)) * 1e3)


def _contact_point(off: dict, on: dict) -> dict:
    """One contact point of the recommended loop's tables: contact RMS without and with
    reaction (N), the RCM point's largest distance from the incision (mm), lost."""
    return dict(
        off=_contact_rms(off), on=_contact_rms(on), incision=_incision_max_mm(on), lost=unstable(on)
    )


def _estimate_errors(tr: dict, amplitude: float) -> tuple[float, float]:
    """(RMS, bias) of f_hat - f_ext over t >= STEADY relative to `amplitude`: the RMS of
    |f_hat - f_ext| (the scatter included), and |mean f_hat - mean f_ext| (the scatter averaged
    out: what an estimate averaged over those 4 s would be off by)."""
    w = tr["t"] >= STEADY
    err = tr["f_hat"][w] - tr["f_ext"][w]
    rms = _rms(np.linalg.norm(err, axis=1)) / amplitude
    return rms, float(np.linalg.norm(np.mean(err, axis=0)) / amplitude)


def row_metrics(runs: dict, noisy: dict) -> dict[str, float]:
    """The study's numbers of one row (mm, N, %, N*m), from `family`'s runs and
    `noisy_family`'s (name -> {Trajectory field: NumPy array (S, ...)}); `diverged` is 1.0 or
    0.0. A window that holds no sample gives NaN."""
    out = constant_metrics(runs)
    bh = runs["breathing"]
    w = bh["t"] >= SETTLE
    out["breathing_rcm_rms_mm"] = _rms(bh["e_rcm"][w]) * 1e3
    out["breathing_task_max_mm"] = float(np.max(bh["e_task"][w])) * 1e3
    out["torque_rms_Nm"] = _rms(bh["tau_cmd"][w])
    # the torque's variation about its mean (gravity holds most of the RMS), worst of the
    # breathing run and the noisy runs (where a compensation feeds the noise into the torque)
    out["torque_variation_Nm"] = max(
        _rms(tr["tau_cmd"][ww] - tr["tau_cmd"][ww].mean(axis=0))
        for tr, ww in [(bh, w)] + [(n, n["t"] >= STEADY) for n in noisy.values()]
    )
    errors = [_estimate_errors(tr, float(name.split()[1])) for name, tr in noisy.items()]
    out["estimate_error_noise_pct"] = 100 * max(rms for rms, _ in errors)
    out["estimate_bias_noise_pct"] = 100 * max(bias for _, bias in errors)
    for mode in ("off", "on"):
        out[f"contact_rms_{mode}_N"] = _contact_rms(runs[f"contact {mode}"])
    off = out["contact_rms_off_N"]
    out["contact_reduction_pct"] = (
        100 * (1 - out["contact_rms_on_N"] / off) if off > 0 else float("nan")
    )
    for key, name in (
        ("max", "contact on"),
        ("tool_force", "contact on, tool force"),
        ("tip_press", "contact on, tip press"),
    ):
        out[f"incision_error_{key}_mm"] = _incision_max_mm(runs[name])
    tip = runs["contact on, tip press"]
    w = tip["t"] >= STEADY
    err = np.sqrt(np.mean(np.sum((tip["f_tip_hat"][w] - tip["f_tip"][w]) ** 2, axis=-1)))
    scale = _rms(np.linalg.norm(tip["f_tip"][w], axis=-1))
    out["tip_estimate_error_pct"] = 100 * err / scale if scale > 0 else float("nan")
    out["diverged"] = float(any(unstable(tr) for tr in [*runs.values(), *noisy.values()]))
    return {k: out[k] for k in ROW_KEYS}


# the columns of study.csv, in order
ROW_KEYS = (
    "rcm_per_N_x_mm",
    "rcm_per_N_y_mm",
    "rcm_per_N_z_mm",
    "rcm_after_1s_max_mm",
    "rcm_after_1s_worst_mm",
    "rcm_per_N_worst_mm",
    "breathing_rcm_max_mm",
    "breathing_rcm_rms_mm",
    "breathing_task_max_mm",
    "torque_rms_Nm",
    "torque_variation_Nm",
    "estimate_error_pct",
    "estimate_error_noise_pct",
    "estimate_bias_noise_pct",
    "contact_rms_off_N",
    "contact_rms_on_N",
    "contact_reduction_pct",
    "incision_error_max_mm",
    "incision_error_tool_force_mm",
    "incision_error_tip_press_mm",
    "tip_estimate_error_pct",
    "diverged",
)


def constant_metrics(runs: dict) -> dict[str, float]:
    """The numbers of the constant-force and breathing runs (`FORCE_RUNS` of `runs`): the RCM
    error per newton along each axis and in the worst direction, 1 s after the onset, the
    breathing RCM error's max (mm) and the constant x force's estimate error (%)."""

    def late_max_mm(t, e):  # the largest error from 1 s after the onset on
        late = e[t >= T_ON + 1.0]
        return float(np.max(late)) * 1e3 if late.size else float("nan")

    out: dict[str, float] = {}
    after = []
    for axis in "xyz":
        tr = runs[f"constant {axis}"]
        out[f"rcm_per_N_{axis}_mm"] = float(np.mean(tr["e_rcm"][tr["t"] >= STEADY])) * 1e3 / FORCE_N
        after.append(late_max_mm(tr["t"], tr["e_rcm"]))
    out["rcm_after_1s_max_mm"] = max(after)
    # any direction: the RCM error is linear in the force, M(t) f with M's columns the
    # responses to the three axes; the worst direction's error is sigma_max(M(t)) |f|
    resp = np.stack(
        [runs[f"constant {a}"]["p_rcm"] - runs[f"constant {a}"]["trocar_ref"] for a in "xyz"],
        axis=-1,
    )  # (S, 3, 3) m per FORCE_N
    t = runs["constant x"]["t"]
    sigma = np.linalg.svd(resp, compute_uv=False)[:, 0]  # (S,) m for FORCE_N
    out["rcm_after_1s_worst_mm"] = late_max_mm(t, sigma)
    out["rcm_per_N_worst_mm"] = float(np.mean(sigma[t >= STEADY])) * 1e3 / FORCE_N
    bh = runs["breathing"]
    out["breathing_rcm_max_mm"] = float(np.max(bh["e_rcm"][bh["t"] >= SETTLE])) * 1e3
    out["estimate_error_pct"] = 100 * _estimate_errors(runs["constant x"], FORCE_N)[0]
    return out


def unstable(tr: dict) -> bool:
    """Lost (`rcm_jax.loop.safety`, the scenario's default `[safety]` bounds: the trocar
    reference 50 mm from its start, a tissue force above 20 N, an RCM or RCM-incision error
    above 20 mm, a joint out of range, a growing error), diverged (the loop's flag, non-finite,
    joint speed above 100 rad/s, RCM error above 0.5 m) or growing: the RCM error's RMS over
    the last third of the window t >= SETTLE more than 3 times (and 0.1 mm above) its RMS over
    the first third (for thirds of about 2 s or more; the study's are 2 s)."""
    if int(tr.get("lost_reasons", 0)) != 0:
        return True
    if bool(np.any(tr["diverged"])) or not np.all(np.isfinite(tr["q"])):
        return True
    if float(np.max(np.abs(tr["qd"]))) > 100.0 or float(np.max(tr["e_rcm"])) > 0.5:
        return True
    t, e = tr["t"], tr["e_rcm"]
    third = (t[-1] - SETTLE) / 3
    if third < 1.9:  # thirds shorter than about half the 4 s breathing period compare phases
        return False
    early = e[(t >= SETTLE) & (t < SETTLE + third)]
    late = e[t > t[-1] - third]
    if not early.size or not late.size:
        return False
    return _rms(late) > 3 * _rms(early) and _rms(late) > 1e-4


TARGETS = (  # (text, metric, bound, better): the issue's targets
    (
        "constant 5 N, any direction: RCM error 1 s after onset <= 0.5 mm (worst direction)",
        "rcm_after_1s_worst_mm",
        0.5,
        "<=",
    ),
    ("breathing 2 N + heartbeat 0.5 N: RCM error max <= 1 mm", "breathing_rcm_max_mm", 1.0, "<="),
    (
        "trocar contact: reaction lowers the contact-force RMS by >= 80 %",
        "contact_reduction_pct",
        80.0,
        ">=",
    ),
    (
        "trocar contact with reaction: RCM error against the moving incision <= 1 mm",
        "incision_error_max_mm",
        1.0,
        "<=",
    ),
    ("constant force estimate error <= 0.5 % without noise", "estimate_error_pct", 0.5, "<="),
)


def _met(value: float, bound: float, sense: str) -> bool:
    return value <= bound if sense == "<=" else value >= bound


def row_doc(
    gains: str, structure: str, tuned: dict | None, recommended: dict | None = None
) -> dict:
    """One row's scenario document: `base_doc`, the gain set `gains` (a name of GAINS, or
    "tuned": the `tuned` fragment), the loop structure `structure` (a name of STRUCTURES); or,
    for gains "recommended", the LOOP_SECTIONS of the `recommended` document (the file
    `sweeps/scenarios/rcm_under_force.toml`), structure and gains both, with the variant
    `structure` of RECOMMENDED_VARIANTS ("loop": the file's own)."""
    if gains == "recommended":
        loop = {k: v for k, v in (recommended or {}).items() if k in LOOP_SECTIONS}
        return _merge(base_doc(), loop, RECOMMENDED_VARIANTS[structure])
    g = tuned if gains == "tuned" else GAINS[gains]
    return _merge(base_doc(), g or {}, STRUCTURES[structure])


def _label(gains: str, structure: str) -> str:
    if gains == "recommended":
        return "recommended loop" + ("" if structure == "loop" else f", {structure}")
    return f"{gains} gains, {structure}"


def stability_scan() -> list[dict]:
    """Contact with reaction, "arm + residual", over SCAN (one batch): diverged or not."""
    contact = family(row_doc("thesis", "arm + residual", None))["contact on"]
    points = {
        f"K_rcm {k:g}, K_0 {k0:g}, K_react {kr:g}": (k, k0, kr)
        for k, k0, kr in itertools.product(SCAN["K_rcm"], SCAN["K_0"], SCAN["K_react"])
    }
    docs = {}
    for name, (k, k0, kr) in points.items():
        gains = {"control": {"K_rcm": [k] * 3, "K_t": [k] * 3}, "observer": {"K_0": [k0] * 7}}
        docs[name] = _merge(contact, gains, {"reaction": {"K_react": kr}})
    runs = _run(docs)
    out = []
    for name, (k, k0, kr) in points.items():
        bad = unstable(runs[name])
        f_rms = np.nan if bad else _contact_rms(runs[name])
        out.append(dict(K_rcm=k, K_0=k0, K_react=kr, diverged=bad, contact_rms_N=f_rms))
    return out


def compensation_scan() -> list[dict]:
    """Residual compensation with model mismatch (every link's mass and inertia scaled), fast
    gains, on the breathing run and the contact run with reaction: unstable or not, RCM error
    max (mm) and contact RMS (N)."""
    fam = family(row_doc("fast", "arm + residual", None))
    cases = {
        f"{member}, K_comp {k_comp:g}, mass x{scale:g}": (member, k_comp, scale)
        for k_comp, scale in itertools.product(COMP_SCAN["K_comp"], COMP_SCAN["mass_scale"])
        for member in ("breathing", "contact on")
    }
    docs = {}
    for name, (member, k_comp, scale) in cases.items():
        mismatch = {"mass_scale": [scale] * 7, "inertia_scale": [scale] * 7}
        docs[name] = _merge(fam[member], {"torque": {"K_comp": k_comp}, "mismatch": mismatch})
    runs = _run(docs)
    out = []
    for name, (member, k_comp, scale) in cases.items():
        tr = runs[name]
        row = dict(run=member, K_comp=k_comp, mass_scale=scale, unstable=unstable(tr))
        row["rcm_max_mm"] = row["force_rms_N"] = np.nan
        if not row["unstable"]:
            row["rcm_max_mm"] = float(np.max(tr["e_rcm"][tr["t"] >= SETTLE])) * 1e3
            row["force_rms_N"] = _contact_rms(tr)
        out.append(row)
    return out


# The held-out grid of the envelope (never tuned on, `sweeps/tune_force.toml` draws elsewhere):
# tissue stiffness x incision motion x the arm's mass and inertia against the model x encoder
# noise with velocities by differences; the tissue's damping stays at ENVELOPE_DAMPING
ENVELOPE_STIFFNESS = (50.0, 158.0, 500.0, 1581.0, 5000.0)  # N/m, log-spaced
ENVELOPE_DAMPING = 5.0  # N s/m
ENVELOPE_MOTIONS = {  # name -> the contact's motion keys (breathing, plus heartbeat)
    "5 mm x, 0.25 Hz": {"motion_amp": [0.005, 0.0, 0.0], "motion_hz": 0.25},
    "15 mm y, 0.5 Hz + 2 mm x, 1.2 Hz": {
        "motion_amp": [0.0, 0.015, 0.0],
        "motion_hz": 0.5,
        "motion2_amp": [0.002, 0.0, 0.0],
        "motion2_hz": 1.2,
    },
    "10 mm xy, 0.1 Hz + 2 mm y, 1.5 Hz": {
        "motion_amp": [0.00707, 0.00707, 0.0],
        "motion_hz": 0.1,
        "motion2_amp": [0.0, 0.002, 0.0],
        "motion2_hz": 1.5,
    },
}
ENVELOPE_MASS = (0.8, 1.0, 1.2)  # every link's mass and inertia, simulated over model
ENVELOPE_NOISE = (False, True)  # NOISE rad encoder noise, velocities by differences
FORCE_RUNS = ("constant x", "constant y", "constant z", "breathing")


def envelope_docs(row_doc: dict, noise: bool) -> dict[str, dict]:
    """The grid's scenarios of one row and noise setting (one compiled program): the force
    runs (`FORCE_RUNS`) per mass scale and the contact runs without and with reaction per
    stiffness, motion and mass scale; name -> document, "run | stiffness | motion | mass"."""
    fam = family(row_doc)
    sensing = {"sensing": {"noise_std": NOISE, "velocity": "difference"}} if noise else {}
    out = {}
    for m in ENVELOPE_MASS:
        mis = {"mismatch": {"mass_scale": [m] * 7, "inertia_scale": [m] * 7}}
        for name in FORCE_RUNS:
            out[f"{name} | - | - | {m:g}"] = _merge(fam[name], mis, sensing)
        for k in ENVELOPE_STIFFNESS:
            contact = {"stiffness": k, "damping": ENVELOPE_DAMPING}
            for motion_name, motion in ENVELOPE_MOTIONS.items():
                over = {"contact": contact | motion}
                for mode in ("off", "on"):
                    name = f"contact {mode} | {k:g} | {motion_name} | {m:g}"
                    out[name] = _merge(fam[f"contact {mode}"], over, mis, sensing)
    return out


def contact_ok(off_rms: float, on_rms: float) -> bool:
    """The issue's contact target at one point: with reaction at most 20 % of the RMS without,
    or at most 0.1 N where it is below 0.5 N without."""
    return on_rms <= (0.1 if off_rms < 0.5 else 0.2 * off_rms)


def envelope_points(label: str, doc: dict) -> list[dict]:
    """The grid's points of one row: one dict per contact point (stiffness, motion, mass,
    noise: contact RMS off and on, the RCM point's largest distance from the incision, lost)
    and per force point (mass, noise: the RCM error 1 s after a constant 5 N, worst direction,
    the breathing RCM error's max, the constant force's estimate error, lost)."""
    out = []
    for noise in ENVELOPE_NOISE:
        runs = _run(envelope_docs(doc, noise))
        for m in ENVELOPE_MASS:
            force = {n: runs[f"{n} | - | - | {m:g}"] for n in FORCE_RUNS}
            point = dict(row=label, kind="force", stiffness_N_per_m="-", motion="-")
            point |= dict(mass_scale=m, noise=noise, **constant_metrics(force))
            point["lost"] = any(unstable(tr) for tr in force.values())
            out.append(point)
            for k in ENVELOPE_STIFFNESS:
                for motion in ENVELOPE_MOTIONS:
                    off, on = (
                        runs[f"contact {x} | {k:g} | {motion} | {m:g}"] for x in ("off", "on")
                    )
                    point = dict(row=label, kind="contact", stiffness_N_per_m=k, motion=motion)
                    point |= dict(mass_scale=m, noise=noise)
                    point |= dict(
                        contact_rms_off_N=_contact_rms(off), contact_rms_on_N=_contact_rms(on)
                    )
                    point["incision_error_max_mm"] = _incision_max_mm(on)
                    # the row's loop is the run with reaction; without it, stiff tissue and a
                    # large motion exceed the force bound by design (the reference run)
                    point["lost"] = unstable(on)
                    point["reasons"] = ",".join(safety.reason_names(int(on["lost_reasons"])))
                    off_names = safety.reason_names(int(off["lost_reasons"]))
                    if unstable(off) and not off_names:
                        off_names = ["unstable"]
                    point["off_reasons"] = ",".join(off_names)
                    out.append(point)
    return out


ENVELOPE_TARGETS = (  # (text, key over the grid, bound): the issue's acceptance, worst point
    (
        "contact-force RMS with reaction <= 20 % of that without (<= 0.1 N below 0.5 N)",
        "contact",
        None,
    ),
    ("the RCM point within 1 mm of the moving incision", "incision_error_max_mm", 1.0),
    (
        "a constant 5 N in any direction moves the RCM <= 0.5 mm after 1 s",
        "rcm_after_1s_worst_mm",
        0.5,
    ),
    ("breathing plus heartbeat moves the RCM <= 1 mm", "breathing_rcm_max_mm", 1.0),
    ("a constant force estimated within 0.5 % without noise", "estimate_error_pct", 0.5),
)


def envelope_summary(points: list[dict]) -> dict:
    """One row's worst values over its grid `points`: per target of ENVELOPE_TARGETS the
    worst value and where, the contact points that miss their target, and the lost points."""
    contact = [p for p in points if p["kind"] == "contact"]
    force = [p for p in points if p["kind"] == "force"]
    out = {"points": len(contact) + len(force), "lost": sum(p["lost"] for p in points)}
    out["lost_where"] = [p for p in points if p["lost"]]
    missed = [p for p in contact if not contact_ok(p["contact_rms_off_N"], p["contact_rms_on_N"])]
    out["contact_missed"] = missed
    ratio = [p["contact_rms_on_N"] / max(p["contact_rms_off_N"], 1e-12) for p in contact]
    out["contact"] = (
        (100 * max(ratio), contact[int(np.argmax(ratio))]) if contact else (np.nan, None)
    )
    for _, key, _ in ENVELOPE_TARGETS[1:]:
        pool = contact if key == "incision_error_max_mm" else force
        if key == "estimate_error_pct":
            pool = [p for p in force if not p["noise"]]
        values = [p[key] for p in pool]
        worst = int(np.nanargmax(values)) if pool and np.any(np.isfinite(values)) else None
        out[key] = (values[worst], pool[worst]) if worst is not None else (np.nan, None)
    return out


def mjx_check(doc: dict) -> dict[str, float]:
    """The tuned row's breathing and contact-with-reaction runs (2 s) on both backends."""
    short = {"timing": {"duration": 2.0, "settle_time": 1.0}}
    fam = family(doc)
    docs = {n: _merge(fam[n], short) for n in ("breathing", "contact on")}
    model, mjx = _run(docs, "model"), _run(docs, "mjx")
    out = {}
    for n in docs:
        out[f"{n}: max |q_model - q_mjx| (rad)"] = float(
            np.max(np.abs(model[n]["q"] - mjx[n]["q"]))
        )
        e_rcm = np.abs(model[n]["e_rcm"] - mjx[n]["e_rcm"])
        out[f"{n}: max |e_rcm model - mjx| (mm)"] = 1e3 * float(np.max(e_rcm))
    return out


def _figures(out: Path, traces: dict) -> None:
    import matplotlib.pyplot as plt

    from rcm_jax.apps.plots.common import save_figure

    for key, title, target, fname in (
        ("constant x", f"constant {FORCE_N:g} N along world x from t = {T_ON} s", 0.5, "constant"),
        ("breathing", "breathing 2 N (0.25 Hz) + heartbeat 0.5 N (1.2 Hz)", 1.0, "breathing"),
    ):
        fig, ax = plt.subplots(figsize=(8, 4))
        for label, runs in traces.items():
            tr = runs[key]
            ax.semilogy(tr["t"], np.maximum(tr["e_rcm"] * 1e3, 1e-5), label=label, lw=1)
        ax.axhline(target, color="k", ls="--", lw=0.8, label="target")
        ax.set(xlabel="t (s)", ylabel="RCM error (mm)", title=title)
        ax.legend(fontsize=6, ncol=2)
        save_figure(fig, out / f"fig_{fname}.png")
    fig, ax = plt.subplots(figsize=(8, 4))
    for label, runs in traces.items():
        for mode, ls in (("off", ":"), ("on", "-")):
            tr = runs[f"contact {mode}"]
            force = np.linalg.norm(tr["f_ext"], axis=1)
            ax.plot(tr["t"], force, ls=ls, lw=1, label=f"{label}, reaction {mode}")
    ax.set(
        xlabel="t (s)",
        ylabel="contact force (N)",
        title="incision moving 5 mm at 0.25 Hz, 300 N/m; admittance reaction off / on",
    )
    ax.legend(fontsize=6, ncol=2)
    save_figure(fig, out / "fig_contact.png")


def load_recommended(path: Path | None) -> dict | None:
    """The recommended loop's document from `path` (checked as a scenario file, so that a bad
    key fails before any run), or None where `path` is None."""
    from rcm_jax.loop.inputs import read_toml
    from rcm_jax.loop.scenario import validate

    if path is None:
        return None
    doc, _ = read_toml(path, f"recommended loop {path}")
    validate(doc, str(path))
    return doc


def run_study(
    out: Path,
    tuned_path: Path | None = DEFAULT_TUNED,
    log: Callable[[str], None] = print,
    recommended_path: Path | None = DEFAULT_RECOMMENDED,
) -> Path:
    """Run every row, write the CSV, the markdown report and the figures; returns the report.
    recommended_path: the recommended loop's scenario file (None: its row is left out)."""
    import jax

    from rcm_jax.apps.files import atomic_write, write_csv
    from rcm_jax.loop.inputs import read_toml

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tuned = None
    if tuned_path is not None and Path(tuned_path).is_file():
        tuned, _ = read_toml(tuned_path, f"tuned gains {tuned_path}")
    recommended = load_recommended(recommended_path)
    rows, traces, skipped, grid, envelopes = [], {}, False, [], {}
    t0 = time.perf_counter()
    for gains, structure in ROWS:
        if gains == "recommended" and recommended is None:
            log("force-study: no recommended loop given (--recommended none); its row is left out")
            continue
        if gains == "tuned" and tuned is None:
            if not skipped:
                where = "given (--tuned none)" if tuned_path is None else f"at {tuned_path}"
                n = sum(g == "tuned" for g, _ in ROWS)
                what = "the tuned row is" if n == 1 else f"the {n} tuned rows are"
                log(f"force-study: no tuned gains {where}; {what} left out")
            skipped = True
            continue
        doc = row_doc(gains, structure, tuned, recommended)
        runs = _run(family(doc))
        noisy = _run(noisy_family(doc))
        m = row_metrics(runs, noisy)
        label = _label(gains, structure)
        rows.append({"row": label, **m})
        points = envelope_points(label, doc)
        grid += points
        envelopes[label] = envelope_summary(points)
        if structure in FIGURE_STRUCTURES:
            traces[label] = runs
        log(
            f"force-study: {label}: RCM {m['rcm_after_1s_max_mm']:.3g} mm after 1 s, "
            f"breathing max {m['breathing_rcm_max_mm']:.3g} mm, reaction lowers the contact "
            f"force by {m['contact_reduction_pct']:.0f} %  ({time.perf_counter() - t0:.0f} s)"
        )
    if not rows:
        raise ValueError("force-study: no row to run (ROWS holds only tuned rows and no gains)")
    jax.clear_caches()
    scan = stability_scan()
    comp = compensation_scan()
    check = mjx_check(row_doc("tuned" if tuned is not None else "fast", "arm + residual", tuned))
    wall = time.perf_counter() - t0
    csv_rows = [{k: f"{v:.6g}" if isinstance(v, float) else v for k, v in r.items()} for r in rows]
    write_csv(out / "study.csv", csv_rows)
    write_csv(out / "envelope.csv", [_grid_row(p) for p in grid])
    _figures(out, traces)
    text = _report(rows, scan, check, tuned_path if tuned is not None else None, wall, comp)
    text += _envelope_report(rows, envelopes)
    if recommended is not None:
        rec = row_doc("recommended", "loop", None, recommended)
        # each part's programs are dropped before the next: the study compiles enough of them
        # to run out of the host's memory maps (LLVM: "Unable to allocate section memory")
        text += _heldout_report(heldout_points(rec))
        jax.clear_caches()
        text += _stability_report(recommended_stability(rec), rec["reaction"]["bandwidth"])
        jax.clear_caches()
        text += _draws_report(draw_points(rec))
    return atomic_write(out / "study.md", text)


# beside the grid: values no row was chosen at (the recommended loop only)
HELDOUT_STIFFNESS = (80.0, 900.0, 3000.0)  # N/m
HELDOUT_DAMPING = (0.0, 20.0)  # N s/m, the ends of the envelope's range
HELDOUT_MOTION = {  # 15 mm diagonal at 0.3 Hz + 1.5 mm vertical at 1 Hz
    "motion_amp": [0.0106, 0.0106, 0.0],
    "motion_hz": 0.3,
    "motion2_amp": [0.0, 0.0, 0.0015],
    "motion2_hz": 1.0,
}
HELDOUT_MASS = {"uniform x1": None, "per link 0.8-1.2": [0.8, 1.2, 0.9, 1.1, 1.0, 0.85, 1.15]}


def heldout_points(doc: dict) -> list[dict]:
    """The recommended loop beside the grid: HELDOUT_STIFFNESS x HELDOUT_DAMPING x
    HELDOUT_MASS x noise off/on on HELDOUT_MOTION (contact RMS off and on, the RCM point's
    largest distance from the incision, lost), and the force runs per mass (the constant
    force's estimate error: a mismatch that is no common scale is not fitted)."""
    fam = family(doc)
    out = []
    for noise in ENVELOPE_NOISE:
        sensing = {"sensing": {"noise_std": NOISE, "velocity": "difference"}} if noise else {}
        docs = {}
        for mass_name, scales in HELDOUT_MASS.items():
            mis = (
                {}
                if scales is None
                else {"mismatch": {"mass_scale": scales, "inertia_scale": scales}}
            )
            if not noise:
                for n in FORCE_RUNS:
                    docs[f"{n} | {mass_name}"] = _merge(fam[n], mis)
                # a tool force with the reaction on and no tissue: nothing to comply with
                free = {"force": {"kind": "constant", "amplitude": FORCE_N, "t_on": T_ON}}
                docs[f"free | {mass_name}"] = _merge(doc, free, mis)
            for k, d in itertools.product(HELDOUT_STIFFNESS, HELDOUT_DAMPING):
                over = {"contact": {"stiffness": k, "damping": d} | HELDOUT_MOTION}
                for mode in ("off", "on"):
                    docs[f"{mode} | {k:g} | {d:g} | {mass_name}"] = _merge(
                        fam[f"contact {mode}"], over, mis, sensing
                    )
        runs = _run(docs)
        for mass_name in HELDOUT_MASS:
            if not noise:
                force = {n: runs[f"{n} | {mass_name}"] for n in FORCE_RUNS}
                m = constant_metrics(force)
                out.append(
                    dict(
                        kind="force",
                        mass=mass_name,
                        noise=False,
                        lost=any(unstable(t) for t in force.values()),
                        **m,
                    )
                )
                free = runs[f"free | {mass_name}"]
                drift = np.linalg.norm(free["trocar_ref"][-1] - free["trocar_ref"][0]) * 1e3
                out.append(
                    dict(kind="free", mass=mass_name, drift_mm=float(drift), lost=unstable(free))
                )
            for k, d in itertools.product(HELDOUT_STIFFNESS, HELDOUT_DAMPING):
                off, on = (runs[f"{x} | {k:g} | {d:g} | {mass_name}"] for x in ("off", "on"))
                point = dict(kind="contact", stiffness=k, damping=d, mass=mass_name, noise=noise)
                point |= _contact_point(off, on)
                point["k_hat"] = float(np.median(on["k_hat"][on["t"] >= SETTLE]))
                out.append(point)
    return out


STABILITY_DAMPING = (0.0, 5.0, 20.0)  # N s/m: the envelope's range


STABILITY_BATCH = 16  # members per linearisation: one program per loop, whatever its count


def _stability(scs: list):
    """`rcm_jax.stability` of the scenarios `scs` in batches of STABILITY_BATCH members (the
    last padded with its last member), so that a loop's linearisations run one compiled
    program whatever their number of members (the recommended table and the draws are two
    loops: their velocity estimates differ)."""
    import jax

    from rcm_jax.loop.stability import stability

    n, size = len(scs), STABILITY_BATCH
    padded = scs + [scs[-1]] * (-n % size)
    parts = [stability(sim.stack(padded[i : i + size])) for i in range(0, len(padded), size)]
    return jax.tree_util.tree_map(lambda *a: np.concatenate(a)[:n], *parts)


def recommended_stability(doc: dict) -> dict:
    """The recommended loop linearised (`rcm_jax.stability`, float64) at every ENVELOPE_STIFFNESS
    x STABILITY_DAMPING, at its own `bandwidth` and at twice it (the integral kept at the same
    fraction): {(stiffness, damping, factor): (spectral radius, dominant frequency Hz)}."""
    import jax

    g = float(doc["reaction"]["bandwidth"])
    ratio = float(doc["reaction"].get("integral", 0.0)) / g
    keys = list(itertools.product(ENVELOPE_STIFFNESS, STABILITY_DAMPING, (1.0, 2.0)))
    with jax.enable_x64(True):
        scs = []
        for k, d, factor in keys:
            over = {"contact": {"stiffness": k, "damping": d}}
            over["reaction"] = {"bandwidth": g * factor, "integral": g * factor * ratio}
            scs.append(make_scenario(_merge(doc, over), dtype=np.float64, source="stability"))
        lin = _stability(scs)
    rho, hz = np.asarray(lin.spectral_radius), np.asarray(lin.frequency_hz)
    return {key: (float(rho[i]), float(hz[i])) for i, key in enumerate(keys)}


def _stability_report(table: dict, bandwidth: float) -> str:
    """The recommended loop's linearisation over stiffness x damping (`recommended_stability`)."""
    lines = [
        "",
        "Linearised (`rcm_jax.stability`, float64; the impedance estimate frozen at the value "
        "its lock-in converges to, the probe off): the spectral radius of one control period "
        f"(< 1: stable) and the dominant mode's frequency, at the file's bandwidth "
        f"{bandwidth:g} 1/s and at twice it.",
        "",
        "| stiffness (N/m) | "
        + " | ".join(f"d = {d:g}, x{f:g}" for d in STABILITY_DAMPING for f in (1.0, 2.0))
        + " |",
        "|---|" + "---|" * (2 * len(STABILITY_DAMPING)),
    ]
    for k in ENVELOPE_STIFFNESS:
        cells = []
        for d in STABILITY_DAMPING:
            for f in (1.0, 2.0):
                rho, hz = table[(k, d, f)]
                cells.append(f"{rho:.5f} ({hz:.3g} Hz){'' if rho < 1 else ' UNSTABLE'}")
        lines.append(f"| {k:g} | " + " | ".join(cells) + " |")
    worst = max(v[0] for (k, d, f), v in table.items() if f == 1.0)
    doubled = sum(v[0] >= 1 for (k, d, f), v in table.items() if f == 2.0)
    lines += [
        "",
        f"At the file's bandwidth the largest spectral radius is {worst:.5f}; at twice it "
        f"{doubled} of {len(ENVELOPE_STIFFNESS) * len(STABILITY_DAMPING)} points are unstable"
        + (
            ": the bandwidth keeps a gain margin below 2 against the impedance estimate's "
            "error (its closed-loop value: `k_hat` in the table above, against |Z| = "
            "|k + i 2 pi 4 Hz d|)."
            if doubled
            else "."
        ),
    ]
    return "\n".join(lines) + "\n"


def draw_points(doc: dict) -> dict:
    """The recommended loop over random draws of the whole envelope (`rcm_jax.apps.force_draws`),
    with its `reaction.inertia_error` and without it (0), each member also without reaction:
    {"inertia_error": (n,) kg, "stiffness": (n,), label: list of per-member dicts (contact off
    and on N, RCM-incision max mm, lost), "stable": (n,) linearised spectral radii}."""
    import jax

    from rcm_jax.apps import force_draws

    docs = force_draws.draw_documents(doc, NOISE)
    out = {
        "inertia_error": force_draws.inertia_errors(docs),
        "stiffness": np.array([d["contact"]["stiffness"] for d in docs]),
        "setting": float(doc["reaction"].get("inertia_error", 0.0)),
    }
    variants = {"recommended": {}, "inertia_error = 0": {"reaction": {"inertia_error": 0.0}}}
    runs = {}
    for label, over in variants.items():
        for i, d in enumerate(docs):
            runs[f"on | {label} | {i}"] = _merge(d, over)
    for i, d in enumerate(docs):
        runs[f"off | {i}"] = _merge(d, NO_REACTION)
    runs = _run(runs)
    for label in variants:
        out[label] = [
            _contact_point(runs[f"off | {i}"], runs[f"on | {label} | {i}"])
            for i in range(len(docs))
        ]
    with jax.enable_x64(True):
        still = [_merge(d, {"sensing": {"noise_std": 0.0}}) for d in docs]
        scs = [make_scenario(d, dtype=np.float64, source="draw") for d in still]
        out["stable"] = _stability(scs).spectral_radius
    return out


def _draws_report(draws: dict) -> str:
    """The recommended loop over the envelope's random draws (`draw_points`)."""
    from rcm_jax.apps import force_draws as fd

    m_e = draws["inertia_error"]
    lines = [
        "",
        "### Over random draws of the envelope, every link mis-modelled by its own factor",
        "",
        f"{len(m_e)} members drawn with seed {fd.DRAW_SEED} (`rcm_jax.apps.force_draws`; no "
        "setting of the recommended file was chosen on them): stiffness "
        f"{fd.DRAW_STIFFNESS[0]:g}-{fd.DRAW_STIFFNESS[1]:g} N/m (log-uniform), damping "
        f"{fd.DRAW_DAMPING[0]:g}-{fd.DRAW_DAMPING[1]:g} N s/m, the incision moving "
        f"{1e3 * fd.DRAW_MOTION_M[0]:g}-{1e3 * fd.DRAW_MOTION_M[1]:g} mm in xy at "
        f"{fd.DRAW_MOTION_HZ[0]:g}-{fd.DRAW_MOTION_HZ[1]:g} Hz plus up to "
        f"{1e3 * fd.DRAW_MOTION2_M[1]:g} mm in 3-D at {fd.DRAW_MOTION2_HZ[0]:g}-"
        f"{fd.DRAW_MOTION2_HZ[1]:g} Hz, each link's mass and inertia scaled by its own factor "
        f"in {fd.DRAW_MASS[0]:g}-{fd.DRAW_MASS[1]:g}, encoder noise up to {NOISE:g} rad with "
        "velocities by differences. The arm's inertia error at the RCM point (the largest "
        "|eigenvalue| of the operational-space inertias' difference, lateral and axial) is "
        f"{m_e.min():.3g}-{m_e.max():.3g} kg (median {np.median(m_e):.3g}); the file's "
        f"`reaction.inertia_error` is {draws['setting']:g} kg "
        "(`rcm_jax.loop.step.robust_bandwidth`: the crossover at most half the tissue's "
        "resonance against that mass).",
        "",
        "| setting | lost | contact target met | worst contact on/off | RCM-incision within "
        "1 mm | worst RCM-incision (mm) |",
        "|---|---|---|---|---|---|",
    ]
    for label in ("recommended", "inertia_error = 0"):
        pts = draws[label]
        met = sum(contact_ok(p["off"], p["on"]) for p in pts)
        worst = max(p["on"] / max(p["off"], 1e-12) for p in pts)
        within = sum(p["incision"] <= 1.0 for p in pts)
        lines.append(
            f"| {label} | {sum(p['lost'] for p in pts)} of {len(pts)} | {met} | {worst:.3g} | "
            f"{within} | {max(p['incision'] for p in pts):.3g} |"
        )
    rho = draws["stable"]
    k = draws["stiffness"]
    soft = k < 300.0
    rec = draws["recommended"]
    soft_met = sum(contact_ok(p["off"], p["on"]) for p, s in zip(rec, soft, strict=True) if s)
    lines += [
        "",
        f"Linearised (noise off, float64): {int(np.sum(rho >= 1))} of {len(rho)} members "
        f"unstable, the largest spectral radius {rho.max():.5f}. Below 300 N/m the recommended "
        f"loop meets the contact target at {soft_met} of {int(soft.sum())} members: there the "
        "crossover that the inertia error leaves "
        f"({0.5 * np.sqrt(50.0 / max(draws['setting'], 1e-9)):.2g} /s at 50 N/m) lies above the "
        "incision's 0.6-3.1 /s by a small factor only.",
    ]
    return "\n".join(lines) + "\n"


def _heldout_report(points: list[dict]) -> str:
    """The recommended loop's design and its values beside the grid (`heldout_points`)."""
    contact = [p for p in points if p["kind"] == "contact"]
    force = [p for p in points if p["kind"] == "force"]
    lines = [
        "",
        "## The recommended loop: a scheduled admittance",
        "",
        '`sweeps/scenarios/rcm_under_force.toml` (row "recommended loop" above). Why it is '
        "built so, from the loop's linearisation (`rcm_jax.stability`, `stability_map.md`): a "
        "fixed admittance gain K_react is stable only below a fixed product K_react k of gain and "
        "tissue stiffness (and K_react d for the tissue's damping, whose force the admittance "
        "feeds back at once), so a gain fast enough at 50 N/m runs away at 5000 N/m, and one "
        "safe at 5000 N/m is too slow at 50 N/m (Bode's gain-phase relation: a hundredfold "
        "range of loop gain cannot fit in the phase that the inner loop leaves). The reaction "
        "therefore schedules its gain on the tissue (gain scheduling: Rugh and Shamma, "
        '"Research on gain scheduling", Automatica 36(10), 2000): `K_a = min(K_react, '
        "bandwidth / |Z|)` with |Z| = |k + i w d| the tissue's impedance at a probe's frequency, "
        "which keeps the outer loop's crossover near `bandwidth` for every tissue. |Z| is "
        "measured online (contact stiffness and damping estimation from force and position, "
        'as surveyed by Erickson, Weber and Sharf, "Contact stiffness and damping estimation '
        'for robotic systems", IJRR 22(1), 2003): a 0.1 mm circular probe at 4 Hz on the '
        "trocar reference, above breathing and heartbeat, read by a lock-in (the force "
        "estimate's and the RCM point's components at 4 Hz, four low-pass stages); the estimate "
        "starts at `stiffness_max` (the stiffest tissue, the safe side) and noise or leakage "
        "raise the force's magnitude, also the safe side. Integral action (`integral`, a type-2 "
        "outer loop) follows the moving incision with an error that falls as (w / bandwidth)^2. "
        "A common scale error of the arm's model (every link's mass and inertia) would read as a "
        "force of about 10 N at 20 % and drag the admittance 200 mm at 50 N/m; the force "
        "estimate fits it beside the force (`observer.fit_scale`: the dynamics are linear in "
        "the inertial parameters, Atkeson, An and Hollerbach, IJRR 5(3), 1986; the scale is read "
        "from the residual that no force at the RCM point explains (with `observer.split`, "
        "that neither the incision's nor the tip's force explains), with the model's bias "
        "torques as an instrumental variable, Soderstrom and Stoica 1983, since the residual "
        "and the model torque share the encoder noise). What no fit removes, each link's own "
        "error, reads as a force too: the RCM point's acceleration times the error of its "
        "operational-space inertia, which closes a second loop through the admittance with its "
        "phase turning at the tissue's resonance against that mass; the crossover is therefore "
        "held at most at half of it, `sqrt(|Z| / inertia_error) / 2` "
        "(`reaction.inertia_error`, `rcm_jax.loop.step.robust_bandwidth`; see the random draws "
        "below: without it such arms run away). The thesis's threshold step and the fixed "
        "admittance stay as options (`reaction.mode`).",
        "",
        "Beside the grid, values no setting was chosen at (the recommended loop only): tissue "
        f"stiffness {', '.join(f'{k:g}' for k in HELDOUT_STIFFNESS)} N/m x damping "
        f"{', '.join(f'{d:g}' for d in HELDOUT_DAMPING)} N s/m (the envelope's ends) x the arm's "
        f"mass and inertia ({'; '.join(HELDOUT_MASS)}: "
        f"{HELDOUT_MASS['per link 0.8-1.2']}) x noise off/on, the incision moving 15 mm "
        "diagonally in xy at 0.3 Hz plus 1.5 mm vertically at 1 Hz (the reaction moves x and y "
        "only: the vertical motion stays in the distance). k_hat: the impedance estimate's "
        "median over the window; it reads the impedance that the xy admittance meets, about "
        "0.87 |k + i 2 pi 4 Hz d| (the contact acts across the shaft, which is inclined).",
        "",
        "| stiffness (N/m) | damping (N s/m) | mass | noise | contact off (N) | on (N) | target | "
        "RCM-incision max (mm) | k_hat (N/m) | lost |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for p in contact:
        ok = "met" if contact_ok(p["off"], p["on"]) else "MISSED"
        lines.append(
            f"| {p['stiffness']:g} | {p['damping']:g} | {p['mass']} | "
            f"{'on' if p['noise'] else 'off'} | {p['off']:.3g} | {p['on']:.3g} | {ok} | "
            f"{p['incision']:.3g} | {p['k_hat']:.4g} | {p['lost']} |"
        )
    lines += ["", "Force runs beside the grid (no noise):", ""]
    for p in force:
        lines.append(
            f"- {p['mass']}: RCM 1 s after 5 N {p['rcm_after_1s_worst_mm']:.3g} mm (worst "
            f"direction), breathing max {p['breathing_rcm_max_mm']:.3g} mm, constant-force "
            f"estimate {p['estimate_error_pct']:.3g} % off, lost {p['lost']}"
        )
    for p in (p for p in points if p["kind"] == "free"):
        lines.append(
            f"- {p['mass']}, a constant {FORCE_N:g} N on the tool in free space with the reaction "
            f"on: the trocar reference moves {p['drift_mm']:.3g} mm (the admittance cannot tell "
            f"the tool's force from the tissue's; `reaction.max_offset` bounds it), lost "
            f"{p['lost']}"
        )
    lost = sum(p["lost"] for p in points)
    missed = sum(not contact_ok(p["off"], p["on"]) for p in contact)
    lines += [
        "",
        f"Lost: {lost} of {len(points)}; contact target missed at {missed} of {len(contact)}; "
        f"RCM-incision max {max(p['incision'] for p in contact):.3g} mm.",
    ]
    return "\n".join(lines) + "\n"


GRID_COLUMNS = (
    "row",
    "kind",
    "stiffness_N_per_m",
    "motion",
    "mass_scale",
    "noise",
    "contact_rms_off_N",
    "contact_rms_on_N",
    "incision_error_max_mm",
    "rcm_after_1s_worst_mm",
    "breathing_rcm_max_mm",
    "estimate_error_pct",
    "lost",
    "reasons",
    "off_reasons",
)


def _grid_row(p: dict) -> dict:
    """One line of envelope.csv: every column of GRID_COLUMNS ("" where the kind has none)."""
    out = {}
    for k in GRID_COLUMNS:
        v = p.get(k, "")
        out[k] = (
            f"{v:.6g}" if isinstance(v, float) else str(v).lower() if isinstance(v, bool) else v
        )
    return out


def _where(p: dict | None) -> str:
    if p is None:
        return "-"
    mass = f"mass x{p['mass_scale']:g}" + (", noise" if p["noise"] else "")
    if p["kind"] == "force":
        return mass
    return f"{p['stiffness_N_per_m']:g} N/m, {p['motion']}, {mass}"


def _envelope_report(rows: list[dict], envelopes: dict) -> str:
    """The section over the held-out grid: each row's value at the study's point beside its
    worst over the grid and where, its lost points, and the targets judged on the worst."""
    n_contact = len(ENVELOPE_STIFFNESS) * len(ENVELOPE_MOTIONS) * len(ENVELOPE_MASS)
    n_contact *= len(ENVELOPE_NOISE)
    lines = [
        "",
        "## Over the envelope (a held-out grid)",
        "",
        f"Every row again over a grid that no tuning saw: tissue stiffness "
        f"{', '.join(f'{k:g}' for k in ENVELOPE_STIFFNESS)} N/m (damping {ENVELOPE_DAMPING:g} "
        f"N s/m) x incision motions ({'; '.join(ENVELOPE_MOTIONS)}) x every link's mass and "
        f"inertia at {', '.join(f'{m:g}' for m in ENVELOPE_MASS)} of the model's x encoder noise "
        f"off and {NOISE:g} rad with velocities by differences: {n_contact} contact points "
        "(without and with reaction) and "
        f"{len(ENVELOPE_MASS) * len(ENVELOPE_NOISE)} force points (constant 5 N along x, y, z; "
        "breathing) per row, 8 s each, in `envelope.csv`. Worst: the largest value over the "
        "grid (contact: the largest ratio of the RMS with reaction to that without). Lost: "
        "the run with reaction (or a force run) flagged by `rcm_jax.loop.safety` at the "
        "default `[safety]` bounds, or the study's unstable test; the run without reaction is "
        "the contact's reference, and its flags (stiff tissue and a large motion exceed the "
        "20 N bound without reaction) are the column `off_reasons` of `envelope.csv`.",
        "",
        "| row | contact on/off: point (%) | worst (%) | where | contact points missed | "
        "RCM-incision max: point (mm) | worst (mm) | where | RCM 1 s after 5 N: point (mm) | "
        "worst (mm) | breathing max: point (mm) | worst (mm) | estimate err.: point (%) | "
        "worst (%) | lost points |",
        "|" + "---|" * 15,
    ]
    for r in rows:
        e = envelopes[r["row"]]
        point_ratio = 100 * r["contact_rms_on_N"] / max(r["contact_rms_off_N"], 1e-12)
        cells = [
            r["row"],
            f"{point_ratio:.3g}",
            f"{e['contact'][0]:.3g}",
            _where(e["contact"][1]),
            f"{len(e['contact_missed'])} of {n_contact}",
            f"{r['incision_error_max_mm']:.3g}",
            f"{e['incision_error_max_mm'][0]:.3g}",
            _where(e["incision_error_max_mm"][1]),
            f"{r['rcm_after_1s_worst_mm']:.3g}",
            f"{e['rcm_after_1s_worst_mm'][0]:.3g}",
            f"{r['breathing_rcm_max_mm']:.3g}",
            f"{e['breathing_rcm_max_mm'][0]:.3g}",
            f"{r['estimate_error_pct']:.3g}",
            f"{e['estimate_error_pct'][0]:.3g}",
            f"{e['lost']} of {e['points']}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "Targets judged on the worst point of the grid (a row with a lost point meets none):",
        "",
    ]
    for text, key, bound in ENVELOPE_TARGETS:
        ok = []
        for r in rows:
            e = envelopes[r["row"]]
            held = e["lost"] == 0
            met = not e["contact_missed"] if key == "contact" else e[key][0] <= bound
            if held and met:
                ok.append(r["row"])
        line = f"- {text}: {'met' if ok else 'MISSED'} by {len(ok)} of {len(rows)} rows"
        line += f" ({', '.join(ok)})" if ok else ""
        if key != "contact":
            best = min(rows, key=lambda r: np.nan_to_num(envelopes[r["row"]][key][0], nan=np.inf))
            line += (
                f"; the smallest worst value {envelopes[best['row']][key][0]:.3g} ({best['row']})"
            )
        else:
            best = min(rows, key=lambda r: len(envelopes[r["row"]]["contact_missed"]))
            n = len(envelopes[best["row"]]["contact_missed"])
            line += f"; the fewest contact points missed: {n} ({best['row']})"
        lines.append(line + ".")
    held = [r["row"] for r in rows if envelopes[r["row"]]["lost"] == 0]
    lines.append(
        f"- Never lost over the grid: {len(held)} of {len(rows)} rows"
        + (f" ({', '.join(held)})." if held else ".")
    )
    lost = [(r["row"], p) for r in rows for p in envelopes[r["row"]]["lost_where"]]
    if lost:
        by_row: dict = {}
        for row, p in lost:
            by_row.setdefault(row, []).append(p)
        lines += [
            "",
            "Where rows are lost (the lowest stiffness of each row's lost contact points):",
            "",
        ]
        for row, ps in by_row.items():
            contact = [p for p in ps if p["kind"] == "contact"]
            force = [p for p in ps if p["kind"] == "force"]
            parts = []
            if contact:
                k_min = min(p["stiffness_N_per_m"] for p in contact)
                parts.append(f"{len(contact)} contact points, from {k_min:g} N/m")
            if force:
                parts.append(f"{len(force)} force points ({'; '.join(_where(p) for p in force)})")
            lines.append(f"- {row}: " + ", ".join(parts) + ".")
    return "\n".join(lines) + "\n"


def _report(
    rows: list[dict],
    scan: list[dict],
    check: dict,
    tuned_path: Path | None,
    wall: float,
    comp: list[dict] = (),
) -> str:
    """The markdown report: the table of `rows`, the targets, the stability scan, the MJX
    check; `wall` s the study's run time."""
    cols = [
        ("row", "row", "{}"),
        ("rcm_per_N_x_mm", "RCM mm/N x", "{:.3g}"),
        ("rcm_per_N_y_mm", "y", "{:.3g}"),
        ("rcm_per_N_z_mm", "z", "{:.3g}"),
        ("rcm_per_N_worst_mm", "worst dir.", "{:.3g}"),
        ("rcm_after_1s_max_mm", "RCM 1 s after 5 N, axes (mm)", "{:.3g}"),
        ("rcm_after_1s_worst_mm", "worst dir. (mm)", "{:.3g}"),
        ("breathing_rcm_max_mm", "breathing RCM max (mm)", "{:.3g}"),
        ("breathing_rcm_rms_mm", "RMS (mm)", "{:.3g}"),
        ("breathing_task_max_mm", "task err. max (mm)", "{:.3g}"),
        ("estimate_error_pct", "estimate err. (%)", "{:.3g}"),
        ("estimate_error_noise_pct", "with noise (%)", "{:.3g}"),
        ("estimate_bias_noise_pct", "its bias (%)", "{:.3g}"),
        ("contact_rms_off_N", "contact RMS off (N)", "{:.3g}"),
        ("contact_rms_on_N", "on (N)", "{:.3g}"),
        ("contact_reduction_pct", "reduction (%)", "{:.0f}"),
        ("incision_error_max_mm", "RCM-incision max (mm)", "{:.3g}"),
        ("incision_error_tool_force_mm", "with tool force (mm)", "{:.3g}"),
        ("incision_error_tip_press_mm", "with tip press (mm)", "{:.3g}"),
        ("tip_estimate_error_pct", "tip estimate err. (%)", "{:.3g}"),
        ("torque_rms_Nm", "torque RMS (N m)", "{:.3g}"),
        ("torque_variation_Nm", "its variation (N m)", "{:.3g}"),
        ("diverged", "unstable", "{:.0f}"),
    ]
    lines = [
        "# RCM under tool-tissue force",
        "",
        f"`rcm-jax force-study` (float32, `model` backend, converged pose, {DURATION:g} s at "
        "1 kHz; "
        f"{wall:.0f} s on this machine). Rows: a gain set and the loop's structure "
        "(`control.feedback`, `torque.compensation`). Gains: thesis = the thesis's K_RCM, K_t, "
        "K_0 (reaction K_react 0.02 m/(N s)); fast = K_RCM = K_t = 20 /s, K_0 = 50 /s, K_react "
        "0.1 m/(N s); tuned = `rcm-jax tune sweeps/tune_force.toml`"
        + (f" (`{tuned_path}`)." if tuned_path else " (not run)."),
        "",
        f"RCM error per newton: mean over t >= {STEADY:g} s of a constant {FORCE_N:g} N along "
        f"world x, y, z (from t = {T_ON:g} s), over {FORCE_N:g} N. Breathing: 2 N at 0.25 Hz "
        f"plus heartbeat 0.5 N at 1.2 Hz along x, t >= {SETTLE:g} s. Estimate error: RMS "
        f"|f_hat - f| over t >= {STEADY:g} s relative to the force, without noise (constant "
        f"{FORCE_N:g} N along x) and with {NOISE:g} rad encoder noise and velocities by "
        "differences (worst of 1, 3, 5 N); its bias: the same window's mean estimate against "
        "the force (the scatter averaged out). Contact: incision moving 5 mm along x at "
        f"0.25 Hz, 300 N/m, 5 N s/m, t >= {SETTLE:g} s, admittance reaction off (K_react = 0) "
        "and on; with tool force: the same with the breathing force on the tool too; with tip "
        "press: the same with the tool tip pressing tissue from t = "
        f"{T_ON:g} s (2 N: 500 N/m, 4 mm; `[tip]`), and the RMS error of the tip force's "
        f"estimate over t >= {STEADY:g} s relative to its RMS (100 %: not estimated, without "
        "`observer.split`). Rows 'trocar frame' and 'split estimate': the recommended loop with "
        '`control.formulation = "trocar"` and with `observer.split = true`. Worst '
        "direction: sigma_max of the 3x3 response to the three axes (the error is linear in "
        "the force). Task error: |t_d - P6| of the breathing run. Torque variation: RMS of "
        "tau_cmd about its mean (gravity holds most of the RMS), worst of the breathing and "
        "the noisy runs. Unstable: a run is lost (`rcm_jax.loop.safety` at the default "
        "`[safety]` bounds: the trocar reference 50 mm off, a tissue force above 20 N, an RCM "
        "or RCM-incision error above 20 mm, a joint out of range, a growing error), diverged, "
        "or its RCM error's RMS over the last third "
        "of the window after settling is more than 3 times that of the first third. A row "
        "counts as meeting a target only if none of its runs is unstable.",
        "",
        "| " + " | ".join(c[1] for c in cols) + " |",
        "|" + "---|" * len(cols),
    ]
    lines += ["| " + " | ".join(fmt.format(r[k]) for k, _, fmt in cols) + " |" for r in rows]
    lines += ["", "## Targets", ""]
    for text, key, bound, sense in TARGETS:
        ok = [r["row"] for r in rows if _met(r[key], bound, sense) and not r["diverged"]]
        sound = [r for r in rows if not r["diverged"] and np.isfinite(r[key])]
        line = f"- {text}: {'met' if ok else 'MISSED'} by {len(ok)} of {len(rows)} rows"
        if ok:
            line += f" (e.g. {ok[0]})"
        if sound:
            best = min(sound, key=lambda r: r[key] if sense == "<=" else -r[key])
            line += f"; best {best[key]:.3g} ({best['row']})"
        lines.append(line + ".")
    sound = [r for r in rows if not r["diverged"]] or rows
    noise = min(sound, key=lambda r: r["estimate_error_noise_pct"])
    filtered = [r for r in sound if "filtered" in r["row"]]
    lines.append(
        f"- Force estimate with {NOISE:g} rad encoder noise and differenced velocities: best "
        f"{noise['estimate_error_noise_pct']:.3g} % ({noise['row']})"
        + (
            "; the filtered rows: "
            + ", ".join(f"{r['row']}: {r['estimate_error_noise_pct']:.3g} %" for r in filtered)
            + " (`observer.filter_hz` = 0.5 low-passes the residual of the reported estimate, "
            "the compensation and the reaction read the unfiltered one)"
            if filtered
            else ""
        )
        + ". Without the filter most of the error is the noise's scatter; the bias (the mean "
        f"estimate's error) is at most {max(r['estimate_bias_noise_pct'] for r in sound):.3g} %."
    )
    stable = [r for r in rows if not r["diverged"]]
    lines.append(f"- {len(stable)} of {len(rows)} rows ran without a lost or unstable run.")
    lines += [
        "",
        "## Stability of the reaction loop (contact with reaction, arm + residual)",
        "",
        "| K_RCM (1/s) | K_0 (1/s) | K_react (m/(N s)) | diverged | contact RMS (N) |",
        "|---|---|---|---|---|",
    ]
    lines += [
        f"| {s['K_rcm']:g} | {s['K_0']:g} | {s['K_react']:g} | "
        f"{'yes' if s['diverged'] else 'no'} | {s['contact_rms_N']:.3g} |"
        for s in scan
    ]
    lines += [
        "",
        "## Residual compensation with model mismatch (fast gains, arm + residual)",
        "",
        "Every link's mass and inertia scaled in the simulated arm; the controller's model is "
        "the table.",
        "",
        "| run | K_comp | mass, inertia x | unstable | RCM max (mm) | force RMS (N) |",
        "|---|---|---|---|---|---|",
    ]
    lines += [
        f"| {c['run']} | {c['K_comp']:g} | {c['mass_scale']:g} | "
        f"{'yes' if c['unstable'] else 'no'} | {c['rcm_max_mm']:.3g} | {c['force_rms_N']:.3g} |"
        for c in comp
    ]
    lines += ["", "## The same loop on MuJoCo MJX (2 s, float32)", ""]
    lines += [f"- {k}: {v:.3g}" for k, v in check.items()]
    return "\n".join(lines) + "\n"
