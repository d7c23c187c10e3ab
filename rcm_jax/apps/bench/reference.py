"""CPU references for `rcm-jax bench`: Pinocchio and MuJoCo C kernels, and the closed loop.

Kernels (part "kernels"): batched inverse dynamics, mass matrix, Coriolis matrix and Jacobians
with Pinocchio (`pin`, a test-only dependency; `rneaInParallel` over a `ModelPool`, the others a
Python loop) and with MuJoCo C (`mj_*` on the committed MJCF looped in Python, one `MjData` per
worker thread or process; one physics step of the batch also by `mujoco.rollout`, whose loop
runs in C). The bindings release the GIL inside each mj_* call (measured: two threads stepping a
2000-body model run 1.95x one), but a call on this 7-joint arm costs 0.2-2 us, about what the
Python around it costs under the GIL, so Python threads do not speed these loops up; processes
do. One call = one arm state; float64 throughout.

Closed loop (part "reference"): the control period of `rcm_jax.loop.sim.control_step` for the bench
scenario (`bench.thesis_members`), written again without JAX: MuJoCo C physics (`mj_step1` /
`mj_step2`, semi-implicit Euler, the force through `xfrc_applied` on link 7 as in
`sim._physics_mjx`), the nominal dynamics B(q) and n(q, qd) from MuJoCo on the same MJCF (its
physically consistent inertias reproduce the table's joint-space dynamics to ~1e-13, see
tests/test_mjcf.py), `Bdot qd` by a central difference of B along qd (float64, ~1e-10 relative),
and NumPy for the RCM law (weighted damped pseudo-inverse, clamp, Kahan-compensated integration
of [q_d; lambda] with lambda clipped to [0, 1]), the computed-torque controller, the momentum
observer and `f_hat = pinv(J_c^T) r`. Members are vectorised in NumPy within a process; chunks
of members run in parallel processes (NumPy's small-array work holds the GIL).

It reproduces the bench scenario, not every `Scenario` feature: encoder noise, velocity by
differences, reaction, trocar contact, model mismatch and unmodelled friction are rejected with a
ValueError naming the field.
"""

from __future__ import annotations

import concurrent.futures
import copy
import functools
import os
import statistics
import time

import numpy as np

BODY7 = 8  # MuJoCo bodies: world, base, link1..link7
FD_STEP = 1e-5  # rad: step |h qd|_inf of the central difference of B(q) along qd
FORCE_DAMPING_EPS = 8.0  # as rcm_jax.core.observer.FORCE_DAMPING_EPS
EPS64 = float(np.finfo(np.float64).eps)


def cpu_count() -> int:
    """Cores this process may run on (os.sched_getaffinity where available)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def _require_pinocchio():
    try:
        import pinocchio as pin
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError(
            "the Pinocchio references need the `pin` package (pip install pin, or the `test` "
            "extra: pip install -e '.[test]')"
        ) from err
    return pin


# ------------------------------------------------------------------------------ Pinocchio model


def table_float64(path=None) -> dict[str, np.ndarray]:
    """The parameter table (`rcm_jax/data/lwr4plus.toml` or `path`) as float64 NumPy arrays.

    Keys: a, alpha, d (7,); mass (7,); com (7, 3); inertia (7, 3, 3); viscous_friction (7,);
    q_min, q_max, qd_max (7,); T_world_base (4, 4); gravity_world, gravity_base (3,).
    Read without JAX, so that float32 JAX sessions still get the exact decimals.
    """
    import tomllib
    from importlib import resources
    from pathlib import Path

    from rcm_jax.core.params import inertia_from_vector

    if path is None:
        text = resources.files("rcm_jax.data").joinpath("lwr4plus.toml").read_text()
    else:
        text = Path(path).read_text()
    doc = tomllib.loads(text)
    dh, dyn, lim, world = doc["dh"], doc["dynamics"], doc["limits"], doc["world"]

    def f(x):
        return np.asarray(x, np.float64)

    T = f(world["T_world_base"])
    g = f(world["gravity"])
    return dict(
        a=f(dh["a"]),
        alpha=f(dh["alpha"]),
        d=f(dh["d"]),
        mass=f(dyn["mass"]),
        com=f(dyn["com"]),
        inertia=inertia_from_vector(dyn["inertia"]),
        viscous_friction=f(dyn["viscous_friction"]),
        q_min=f(lim["q_min"]),
        q_max=f(lim["q_max"]),
        qd_max=f(lim["qd_max"]),
        T_world_base=T,
        gravity_world=g,
        gravity_base=T[:3, :3].T @ g,
    )


def pinocchio_model(params=None):
    """A `pinocchio.Model` of the chain built from the DH table (as tests/conftest.py does).

    params: an `ArmParams` (any dtype; converted to float64) or None for the packaged table read
    in float64. Joint i is a revolute about z of a joint frame at DH frame i-1; link i's inertia
    is moved into that frame through the fixed DH part Tz(d_i) Tx(a_i) Rx(alpha_i). Frames
    `dh1`..`dh7` are the DH frames. Gravity in the base frame; viscous friction in
    `model.damping` (Pinocchio's rnea does not add it; the table's is zero).
    """
    pin = _require_pinocchio()
    if params is None:
        p = table_float64()
    else:
        p = {
            k: np.asarray(getattr(params, k), np.float64)
            for k in ("a", "alpha", "d", "mass", "com", "inertia", "viscous_friction")
        }
        p["gravity_base"] = np.asarray(params.gravity_base, np.float64)
    model = pin.Model()
    parent, placement = 0, np.eye(4)
    for i in range(7):
        jid = model.addJoint(
            parent, pin.JointModelRZ(), pin.SE3(placement[:3, :3], placement[:3, 3]), f"j{i + 1}"
        )
        ca, sa = np.cos(p["alpha"][i]), np.sin(p["alpha"][i])
        F = np.array(
            [[1, 0, 0, p["a"][i]], [0, ca, -sa, 0], [0, sa, ca, p["d"][i]], [0, 0, 0, 1.0]]
        )
        com = F[:3, :3] @ p["com"][i] + F[:3, 3]
        inertia = F[:3, :3] @ p["inertia"][i] @ F[:3, :3].T
        model.appendBodyToJoint(
            jid, pin.Inertia(float(p["mass"][i]), com, inertia), pin.SE3.Identity()
        )
        model.addFrame(
            pin.Frame(f"dh{i + 1}", jid, 0, pin.SE3(F[:3, :3], F[:3, 3]), pin.FrameType.OP_FRAME)
        )
        parent, placement = jid, F
    model.gravity.linear = p["gravity_base"]
    model.damping[:] = p["viscous_friction"]
    return model


# ------------------------------------------------------------------------------ kernels


def random_states(n: int, seed: int = 0):
    """n random (q, qd, qdd), each (n, 7) float64, inside the table's joint and velocity limits."""
    p = table_float64()
    rng = np.random.default_rng(seed)
    q = rng.uniform(p["q_min"], p["q_max"], (n, 7))
    qd = rng.uniform(-1, 1, (n, 7)) * p["qd_max"]
    qdd = rng.uniform(-5, 5, (n, 7))
    return q, qd, qdd


