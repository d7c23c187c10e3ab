"""Video of a closed-loop run: MuJoCo draws the arm, the loop's points and the two forces.

Each frame is the simulated arm's MJCF model at the logged joint positions `traj.q`, rendered by
`mujoco.Renderer` from a fixed free camera: the packaged model (`rcm_jax.loop.mjcf.load_model`)
for the thesis table, else the MJCF text of the caller's arm (`mjcf=`; `render_scenario(params=)`
takes it from `rcm_jax.loop.sim.simulated_arm`), so that the drawn tool is the one whose points
the run logged. Markers are added to the scene (world frame, as the trajectory logs them):

- the trocar reference `trocar_ref` (red sphere; reaction moves it), the true incision point
  `trocar_true` (black sphere) and the tool's RCM point `p_rcm` (green sphere);
- the applied force `f_ext` (magenta arrow) pushing at the tool point it acts on, its tip there:
  the tool's point at the incision when the scenario has tissue contact, else the RCM point
  (`rcm_jax.loop.step.external_force`);
- the estimated force `f_hat` (blue arrow, eq. 5.7) from the RCM point, the point the
  observer's Jacobian `J_c` assumes, its tail there. A good estimate continues the applied
  arrow in a straight line (neither hides the other). Both arrows are `FORCE_SCALE` m long per
  newton.

The floor (the body wall the tool passes through) is drawn translucent, so the inserted part of
the tool shows, and the tool twice its modelled radius; the model's own sites are hidden (the
markers replace them). A caption gives the time and the legend.

Frames are sampled at `fps` from the logged samples (the sample nearest each frame time) and
written as H.264 MP4 (imageio's ffmpeg) or GIF (Pillow), chosen by the file's suffix, through a
temporary file renamed into place at the end: an interrupted render leaves no partial video.

Headless OpenGL: MuJoCo chooses its GL backend from `MUJOCO_GL` once, when `mujoco` is first
imported. `open_renderer` sets `MUJOCO_GL=egl` when it is unset and mujoco not yet imported, and
builds the requested backend's context itself otherwise, so that a process that imported mujoco
earlier (with another backend) still renders headless. `gl_backend` reads MUJOCO_GL as MuJoCo does
(its aliases of glfw included); a value that gives no context rcm_jax builds, and a context that
cannot be created, raise `RenderError` naming `MUJOCO_GL`, the backend and what to install or set.
`render_scenario` (and the CLI) create the context before simulating: a machine that cannot
render says so at once.
"""

from __future__ import annotations

import contextlib
import math
import os
import platform
import sys
import time
import warnings
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from jax.typing import ArrayLike

from rcm_jax.loop.budget import DEFAULT_LIMITS, Limits
from rcm_jax.loop.inputs import InputError

if TYPE_CHECKING:
    import mujoco

    from rcm_jax.core.params import ArmParams
    from rcm_jax.loop.scenario import Scenario
    from rcm_jax.loop.step import Trajectory

FORCE_SCALE = 0.2  # m of arrow per N of force (contact forces are ~0.5-1 N: 10-20 cm)
SUFFIXES = (".mp4", ".gif")
BACKENDS = ("egl", "osmesa", "glfw")  # the OpenGL backends whose offscreen context rcm_jax builds
# MUJOCO_GL as MuJoCo reads it (mujoco/rendering/classic/gl_context.py of MuJoCo 4.0): lower
# case, stripped; these values switch its rendering off ...
GL_DISABLED = ("disable", "disabled", "off", "false", "0")
# ... these choose its default context: glfw on Linux and Windows (CGL, then glfw, on macOS)
GL_DEFAULT_ALIASES = ("enable", "enabled", "on", "true", "1")
# ... and these are a platform's own: 'glx' (Linux) and 'wgl' (Windows) choose glfw too (MuJoCo
# imports mujoco.glfw for every value there but egl and osmesa); 'cgl' macOS's CGL, not built here
GL_PLATFORM_VALUES = {"Linux": ("glx", "egl", "osmesa"), "Windows": ("wgl",), "Darwin": ("cgl",)}
DEFAULT_FPS = 20.0
DEFAULT_SIZE = (320, 240)  # width, height in pixels

