"""The sweep file: its parsing and checks (`load_sweep`), and the parameter points it names.

A sweep file names a base scenario and the scenario fields to vary (the format is described in
`rcm_jax.apps.sweep`). Every error names the entry, and every member's scenario is validated
before anything runs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import tomllib
from pathlib import Path

import numpy as np

from rcm_jax.apps.sweep.members import member_config, point_uniforms
from rcm_jax.loop import metrics, schema, sim
from rcm_jax.loop.scenario import load_fragment, merge_config, validate

# fields that change the compiled program: one value per sweep (static, or of free length)
STATIC_FIELDS = schema.PROGRAM_FIELDS
TRACE_FIELDS = tuple(sim.Trajectory._fields)
METRIC_FIELDS = tuple(metrics.Metrics._fields)
PLOT_KINDS = ("heatmap", "line")
OVERLAYS = ("first_order_error", "first_order_lag")
_SWEEP_KEYS = {
    "name": str,
    "mode": str,
    "samples": int,
    "repeat": int,
    "seed": int,
    "chunk": int,
    "memory_mb": (int, float),
    "traces": list,
    "trace_points": int,
    "distributed": bool,
}


@dataclasses.dataclass(frozen=True)
class Axis:
    """One varied field: explicit values, or a range [low, high] (n points on a grid, or drawn
    in random mode) on a linear or log scale."""

    field: str  # "section.key"
    values: tuple | None  # explicit values (grid / list / random choice)
    low: float | None = None
    high: float | None = None
    n: int | None = None
    scale: str = "linear"

    def grid(self) -> list:
        if self.values is not None:
            return list(self.values)
        if self.scale == "log":
            return np.geomspace(self.low, self.high, self.n).tolist()
        return np.linspace(self.low, self.high, self.n).tolist()

    def draw(self, u: float):
        """The value at uniform draw u in [0, 1)."""
        if self.values is not None:
            return self.values[min(int(u * len(self.values)), len(self.values) - 1)]
        if self.scale == "log":
            return float(
                math.exp(math.log(self.low) + u * (math.log(self.high) - math.log(self.low)))
            )
        return float(self.low + u * (self.high - self.low))


@dataclasses.dataclass(frozen=True)
class Sweep:
    """A checked sweep file (see `load_sweep`)."""

    name: str
    mode: str
    samples: int
    repeat: int
    seed: int
    chunk: int
    memory_mb: float
    traces: tuple[str, ...]
    trace_points: int
    distributed: bool
    base: dict  # validated base scenario config
    axes: tuple[Axis, ...]
    plots: tuple[dict, ...]
    text: str  # the file as given
    digest: str  # hash of the parsed content (with the gains fragment merged)
    gains_text: str | None = None  # the gains fragment as given, stored as gains.toml

    @property
    def n_points(self) -> int:
        if self.mode == "grid":
            return math.prod(len(a.grid()) for a in self.axes)
        if self.mode == "list":
            return len(self.axes[0].values)
        return self.samples

    @property
    def n_members(self) -> int:
        return self.n_points * self.repeat


def metric_columns() -> list[str]:
    """The metric columns of members.csv: one per metric, a vector metric one per axis."""
    cols = []
    for f in METRIC_FIELDS:
        if f == "estimation_rms_axis_rel":
            cols += [f"{f}_{a}" for a in "xyz"]
        else:
            cols.append(f)
    return cols


def points(sweep: Sweep) -> list[dict]:
    """The parameter points {field: value}, in member order (each repeated sweep.repeat times)."""
    if sweep.mode == "grid":
        grids = [a.grid() for a in sweep.axes]
        pts = [
            dict(zip([a.field for a in sweep.axes], combo, strict=True))
            for combo in itertools.product(*grids)
        ]
    elif sweep.mode == "list":
        pts = [{a.field: a.values[i] for a in sweep.axes} for i in range(len(sweep.axes[0].values))]
    else:
        u = point_uniforms(sweep.seed, sweep.samples, len(sweep.axes))
        pts = [
            {a.field: a.draw(float(x)) for a, x in zip(sweep.axes, row, strict=True)} for row in u
        ]
    return [p for p in pts for _ in range(sweep.repeat)]


def _parse_axis(field: str, spec, source: str, mode: str) -> Axis:
    where = f"{source}: vary.{field}"
    schema.field(field, where)
    if field in STATIC_FIELDS:
        raise ValueError(
            f"{where}: {field} is fixed for a whole sweep (it changes the compiled program); "
            "run one sweep per value"
        )
    if field == "sensing.seed":
        raise ValueError(f"{where}: seeds come from sweep.seed and the member index; vary repeat")
    if not isinstance(spec, dict):
        raise ValueError(f"{where}: expected a table with values = [...] or range = [lo, hi]")
    unknown = set(spec) - {"values", "range", "n", "scale"}
    if unknown:
        raise ValueError(
            f"{where}: unknown key(s) {sorted(unknown)}; expected values, range, n, scale"
        )
    if ("values" in spec) == ("range" in spec):
        raise ValueError(f"{where}: give exactly one of values = [...] or range = [lo, hi]")
    scale = spec.get("scale", "linear")
    if scale not in ("linear", "log"):
        raise ValueError(f"{where}.scale: expected 'linear' or 'log', got {scale!r}")
    if "values" in spec:
        values = spec["values"]
        if not isinstance(values, list) or not values:
            raise ValueError(f"{where}.values: expected a non-empty list, got {values!r}")
        if "n" in spec:
            raise ValueError(f"{where}.n: only with range (values sets the count)")
        return Axis(field, tuple(values), scale=scale)
    rng = spec["range"]
    if (
        not isinstance(rng, list)
        or len(rng) != 2
        or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in rng)
        or not all(math.isfinite(v) for v in rng)
    ):
        raise ValueError(f"{where}.range: expected [low, high] numbers, got {rng!r}")
    low, high = float(rng[0]), float(rng[1])
    if not high > low:
        raise ValueError(f"{where}.range: empty range {rng!r}; expected low < high")
    if scale == "log" and low <= 0:
        raise ValueError(f"{where}.range: a log scale needs low > 0, got {rng!r}")
    n = spec.get("n")
    if mode == "random":
        if n is not None:
            raise ValueError(f"{where}.n: random mode draws sweep.samples points; drop n")
    elif mode == "list":
        raise ValueError(f"{where}: list mode needs values = [...], not range")
    else:
        if not isinstance(n, int) or isinstance(n, bool) or n < 1:
            raise ValueError(f"{where}.n: expected an integer >= 1 with range, got {n!r}")
    return Axis(field, None, low, high, n, scale)


def _check_sweep_table(sw: dict, source: str) -> None:
    for key, value in sw.items():
        if key not in _SWEEP_KEYS:
            raise ValueError(
                f"{source}: unknown key sweep.{key}; expected one of {sorted(_SWEEP_KEYS)}"
            )
        want = _SWEEP_KEYS[key]
        if isinstance(value, bool) and want is not bool or not isinstance(value, want):
            raise ValueError(
                f"{source}: sweep.{key}: expected {getattr(want, '__name__', 'a number')}, "
                f"got {value!r}"
            )
    mode = sw.get("mode", "grid")
    if mode not in ("grid", "random", "list"):
        raise ValueError(f"{source}: sweep.mode: expected grid, random or list, got {mode!r}")
    for key in ("samples", "repeat", "trace_points"):
        if key in sw and sw[key] < 1:
            raise ValueError(f"{source}: sweep.{key}: expected an integer >= 1, got {sw[key]}")
    for key in ("seed", "chunk"):
        if key in sw and sw[key] < 0:
            raise ValueError(f"{source}: sweep.{key}: expected an integer >= 0, got {sw[key]}")
    if "memory_mb" in sw and not sw["memory_mb"] > 0:
        raise ValueError(f"{source}: sweep.memory_mb: expected a number > 0, got {sw['memory_mb']}")
    if mode == "random" and "samples" not in sw:
        raise ValueError(f"{source}: sweep.samples: random mode needs the number of points")
    if mode != "random" and "samples" in sw:
        raise ValueError(f"{source}: sweep.samples: only for mode = 'random'")
    for tr in sw.get("traces", ["f_ext", "f_hat"]):
        if tr not in TRACE_FIELDS:
            raise ValueError(
                f"{source}: sweep.traces: unknown {tr!r}; expected from {list(TRACE_FIELDS)}"
            )


def load_sweep(
    path: str | Path | None = None, text: str | None = None, name=None, gains=None
) -> Sweep:
    """Read and check a sweep file; every error names the entry. Nothing is simulated.

    `gains`: a scenario fragment file (e.g. `rcm-jax tune`'s tuned_gains.toml) merged into the
    base scenario; it is part of the sweep's hash and is stored with the results."""
    source = str(path) if path is not None else "sweep"
    if text is None:
        text = Path(path).read_text()
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{source}: not valid TOML: {err}") from err
    gains_text = None
    if gains is not None:
        fragment = load_fragment(gains)
        gains_text = Path(gains).read_text()
        doc = dict(doc, scenario=merge_config(doc.get("scenario", {}), fragment))
    for section in doc:
        if section not in ("sweep", "scenario", "vary", "plot"):
            raise ValueError(
                f"{source}: unknown section [{section}]; expected sweep, scenario, vary, plot"
            )
    sw = doc.get("sweep", {})
    _check_sweep_table(sw, source)
    mode = sw.get("mode", "grid")
    base = validate(doc.get("scenario", {}), f"{source} [scenario]")
    vary = doc.get("vary", {})
    if not isinstance(vary, dict) or not vary:
        raise ValueError(f"{source}: [vary] must name at least one scenario field to vary")
    axes = tuple(_parse_axis(f, spec, source, mode) for f, spec in vary.items())
    if mode == "list":
        lengths = {a.field: len(a.values) for a in axes}
        if len(set(lengths.values())) > 1:
            raise ValueError(f"{source}: list mode needs equally long vary.*.values, got {lengths}")
    plots = tuple(doc.get("plot", []))
    fields = {a.field for a in axes}
    for i, p in enumerate(plots):
        _check_plot(p, fields, f"{source}: plot[{i}]")
    digest = hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()
    sweep = Sweep(
        name=name or sw.get("name") or (Path(path).stem if path is not None else "sweep"),
        mode=mode,
        samples=sw.get("samples", 0),
        repeat=sw.get("repeat", 1),
        seed=sw.get("seed", 0),
        chunk=sw.get("chunk", 0),
        memory_mb=float(sw.get("memory_mb", 1024)),
        traces=tuple(sw.get("traces", ["f_ext", "f_hat"])),
        trace_points=sw.get("trace_points", 200),
        distributed=sw.get("distributed", False),
        base=base,
        axes=axes,
        plots=plots,
        text=text,
        digest=digest[:16],
        gains_text=gains_text,
    )
    if sweep.n_members < 1:
        raise ValueError(f"{source}: the sweep has no members")
    # every member's scenario is checked now, before anything runs
    for i, point in enumerate(points(sweep)):
        try:
            validate(member_config(base, point), "scenario")
        except ValueError as err:
            shown = ", ".join(f"{k} = {v!r}" for k, v in point.items())
            raise ValueError(f"{source}: member {i} ({shown}): {err}") from None
    return sweep


def _check_plot(p: dict, fields: set, where: str):
    if not isinstance(p, dict):
        raise ValueError(f"{where}: expected a table")
    kind = p.get("kind")
    if kind not in PLOT_KINDS:
        raise ValueError(f"{where}.kind: expected one of {list(PLOT_KINDS)}, got {kind!r}")
    known = {"kind", "x", "y", "metric", "group", "overlay", "log_x", "log_y", "title"}
    if set(p) - known:
        raise ValueError(f"{where}: unknown key(s) {sorted(set(p) - known)}")
    need = ("x", "y") if kind == "heatmap" else ("x",)
    for k in need:
        if p.get(k) not in fields:
            raise ValueError(
                f"{where}.{k}: expected a varied field {sorted(fields)}, got {p.get(k)!r}"
            )
    if "group" in p and p["group"] not in fields:
        raise ValueError(
            f"{where}.group: expected a varied field {sorted(fields)}, got {p['group']!r}"
        )
    metric = p.get("metric")
    if metric not in metric_columns():
        raise ValueError(f"{where}.metric: expected one of {metric_columns()}, got {metric!r}")
    if "overlay" in p and p["overlay"] not in OVERLAYS:
        raise ValueError(f"{where}.overlay: expected one of {list(OVERLAYS)}, got {p['overlay']!r}")