def _median_s(fn, repeats: int) -> float:
    fn()  # untimed first call (allocations, thread start-up)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _row(kernel, impl, batch, run_s, threads) -> dict:
    return dict(
        part="kernels",
        kernel=kernel,
        impl=impl,
        batch=batch,
        dtype="float64",
        run_s=run_s,
        calls_per_s=batch / run_s,
        threads=threads,
    )


def pinocchio_kernels(
    batch: int, threads: int | None = None, repeats: int = 5, seed: int = 0
) -> list[dict]:
    """Pinocchio on `batch` random states: rnea by `rneaInParallel` over `threads` (default: all
    cores), crba, computeCoriolisMatrix and the frame-7 Jacobian (computeJointJacobians +
    getFrameJacobian) as Python loops on one thread. Rows as `bench.rollout_throughput`."""
    pin = _require_pinocchio()
    threads = threads or cpu_count()
    model = pinocchio_model()
    data = model.createData()
    q, qd, qdd = random_states(batch, seed)
    qT, qdT, qddT = (np.asfortranarray(x.T) for x in (q, qd, qdd))  # (7, batch) column-major
    tau = np.zeros((model.nv, batch), order="F")
    pool = pin.ModelPool(model, threads)
    frame = model.getFrameId("dh7")
    world = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED

    def rnea():
        pin.rneaInParallel(threads, pool, qT, qdT, qddT, tau)

    def crba():
        for k in range(batch):
            pin.crba(model, data, q[k])

    def coriolis():
        for k in range(batch):
            pin.computeCoriolisMatrix(model, data, q[k], qd[k])

    def jacobian():
        for k in range(batch):
            pin.computeJointJacobians(model, data, q[k])
            pin.updateFramePlacements(model, data)
            pin.getFrameJacobian(model, data, frame, world)

    impl = f"Pinocchio {pin.__version__}"
    return [
        _row("rnea", impl + " rneaInParallel", batch, _median_s(rnea, repeats), threads),
        _row("mass_matrix", impl + " crba loop", batch, _median_s(crba, repeats), 1),
        _row("coriolis_matrix", impl + " loop", batch, _median_s(coriolis, repeats), 1),
        _row("jacobian", impl + " frame Jacobian loop", batch, _median_s(jacobian, repeats), 1),
    ]


@functools.lru_cache(maxsize=1)
def _mj_model():
    """The committed MJCF, constraint-free (as `sim.base_mjx_model`); cached per process."""
    from rcm_jax.loop.mjcf import load_model

    return load_model(constraint_free=True)


def _mj_inverse(m, d, q, qd, qdd, out, lo, hi):
    import mujoco

    inverse = mujoco.mj_inverse
    tau = out["tau"]
    for k in range(lo, hi):
        d.qpos[:], d.qvel[:], d.qacc[:] = q[k], qd[k], qdd[k]
        inverse(m, d)
        tau[k] = d.qfrc_inverse


