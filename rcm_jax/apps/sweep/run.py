"""`rcm-jax sweep <file.toml>`: batch parameter sweeps with a resumable result store.

A sweep file names a base scenario and the scenario fields to vary:

    [sweep]
    name = "observer_bandwidth"   # results/<name>/ unless --out; default: the file's stem
    mode = "grid"                 # grid (outer product) | random (seeded draws) | list (zipped)
    samples = 64                  # random mode: number of parameter points
    repeat = 1                    # members per point, differing only in their noise seed
    seed = 0                      # member i's seeds come from fold_in(key(seed), i)
    chunk = 0                     # members per compiled call (0: sized from horizon and stride)
    memory_mb = 1024              # budget for one chunk's device arrays, sets the default chunk
    traces = ["f_ext", "f_hat"]   # per-member trajectory fields kept for plots (NPZ)
    trace_points = 200            # samples kept per trace (strided)
    distributed = false           # multi-host: call jax.distributed.initialize() first

    [scenario]                    # the base scenario: the sections of a scenario file
    timing = { duration = 12.0 }

    [vary."observer.K_0"]         # any scenario field "section.key"
    values = [2.0, 5.0, 10.0]     # a number broadcasts over a vector field (K_0: 7 joints)
    [vary."force.frequency"]
    range = [0.1, 5.0]            # with n (grid) or drawn (random)
    n = 8
    scale = "log"                 # or "linear"

    [[plot]]                      # figures `rcm-jax plot` draws from the store
    kind = "heatmap"              # heatmap (x, y, metric) | line (x, metric, group)
    x = "force.frequency"
    y = "observer.K_0"
    metric = "estimation_rms_rel"
    overlay = "first_order_error" # analytic K0/(s+K0) prediction: first_order_error | _lag

Execution: members run in chunks, each one compiled batched rollout (plus metrics) whose batch
axis is sharded over all local devices (`jax.sharding`); the last chunk is padded, so every chunk
reuses one compiled program. Results depend neither on the chunk size nor on the device count:
each member's seeds derive from its index alone.

Store (`results/<name>/`): `sweep.toml` (the file as run), `meta.json` (file hash, versions,
device, git revision, seed, progress), `chunks/chunk_NNNNN.npz` (written atomically, one per
completed chunk), and, rebuilt from the chunks after each one, `members.csv` (one row per member:
index, varied values, every metric, diverged) and at the end `arrays.npz` (traces). A rerun skips
completed chunks and refuses a store made by a different sweep file.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import itertools
import json
import math
import os
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rcm_jax.apps import provenance
from rcm_jax.loop import metrics as _metrics
from rcm_jax.loop import progress as _progress
from rcm_jax.loop import sim
from rcm_jax.loop.scenario import (
    _SCHEMA,
    load_fragment,
    merge_config,
    scenario_from_config,
    validate,
)

# fields that change the compiled program: one value per sweep
STATIC_FIELDS = {
    "timing.dt",
    "timing.substeps",
    "timing.duration",
    "timing.log_every",
    "reaction.mode",
    "sensing.velocity",
    "control.extended",
    "control.pinv",
    "control.weight_lambda",
    "sim.backend",
    "task.lambda_schedule",
    "task.lambda_schedule_times",
}
TRACE_FIELDS = tuple(sim.Trajectory._fields)
METRIC_FIELDS = tuple(_metrics.Metrics._fields)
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


# ------------------------------------------------------------------------------------------
# the sweep file


def _schema_entry(field: str, where: str):
    section, _, key = field.partition(".")
    if section not in _SCHEMA or key not in _SCHEMA[section]:
        known = sorted(f"{s}.{k}" for s in _SCHEMA for k in _SCHEMA[s])
        raise ValueError(f"{where}: unknown scenario field {field!r}; expected one of {known}")
    return _SCHEMA[section][key]


def _as_field_value(field: str, value, where: str):
    """A number for a vector field broadcasts over its components."""
    kind, shape, _, _ = _schema_entry(field, where)
    if shape not in (None, ()) and isinstance(value, int | float) and not isinstance(value, bool):
        return [float(value)] * shape[0]
    if kind == "float" and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def _member_config(base: dict, fields: dict) -> dict:
    cfg = {s: dict(v) for s, v in base.items()}
    for field, value in fields.items():
        section, _, key = field.partition(".")
        cfg[section][key] = _as_field_value(field, value, "vary")
    return cfg


def _parse_axis(field: str, spec, source: str, mode: str) -> Axis:
    where = f"{source}: vary.{field}"
    _schema_entry(field, where)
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
    traces = sw.get("traces", ["f_ext", "f_hat"])
    for tr in traces:
        if tr not in TRACE_FIELDS:
            raise ValueError(
                f"{source}: sweep.traces: unknown {tr!r}; expected from {list(TRACE_FIELDS)}"
            )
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
        traces=tuple(traces),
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
            validate(_member_config(base, point), "scenario")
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
    if metric not in _metric_columns():
        raise ValueError(f"{where}.metric: expected one of {_metric_columns()}, got {metric!r}")
    if "overlay" in p and p["overlay"] not in OVERLAYS:
        raise ValueError(f"{where}.overlay: expected one of {list(OVERLAYS)}, got {p['overlay']!r}")


def _metric_columns() -> list[str]:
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
        u = _uniforms(sweep.seed, sweep.samples, len(sweep.axes))
        pts = [
            {a.field: a.draw(float(x)) for a, x in zip(sweep.axes, row, strict=True)} for row in u
        ]
    return [p for p in pts for _ in range(sweep.repeat)]


def _on_cpu():
    return jax.default_device(jax.local_devices(backend="cpu")[0])


def _uniforms(seed: int, n_points: int, n: int) -> np.ndarray:
    """(n_points, n) uniform draws; point i's row depends on (seed, i) alone."""
    key = jax.random.key(seed)

    def one(i):
        return jax.random.uniform(jax.random.fold_in(jax.random.fold_in(key, i), 1), (n,))

    with _on_cpu():
        return np.asarray(jax.vmap(one)(jnp.arange(n_points)))


