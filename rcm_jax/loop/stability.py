"""Stability of the closed loop: one control period linearised about its equilibrium.

The loop (`rcm_jax.loop.step.advance`: sensing, RCM law, joint controller, observer, reaction,
compensation, tissue contact and the physics' substeps) is a discrete map `x+ = F(x)` of its
state over one period `dt`. About an equilibrium `x*`, a small deviation evolves as
`dx+ = J dx` with `J = dF/dx (x*)` (`jax.jacfwd` through the whole step), so the loop is
locally asymptotically stable when every eigenvalue of J lies inside the unit circle: the
spectral radius `rho = max |eig J|` < 1. An eigenvalue `lambda` is a mode that grows or decays
by `|lambda|` per period (a time constant `-dt / ln|lambda|`) and turns by `arg lambda`
(`|arg lambda| / (2 pi dt)` Hz); its eigenvector says which parts of the state move in it.

The state varied is what carries the loop's dynamics: the arm (q, qd), the reference chain
(q_d, lambda), the observer (p_hat, r), the trocar reference, the previous measurement (for
velocities by differences) and the filtered residual, and the scheduled reaction's integral
part and its model-torque observer. Left out, as they are not dynamics: time, the noise's key,
the compensated sum's rounding carry (`x_comp`) and the divergence flag; and, as estimates that
settle over seconds and are frozen at their value (`static_case`), the scheduled reaction's
lock-in and the common scale error's moments.

A periodic or moving incision, a time-varying force and encoder noise are inputs of this map,
not parts of its state: they do not change J except through the point it is taken at. The
linearisation is therefore taken about the static case (`static_case`: the incision at rest at
its mean `p_inc0`, the applied force and the noise off), where the loop has an equilibrium: the
arm at rest with its RCM at the incision and the observer's residual at zero. What that misses:
the Jacobian along a moving incision is periodic, and a loop whose frozen Jacobians are all
stable can still be destabilised by the motion (parametric resonance, when the motion's frequency
is near twice a lightly damped mode's); the tissue's one-sided contact and the clips (lambda in
[0, 1], the reference's wind-up bound) are linearised on the side the equilibrium sits on; and
the thesis's threshold reaction moves the reference in steps whose derivative is zero, so its
linearisation is the loop without reaction (its limit cycle is not an eigenvalue). Rollouts of
the full scenario check what the linearisation predicts (`results/rcm_under_force/`).

Some eigenvalues are 1 by construction, not by the loop's dynamics: a part of the state that
nothing moves (the trocar reference's height, which the reaction never moves; all of it without
reaction) maps to itself. Those parts are held (their rows of J are unit rows, so their
eigenvalue 1 splits off exactly) and left out of `rho`. A redundant arm can also have a direction
that no task acts on (self-motion with no secondary task): such modes, within `neutral_tol` of 1,
are counted apart in `Stability.neutral` and also left out of `rho`.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rcm_jax.core.params import ArmParams
from rcm_jax.loop.arm import inputs_for, models_for
from rcm_jax.loop.scenario import Scenario
from rcm_jax.loop.step import LoopState, advance, frozen_estimates, init_state

# the parts of the state that the linearisation varies: name -> its LoopState field path
PARTS = (
    ("q", ("q",), 7),
    ("qd", ("qd",), 7),
    ("q_d", ("q_d",), 7),
    ("lambda", ("lam",), 1),
    ("observer p_hat", ("observer", "p_hat"), 7),
    ("observer r", ("observer", "r"), 7),
    ("trocar_ref", ("trocar_ref",), 3),
    ("trocar_int", ("trocar_int",), 3),
    ("model observer p_hat", ("model_torque", "p_hat"), 7),
    ("model observer r", ("model_torque", "r"), 7),
    ("q_meas_prev", ("q_meas_prev",), 7),
    ("r_f", ("r_f",), 7),
)
# what a part's motion in a mode means, for `describe`
MEANING = {
    "q": "the arm",
    "qd": "the arm",
    "q_d": "the RCM law's reference",
    "lambda": "the RCM law's reference",
    "observer p_hat": "the observer",
    "observer r": "the observer",
    "trocar_ref": "the trocar reference (reaction)",
    "trocar_int": "the trocar reference (reaction)",
    "model observer p_hat": "the observer (model torque)",
    "model observer r": "the observer (model torque)",
    "q_meas_prev": "the arm (its last measurement)",
    "r_f": "the observer (its reported residual)",
}


class Stability(NamedTuple):
    """The linearisation of one control period (`stability`); a batch adds a leading axis.

    spectral_radius: () max |eigenvalue| over the loop's modes (held parts and neutral modes
    left out): < 1 is locally stable. frequency_hz: () Hz, the dominant mode's |arg| / (2 pi dt)
    (0: it does not oscillate). time_constant_s: () s, -dt / ln(spectral_radius) (negative: the
    e-folding time of a growing mode). shares: (P,) the dominant eigenvector's squared norm per
    part of `PARTS` (a sum of 1; each part's entries scaled by its typical size at the
    equilibrium's units: rad, rad/s, N*m*s, N*m, m, as they are). neutral: () int, modes within
    `neutral_tol` of 1 left out. eigenvalues: (n,) complex, all of J's over the varied state.
    residual: () max |F(x*) - x*| over the varied state, how far x* is from an equilibrium (a
    settled loop: small against the deviations that matter). jacobian: (n, n) J.
    """

    spectral_radius: np.ndarray
    frequency_hz: np.ndarray
    time_constant_s: np.ndarray
    shares: np.ndarray
    neutral: np.ndarray
    eigenvalues: np.ndarray
    residual: np.ndarray
    jacobian: np.ndarray

    def describe(self) -> str | list[str]:
        """One line per member: the spectral radius, the dominant mode's frequency and time
        constant, and the parts of the state it moves most."""
        if np.ndim(self.spectral_radius):
            return [
                Stability(*(np.asarray(f)[i] for f in self)).describe()
                for i in range(np.shape(self.spectral_radius)[0])
            ]
        rho, f, tau = (
            float(x) for x in (self.spectral_radius, self.frequency_hz, self.time_constant_s)
        )
        verdict = "stable" if rho < 1 else "UNSTABLE"
        mode = f"oscillates at {f:.3g} Hz" if f > 0 else "does not oscillate"
        grows = f"decays with {tau:.3g} s" if tau > 0 else f"grows with {-tau:.3g} s"
        order = np.argsort(self.shares)[::-1]
        parts = ", ".join(
            f"{PARTS[i][0]} {100 * self.shares[i]:.0f}%" for i in order[:3] if self.shares[i] > 0.05
        )
        return (
            f"{verdict}: spectral radius {rho:.6f}; the dominant mode {mode}, {grows}, "
            f"and moves {MEANING[PARTS[order[0]][0]]} ({parts})"
        )


def static_case(sc: Scenario) -> Scenario:
    """`sc` with its inputs held still: the incision at rest at `p_inc0`, no applied force, no
    encoder noise (the point `stability` linearises about; see the module docstring). The
    scheduled reaction (`reaction.mode = "scheduled"`) is linearised with its probe off and its
    impedance estimate frozen at the value its lock-in converges to, `|k + i w d|` at the
    probe's frequency (its own slow dynamics, seconds, are left out). In closed loop the estimate
    settles about 13 % below that value (`rcm_jax.loop.step.stiffness_estimate`: the contact
    acts across the inclined shaft), so the frozen gain is about 13 % below the running one."""
    zero = jnp.zeros_like
    f = sc.force
    force = dataclasses.replace(
        f,
        constant=zero(f.constant),
        square_amp=zero(f.square_amp),
        sine_amp=zero(f.sine_amp),
        sine2_amp=zero(f.sine2_amp),
        ramp_rate=zero(f.ramp_rate),
    )
    contact = dataclasses.replace(
        sc.contact,
        motion_amp=zero(sc.contact.motion_amp),
        motion2_amp=zero(sc.contact.motion2_amp),
    )
    out = sc.replace(force=force, contact=contact, noise_std=zero(sc.noise_std))
    return frozen_estimates(out)


def _get(s: LoopState, path):
    for name in path:
        s = getattr(s, name)
    return s


def state_vector(s: LoopState) -> jax.Array:
    """The varied parts of a loop state (`PARTS`) as one vector (66,)."""
    return jnp.concatenate([jnp.ravel(_get(s, p)) for _, p, _ in PARTS])


def _with(s: LoopState, x: jax.Array) -> LoopState:
    out, i = s, 0
    for _, path, size in PARTS:
        part = x[i : i + size].reshape(jnp.shape(_get(s, path)))
        i += size
        if len(path) == 1:
            out = out._replace(**{path[0]: part})
        else:
            inner = getattr(out, path[0])._replace(**{path[1]: part})
            out = out._replace(**{path[0]: inner})
    return out


def transition(inputs, sc: Scenario, at: LoopState):
    """F: the varied state (`state_vector`) -> the same one control period later, of the static
    case of `sc` (one member), the other parts of the state (time, key, ...) those of `at`."""
    sc = static_case(sc)
    models = models_for(*inputs, sc)

    def step(x):
        new = advance(models, sc, _with(at, x))[0]
        return state_vector(new)

    return step


def linearise(inputs, sc: Scenario, settle_steps: int, newton: int = 3):
    """(the loop state at x*, J, F(x*) - x*) of one member: the static case run for
    `settle_steps` control periods from `sc`'s start with the reaction held (an unstable
    reaction would never settle; its equilibrium is where the estimated force vanishes, which
    the held run approaches), then `newton` Newton steps on `F(x) = x` with the reaction on
    (least squares: J - I is singular along held parts and neutral modes), then `jax.jacfwd` of
    one period (`transition`) at the state reached, time held there. Pure: jit and vmap it
    (`stability` does)."""
    still = static_case(sc)
    held = still.replace(
        K_react=jnp.zeros_like(sc.K_react), reaction_step=jnp.zeros_like(sc.K_react)
    )
    models = models_for(*inputs, still)

    def period(s, _):
        return advance(models, held, s)[0], None

    settled, _ = jax.lax.scan(period, init_state(models, still), None, length=settle_steps)
    settled = settled._replace(x_comp=jnp.zeros_like(settled.x_comp))
    step = transition(inputs, sc, settled)
    x0 = state_vector(settled)
    eye = jnp.eye(x0.size, dtype=x0.dtype)

    # J and F(x) from one forward-mode pass, in a loop: the program holds one copy of the
    # period's derivative, not newton + 1 unrolled ones (its compile time is mostly theirs)
    def value_twice(x):  # the period once: its value is both the output and the aux
        y = step(x)
        return y, y

    linear = jax.jacfwd(value_twice, has_aux=True)

    def newton_step(_, carry):
        x = carry[0]
        jac, fx = linear(x)
        return x + jnp.linalg.lstsq(jac - eye, x - fx)[0], x, jac, fx - x

    # newton + 1 passes: the last one's J and residual are at the state the newton steps reached
    carry = (x0, x0, jnp.zeros_like(eye), x0)
    _, x, jac, res = jax.lax.fori_loop(0, newton + 1, newton_step, carry)
    return _with(settled, x), jac, res


_linearise_batch = jax.jit(jax.vmap(linearise, in_axes=(None, 0, None)), static_argnums=(2,))


def stability(
    sc: Scenario,
    params: ArmParams | None = None,
    settle: float = 6.0,
    neutral_tol: float | None = None,
) -> Stability:
    """The stability of `sc`'s closed loop about its static equilibrium (see the module
    docstring): one scenario, or a batch (every leaf with a leading axis, as `simulate_batch`
    takes; the result's fields then carry it too).

    params: the arm, as in `rcm_jax.simulate`. settle: s of the static case run from `sc`'s
    start before linearising (long enough for the RCM and the observer to converge; the
    `residual` field says how close to rest the loop got). neutral_tol: how near to 1 an
    eigenvalue counts as neutral (default 1e-6 in float64, 1e-4 in float32). Runs the scenario's
    dtype: float64 (`jax.enable_x64`) is recommended, as modes near the unit circle differ from 1
    by little. The eigenvalues are computed on the host (NumPy; J is about 50 x 50).
    """
    batched = np.ndim(sc.lambda0) > 0
    batch = sc if batched else jax.tree_util.tree_map(lambda v: jnp.asarray(v)[None], sc)
    inputs = inputs_for(batch, params)
    steps = int(round(settle / sc.dt))
    _, jac, res = _unstored(_linearise_batch, inputs, batch, steps)
    if neutral_tol is None:
        neutral_tol = 1e-6 if jac.dtype == jnp.float64 else 1e-4
    jac, res = np.asarray(jac, np.float64), np.asarray(res, np.float64)
    out = [_analyse(jac[i], res[i], sc.dt, neutral_tol) for i in range(len(jac))]
    fields = [np.stack(f) for f in zip(*out, strict=True)]
    result = Stability(*fields)
    return result if batched else Stability(*(f[0] for f in result))


def _unstored(fn, *args):
    """`fn(*args)` with JAX's persistent compilation cache not storing what it compiles: writing
    this program's executable into the cache crashed the process (a segfault or an abort inside
    `compilation_cache.put_executable_and_time`, in XLA's `serialize`; jaxlib 0.10.2 on the CPU)
    in two of the suite's pytest-xdist runs, never alone. The program is compiled once per
    process instead."""
    name = "jax_persistent_cache_min_compile_time_secs"
    before = getattr(jax.config, name)
    jax.config.update(name, float("inf"))
    try:
        return fn(*args)
    finally:
        jax.config.update(name, before)


def _analyse(jac, res, dt, tol) -> Stability:
    n = jac.shape[0]
    eye = np.eye(n)
    held = np.array([np.array_equal(jac[i], eye[i]) for i in range(n)])
    keep = ~held
    reduced = jac[np.ix_(keep, keep)]
    w, v = np.linalg.eig(reduced)
    neutral = np.abs(w - 1.0) < tol
    live = ~neutral
    if live.any():
        k = np.flatnonzero(live)[np.argmax(np.abs(w[live]))]
        rho = float(np.abs(w[k]))
        vec = np.zeros(n, complex)
        vec[keep] = v[:, k]
    else:
        k, rho, vec = None, 0.0, np.zeros(n, complex)
    freq = 0.0 if k is None else float(abs(np.angle(w[k])) / (2 * np.pi * dt))
    tau = np.inf if rho == 0 else (-dt / np.log(rho) if rho != 1 else np.inf)
    energy = np.abs(vec) ** 2
    bounds = np.cumsum([0, *(size for _, _, size in PARTS)])
    shares = np.array([energy[a:b].sum() for a, b in zip(bounds[:-1], bounds[1:], strict=True)])
    shares = shares / shares.sum() if shares.sum() > 0 else shares
    all_w = np.concatenate([w, np.ones(int(held.sum()))])
    return Stability(
        np.float64(rho),
        np.float64(freq),
        np.float64(tau),
        shares,
        np.int64(neutral.sum()),
        all_w,
        np.float64(np.max(np.abs(res))),
        jac,
    )