def _mj_mass(m, d, q, qd, qdd, out, lo, hi):
    import mujoco

    kinematics, com_pos, crb, full_m = (
        mujoco.mj_kinematics,
        mujoco.mj_comPos,
        mujoco.mj_crb,
        mujoco.mj_fullM,
    )
    M = out["M"]
    for k in range(lo, hi):
        d.qpos[:] = q[k]
        kinematics(m, d)
        com_pos(m, d)
        crb(m, d)
        full_m(m, d, M[k])


def _mj_jacobian(m, d, q, qd, qdd, out, lo, hi):
    import mujoco

    kinematics, com_pos, jac_site = mujoco.mj_kinematics, mujoco.mj_comPos, mujoco.mj_jacSite
    J = out["J"]
    tip = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tool_tip")
    for k in range(lo, hi):
        d.qpos[:] = q[k]
        kinematics(m, d)
        com_pos(m, d)
        jac_site(m, d, J[k], None, tip)


def _mj_step(m, d, q, qd, qdd, out, lo, hi):
    import mujoco

    step = mujoco.mj_step
    q_next = out["q"]
    for k in range(lo, hi):
        d.qpos[:], d.qvel[:] = q[k], qd[k]
        d.ctrl[:] = 0.0
        step(m, d)
        q_next[k] = d.qpos


# kernel name: (what MuJoCo calls per state, loop over states lo..hi)
_MJ_KERNELS = {
    "rnea": ("mj_inverse", _mj_inverse),
    "mass_matrix": ("mj_kinematics+mj_comPos+mj_crb+mj_fullM", _mj_mass),
    "jacobian": ("mj_kinematics+mj_comPos+mj_jacSite", _mj_jacobian),
    "physics_step": ("mj_step", _mj_step),
}


def _mj_outputs(batch: int) -> dict:
    return dict(
        tau=np.zeros((batch, 7)),
        M=np.zeros((batch, 7, 7)),
        J=np.zeros((batch, 3, 7)),
        q=np.zeros((batch, 7)),
    )


@functools.lru_cache(maxsize=2)
def _worker_buffers(batch: int, seed: int):
    """(states, outputs, MjData) of a kernel worker process, kept between calls."""
    import mujoco

    return random_states(batch, seed), _mj_outputs(batch), mujoco.MjData(_mj_model())


def _mj_kernel_chunk(kernel: str, batch: int, seed: int, lo: int, hi: int) -> float:
    """Run one MuJoCo kernel on states lo..hi of `random_states(batch, seed)` (process worker)."""
    (q, qd, qdd), out, d = _worker_buffers(batch, seed)
    _MJ_KERNELS[kernel][1](_mj_model(), d, q, qd, qdd, out, lo, hi)
    return float(hi - lo)


def mujoco_kernels(
    batch: int,
    threads: int | None = None,
    repeats: int = 5,
    seed: int = 0,
    parallel: str = "processes",
) -> list[dict]:
    """MuJoCo C on `batch` random states, one MjData per worker, `threads` workers (default: all
    cores) on contiguous chunks of the batch: rnea (`mj_inverse`: positions, velocities and
    inverse dynamics from scratch), mass matrix (`mj_crb`, `mj_fullM`), tool-tip Jacobian
    (`mj_jacSite`) and one physics step (`mj_step`), each looped in Python; plus one physics step
    of the whole batch by `mujoco.rollout` (the loop in C, on its own C thread pool).

    parallel: "processes" (a spawned pool, started during the untimed first call; each worker
    draws the same states itself, so only the chunk bounds travel) or "threads" (the bindings
    release the GIL inside each mj_* call, but on this 7-joint arm a call costs about as much as
    the Python around it, which holds the GIL: measured slower with 2 threads than with 1).
    Rows as `bench.rollout_throughput`.
    """
    import mujoco
    import mujoco.rollout

    if parallel not in ("threads", "processes"):
        raise ValueError(f"parallel: expected 'threads' or 'processes', got {parallel!r}")
    threads = max(1, min(threads or cpu_count(), batch))
    m = _mj_model()
    q, qd, qdd = random_states(batch, seed)
    out = _mj_outputs(batch)
    bounds = [int(v) for v in np.linspace(0, batch, threads + 1)]
    chunks = list(zip(bounds[:-1], bounds[1:], strict=True))
    impl = f"MuJoCo C {mujoco.__version__}"
    rows = []
    if threads == 1:
        ex, label = None, "loop"
    elif parallel == "threads":
        ex, label = concurrent.futures.ThreadPoolExecutor(threads), "loop, Python threads"
    else:
        ex, label = _pool(threads), "loop, processes"
    datas = [mujoco.MjData(m) for _ in range(threads)]
    try:
        for kernel, (calls, fn) in _MJ_KERNELS.items():
            if ex is None:

                def run(fn=fn):
                    fn(m, datas[0], q, qd, qdd, out, 0, batch)

            elif parallel == "threads":

                def run(fn=fn):
                    futs = [
                        ex.submit(fn, m, datas[j], q, qd, qdd, out, lo, hi)
                        for j, (lo, hi) in enumerate(chunks)
                    ]
                    for f in futs:
                        f.result()

            else:

                def run(kernel=kernel):
                    futs = [
                        ex.submit(_mj_kernel_chunk, kernel, batch, seed, lo, hi)
                        for lo, hi in chunks
                    ]
                    for f in futs:
                        f.result()

            run_s = _median_s(run, repeats)
            rows.append(_row(kernel, f"{impl} {calls} ({label})", batch, run_s, threads))
    finally:
        if ex is not None:
            ex.shutdown()
    # one step of every member in C: mujoco.rollout over its own thread pool
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
    state0 = np.zeros((batch, mujoco.mj_stateSize(m, spec)))
    d = datas[0]
    for k in range(batch):
        d.qpos[:], d.qvel[:] = q[k], qd[k]
        mujoco.mj_getState(m, d, state0[k], spec)
    ctrl = np.zeros((batch, 1, m.nu))
    state = np.zeros((batch, 1, state0.shape[1]))
    sensordata = np.zeros((batch, 1, m.nsensordata))
    with mujoco.rollout.Rollout(nthread=threads if threads > 1 else 0) as ro:

        def run_rollout():
            ro.rollout(m, datas, state0, ctrl, nstep=1, state=state, sensordata=sensordata)

        run_s = _median_s(run_rollout, repeats)
    rows.append(_row("physics_step", f"{impl} mujoco.rollout (C threads)", batch, run_s, threads))
    return rows


