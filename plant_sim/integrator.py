"""Fixed-step integration of the plant between control ticks.

The force is held by the zero-order hold, so over a control period the plant is a smooth ODE
and classical Runge-Kutta 4 at the control period is accurate to far below the wire's float32
resolution (tests compare it with ``scipy.integrate.solve_ivp`` at tight tolerance). States are
tuples of components (floats, or arrays of shape (n,) for a batch).
"""

from __future__ import annotations

from collections.abc import Callable

from protocol.types import StateLike

Rhs = Callable[[float, StateLike], StateLike]


def rk4_step(f: Rhs, t: float, x: StateLike, h: float) -> StateLike:
    """One classical Runge-Kutta 4 step of ``x_dot = f(t, x)`` from ``t`` to ``t + h``."""
    h2 = 0.5 * h
    k1 = f(t, x)
    k2 = f(t + h2, tuple(xi + h2 * ki for xi, ki in zip(x, k1, strict=True)))
    k3 = f(t + h2, tuple(xi + h2 * ki for xi, ki in zip(x, k2, strict=True)))
    k4 = f(t + h, tuple(xi + h * ki for xi, ki in zip(x, k3, strict=True)))
    h6 = h / 6.0
    return tuple(
        xi + h6 * (a + 2.0 * (b + c) + d) for xi, a, b, c, d in zip(x, k1, k2, k3, k4, strict=True)
    )


def integrate(f: Rhs, t: float, x: StateLike, period: float, substeps: int = 1) -> StateLike:
    """Advance ``x`` by one control ``period`` in ``substeps`` RK4 steps."""
    h = period / substeps
    for i in range(substeps):
        x = rk4_step(f, t + i * h, x, h)
    return x
