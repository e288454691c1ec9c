import numpy as np
import pytest
from scipy.integrate import solve_ivp

from springs.cubic import cubic_target


def ivp_positions(ks, kd, target, x0, v0, rtol=1e-12, atol=1e-14):
    """solve_ivp (DOP853) of Eq. 4 interval by interval, positions at the samples (N, n, 3)."""
    n = target.n_vertices
    ks = np.broadcast_to(np.asarray(ks, float), (n,))[:, None]
    kd = np.broadcast_to(np.asarray(kd, float), (n,))[:, None]
    y = np.concatenate([np.ravel(x0), np.ravel(v0)])
    out = [np.array(x0, float)]
    for i in range(target.n_samples - 1):
        q, a, b, c, dt = target.q[i], target.a[i], target.b[i], target.c[i], target.dt

        def rhs(t, y):
            x, v = y[:3 * n].reshape(n, 3), y[3 * n:].reshape(n, 3)
            s = t / dt
            xt = ((q * s + a) * s + b) * s + c
            vt = ((3 * q * s + 2 * a) * s + b) / dt
            return np.concatenate([v.ravel(), (ks * (xt - x) + kd * (vt - v)).ravel()])

        sol = solve_ivp(rhs, (0.0, dt), y, method="DOP853", rtol=rtol, atol=atol)
        assert sol.success
        y = sol.y[:, -1]
        out.append(y[:3 * n].reshape(n, 3))
    return np.array(out)


@pytest.fixture
def ivp():
    return ivp_positions


@pytest.fixture
def random_target():
    def make(N=6, n=3, dt=1 / 30, seed=0, scale=0.05):
        rng = np.random.default_rng(seed)
        x = rng.normal(size=(n, 3)) + np.cumsum(rng.normal(size=(N, n, 3)) * scale, axis=0)
        return cubic_target(x, dt)
    return make