def kernel_references(
    batch: int,
    threads: int | None = None,
    repeats: int = 5,
    pinocchio: bool | None = None,
    parallel: str = "processes",
) -> list[dict]:
    """MuJoCo C rows, then Pinocchio rows (pinocchio None: only if `pin` is installed)."""
    rows = mujoco_kernels(batch, threads, repeats, parallel=parallel)
    if pinocchio is None:
        try:
            _require_pinocchio()
            pinocchio = True
        except ImportError:
            pinocchio = False
    if pinocchio:
        rows += pinocchio_kernels(batch, threads, repeats)
    return rows


# ------------------------------------------------------------------------------ closed loop

# Scenario leaves copied per member (name in the spec: path in the Scenario)
_LEAVES = {
    "trocar_world": "trocar_world",
    "q0": "q0",
    "lambda0": "lambda0",
    "schedule_times": "schedule_times",
    "schedule_values": "schedule_values",
    "gamma_d": "gamma_d",
    "psi_d_world": "psi_d_world",
    "K_rcm": "gains.K_rcm",
    "K_t": "gains.K_t",
    "K_lambda": "gains.K_lambda",
    "K_range": "gains.K_range",
    "damping": "gains.damping",
    "clamp": "gains.clamp",
    "lambda_margin": "gains.lambda_margin",
    "K_P": "K_P",
    "K_D": "K_D",
    "K_0": "K_0",
    **{
        f"force_{k}": f"force.{k}"
        for k in (
            "constant",
            "square_amp",
            "square_hz",
            "sine_amp",
            "sine_hz",
            "sine2_amp",
            "sine2_hz",
            "ramp_rate",
            "ramp_duration",
            "t_on",
        )
    },
}
# Leaves that must hold this value for every member (the features the reference leaves out)
_FIXED = {
    "noise_std": 0.0,
    "contact.stiffness": 0.0,
    "mass_scale": 1.0,
    "com_scale": 1.0,
    "inertia_scale": 1.0,
    "joint_damping": 0.0,
    "coulomb": 0.0,
}


def _get(sc, path: str):
    for part in path.split("."):
        sc = getattr(sc, part)
    return np.asarray(sc, np.float64)


def member_specs(scenario_batch, member_indices=None) -> tuple[dict, dict]:
    """(per-member float64 arrays with a leading member axis, static settings) of a Scenario
    batch (leaves with a leading batch axis, as `sim.tile`; an unbatched Scenario is a batch of
    one). Raises ValueError naming every field the reference does not support."""
    sc = scenario_batch
    batched = np.ndim(sc.q0) == 2
    size = np.shape(sc.q0)[0] if batched else 1
    idx = np.arange(size) if member_indices is None else np.asarray(member_indices, int)
    if idx.ndim != 1 or idx.size == 0 or idx.min() < 0 or idx.max() >= size:
        raise ValueError(f"member_indices: expected indices into a batch of {size}, got {idx}")
    bad = []
    if sc.reaction != "off":
        bad.append(f"reaction={sc.reaction!r} (only 'off')")
    if sc.velocity != "true":
        bad.append(f"velocity={sc.velocity!r} (only 'true')")
    for path, want in _FIXED.items():
        v = _get(sc, path)
        v = v[idx] if batched else v[None]
        if not np.all(v == want):
            bad.append(f"{path} (only {want} for every member)")
    if bad:
        raise ValueError(
            "rcm_jax.apps.bench.reference supports only the bench scenario; unsupported: "
            + ", ".join(bad)
        )
    spec = {}
    for name, path in _LEAVES.items():
        v = _get(sc, path)
        spec[name] = v[idx] if batched else v[None]
    static = dict(
        dt=float(sc.dt),
        n_substeps=int(sc.n_substeps),
        log_every=int(sc.log_every),
        n_steps=int(sc.n_steps),
        extended=bool(sc.options.extended),
        pinv=str(sc.options.pinv),
        weight_lambda=bool(sc.options.weight_lambda),
    )
    return spec, static