def member_seeds(seed: int, indices) -> np.ndarray:
    """Noise seeds of the members `indices`: bits of fold_in(key(seed), index), so a member's
    seed does not depend on chunking or device count."""
    key = jax.random.key(seed)

    def one(i):
        return jax.random.bits(jax.random.fold_in(jax.random.fold_in(key, i), 0), (), jnp.uint32)

    with _on_cpu():
        bits = np.asarray(jax.vmap(one)(jnp.asarray(np.asarray(indices, np.int64), jnp.int32)))
    return (bits >> 1).astype(np.int64)  # < 2**31: a valid sensing.seed


# ------------------------------------------------------------------------------------------
# execution


def _per_member_bytes(base: dict) -> float:
    tim = base["timing"]
    samples = round(tim["duration"] / tim["dt"]) // tim["log_every"]
    row = sum(
        int(np.prod(s)) for s in (1, 7, 7, 1, 1, 3, 3, 3, 3, 3, 3, 6, 7, 7, 7, 1, 1, 1)
    )  # Trajectory fields per sample
    return 4.0 * row * samples * 3  # the trajectory, its metrics pass and transfer buffers


def default_chunk(sweep: Sweep, n_devices: int) -> int:
    """Members per chunk: sweep.chunk when given, else what fits sweep.memory_mb (a multiple
    of the device count). Chunks are padded to a multiple of the device count when run, so an
    explicit chunk size (and the store) does not depend on the devices."""
    if sweep.chunk:
        return min(sweep.chunk, sweep.n_members)
    c = int(sweep.memory_mb * 1e6 / _per_member_bytes(sweep.base))
    c = max(n_devices, min(c, 4096 * n_devices)) // n_devices * n_devices
    return min(c, sweep.n_members)


def _chunk_program(nominal, consistent, mjx_base, batch, trace_idx, traces, q_min, q_max):
    traj = jax.vmap(sim.run, in_axes=(None, 0, None))(
        sim.SimInputs(nominal, consistent, mjx_base), batch, True
    )
    m = _metrics.batch_metrics(traj, batch, q_min, q_max)
    kept = {name: getattr(traj, name)[:, trace_idx] for name in traces}
    return m, kept


_chunk_jit = jax.jit(_chunk_program, static_argnames=("traces",))


def _np_stack(scenarios: list):
    return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *scenarios)


def _mesh_sharding(n_devices: int):
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.array(jax.devices()[:n_devices]), ("batch",))
    return NamedSharding(mesh, PartitionSpec("batch"))