# colours (RGBA) of the markers, named in the caption
APPLIED_RGBA = (0.9, 0.1, 0.8, 1.0)
ESTIMATE_RGBA = (0.1, 0.35, 1.0, 1.0)
TROCAR_REF_RGBA = (0.9, 0.1, 0.1, 0.45)
INCISION_RGBA = (0.05, 0.05, 0.05, 1.0)
RCM_RGBA = (0.1, 0.8, 0.2, 1.0)
ARROW_WIDTH = 0.008  # m, arrow shaft radius
TROCAR_REF_RADIUS, INCISION_RADIUS, RCM_RADIUS = 0.016, 0.007, 0.006  # m
MIN_ARROW = 1e-4  # m: a shorter arrow is not drawn (a zero force)
MARKER_GEOMS = 5  # geoms added to the scene per frame


class RenderError(RuntimeError):
    """The video cannot be made in this environment (no OpenGL context, no video writer); the
    message says what is missing and what to install or set."""


class Camera(NamedTuple):
    """A free camera looking at `lookat` (3,) m world from `distance` m, at `azimuth_deg`
    (about world z, MuJoCo's convention: the viewing direction's angle from +x) and
    `elevation_deg` (negative: looking down). None takes `default_camera`'s value."""

    lookat: tuple[float, float, float] | None = None
    distance: float = 1.1
    azimuth_deg: float | None = None
    elevation_deg: float = -20.0


class Marks(NamedTuple):
    """What a frame shows besides the arm; world frame."""

    t: float  # s
    p_rcm: np.ndarray  # (3,) m, RCM point of the simulated arm
    trocar_ref: np.ndarray  # (3,) m
    trocar_true: np.ndarray  # (3,) m, the true incision point
    f_ext: np.ndarray  # (3,) N applied
    f_hat: np.ndarray  # (3,) N estimated (eq. 5.7)
    contact: bool  # tissue contact: f_ext acts at the tool's point at the incision


