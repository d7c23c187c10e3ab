"""The inputs and the file of a video by `rcm_jax.apps.render`: the scenario file and the
options, checked before anything is simulated or rendered; the logged samples the frames show
(at `fps`, each the sample nearest its time); the writer of H.264 MP4 (imageio's ffmpeg) or GIF
(Pillow), by the file's suffix, through a temporary file renamed into place at the end (an
interrupted render leaves no partial video).
"""

from __future__ import annotations

import contextlib
import math
import os
import warnings
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from jax.typing import ArrayLike

from rcm_jax.apps.render_gl import RenderError
from rcm_jax.loop.budget import DEFAULT_LIMITS, Limits
from rcm_jax.loop.inputs import InputError

if TYPE_CHECKING:
    from rcm_jax.loop.scenario import Scenario

SUFFIXES = (".mp4", ".gif")
GIF_FPS = (100.0 / 65535, 50.0)  # frames per second a GIF's centisecond delays can hold
MP4_FPS = (1.0, 240.0)


def check_video_path(path: str | Path, option: str = "path") -> Path:
    """`path` as a Path if its suffix names a known format (`SUFFIXES`) and its folder can be
    created or written; else an `InputError` naming `option`. Creates nothing."""
    from rcm_jax.apps.files import check_output_dir

    p = Path(path)
    if p.suffix.lower() not in SUFFIXES:
        raise InputError(
            f"{option} {p}: unknown video format {p.suffix or '(no suffix)'!r}; "
            f"expected a file name ending in {' or '.join(SUFFIXES)}"
        )
    if p.is_dir():
        raise InputError(f"{option} {p}: is a folder; expected a file name")
    check_output_dir(p.parent if str(p.parent) else ".", option)
    return p


def check_frame_options(width, height, fps, suffix: str) -> None:
    """`InputError` unless width and height are pixel counts in [16, 4096] (even for MP4's
    yuv420p) and fps a number of frames per second that the writer can store (`GIF_FPS`,
    `MP4_FPS`)."""
    for name, v in (("width", width), ("height", height)):
        if not isinstance(v, int | np.integer) or not 16 <= v <= 4096:
            raise InputError(f"{name}: expected an integer number of pixels in [16, 4096], got {v}")
        if suffix == ".mp4" and v % 2:
            raise InputError(f"{name} {v}: H.264 (yuv420p) MP4 needs an even number of pixels")
    low, high = GIF_FPS if suffix == ".gif" else MP4_FPS
    if not (isinstance(fps, int | float) and math.isfinite(fps) and low <= fps <= high):
        why = (
            "a GIF stores each frame's delay in hundredths of a second (at most 655.35 s; "
            "viewers show shorter delays than 0.02 s slower)"
            if suffix == ".gif"
            else "an MP4 (H.264) plays at least one frame per second"
        )
        raise InputError(f"fps {fps}: expected a number in [{low:g}, {high:g}] ({why})")


def frame_samples(t: ArrayLike, fps: float, t_start=None, t_end=None) -> np.ndarray:
    """Indices (F,) of the logged samples shown by the frames: frame j at time
    `t_start + j / fps` (s) shows the sample of `t` (S,) s nearest to it, for every frame time
    up to `t_end` (default: the whole run)."""
    t = np.asarray(t, np.float64)
    lo = t[0] if t_start is None else max(float(t_start), t[0])
    hi = t[-1] if t_end is None else min(float(t_end), t[-1])
    if hi < lo <= hi + 1e-6 * max(1.0, abs(hi)):
        lo = hi  # a float32 run may log the last sample a rounding before the start asked for
    if not hi >= lo:
        raise InputError(
            f"the window [{t_start}, {t_end}] s holds no sample of the run [{t[0]:g}, {t[-1]:g}] s"
        )
    times = lo + np.arange(int(math.floor((hi - lo) * fps + 1e-9)) + 1) / fps
    if len(t) == 1:
        return np.zeros(len(times), int)
    right = np.clip(np.searchsorted(t, times), 1, len(t) - 1)
    return np.where(times - t[right - 1] <= t[right] - times, right - 1, right)