class _Arm:
    """Constants of the MJCF arm and scratch MjData for the nominal model (one per process)."""

    def __init__(self):
        import mujoco

        m = copy.copy(_mj_model())  # own copy: the loop sets its timestep
        if np.any(m.dof_damping != 0):
            raise ValueError(
                "rcm_jax.apps.bench.reference assumes the MJCF's zero joint damping "
                f"(viscous friction); got dof_damping {m.dof_damping}"
            )
        self.m = m
        self.kin = mujoco.MjData(m)  # controller FK at q_d
        self.nom = mujoco.MjData(m)  # nominal dynamics at the measurement
        self.fd = mujoco.MjData(m)  # central difference of B along qd
        mujoco.mj_kinematics(m, self.kin)
        self.R = self.kin.xmat[1].reshape(3, 3).copy()  # T_world_base (body `base`)
        self.t = self.kin.xpos[1].copy()
        self.s6 = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "p6")
        self.s7 = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tool_tip")
        self.L = float(m.site_pos[self.s7][2])  # |P7 - P6| = tool_offset
        self.q_min = m.jnt_range[:, 0].copy()
        self.q_max = m.jnt_range[:, 1].copy()
        self._fd = None

    def tool_jacobians(self, d, q, p6, p7, J6, J7):
        """World P6, P7 (b, 3) and their linear Jacobians (b, 3, 7) at q (b, 7), in place."""
        import mujoco

        m = self.m
        for i in range(q.shape[0]):
            d.qpos[:] = q[i]
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            mujoco.mj_jacSite(m, d, J6[i], None, self.s6)
            mujoco.mj_jacSite(m, d, J7[i], None, self.s7)
            p6[i] = d.site_xpos[self.s6]
            p7[i] = d.site_xpos[self.s7]

    def nominal(self, q, qd, B, n, bdq, J6, J7):
        """B(q) (b, 7, 7), n = rnea(q, qd, 0) (b, 7), Bdot qd (b, 7) and the world Jacobians of
        P6 and P7 (b, 3, 7) of the nominal model at (q, qd) (b, 7), in place.

        `Bdot qd` is the central difference `(B(q + h qd) - B(q - h qd)) qd / (2 h)` with
        `h |qd|_inf = FD_STEP`: truncation and round-off both ~1e-11 relative in float64.
        """
        import mujoco

        kinematics, com_pos, crb = mujoco.mj_kinematics, mujoco.mj_comPos, mujoco.mj_crb
        full_m, jac_site = mujoco.mj_fullM, mujoco.mj_jacSite
        m, d, fd, s6, s7 = self.m, self.nom, self.fd, self.s6, self.s7
        b = q.shape[0]
        speed = np.abs(qd).max(axis=1)
        moving = speed > 0
        h = np.where(moving, FD_STEP / np.where(moving, speed, 1.0), 0.0)
        q_plus = q + h[:, None] * qd
        q_minus = q - h[:, None] * qd
        Bp, Bm = self._fd_buffers(b)
        for i in range(b):
            d.qpos[:] = q[i]
            d.qvel[:] = qd[i]
            kinematics(m, d)
            com_pos(m, d)
            crb(m, d)
            full_m(m, d, B[i])
            mujoco.mj_comVel(m, d)
            mujoco.mj_rne(m, d, 0, n[i])  # c + g (no friction: dof_damping is zero)
            jac_site(m, d, J6[i], None, s6)
            jac_site(m, d, J7[i], None, s7)
            if moving[i]:
                for qq, out in ((q_plus[i], Bp[i]), (q_minus[i], Bm[i])):
                    fd.qpos[:] = qq
                    kinematics(m, fd)
                    com_pos(m, fd)
                    crb(m, fd)
                    full_m(m, fd, out)
        bdq[:] = np.einsum("bij,bj->bi", Bp - Bm, qd) / np.where(moving, 2 * h, 1.0)[:, None]
        bdq[~moving] = 0.0

    def _fd_buffers(self, b):
        if self._fd is None or self._fd[0].shape[0] != b:
            self._fd = (np.zeros((b, 7, 7)), np.zeros((b, 7, 7)))
        return self._fd


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def rcm_law(p6, p7, J6, J7, q, lam, p_trocar, lambda_d, gamma_d, psi_d, L, q_min, q_max, g, opt):
    """`rcm_jax.core.rcm.rcm_control` in NumPy for b members, base frame: returns xdot (b, 8).

    p6, p7 (b, 3) m; J6, J7 (b, 3, 7); q (b, 7) rad; lam, lambda_d, gamma_d, psi_d (b,);
    p_trocar (b, 3) m; L () m tool offset; q_min, q_max (7,) rad; g dict of the gains (K_rcm,
    K_t (b, 3); K_lambda, K_range, damping, clamp, lambda_margin (b,)); opt dict (extended, pinv,
    weight_lambda).
    """
    b = q.shape[0]
    lam_ = lam[:, None]
    p_rcm = p6 + lam_ * (p7 - p6)
    J_rcm = np.concatenate([J6 + lam_[:, :, None] * (J7 - J6), (p7 - p6)[:, :, None]], axis=2)
    e_rcm = p_trocar - p_rcm
    cg = np.cos(gamma_d)
    direction = np.stack([cg * np.cos(psi_d), cg * np.sin(psi_d), np.sin(gamma_d)], axis=1)
    e_t = p_trocar + (lambda_d * L)[:, None] * direction - p6
    if opt["extended"]:
        J_t = np.concatenate([J6, np.zeros((b, 3, 1))], axis=2)
        J = np.concatenate([J_t, J_rcm], axis=1)  # (b, 6, 8)
        Ke = np.concatenate([g["K_t"] * e_t, g["K_rcm"] * e_rcm], axis=1)
    else:
        J = J_rcm
        Ke = g["K_rcm"] * e_rcm
    m = J.shape[1]
    weights = None
    if opt["weight_lambda"]:
        margin = g["lambda_margin"]
        w_lam = _smoothstep(lam / margin) * _smoothstep((1.0 - lam) / margin)
        weights = np.concatenate([np.ones((b, 7)), w_lam[:, None]], axis=1)
    if opt["pinv"] == "dls":
        JW = J if weights is None else J * weights[:, None, :]
        A = JW @ np.swapaxes(J, 1, 2) + (g["damping"] ** 2)[:, None, None] * np.eye(m)
        Jp = np.swapaxes(np.linalg.solve(A, JW), 1, 2)  # (b, 8, m)
    else:
        rtol = 10.0 * max(J.shape[1:]) * EPS64  # jnp.linalg.pinv's default
        if weights is None:
            Jp = np.linalg.pinv(J, rcond=rtol)
        else:
            s = np.sqrt(np.maximum(weights, 0.0))
            Jp = s[:, :, None] * np.linalg.pinv(J * s[:, None, :], rcond=rtol)
    span = q_max - q_min
    grad_range = (q - 0.5 * (q_max + q_min)) / (7 * span**2)
    w = np.concatenate(
        [-g["K_range"][:, None] * grad_range, (g["K_lambda"] * (lambda_d - lam))[:, None]], axis=1
    )
    Jw = np.einsum("bij,bj->bi", J, w)
    xdot = np.einsum("bij,bj->bi", Jp, Ke - Jw) + w
    clamp = g["clamp"][:, None]
    return np.clip(xdot, -clamp, clamp)


