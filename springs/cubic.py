"""Cubic C1 target through sampled vertex positions (paper Eq. 1-3).

Between samples n and n+1 the target is ``x̂(t_n + sΔt) = q s³ + a s² + b s + c``
(Eq. 2) with Hermite end conditions (Eq. 3): positions ``x_net^n, x_net^{n+1}``
and derivatives (in units of s) by central differences
``½(x^{n+1} − x^{n−1})``; the first and the last sample use the one-sided
difference, so the first AND the last interval are defined.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CubicTarget:
    """Piecewise cubic target, one polynomial per interval.

    Attributes
    ----------
    q, a, b, c : (N-1, n, 3) float64
        Coefficients of Eq. 2 per interval (powers of Δt absorbed).
    dt : float
        Sample spacing Δt > 0.
    t0 : float
        Time of the first sample.
    """

    q: np.ndarray
    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    dt: float
    t0: float = 0.0

    @property
    def n_samples(self) -> int:
        """Number of samples N (intervals + 1)."""
        return self.q.shape[0] + 1

    @property
    def n_vertices(self) -> int:
        return self.q.shape[1]

    @property
    def times(self) -> np.ndarray:
        """(N,) float64 sample times t_n = t0 + n Δt."""
        return self.t0 + self.dt * np.arange(self.n_samples)

    @property
    def samples(self) -> np.ndarray:
        """(N, n, 3) float64 the sampled positions the cubic passes through."""
        end = (self.q[-1] + self.a[-1] + self.b[-1] + self.c[-1])[None]
        return np.concatenate([self.c, end], axis=0)

    def locate(self, t) -> tuple[np.ndarray, np.ndarray]:
        """Interval index and local parameter for times.

        Parameters
        ----------
        t : float or (m,) float
            Times inside ``[t0, t0 + (N-1)Δt]``.

        Returns
        -------
        index : (m,) int64
            Interval per time (the last interval owns the end time).
        s : (m,) float64
            Local parameter in [0, 1].
        """
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        if t.ndim != 1 or not np.all(np.isfinite(t)):
            raise ValueError("t must be a finite scalar or 1-D array of times")
        u = (t - self.t0) / self.dt
        last = self.n_samples - 1
        tol = 1e-9 * max(1.0, last)
        if np.any(u < -tol) or np.any(u > last + tol):
            raise ValueError(
                f"times must lie in [{self.t0}, {self.t0 + last * self.dt}] "
                "(the sampled range); extend the samples to evaluate further")
        u = np.clip(u, 0.0, last)
        index = np.minimum(np.floor(u).astype(np.int64), last - 1)
        return index, u - index

    def position(self, t) -> np.ndarray:
        """x̂(t) : (m, n, 3) float64 for times t (m,)."""
        i, s = self.locate(t)
        s = s[:, None, None]
        return ((self.q[i] * s + self.a[i]) * s + self.b[i]) * s + self.c[i]

    def velocity(self, t) -> np.ndarray:
        """dx̂/dt : (m, n, 3) float64 for times t (m,)."""
        i, s = self.locate(t)
        s = s[:, None, None]
        return ((3.0 * self.q[i] * s + 2.0 * self.a[i]) * s + self.b[i]) / self.dt

    def acceleration(self, t) -> np.ndarray:
        """d²x̂/dt² : (m, n, 3) float64 for times t (m,)."""
        i, s = self.locate(t)
        s = s[:, None, None]
        return (6.0 * self.q[i] * s + 2.0 * self.a[i]) / self.dt ** 2


def validated_samples(x_net, name: str = "x_net") -> np.ndarray:
    """x_net as (N, n, 3) float64, N >= 2, finite — or a ValueError naming the fix."""
    x = np.asarray(x_net, dtype=np.float64)
    if x.ndim != 3 or x.shape[2] != 3:
        raise ValueError(f"{name} must be (N, n, 3) samples, got shape {x.shape}; "
                         "stack frames along axis 0")
    if x.shape[0] < 2:
        raise ValueError(f"{name} needs at least two samples to define an interval, "
                         f"got N={x.shape[0]}")
    if not np.all(np.isfinite(x)):
        bad = np.argwhere(~np.isfinite(x))[0]
        raise ValueError(f"{name} contains non-finite values (first at frame {bad[0]}, "
                         f"vertex {bad[1]}); clean or drop those frames")
    return np.ascontiguousarray(x)


def validated_dt(dt) -> float:
    dt = float(dt)
    if not np.isfinite(dt) or dt <= 0.0:
        raise ValueError(f"dt must be a finite positive sample spacing, got {dt}")
    return dt


def sample_slopes(x: np.ndarray) -> np.ndarray:
    """Derivatives in units of s at every sample (Eq. 3), (N, n, 3).

    Central differences inside, one-sided at the first and last sample.
    """
    m = np.empty_like(x)
    m[0] = x[1] - x[0]
    m[-1] = x[-1] - x[-2]
    m[1:-1] = 0.5 * (x[2:] - x[:-2])
    return m


def cubic_target(x_net, dt, t0: float = 0.0) -> CubicTarget:
    """The C1 cubic target through samples (Eq. 1-3).

    Parameters
    ----------
    x_net : (N, n, 3) float
        Sampled vertex positions, N >= 2.
    dt : float
        Sample spacing Δt > 0.
    t0 : float
        Time of the first sample.

    Returns
    -------
    CubicTarget
        With q, a, b, c : (N-1, n, 3).
    """
    x = validated_samples(x_net)
    dt = validated_dt(dt)
    m = sample_slopes(x)
    x0, x1, m0, m1 = x[:-1], x[1:], m[:-1], m[1:]
    # Hermite basis solved for Eq. 3: c = x0, b = m0, a + q = x1 - x0 - m0, 2a + 3q = m1 - m0
    q = 2.0 * (x0 - x1) + m0 + m1
    a = 3.0 * (x1 - x0) - 2.0 * m0 - m1
    return CubicTarget(q=q, a=a, b=m0.copy(), c=x0.copy(), dt=dt, t0=float(t0))