def log_times(sc: Scenario) -> np.ndarray:
    """The times (S,) s at which a run of `sc` logs its samples (`Trajectory.t`, exact): sample
    k is the state at step k * log_every, t = k * log_every * dt."""
    return np.arange(sc.n_steps // sc.log_every) * (sc.log_every * sc.dt)


def check_window(
    sc: Scenario,
    t_start: float | None = None,
    t_end: float | None = None,
    start_option: str = "t_start",
    end_option: str = "t_end",
) -> None:
    """`InputError` naming the option (`start_option`, `end_option`: how the caller calls
    t_start and t_end) unless the frames' window [t_start, t_end] s holds a logged sample of a
    run of `sc` (`log_times`); checked from the scenario alone, before it is simulated."""
    t = log_times(sc)
    # 1e-6 relative: the float32 rounding of a logged time (frame_samples allows the same)
    if t_start is not None and not t_start <= t[-1] + 1e-6 * max(1.0, t[-1]):
        raise InputError(
            f"{start_option} {t_start:g} s: after the run's last sample, at {t[-1]:g} s "
            f"(timing.duration {sc.duration:g} s, a sample every {sc.log_every * sc.dt:g} s)"
        )
    if t_end is not None and not t_end >= (0.0 if t_start is None else t_start):
        raise InputError(f"{end_option} {t_end:g} s: before {start_option} ({t_start or 0:g} s)")


def load_render_scenario(
    path: str | Path,
    duration: float | None = None,
    gains: dict | None = None,
    limits: Limits | None = DEFAULT_LIMITS,
) -> Scenario:
    """The scenario file `path` with `gains` (a scenario fragment, e.g. tuned_gains.toml's
    contents) merged in and `duration` s replacing its timing.duration; validated as
    `load_scenario` does (errors name the file and the key). A settle_time that would lie past
    the shortened run is dropped (it only places the metrics' window, which a video has not).
    """
    from rcm_jax.loop.inputs import read_toml
    from rcm_jax.loop.scenario import make_scenario, merge_config

    doc, _ = read_toml(path)
    if duration is not None:
        from rcm_jax.loop.schema import defaults

        step = defaults()["timing"] | (doc["timing"] if isinstance(doc.get("timing"), dict) else {})
        dt, every = step["dt"], step["log_every"]
        if isinstance(dt, int | float) and isinstance(every, int) and not duration >= dt * every:
            raise InputError(
                f"--duration {duration:g} s: shorter than one logged sample of the run "
                f"(timing.dt {dt:g} s x timing.log_every {every}); nothing to show"
            )
    # a section that is no table is left for validation to name
    if gains and all(isinstance(v, dict) for v in doc.values()):
        doc = merge_config(doc, gains)
    timing = doc.get("timing", {})
    if duration is not None and isinstance(timing, dict):
        timing = dict(timing, duration=duration)
        settle = timing.get("settle_time")
        if isinstance(settle, int | float) and settle >= duration:
            del timing["settle_time"]
        doc = {**doc, "timing": timing}
    try:
        return make_scenario(doc, source=str(path), limits=limits)
    except InputError as err:  # the shortened run's end is --duration's
        if duration is not None and "force.t_on" in str(err) and "never act" in str(err):
            raise InputError(f"--duration {duration:g} s: {err}") from None
        raise


def write_video(
    frames: Iterable[np.ndarray],
    path: str | Path,
    fps: float,
    n_frames: int | None = None,
    progress: Callable[[float], None] | None = None,
) -> int:
    """Write the iterable `frames` of (H, W, 3) uint8 images to `path` (.mp4 or .gif) at `fps`,
    through a temporary file in the same folder renamed over `path` at the end: an error or
    Ctrl-C leaves no partial file. `progress(fraction)` after each frame, if `n_frames` is
    given. Returns the number of frames written."""
    path = check_video_path(path)
    suffix = path.suffix.lower()
    try:
        import imageio.v2 as iio

        if suffix == ".mp4":
            import imageio_ffmpeg  # noqa: F401 - the bundled ffmpeg binary
    except ImportError as err:
        raise RenderError(
            f"writing {suffix} video needs imageio and imageio-ffmpeg ({err}); install the "
            "video extra: pip install 'rcm_jax[video]'"
        ) from err
    if suffix == ".mp4":  # sizes are checked even: macro_block_size 1 resizes nothing
        options = {"format": "FFMPEG", "fps": fps, "codec": "libx264", "pixelformat": "yuv420p"}
        options |= {"macro_block_size": 1, "ffmpeg_log_level": "error"}
    else:  # GIF: frame durations in ms (the format stores centiseconds)
        options = {"format": "GIF", "duration": 1000.0 / fps, "loop": 0}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{suffix}")
    n = 0
    try:
        with warnings.catch_warnings():
            # imageio starts ffmpeg by fork + exec (subprocess); JAX warns of any fork in a
            # process running its threads, but the child execs at once and runs no Python
            warnings.filterwarnings("ignore", r"os\.fork\(\) was called", RuntimeWarning)
            with iio.get_writer(tmp, mode="I", **options) as writer:
                for image in frames:
                    writer.append_data(image)
                    n += 1
                    if progress is not None and n_frames:
                        progress(n / n_frames)
        if n == 0:
            raise InputError(f"{path}: no frames to write")
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
    return n
