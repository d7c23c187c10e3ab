"""CPU reference kernels of `rcm-jax bench` (part "kernels"): Pinocchio and MuJoCo C.

Batched inverse dynamics, mass matrix, Coriolis matrix and Jacobians with Pinocchio (`pin`, a
test-only dependency; `rneaInParallel` over a `ModelPool`, the others a Python loop) and with
MuJoCo C (`mj_*` on the packaged MJCF looped in Python, one `MjData` per worker thread or
process; one physics step of the batch also by `mujoco.rollout`, whose loop runs in C). The
bindings release the GIL inside each mj_* call (measured: two threads stepping a 2000-body model
run 1.95x one), but a call on this 7-joint arm costs 0.2-2 us, about what the Python around it
costs under the GIL, so Python threads do not speed these loops up; processes do. One call = one
arm state; float64 throughout. Rows as `rcm_jax.apps.bench.kernels.kernel_throughput`.
"""

from __future__ import annotations

import concurrent.futures
import functools

import mujoco
import mujoco.rollout
import numpy as np

from rcm_jax.apps.bench.host import cpu_count, process_pool
from rcm_jax.apps.bench.reference.data import mjcf_model, random_states, table_float64
from rcm_jax.apps.bench.timing import median_s


def require_pinocchio():
    """The `pinocchio` module, or an ImportError that says how to install it."""
    try:
        import pinocchio as pin
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError(
            "the Pinocchio references need the `pin` package (pip install pin, or the `test` "
            "extra: pip install -e '.[test]')"
        ) from err
    return pin


def pinocchio_model(params=None):
    """A `pinocchio.Model` of the chain built from the DH table (as tests/conftest.py does).

    params: an `ArmParams` (any dtype; converted to float64) or None for the packaged table read
    in float64. Joint i is a revolute about z of a joint frame at DH frame i-1; link i's inertia
    is moved into that frame through the fixed DH part Tz(d_i) Tx(a_i) Rx(alpha_i). Frames
    `dh1`..`dh7` are the DH frames. Gravity in the base frame; viscous friction in
    `model.damping` (Pinocchio's rnea does not add it; the table's is zero).
    """
    pin = require_pinocchio()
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


def kernel_row(kernel: str, impl: str, batch: int, run_s: float, threads: int) -> dict:
    """A float64 row of the "kernels" part: `batch` arm evaluations in `run_s` s."""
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
    getFrameJacobian) as Python loops on one thread."""
    pin = require_pinocchio()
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
        kernel_row("rnea", impl + " rneaInParallel", batch, median_s(rnea, repeats), threads),
        kernel_row("mass_matrix", impl + " crba loop", batch, median_s(crba, repeats), 1),
        kernel_row("coriolis_matrix", impl + " loop", batch, median_s(coriolis, repeats), 1),
        kernel_row(
            "jacobian", impl + " frame Jacobian loop", batch, median_s(jacobian, repeats), 1
        ),
    ]


# MuJoCo C kernels: each loops over states lo..hi of (q, qd, qdd), writing into `out`


def _mj_inverse(m, d, q, qd, qdd, out, lo, hi):
    inverse = mujoco.mj_inverse
    tau = out["tau"]
    for k in range(lo, hi):
        d.qpos[:], d.qvel[:], d.qacc[:] = q[k], qd[k], qdd[k]
        inverse(m, d)
        tau[k] = d.qfrc_inverse


def _mj_mass(m, d, q, qd, qdd, out, lo, hi):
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
    kinematics, com_pos, jac_site = mujoco.mj_kinematics, mujoco.mj_comPos, mujoco.mj_jacSite
    J = out["J"]
    tip = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tool_tip")
    for k in range(lo, hi):
        d.qpos[:] = q[k]
        kinematics(m, d)
        com_pos(m, d)
        jac_site(m, d, J[k], None, tip)


def _mj_step(m, d, q, qd, qdd, out, lo, hi):
    step = mujoco.mj_step
    q_next = out["q"]
    for k in range(lo, hi):
        d.qpos[:], d.qvel[:] = q[k], qd[k]
        d.ctrl[:] = 0.0
        step(m, d)
        q_next[k] = d.qpos


# kernel name: (what MuJoCo calls per state, loop over states lo..hi)
MJ_KERNELS = {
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
    return random_states(batch, seed), _mj_outputs(batch), mujoco.MjData(mjcf_model())


def _mj_kernel_chunk(kernel: str, batch: int, seed: int, lo: int, hi: int) -> float:
    """Run one MuJoCo kernel on states lo..hi of `random_states(batch, seed)` (process worker)."""
    (q, qd, qdd), out, d = _worker_buffers(batch, seed)
    MJ_KERNELS[kernel][1](mjcf_model(), d, q, qd, qdd, out, lo, hi)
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
    """
    if parallel not in ("threads", "processes"):
        raise ValueError(f"parallel: expected 'threads' or 'processes', got {parallel!r}")
    threads = max(1, min(threads or cpu_count(), batch))
    m = mjcf_model()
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
        ex, label = process_pool(threads), "loop, processes"
    datas = [mujoco.MjData(m) for _ in range(threads)]
    try:
        for kernel, (calls, fn) in MJ_KERNELS.items():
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

            run_s = median_s(run, repeats)
            rows.append(kernel_row(kernel, f"{impl} {calls} ({label})", batch, run_s, threads))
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

        run_s = median_s(run_rollout, repeats)
    rows.append(
        kernel_row("physics_step", f"{impl} mujoco.rollout (C threads)", batch, run_s, threads)
    )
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
            require_pinocchio()
            pinocchio = True
        except ImportError:
            pinocchio = False
    if pinocchio:
        rows += pinocchio_kernels(batch, threads, repeats)
    return rows