class RenderReport(NamedTuple):
    """What `render_trajectory` wrote."""

    path: Path
    frames: int
    seconds: float  # s of video (frames / fps)
    t_first: float  # s, simulated time of the first frame
    t_last: float  # s, of the last frame
    wall_s: float  # s spent rendering and encoding
    bytes: int  # size of the written file
    width: int
    height: int
    fps: float
    backend: str  # the OpenGL backend used ('egl', 'osmesa', 'glfw')
    diverged_at: float | None = None  # s, the first diverged sample's time; None: finite run

    @property
    def size(self) -> str:
        """The file's size in kB or MB."""
        return f"{self.bytes / 1e3:.0f} kB" if self.bytes < 1e6 else f"{self.bytes / 1e6:.1f} MB"

    def describe(self) -> str:
        return (
            f"{self.frames} frames (t = {self.t_first:g}-{self.t_last:g} s), {self.seconds:.2f} s "
            f"of video at {self.fps:g} fps, {self.width}x{self.height}, {self.size}, rendered in "
            f"{self.wall_s:.1f} s ({self.backend})"
        )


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
    yuv420p) and fps a number of frames per second in (0, 240]."""
    for name, v in (("width", width), ("height", height)):
        if not isinstance(v, int | np.integer) or not 16 <= v <= 4096:
            raise InputError(f"{name}: expected an integer number of pixels in [16, 4096], got {v}")
        if suffix == ".mp4" and v % 2:
            raise InputError(f"{name} {v}: H.264 (yuv420p) MP4 needs an even number of pixels")
    if not (isinstance(fps, int | float) and math.isfinite(fps) and 0 < fps <= 240):
        raise InputError(f"fps: expected a number in (0, 240], got {fps}")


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
    n = int(math.floor((hi - lo) * fps + 1e-9)) + 1
    times = lo + np.arange(n) / fps
    if len(t) == 1:
        return np.zeros(n, int)
    right = np.clip(np.searchsorted(t, times), 1, len(t) - 1)
    left = right - 1
    return np.where(times - t[left] <= t[right] - times, left, right)


def log_times(sc: Scenario) -> np.ndarray:
    """The times (S,) s at which a run of `sc` logs its samples (`Trajectory.t`, exact): sample
    k is the state at step k * log_every, t = k * log_every * dt."""
    n = sc.n_steps // sc.log_every
    return np.arange(n) * (sc.log_every * sc.dt)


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


def as_numpy(traj: Trajectory) -> Trajectory:
    """`traj` with each array as a NumPy array, converted once (a frame then reads only its own
    sample; a JAX array would be indexed on the device, frame by frame)."""
    return traj._replace(**{name: np.asarray(v) for name, v in traj._asdict().items()})


def marks_at(traj: Trajectory, i: int, contact: bool) -> Marks:
    """The `Marks` of logged sample `i` of `traj` (a `Trajectory` of one run; NumPy arrays, see
    `as_numpy`, else each field is indexed where it lives)."""
    return Marks(
        t=float(traj.t[i]),
        p_rcm=np.asarray(traj.p_rcm[i], np.float64),
        trocar_ref=np.asarray(traj.trocar_ref[i], np.float64),
        trocar_true=np.asarray(traj.trocar_true[i], np.float64),
        f_ext=np.asarray(traj.f_ext[i], np.float64),
        f_hat=np.asarray(traj.f_hat[i], np.float64),
        contact=bool(contact),
    )


def _has_contact(sc: Scenario) -> bool:
    stiffness = np.asarray(sc.contact.stiffness)
    if stiffness.ndim:
        raise InputError("render: expected the scenario of one run, got a batch")
    return bool(stiffness > 0)


# --------------------------------------------------------------------------------------------
# the OpenGL context


def gl_backend(backend: str | None = None, system: str | None = None) -> str:
    """The OpenGL backend to render with (one of `BACKENDS`): `backend`, else `MUJOCO_GL`, read
    as MuJoCo reads it on `system` (default: this one, `platform.system()`).

    Unset or empty: 'egl' (headless; MuJoCo's own default is glfw, which needs a display).
    MuJoCo's other names of its glfw context ('enable', 'enabled', 'on', 'true', '1'; 'glx' on
    Linux, 'wgl' on Windows) give 'glfw'. The rest raise `RenderError`: values that switch
    MuJoCo's rendering off ('off', '0', ...), macOS's CGL (rcm_jax does not build it), values
    MuJoCo refuses; the message lists the values MuJoCo accepts on `system` and what each
    gives here."""
    system = platform.system() if system is None else system
    raw = os.environ.get("MUJOCO_GL", "") if backend is None else backend
    name = str(raw).lower().strip()
    if not name:
        return "egl"
    if name in BACKENDS:
        return name
    native = GL_PLATFORM_VALUES.get(system, ())
    glfw_names = () if system == "Darwin" else (*GL_DEFAULT_ALIASES, *native)
    if name in glfw_names:
        return "glfw"  # MuJoCo's choice for them (it imports mujoco.glfw)
    if name in GL_DISABLED:
        why = "switches MuJoCo's rendering off"
    elif name in (*GL_DEFAULT_ALIASES, *native):
        why = "chooses macOS's CGL context, which rcm_jax does not build"
    else:
        why = f"not a value MuJoCo accepts on {system}"
    accepted = (*GL_DEFAULT_ALIASES, "glfw", *native, *GL_DISABLED)
    glfw_also = [v for v in glfw_names if v not in BACKENDS]
    also = f", also named {', '.join(glfw_also)}" if glfw_also else ""
    given = f"backend {name!r}" if backend is not None else f"MUJOCO_GL={name!r}"
    raise RenderError(
        f"{given}: {why}. MuJoCo accepts MUJOCO_GL = {', '.join(accepted)} or unset on "
        f"{system}; rcm_jax renders with egl (unset: the default) or osmesa, headless on Linux, "
        f"or glfw (needs a display{also})"
    )


def _context_class(backend: str):
    if backend == "egl":
        from mujoco.egl import GLContext
    elif backend == "osmesa":
        from mujoco.osmesa import GLContext
    else:
        from mujoco.glfw import GLContext
    return GLContext


@contextlib.contextmanager
def _renderer_context_class(cls):
    """`mujoco.Renderer` builds its context from the class that mujoco chose from MUJOCO_GL at
    its first import (`mujoco.rendering.classic.gl_context.GLContext`); for one construction,
    make that `cls`."""
    from mujoco.rendering.classic import gl_context

    missing = object()
    old = getattr(gl_context, "GLContext", missing)
    gl_context.GLContext = cls
    try:
        yield
    finally:
        if old is missing:
            del gl_context.GLContext
        else:
            gl_context.GLContext = old


def open_renderer(
    model: mujoco.MjModel, width: int, height: int, backend: str | None = None
) -> tuple[mujoco.Renderer, str]:
    """A `mujoco.Renderer` of `model` (its offscreen buffer enlarged to width x height pixels if
    needed) on the OpenGL backend `gl_backend(backend)`. Returns (renderer, backend name).

    Raises `RenderError` naming MUJOCO_GL, the backend and the underlying error if no context
    can be created (no libEGL or no EGL driver, no OSMesa, no display for glfw)."""
    name = gl_backend(backend)
    if "mujoco" not in sys.modules and "MUJOCO_GL" not in os.environ:
        os.environ["MUJOCO_GL"] = name  # read once, by mujoco's first import
    import mujoco

    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), int(width))
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), int(height))
    try:
        cls = _context_class(name)
        with _renderer_context_class(cls):
            renderer = mujoco.Renderer(model, height=int(height), width=int(width))
    except Exception as err:  # noqa: BLE001 - ImportError, RuntimeError, GLError, OSError ...
        detail = " ".join(f"{type(err).__name__}: {err}".split()).rstrip(".")
        raise RenderError(
            f"cannot create an OpenGL context for MuJoCo's renderer with backend {name!r} "
            f"(MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r}): {detail}. Headless rendering "
            "needs EGL: libEGL with a driver (Mesa: apt-get install libegl1 libgl1-mesa-dri; "
            "or the NVIDIA driver); or set MUJOCO_GL=osmesa with libosmesa6 installed; "
            "MUJOCO_GL=glfw needs a display"
        ) from err
    return renderer, name


# --------------------------------------------------------------------------------------------
# frames


def default_camera(model: mujoco.MjModel, trocar_world: ArrayLike) -> Camera:
    """The camera that frames the arm and the trocar: looking at a point 0.2 m above the
    line from the arm's base to the trocar, 60% of the way to the trocar, from the side of
    that line (105 deg round from it), 1.1 m away, 20 deg from above."""
    base = np.asarray(model.body("base").pos, np.float64)
    trocar = np.asarray(trocar_world, np.float64)
    at = 0.4 * base[:2] + 0.6 * trocar[:2]
    line = math.degrees(math.atan2(trocar[1] - base[1], trocar[0] - base[0]))
    return Camera((float(at[0]), float(at[1]), float(trocar[2] + 0.2)), 1.1, line + 105.0)


class SceneRenderer:
    """Frames of the arm with the loop's markers; a context manager (frees the GL context).

    `SceneRenderer(width, height, camera, trocar_world=..., mjcf=...)`, then `frame(q, marks)`
    -> (height, width, 3) uint8 RGB. The arm drawn is the MJCF text `mjcf` (the simulated arm
    of the run, `rcm_jax.loop.sim.simulated_arm(params).mjcf`), or the packaged model when it is
    None (the thesis table's arm). The GL context is created here: a machine that cannot render
    raises `RenderError` from the constructor."""

    def __init__(
        self,
        width: int = DEFAULT_SIZE[0],
        height: int = DEFAULT_SIZE[1],
        camera: Camera | None = None,
        trocar_world: ArrayLike = (0.5, 0.5, 0.0),
        backend: str | None = None,
        caption: bool = True,
        mjcf: str | None = None,
    ):
        import mujoco

        from rcm_jax.loop.mjcf import load_model

        model = load_model() if mjcf is None else mujoco.MjModel.from_xml_string(mjcf)
        self.renderer, self.backend = open_renderer(model, width, height, backend)

        self._mj = mujoco
        self.model, self.data = model, mujoco.MjData(model)
        model.site_rgba[:, 3] = 0.0  # the markers replace the model's sites
        model.geom_rgba[model.geom("floor").id, 3] = 0.5
        model.geom_size[model.geom("tool").id, 0] *= 2.0
        self._p6 = model.site("p6").id
        self._p7 = model.site("tool_tip").id
        cam = camera or Camera()
        default = default_camera(model, trocar_world)
        self.camera = Camera(
            default.lookat if cam.lookat is None else tuple(float(v) for v in cam.lookat),
            float(cam.distance),
            default.azimuth_deg if cam.azimuth_deg is None else float(cam.azimuth_deg),
            float(cam.elevation_deg),
        )
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        self._cam.lookat[:] = self.camera.lookat
        self._cam.distance = self.camera.distance
        self._cam.azimuth = self.camera.azimuth_deg
        self._cam.elevation = self.camera.elevation_deg
        self.width, self.height = int(width), int(height)
        self.caption = caption
        self._last_q = None

    def __enter__(self) -> SceneRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None

    @property
    def fovy_deg(self) -> float:
        """Vertical field of view of the free camera, deg."""
        return float(self.model.vis.global_.fovy)

    def tool_points(self) -> tuple[np.ndarray, np.ndarray]:
        """(P6, P7) (3,) m world of the pose last drawn (MuJoCo's sites p6 and tool_tip)."""
        return self.data.site_xpos[self._p6].copy(), self.data.site_xpos[self._p7].copy()

    def _pose(self, q) -> bool:
        q = np.asarray(q, np.float64)
        finite = bool(np.all(np.isfinite(q)))
        if finite:
            self._last_q = q
        if self._last_q is not None:  # a diverged sample (NaN) keeps the last finite pose
            self.data.qpos[:] = self._last_q
        self._mj.mj_forward(self.model, self.data)
        return finite

    def frame(self, q: ArrayLike, marks: Marks) -> np.ndarray:
        """The arm at joint positions `q` (7,) rad with `marks`: (height, width, 3) uint8."""
        finite = self._pose(q)
        self.renderer.update_scene(self.data, self._cam)
        scene = self.renderer.scene
        if scene.ngeom + MARKER_GEOMS > scene.maxgeom:
            raise RenderError(f"the scene holds {scene.maxgeom} geoms, too few for the markers")
        p6, p7 = self.tool_points()
        p_app = marks.p_rcm
        if marks.contact:  # the tissue pushes at the tool's point nearest the incision
            axis = p7 - p6
            s = float(np.dot(marks.trocar_true - p6, axis) / np.dot(axis, axis))
            p_app = p6 + s * axis
        for pos, radius, rgba in (
            (marks.trocar_ref, TROCAR_REF_RADIUS, TROCAR_REF_RGBA),
            (marks.trocar_true, INCISION_RADIUS, INCISION_RGBA),
            (marks.p_rcm, RCM_RADIUS, RCM_RGBA),
        ):
            self._sphere(scene, pos, radius, rgba)
        # the applied force pushes the tool at p_app (tip there); the estimate starts at the RCM
        # point: the two never hide each other, and a good estimate continues the applied
        # arrow in a straight line
        self._arrow(scene, p_app - FORCE_SCALE * marks.f_ext, p_app, APPLIED_RGBA)
        self._arrow(scene, marks.p_rcm, marks.p_rcm + FORCE_SCALE * marks.f_hat, ESTIMATE_RGBA)
        image = self.renderer.render()
        if self.caption:
            image = _draw_caption(image, marks, diverged=not finite)
        return image

    def _geom(self, scene):
        g = scene.geoms[scene.ngeom]
        scene.ngeom += 1
        return g

    def _sphere(self, scene, pos, radius, rgba):
        pos = np.asarray(pos, np.float64)
        if not np.all(np.isfinite(pos)):
            return
        mj = self._mj
        mj.mjv_initGeom(
            self._geom(scene),
            mj.mjtGeom.mjGEOM_SPHERE,
            np.array([radius, 0.0, 0.0]),
            pos,
            np.eye(3).ravel(),
            np.asarray(rgba, np.float32),
        )

    def _arrow(self, scene, start, end, rgba):
        start, end = np.asarray(start, np.float64), np.asarray(end, np.float64)
        if not (np.all(np.isfinite(end)) and np.linalg.norm(end - start) > MIN_ARROW):
            return
        mj = self._mj
        g = self._geom(scene)
        mj.mjv_initGeom(
            g,
            mj.mjtGeom.mjGEOM_ARROW,
            np.zeros(3),
            np.zeros(3),
            np.eye(3).ravel(),
            np.asarray(rgba, np.float32),
        )
        mj.mjv_connector(g, mj.mjtGeom.mjGEOM_ARROW, ARROW_WIDTH, start, end)
        # MuJoCo 4.0 draws an arrow over half of its size[2], which mjv_connector sets to the
        # full length (measured against a capsule of the same ends): doubled, the tip lands at
        # `end` (tests/test_render.py projects it)
        g.size[2] = 2.0 * np.linalg.norm(end - start)


def _draw_caption(image: np.ndarray, marks: Marks, diverged: bool) -> np.ndarray:
    """The time, the two forces' magnitudes and the legend, drawn on `image` (Pillow)."""
    from PIL import Image, ImageDraw, ImageFont

    h, w = image.shape[:2]
    size = max(8, h // 22)
    try:
        font = ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: the fixed bitmap font
        font = ImageFont.load_default()
    im = Image.fromarray(image)
    draw = ImageDraw.Draw(im, "RGBA")
    f_ext, f_hat = np.linalg.norm(marks.f_ext), np.linalg.norm(marks.f_hat)
    top = f"t = {marks.t:6.2f} s   |f| {f_ext:.2f} N, est. {f_hat:.2f} N"
    if diverged:
        top += "   DIVERGED"
    draw.text((4, 3), top, fill=(255, 255, 255), font=font)
    rows = [
        [("applied f", APPLIED_RGBA), ("estimate", ESTIMATE_RGBA)],
        [("trocar ref", TROCAR_REF_RGBA), ("incision", INCISION_RGBA), ("RCM", RCM_RGBA)],
    ]
    y = h - 2 * (size + 3) - 2
    draw.rectangle((0, y - 2, w, h), fill=(255, 255, 255, 170))
    for j, row in enumerate(rows):
        x, yy = 4, y + j * (size + 3)
        for label, rgba in row:
            colour = tuple(int(255 * c) for c in rgba[:3])
            draw.rectangle((x, yy + 2, x + size - 2, yy + size), fill=colour)
            draw.text((x + size + 1, yy), label, fill=(0, 0, 0), font=font)
            x += size + 8 + int(draw.textlength(label, font=font))
        if j == 0:
            draw.text((x + 4, yy), f"{FORCE_SCALE:g} m/N", fill=(0, 0, 0), font=font)
    return np.asarray(im)


# --------------------------------------------------------------------------------------------
# video files


def _video_writer(tmp: Path, suffix: str, fps: float):
    try:
        import imageio.v2 as iio

        if suffix == ".mp4":
            import imageio_ffmpeg  # noqa: F401 - the bundled ffmpeg binary
    except ImportError as err:
        raise RenderError(
            f"writing {suffix} video needs imageio and imageio-ffmpeg ({err}); install the "
            "video extra: pip install 'rcm_jax[video]'"
        ) from err
    if suffix == ".mp4":
        return iio.get_writer(
            tmp,
            format="FFMPEG",
            mode="I",
            fps=fps,
            codec="libx264",
            pixelformat="yuv420p",
            macro_block_size=1,  # sizes are checked even; no silent resize
            ffmpeg_log_level="error",
        )
    # GIF: frame durations in ms (the format stores centiseconds)
    return iio.get_writer(tmp, format="GIF", mode="I", duration=1000.0 / fps, loop=0)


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
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{suffix}")
    n = 0
    try:
        with warnings.catch_warnings():
            # imageio starts ffmpeg by fork + exec (subprocess); JAX warns of any fork in a
            # process running its threads, but the child execs at once and runs no Python
            warnings.filterwarnings("ignore", r"os\.fork\(\) was called", RuntimeWarning)
            writer = _video_writer(tmp, suffix, fps)
            try:
                for image in frames:
                    writer.append_data(image)
                    n += 1
                    if progress is not None and n_frames:
                        progress(n / n_frames)
            finally:
                writer.close()
        if n == 0:
            raise InputError(f"{path}: no frames to write")
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
    return n


def render_trajectory(
    traj: Trajectory,
    sc: Scenario,
    path: str | Path,
    *,
    fps: float = DEFAULT_FPS,
    width: int = DEFAULT_SIZE[0],
    height: int = DEFAULT_SIZE[1],
    camera: Camera | None = None,
    t_start: float | None = None,
    t_end: float | None = None,
    backend: str | None = None,
    caption: bool = True,
    mjcf: str | None = None,
    progress: Callable[[float], None] | None = None,
) -> RenderReport:
    """Render the closed-loop run `traj` (a `Trajectory` of one run, samples (S,)) of scenario
    `sc` to the video `path` (.mp4: H.264; .gif).

    Frames at `fps` (1/s) over [t_start, t_end] s (default: the whole run), each the logged
    sample nearest its time; width x height pixels (even for MP4); `camera` (default
    `default_camera`); `backend` the OpenGL backend (default MUJOCO_GL, else egl); `mjcf` the
    MJCF text of the simulated arm (`rcm_jax.loop.sim.simulated_arm(params).mjcf`; None: the
    packaged model, the thesis table's arm); `progress(fraction)` after each frame. Raises
    `InputError` for bad options (before anything is rendered) and `RenderError` when no GL
    context or video writer is available.
    """
    path = check_video_path(path)
    check_frame_options(width, height, fps, path.suffix.lower())
    _has_contact(sc)
    traj = _one_run(traj)
    frame_samples(traj.t, fps, t_start, t_end)
    t0 = time.perf_counter()
    with SceneRenderer(
        width, height, camera, np.asarray(sc.trocar_world), backend, caption, mjcf=mjcf
    ) as scene:
        return _render_run(scene, traj, sc, path, fps, t_start, t_end, progress, t0)


def _one_run(traj: Trajectory) -> Trajectory:
    traj = as_numpy(traj)
    if traj.q.ndim != 2:
        raise InputError(f"render: expected the trajectory of one run, q of shape {traj.q.shape}")
    return traj


def _render_run(scene, traj, sc, path, fps, t_start, t_end, progress, t0) -> RenderReport:
    """Render `traj` (NumPy, one run) with the open `scene` (a `SceneRenderer`) to `path`."""
    contact = _has_contact(sc)
    idx = frame_samples(traj.t, fps, t_start, t_end)
    q = np.asarray(traj.q, np.float64)
    frames = (scene.frame(q[i], marks_at(traj, i, contact)) for i in idx)
    n = write_video(frames, path, fps, len(idx), progress)
    t = np.asarray(traj.t, np.float64)
    diverged = np.asarray(traj.diverged, bool)
    return RenderReport(
        path,
        n,
        n / fps,
        float(t[idx[0]]),
        float(t[idx[-1]]),
        time.perf_counter() - t0,
        path.stat().st_size,
        scene.width,
        scene.height,
        float(fps),
        scene.backend,
        float(t[np.argmax(diverged)]) if diverged.any() else None,
    )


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
    return make_scenario(doc, source=str(path), limits=limits)


def render_scenario(
    scenario: Scenario | str | os.PathLike,
    path: str | Path,
    *,
    params: ArmParams | None = None,
    fps: float = DEFAULT_FPS,
    width: int = DEFAULT_SIZE[0],
    height: int = DEFAULT_SIZE[1],
    camera: Camera | None = None,
    t_start: float | None = None,
    t_end: float | None = None,
    backend: str | None = None,
    caption: bool = True,
    progress: Callable[[float], None] | None = None,
) -> RenderReport:
    """Simulate `scenario` (a `Scenario`, or the path of a scenario TOML file) with
    `rcm_jax.loop.sim.simulate(scenario, params)` and render it to `path`, drawing the
    simulated arm of `params` (default: the thesis table; see `render_trajectory` for the
    other arguments).

    Everything that can fail is found before the simulation: the options, the frames' window
    against the scenario's duration (`check_window`), and the OpenGL context (created first;
    for an arm other than the table, after `simulated_arm` fits its inertias, ~10 s once).
    `progress(fraction)` follows the rendering; the simulation reports to the sink of
    `rcm_jax.loop.progress`, if one is installed."""
    from rcm_jax.loop.sim import simulate, simulated_arm

    if isinstance(scenario, str | os.PathLike):
        scenario = load_render_scenario(scenario)
    path = check_video_path(path)
    check_frame_options(width, height, fps, path.suffix.lower())
    _has_contact(scenario)
    check_window(scenario, t_start, t_end)
    mjcf = None  # the packaged model: the thesis table's arm
    if params is not None:
        mjcf = simulated_arm(params, "model", caller="render_scenario").mjcf
    with SceneRenderer(  # the GL context, or a RenderError, before the simulation
        width, height, camera, np.asarray(scenario.trocar_world), backend, caption, mjcf=mjcf
    ) as scene:
        traj = _one_run(simulate(scenario, params, progress=True))
        t0 = time.perf_counter()
        return _render_run(scene, traj, scenario, path, fps, t_start, t_end, progress, t0)
