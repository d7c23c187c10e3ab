"""Time-integration primitives shared by the kinematic and the closed-loop rollouts."""

from __future__ import annotations


def kahan_add(x, c, dx):
    """Compensated sum `x + dx` with running compensation c: returns (x_new, c_new).

    In float32 a joint near 2 rad has a spacing of 2.4e-7 rad, so the small increments of a
    converging law (gain 0.5 /s, dt 1 ms) are rounded away and the RCM error stalls near 1e-4 m;
    carrying the lost low-order part keeps the integration exact to float32 round-off.
    """
    y = dx - c
    t = x + y
    return t, (t - x) - y


def rk4_increment(f, x, t, dt):
    """The increment of one classical Runge-Kutta step of `xdot = f(x, t)` (add it to x)."""
    k1 = f(x, t)
    k2 = f(x + 0.5 * dt * k1, t + 0.5 * dt)
    k3 = f(x + 0.5 * dt * k2, t + 0.5 * dt)
    k4 = f(x + dt * k3, t + dt)
    return dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