def force_at(spec: dict, t: float) -> np.ndarray:
    """`rcm_jax.core.profiles.force_at` for every member: (b, 3) N world."""
    s = t - spec["force_t_on"]
    two_pi = 2.0 * np.pi
    f = (
        spec["force_constant"]
        + spec["force_square_amp"] * np.sign(np.sin(two_pi * spec["force_square_hz"] * s))[:, None]
        + spec["force_sine_amp"] * np.sin(two_pi * spec["force_sine_hz"] * s)[:, None]
        + spec["force_sine2_amp"] * np.sin(two_pi * spec["force_sine2_hz"] * s)[:, None]
        + spec["force_ramp_rate"] * np.clip(s, 0.0, spec["force_ramp_duration"])[:, None]
    )
    return np.where((s >= 0.0)[:, None], f, 0.0)


def _rollout_chunk(spec: dict, static: dict, n_steps: int) -> dict:
    """The closed loop for the members of `spec` (see `member_specs`); runs in any process."""
    import mujoco

    arm = _Arm()
    m = arm.m
    dt, ns, le = static["dt"], static["n_substeps"], static["log_every"]
    m.opt.timestep = dt / ns
    b = spec["q0"].shape[0]
    R, tw, L = arm.R, arm.t, arm.L
    sims = [mujoco.MjData(m) for _ in range(b)]
    for i, d in enumerate(sims):
        d.qpos[:] = spec["q0"][i]
        d.qvel[:] = 0.0
    gains = {k: spec[k] for k in ("K_rcm", "K_t", "K_lambda", "K_range", "damping", "clamp")}
    gains["lambda_margin"] = spec["lambda_margin"]
    opt = {k: static[k] for k in ("extended", "pinv", "weight_lambda")}
    p_trocar = (spec["trocar_world"] - tw) @ R  # base frame, R^T (p - t)
    psi_w = spec["psi_d_world"]
    d_psi = np.stack([np.cos(psi_w), np.sin(psi_w), np.zeros_like(psi_w)], 1) @ R  # R^T d
    psi_b = np.arctan2(d_psi[:, 1], d_psi[:, 0])
    times, values = spec["schedule_times"], spec["schedule_values"]
    K_P, K_D, K_0 = spec["K_P"], spec["K_D"], spec["K_0"]
    # state
    q = spec["q0"].copy()
    qd = np.zeros((b, 7))
    q_d = q.copy()
    lam = spec["lambda0"].copy()
    x_comp = np.zeros((b, 8))
    p_hat = np.zeros((b, 7))  # B(q0) qd0 with qd0 = 0
    # scratch
    p6, p7 = np.zeros((b, 3)), np.zeros((b, 3))
    J6, J7 = np.zeros((b, 3, 7)), np.zeros((b, 3, 7))
    J6m, J7m = np.zeros((b, 3, 7)), np.zeros((b, 3, 7))
    B, n, bdq = np.zeros((b, 7, 7)), np.zeros((b, 7)), np.zeros((b, 7))
    x7, R7, c7 = np.zeros((b, 3)), np.zeros((b, 3, 3)), np.zeros((b, 3))
    n_log = -(-n_steps // le)
    out = {
        "t": np.zeros(n_log),
        "q": np.zeros((b, n_log, 7)),
        "qd": np.zeros((b, n_log, 7)),
        "lam": np.zeros((b, n_log)),
        "f_ext": np.zeros((b, n_log, 3)),
        "f_hat": np.zeros((b, n_log, 3)),
        "residual": np.zeros((b, n_log, 7)),
        "tau_cmd": np.zeros((b, n_log, 7)),
    }
    rows = np.arange(b)
    for k in range(n_steps):
        t = k * dt
        # --- RCM control law on the reference chain (base frame)
        j = np.clip((times <= t).sum(axis=1) - 1, 0, times.shape[1] - 1)
        lambda_d = values[rows, j]
        arm.tool_jacobians(arm.kin, q_d, p6, p7, J6, J7)
        xdot = rcm_law(
            (p6 - tw) @ R,
            (p7 - tw) @ R,
            R.T @ J6,
            R.T @ J7,
            q_d,
            lam,
            p_trocar,
            lambda_d,
            spec["gamma_d"],
            psi_b,
            L,
            arm.q_min,
            arm.q_max,
            gains,
            opt,
        )
        x = np.concatenate([q_d, lam[:, None]], axis=1)
        y = dt * xdot - x_comp
        x_new = x + y
        x_comp = (x_new - x) - y
        q_d_new, lam_new = x_new[:, :7], np.clip(x_new[:, 7], 0.0, 1.0)
        # --- computed-torque joint controller on the nominal model (measurement = true state)
        arm.nominal(q, qd, B, n, bdq, J6m, J7m)
        u = K_P * (q_d_new - q) + K_D * (xdot[:, :7] - qd)
        tau = np.einsum("bij,bj->bi", B, u) + n
        # --- external force at the RCM point (lambda of the period's start) and physics
        f = force_at(spec, t)
        lz = lam * L  # the point in DH frame 7: (0, 0, lam L)
        for _ in range(ns):
            for i, d in enumerate(sims):
                mujoco.mj_step1(m, d)
                x7[i] = d.xpos[BODY7]
                R7[i] = d.xmat[BODY7].reshape(3, 3)
                c7[i] = d.xipos[BODY7]
            p_app = x7 + R7[:, :, 2] * lz[:, None]
            moment = np.cross(p_app - c7, f)
            for i, d in enumerate(sims):
                d.ctrl[:] = tau[i]
                d.xfrc_applied[BODY7, :3] = f[i]
                d.xfrc_applied[BODY7, 3:] = moment[i]
                mujoco.mj_step2(m, d)
        # --- momentum observer and force estimate (world frame, eq. 5.7)
        r = K_0 * (np.einsum("bij,bj->bi", B, qd) - p_hat)
        p_hat = p_hat + dt * (tau - (n - bdq) + r)
        J_c = J6m + lam[:, None, None] * (J7m - J6m)
        A = J_c @ np.swapaxes(J_c, 1, 2)
        mu2 = FORCE_DAMPING_EPS * EPS64 * np.trace(A, axis1=1, axis2=2) / 3
        f_hat = np.linalg.solve(
            A + mu2[:, None, None] * np.eye(3), np.einsum("bij,bj->bi", J_c, r)[:, :, None]
        )[:, :, 0]
        if k % le == 0:
            s = k // le
            out["t"][s] = t
            out["q"][:, s] = q
            out["qd"][:, s] = qd
            out["lam"][:, s] = lam
            out["f_ext"][:, s] = f
            out["f_hat"][:, s] = f_hat
            out["residual"][:, s] = r
            out["tau_cmd"][:, s] = tau
        # --- advance
        q = np.stack([d.qpos for d in sims])
        qd = np.stack([d.qvel for d in sims])
        q_d, lam = q_d_new, lam_new
    return out


def _split(spec: dict, parts: int) -> list[dict]:
    b = spec["q0"].shape[0]
    bounds = np.linspace(0, b, parts + 1).astype(int)
    return [
        {k: v[bounds[j] : bounds[j + 1]] for k, v in spec.items()}
        for j in range(parts)
        if bounds[j + 1] > bounds[j]
    ]


def _merge(outs: list[dict]) -> dict:
    merged = {"t": outs[0]["t"]}
    for k in outs[0]:
        if k != "t":
            merged[k] = np.concatenate([o[k] for o in outs], axis=0)
    return merged


def _pool(processes: int):
    import multiprocessing

    # spawn, not fork: the parent runs JAX's threads, which a fork would copy mid-flight
    return concurrent.futures.ProcessPoolExecutor(
        processes, mp_context=multiprocessing.get_context("spawn")
    )


def _run_specs(spec, static, n_steps, processes, pool=None) -> dict:
    if processes == 1:
        return _rollout_chunk(spec, static, n_steps)
    chunks = _split(spec, processes)
    futs = [pool.submit(_rollout_chunk, c, static, n_steps) for c in chunks]
    return _merge([f.result() for f in futs])


def reference_rollout(
    scenario_batch, member_indices=None, n_steps: int | None = None, processes: int = 1
) -> dict:
    """The closed loop of `sim.control_step` with MuJoCo C physics and NumPy control, float64.

    Args:
        scenario_batch: a Scenario whose leaves carry a leading batch axis (`sim.tile`,
            `bench.thesis_members`), or a single Scenario.
        member_indices: the members to run (default all).
        n_steps: control periods to run (default the scenario's `n_steps`).
        processes: worker processes (members split into contiguous chunks).
    Returns:
        dict of NumPy arrays logged every `log_every` steps like `sim.Trajectory` (row s = the
        state at the start of step s * log_every and that step's estimates): t (S,) s; q, qd
        (b, S, 7); lam (b, S); f_ext, f_hat (b, S, 3) N world; residual, tau_cmd (b, S, 7) N*m.
    Raises:
        ValueError naming the scenario fields the reference does not support.
    """
    spec, static = member_specs(scenario_batch, member_indices)
    n_steps = static["n_steps"] if n_steps is None else int(n_steps)
    processes = max(1, min(int(processes), spec["q0"].shape[0]))
    if processes == 1:
        return _run_specs(spec, static, n_steps, 1)
    with _pool(processes) as pool:
        return _run_specs(spec, static, n_steps, processes, pool)


def compare(reference: dict, traj, member_indices=None) -> dict:
    """Largest differences between a reference rollout and an rcm_jax `Trajectory` of a batch:
    dict(q_diff_max rad, qd_diff_max rad/s, f_hat_diff_max N, residual_diff_max N*m, samples)."""
    idx = slice(None) if member_indices is None else np.asarray(member_indices, int)
    S = reference["q"].shape[1]

    def diff(key, field):
        a = np.asarray(getattr(traj, field), np.float64)[idx, :S]
        return float(np.max(np.abs(a - reference[key])))

    return dict(
        q_diff_max=diff("q", "q"),
        qd_diff_max=diff("qd", "qd"),
        f_hat_diff_max=diff("f_hat", "f_hat"),
        residual_diff_max=diff("residual", "residual"),
        samples=S,
    )


def reference_throughput(
    n_members: int,
    duration: float,
    processes: int | None = None,
    repeats: int = 3,
    check: bool = False,
    backend: str = "model",
) -> dict:
    """Env-steps/s of `reference_rollout` on `bench.thesis_members(n_members, duration)`.

    processes: worker processes (default all cores; 1 runs in this process). The pool starts and
    each worker loads the model during an untimed first run; `run_s` is the median of `repeats`
    further runs. check: first run `sim.simulate_batch` on the same batch (backend, JAX's
    default dtype; reuses a compiled rollout of the same shape) and add its differences
    (`compare`) to the row.
    """
    from rcm_jax.apps.bench.suite import thesis_members

    processes = max(1, min(processes or cpu_count(), n_members))
    batch = thesis_members(n_members, duration, backend)
    spec, static = member_specs(batch)
    n_steps = static["n_steps"]
    extra = {}
    if check:
        from rcm_jax.loop import sim

        traj = sim.simulate_batch(batch)
        ref = _run_specs(spec, static, n_steps, 1)
        extra = dict(check_backend=backend, check_dtype=str(batch.K_0.dtype), **compare(ref, traj))
    pool = _pool(processes) if processes > 1 else None
    try:
        run_s = _median_s(lambda: _run_specs(spec, static, n_steps, processes, pool), repeats)
    finally:
        if pool is not None:
            pool.shutdown()
    return dict(
        part="reference",
        impl="MuJoCo C + NumPy",
        batch=n_members,
        steps=n_steps,
        dtype="float64",
        threads=processes,
        run_s=run_s,
        env_steps_per_s=n_members * n_steps / run_s,
        **extra,
    )