def _shard(batch, sharding):
    """Place a host batch along the device mesh's batch axis. Built shard by shard from the
    host copy, which every process holds (members are deterministic), so the same code serves
    one process and a multi-host run."""
    return jax.tree_util.tree_map(
        lambda x: jax.make_array_from_callback(x.shape, sharding, lambda i, x=x: x[i]), batch
    )


def _gather(tree):
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return jax.tree_util.tree_map(
            np.asarray, multihost_utils.process_allgather(tree, tiled=True)
        )
    return jax.tree_util.tree_map(np.asarray, tree)


def _atomic_write(path: Path, data: bytes):
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _save_npz(path: Path, arrays: dict):
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    _atomic_write(path, buf.getvalue())


class Progress:
    """`sweep [#####.....] 3/8 chunks  768/2048 members  1.2e+06 env-steps/s  ETA 32 s`."""

    def __init__(self, name, n_chunks, done, chunk, n_steps, stream=None, width=30):
        self.name, self.n_chunks, self.chunk, self.n_steps = name, n_chunks, chunk, n_steps
        self.done0 = self.done = done
        self.stream = stream or sys.stderr
        self.width = width
        self.t0 = time.perf_counter()
        self.run_s = 0.0  # wall time of chunks after the first of this call (compile apart)
        self.timed_chunks = 0
        self.last_rate = float("nan")

    def draw(self, within: float = 0.0, force: bool = False):
        now = time.perf_counter()
        if not force and now - getattr(self, "_last", 0.0) < 0.5:
            return  # at most two redraws a second
        self._last = now
        frac = (self.done + within) / self.n_chunks
        n = int(round(self.width * frac))
        rate = (
            self.timed_chunks * self.chunk * self.n_steps / self.run_s
            if self.run_s
            else self.last_rate
        )
        left = self.n_chunks - self.done - within
        per = self.run_s / self.timed_chunks if self.timed_chunks else float("nan")
        eta = left * per
        members = min(self.done * self.chunk, self.n_chunks * self.chunk)
        self.stream.write(
            f"\r{self.name} [{'#' * n}{'.' * (self.width - n)}] {self.done}/{self.n_chunks} chunks"
            f"  {members} members  {rate:.3g} env-steps/s  ETA {eta:.0f} s   "
        )
        self.stream.flush()

    def chunk_done(self, wall: float, first_of_call: bool):
        self.done += 1
        if first_of_call:
            self.last_rate = self.chunk * self.n_steps / wall
        else:
            self.run_s += wall
            self.timed_chunks += 1
        self.draw(force=True)
        if self.done == self.n_chunks:
            self.stream.write("\n")


def run_sweep(
    sweep: Sweep,
    out: str | Path | None = None,
    chunk: int | None = None,
    max_chunks: int | None = None,
    n_devices: int | None = None,
    log=print,
    stream=None,
) -> dict:
    """Run (or resume) `sweep` into `out` (default results/<name>). Returns a summary dict.

    `max_chunks` stops after that many chunks of this call (a stand-in for an interruption).
    """
    from rcm_jax.core.params import lwr4plus

    if sweep.distributed:
        jax.distributed.initialize()
    out = Path(out) if out is not None else Path("results") / sweep.name
    n_dev = n_devices or jax.device_count()
    primary = jax.process_index() == 0
    meta_path = out / "meta.json"
    if meta_path.exists():
        meta = json.loads(meta_path.read_text())
        if meta.get("sweep_hash") != sweep.digest:
            raise ValueError(
                f"{out}: holds results of a different sweep file (hash {meta.get('sweep_hash')}, "
                f"this file {sweep.digest}); use another --out or remove the directory"
            )
        if meta.get("code_hash") != (this_code := provenance.code_digest(*provenance.SWEEP_CODE)):
            raise ValueError(
                f"{out}: was computed by other rcm_jax code (code hash {meta.get('code_hash')}, "
                f"this code {this_code}); resuming would mix results of two "
                "versions: use another --out or remove the directory"
            )
        size = int(meta["chunk"])
        if chunk is not None and chunk != size:
            raise ValueError(f"{out}: was run with chunk = {size}; resume with the same chunk")
    else:
        size = chunk or default_chunk(sweep, n_dev)
        meta = None
    n = sweep.n_members
    n_chunks = math.ceil(n / size)
    padded = int(math.ceil(size / n_dev) * n_dev)  # compiled batch: a multiple of the devices
    chunk_dir = out / "chunks"
    if primary:
        chunk_dir.mkdir(parents=True, exist_ok=True)
        (out / "sweep.toml").write_text(sweep.text)
        if sweep.gains_text is not None:
            (out / "gains.toml").write_text(sweep.gains_text)
    done = {i for i in range(n_chunks) if (chunk_dir / f"chunk_{i:05d}.npz").exists()}
    if meta is None:
        meta = dict(
            sweep=sweep.name,
            sweep_hash=sweep.digest,
            code_hash=provenance.code_digest(*provenance.SWEEP_CODE),
            seed=sweep.seed,
            n_members=n,
            chunk=size,
            n_chunks=n_chunks,
            varied=[a.field for a in sweep.axes],
            created=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            runs=[],
        )
    pts = points(sweep)
    nominal = lwr4plus()
    dtype_name = str(nominal.mass.dtype)
    q_min, q_max = nominal.q_min, nominal.q_max
    tim = sweep.base["timing"]
    n_steps = round(tim["duration"] / tim["dt"])
    n_samples = n_steps // tim["log_every"]
    trace_idx = np.unique(
        np.linspace(0, n_samples - 1, min(sweep.trace_points, n_samples)).round().astype(int)
    )
    run = dict(
        started=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        device=f"{jax.device_count()} x {jax.devices()[0].device_kind} ({jax.default_backend()})",
        devices_used=n_dev,
        processes=jax.process_count(),
        git_revision=provenance.git_revision(),
        versions=provenance.versions(),
        chunks_done=0,
        wall_s=0.0,
    )
    meta["runs"].append(run)
    if primary:  # the chunk size is on disk before any chunk is: a resume reads the same one
        _atomic_write(meta_path, (json.dumps(meta, indent=2) + "\n").encode())
    for ci in sorted(done):
        with np.load(chunk_dir / f"chunk_{ci:05d}.npz") as z:
            want = np.arange(ci * size, min(n, (ci + 1) * size))
            if not np.array_equal(z["index"], want):
                raise ValueError(
                    f"{chunk_dir}/chunk_{ci:05d}.npz holds members {z['index'].tolist()}, "
                    f"expected {want.tolist()}; the store is inconsistent, remove it"
                )
    sharding = _mesh_sharding(n_dev) if n_dev > 1 else None
    bar = Progress(sweep.name, n_chunks, len(done), size, n_steps, stream=stream)
    todo = [i for i in range(n_chunks) if i not in done]
    if done:
        log(f"sweep {sweep.name}: resuming, {len(done)} of {n_chunks} chunks already in {out}")
    first = True
    ran = 0
    t_call = time.perf_counter()
    consistent = sim.consistent_inertials(dtype_name)
    mjx_base = sim.base_mjx_model() if sweep.base["sim"]["backend"] == "mjx" else None
    _progress.set_reporter(bar.draw)
    try:
        for ci in todo:
            if max_chunks is not None and ran >= max_chunks:
                break
            t0 = time.perf_counter()
            idx = list(range(ci * size, min(n, (ci + 1) * size)))
            seeds = member_seeds(sweep.seed, idx)
            members = []
            for i, seed in zip(idx, seeds, strict=True):
                cfg = _member_config(sweep.base, pts[i])
                cfg["sensing"]["seed"] = int(seed)
                members.append(scenario_from_config(validate(cfg, f"member {i}")))
            members += [members[-1]] * (padded - len(members))
            batch = _np_stack(members)
            if sharding is not None:
                batch = _shard(batch, sharding)
            _progress.set_reporter(lambda f, done=bar.done: bar.draw(min(f, 1.0)))
            m, kept = _chunk_jit(
                nominal, consistent, mjx_base, batch, trace_idx, sweep.traces, q_min, q_max
            )
            m, kept = _gather((m, kept))
            k_real = len(idx)
            m = jax.tree_util.tree_map(lambda x, k_real=k_real: x[:k_real], m)
            kept = {k: v[:k_real] for k, v in kept.items()}
            arrays = {
                "index": np.asarray(idx),
                "seed": seeds,
                **{f"metric_{k}": v for k, v in m._asdict().items()},
            }
            arrays.update({f"trace_{k}": v for k, v in kept.items()})
            arrays["trace_t"] = (trace_idx * tim["dt"] * tim["log_every"]).astype(np.float64)
            if primary:
                _save_npz(chunk_dir / f"chunk_{ci:05d}.npz", arrays)
                write_table(sweep, out, n_chunks)
            wall = time.perf_counter() - t0
            bar.chunk_done(wall, first)
            first = False
            ran += 1
            run["chunks_done"] += 1
            run["wall_s"] = time.perf_counter() - t_call
            if primary:
                meta["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
                _atomic_write(meta_path, (json.dumps(meta, indent=2) + "\n").encode())
    finally:
        _progress.set_reporter(None)
    complete = all((chunk_dir / f"chunk_{i:05d}.npz").exists() for i in range(n_chunks))
    if primary:
        meta["complete"] = complete
        if bar.timed_chunks:
            run["env_steps_per_s"] = bar.timed_chunks * size * n_steps / bar.run_s
        _atomic_write(meta_path, (json.dumps(meta, indent=2) + "\n").encode())
        if complete:
            write_arrays(out, n_chunks)
    n_done = sum(1 for i in range(n_chunks) if (chunk_dir / f"chunk_{i:05d}.npz").exists())
    log(
        f"sweep {sweep.name}: {n_done}/{n_chunks} chunks in {out}"
        + ("" if complete else " (incomplete: run again to resume)")
    )
    return dict(out=out, complete=complete, chunks=n_chunks, ran=ran, chunk=size, run=run)


def _load_chunks(out: Path, n_chunks: int) -> list[dict]:
    chunks = []
    for i in range(n_chunks):
        p = out / "chunks" / f"chunk_{i:05d}.npz"
        if p.exists():
            with np.load(p) as z:
                chunks.append({k: z[k] for k in z.files})
    return chunks


def _fmt_value(v) -> str:
    if isinstance(v, list):
        return ";".join(_fmt_value(x) for x in v)
    if isinstance(v, float):
        return repr(v)
    return str(v)


def write_table(sweep: Sweep, out: Path, n_chunks: int):
    """members.csv from the completed chunks: one row per member, sorted by index."""
    chunks = _load_chunks(out, n_chunks)
    pts = points(sweep)
    fields = [a.field for a in sweep.axes]
    header = ["index", *fields, "seed", *_metric_columns()]
    rows = []
    for c in chunks:
        for j, i in enumerate(c["index"]):
            i = int(i)
            seed = int(c["seed"][j])
            row = [str(i), *(_fmt_value(pts[i][f]) for f in fields), str(seed)]
            for f in METRIC_FIELDS:
                v = c[f"metric_{f}"][j]
                if f == "estimation_rms_axis_rel":
                    row += [repr(float(x)) for x in v]
                elif f == "diverged":
                    row.append(str(bool(v)).lower())
                else:
                    row.append(repr(float(v)))
            rows.append((i, row))
    rows.sort(key=lambda r: r[0])
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(r for _, r in rows)
    _atomic_write(out / "members.csv", buf.getvalue().encode())


def write_arrays(out: Path, n_chunks: int):
    """arrays.npz: the traces of every member, in index order."""
    chunks = _load_chunks(out, n_chunks)
    keys = [k for k in chunks[0] if k.startswith("trace_") and k != "trace_t"]
    order = np.argsort(np.concatenate([c["index"] for c in chunks]))
    arrays = {
        "index": np.concatenate([c["index"] for c in chunks])[order],
        "t": chunks[0]["trace_t"],
    }
    for k in keys:
        arrays[k[len("trace_") :]] = np.concatenate([c[k] for c in chunks])[order]
    _save_npz(out / "arrays.npz", arrays)


def read_table(path: str | Path) -> tuple[list[str], list[list[str]]]:
    with open(path, newline="") as fh:
        r = list(csv.reader(fh))
    return r[0], r[1:]


def store_sweep(out: str | Path) -> Sweep:
    """The sweep a result directory was made from (its saved sweep.toml)."""
    out = Path(out)
    if not (out / "sweep.toml").exists() or not (out / "meta.json").exists():
        raise FileNotFoundError(f"{out}: not a sweep result directory (no sweep.toml/meta.json)")
    meta = json.loads((out / "meta.json").read_text())
    gains = out / "gains.toml"
    return load_sweep(
        out / "sweep.toml", name=meta["sweep"], gains=gains if gains.exists() else None
    )


def describe_field_value(v: Any) -> float:
    """A number for plotting: the first component of a vector value."""
    if isinstance(v, list):
        return float(v[0])
    return float(v)
