"""Warm starts for a set of random poses: solve in waves, predict each start from all solved so far.

A random pose's nearest solved neighbour is far away in a many-angle joint space, so carrying
the neighbour's displacement into the new skinning frames (``tasks.warm_start``) starts far
from the equilibrium. Interpolating the displacement field over *all* solved poses starts
closer, so the poses are solved in waves:

1. ``solve_order`` — inside out: the poses by increasing distance from rest in joint-angle
   space, so the first wave is cheap cold solves and each later wave a shell just beyond the
   solved ones;
2. ``waves`` — the first ``seed`` poses one at a time (``plan``), then waves half as large as
   everything solved before them (growth 1.5: sizes 8, 8, 12, 18, 27, ...);
3. ``DisplacementPredictor`` — a cubic RBF (``scipy.interpolate.RBFInterpolator``) from
   the joint angles that vary to the per-node displacement in the local skinning frames of
   every solved pose, with a linear polynomial tail, quadratic once there are three poses per
   quadratic term; a wave's starts are its predictions, x0 = x_skin(θ) + R(θ) d(θ).

The starts of one wave depend only on the samples solved before it, not on which worker
finished first, so a run is reproducible (the README's warm-start paragraph has the start
errors of the kernels and orders).

Determinism: the waves are a function of the pose set alone (``plan``: ``SEED`` single-pose
waves, then growth ``WAVE_GROWTH``, whatever the worker count and whatever is already stored), and a wave's starts are predicted from exactly the samples of the waves before it,
in the order of their keys (``wave_starts``); each sample's key names that history
(``history_digest``), so a resumed run recomputes a missing sample from the predictor an
uninterrupted run used, and a stored sample never stands for another history.
"""
from __future__ import annotations

import hashlib

import numpy as np

# the poses solved one at a time from rest, and the growth of the later waves; constants, so
# that the waves do not depend on the number of workers
SEED = 8
# waves grow by half of what is solved: more synchronisation points than doubling, for starts
# predicted from a longer history
WAVE_GROWTH = 1.5
# history poses whose gradients enter a wave's fit, the nearest to the wave: each adds 2k
# pseudo-points to a dense RBF system, whose solve grows with the cube of its size and runs
# in the client while the workers wait; past a few hundred solved poses the values carry
# the fit (README, "Warm starts")
MAX_GRADIENT_POSES = 32


def plan(thetas: np.ndarray) -> list[np.ndarray]:
    """The waves of the poses ``thetas (P, b, 3)``: lists of pose indices in ``solve_order``, a
    function of the poses alone. The ``SEED`` poses nearest rest come one at a time (a
    continuation path from rest: each starts from the ones before it, the first from the
    skin), then waves of ``SEED`` growing by ``WAVE_GROWTH``."""
    order = solve_order(thetas)
    return [order[i:i + 1] for i in range(min(SEED, len(order)))] + waves(order[SEED:], SEED, SEED, WAVE_GROWTH)


def history_digest(keys) -> str:
    """Hash of the set of sample keys a wave's starts are predicted from (order-free)."""
    h = hashlib.sha256()
    for k in sorted(set(keys)):
        h.update(k.encode())
        h.update(b"\0")
    return h.hexdigest()[:24]


def wave_starts(thetas: np.ndarray, hist_thetas: np.ndarray, hist_D: np.ndarray, hist_gradients: list,
                columns: np.ndarray | None = None, max_gradient_poses: int = MAX_GRADIENT_POSES):
    """Starts of one wave's poses from the solved samples of the waves before it.

    Parameters
    ----------
    thetas : (q, b, 3) the wave's poses.
    hist_thetas : (h, b, 3), hist_D : (h, N, 3) local displacements, hist_gradients : h items
        (None or (J, columns)), of the history in the order of their keys.
    columns : optional (k,) the angles (indices into θ.ravel()) a start depends on: the
        prediction's inputs and the nearest-neighbour distance. Default the angles the history's
        sensitivities cover (the sampled ones), or every angle when it has none.
    max_gradient_poses : the history poses whose gradients enter the fit (as pseudo-points):
        at most this many of those that have one, the nearest to the wave's poses (each adds 2k points to a dense
        RBF system; every pose enters with its value).

    Returns
    -------
    (starts, sources): q items each, a (N, 3) float32 local displacement or None (start from
    the skin), and "predicted" (``DisplacementPredictor``), "neighbour" (the nearest solved
    pose's displacement, where the history is too small to fit) or "skin" (no history).
    """
    q, h = len(thetas), len(hist_thetas)
    if h == 0:
        return [None] * q, ["skin"] * q
    if columns is None and any(g is not None for g in hist_gradients):
        columns = np.unique(np.concatenate([np.asarray(g[1], np.int64) for g in hist_gradients if g is not None]))
    a = np.asarray(thetas, np.float64).reshape(q, -1)
    b = np.asarray(hist_thetas, np.float64).reshape(h, -1)
    if columns is not None:
        a, b = a[:, columns], b[:, columns]
    from scipy.spatial.distance import cdist
    dist = cdist(a, b)                                                        # (q, h)
    has = np.flatnonzero([g is not None for g in hist_gradients])
    rows = np.sort(has[np.argsort(dist.min(axis=0)[has], kind="stable")[:max_gradient_poses]])
    pred = DisplacementPredictor(hist_thetas, hist_D, gradients=list(hist_gradients), columns=columns,
                                 gradient_rows=rows).predict(thetas)
    if pred is not None:
        return [p.astype(np.float32) for p in pred], ["predicted"] * q
    near = np.argmin(dist, axis=1)                                            # ties: first in key order
    return [np.asarray(hist_D[j], np.float32) for j in near], ["neighbour"] * q



def solve_order(thetas: np.ndarray) -> np.ndarray:
    """(P,) permutation: the poses ``thetas (P, b, 3)`` inside out, by increasing distance
    from the rest pose (Euclidean in θ; ties in input order).

    The first wave has no prediction and starts from the skin: near-rest poses, where the skin
    is closest to the equilibrium, are cheap cold solves. Every later wave is a shell just
    outside the poses solved before it, so its predictions extrapolate a short way (the linear
    tail of the RBF) from a dense history, and the extremes, the hardest poses, come last with
    the largest history."""
    if len(thetas) == 0:
        return np.zeros(0, np.int64)
    t = np.asarray(thetas, np.float64).reshape(len(thetas), -1)
    return np.argsort(np.linalg.norm(t, axis=1), kind="stable").astype(np.int64)


def waves(todo: np.ndarray, n_solved: int, seed: int, growth: float = 2.0) -> list[np.ndarray]:
    """Split ``todo`` (poses to solve, in ``solve_order``) into waves.

    Each wave is ``growth - 1`` times the number of poses solved before it (``n_solved``
    already on disk, plus the earlier waves; at least ``seed``): a wave's starts are predicted
    from all the samples solved before it. ``growth`` 2 gives sizes 8, 8, 16, 32, ...
    (log2 P synchronisation points), 1.5 gives 8, 8, 8, 12, 18, ... (more, smaller waves
    whose poses are predicted from a history nearer their own index)."""
    if not growth > 1:
        raise ValueError(f"wave growth must be > 1, got {growth}")
    todo = np.asarray(todo, np.int64)
    out, start, solved = [], 0, int(n_solved)
    while start < len(todo):
        size = max(int(seed), int(np.ceil((growth - 1.0) * solved)))
        out.append(todo[start:start + size])
        start += size
        solved += len(out[-1])
    return out


class DisplacementPredictor:
    """Local-frame displacement of every node as a smooth function of the joint angles.

    Parameters
    ----------
    thetas : (n, b, 3) solved poses; D : (n, N, 3) their equilibria as local-frame
        displacements (``tasks.local_displacement``).
    min_per_dim : without gradients the fit needs at least this many solved poses per varying
        angle (plus one); fewer (an early wave) and ``predict`` returns None: a linear fit
        through a handful of poses in many angles predicts worse than plain skinning.
    gradients : optional, one item per pose: None or (J (k, N, 3), columns (k,)) with
        J[c] = dD/dθ.ravel()[columns[c]] (``pipelines.samples.displacement_sensitivity``).
        When any pose has them, the fit is gradient-enhanced: each pose with a gradient adds
        Taylor pseudo-points D ± ``step`` J[c] at θ ± ``step`` along each angle, and the RBF runs on
        the coordinates of D in an orthonormal basis of the history (the displacements, plus
        the gradients while that is at most ``GRADIENT_BASIS`` vectors), with a linear tail:
        the gradients give early waves a prediction at all and later ones a closer start.
    step : pseudo-point offset (rad).
    columns : optional (k,) indices into θ.ravel(): the angles the fit runs over (those that
        vary in the history among them; default every angle that varies). The stage passes the
        scene's sampled angles: frames of a motion also move joints the random poses hold
        fixed, and a fit over angles only a few history poses vary extrapolates by metres.
    gradient_rows : optional indices of the poses whose gradients add pseudo-points (default
        all that have one); every pose adds its value.
    """
    GRADIENT_BASIS = 256

    def __init__(self, thetas: np.ndarray, D: np.ndarray, min_per_dim: int = 2, gradients=None,
                 step: float = 0.15, columns: np.ndarray | None = None, gradient_rows=None):
        th = np.asarray(thetas, np.float64)
        self.n = len(th)
        flat = th.reshape(self.n, -1) if self.n else np.zeros((0, 0))
        # only the angles that vary: constant columns make the polynomial tail singular
        self.columns = np.flatnonzero(np.ptp(flat, axis=0) > 1e-9) if self.n else np.zeros(0, np.int64)
        if columns is not None:
            self.columns = np.intersect1d(self.columns, np.asarray(columns, np.int64))
        self.interp = None
        self._basis = None
        # a pose whose sensitivity was not computed (an indefinite Hessian) enters with its value
        rows = np.arange(self.n) if gradient_rows is None else np.asarray(gradient_rows, np.int64)
        usable = gradients is not None and len(gradients) == self.n
        rows = rows[np.array([gradients[i] is not None for i in rows], bool)] if usable else rows[:0]
        self.gradient_enhanced = bool(self.n and len(rows))
        if self.gradient_enhanced:
            self._fit_with_gradients(flat, np.asarray(D, np.float64), gradients, step, rows)
        elif self.n and len(self.columns) and self.n >= min_per_dim * len(self.columns) + 1:
            from scipy.interpolate import RBFInterpolator
            D = np.asarray(D, np.float64)
            d = len(self.columns)
            degree = 2 if self.n >= 3 * (d + 1) * (d + 2) // 2 else 1
            try:
                self.interp = RBFInterpolator(flat[:, self.columns], D.reshape(self.n, -1),
                                              kernel="cubic", degree=degree)
            except (np.linalg.LinAlgError, ValueError):   # poses on a lower-dimensional set
                self.interp = None

    def _fit_with_gradients(self, flat, D, gradients, step, rows):
        from scipy.interpolate import RBFInterpolator
        n = self.n
        gradients = [gradients[i] for i in rows]
        # the angles with gradient data vary through the pseudo-points even when the poses agree
        self.columns = np.union1d(self.columns, np.concatenate([np.asarray(g[1]) for g in gradients]))
        pos = {int(c): j for j, c in enumerate(self.columns)}
        Dh = D.reshape(n, -1)
        mu = Dh.mean(axis=0)
        Js = []
        for J, cols in gradients:
            J = np.asarray(J, np.float64)
            if J.shape != (len(cols),) + D.shape[1:]:
                raise ValueError(f"a gradient has shape {J.shape}, expected (columns, N, 3) = "
                                 f"({len(cols)}, {', '.join(map(str, D.shape[1:]))}): the stored sample's "
                                 "sensitivity is of another mesh; delete the stage's samples to recompute")
            Js.append(J.reshape(len(cols), -1))
        vectors = [Dh - mu] + (Js if n + sum(len(J) for J in Js) <= self.GRADIENT_BASIS else [])
        Q = np.linalg.qr(np.concatenate(vectors).T)[0]          # (3N, r) orthonormal
        cD = (Dh - mu) @ Q
        base = flat[:, self.columns]
        sign = np.array([1.0, -1.0])[None, :, None]
        pts, vals = [base], [cD]
        for i, J, (_, cols) in zip(rows, Js, gradients):          # pseudo-points at θ_i ± step e_c
            k = len(cols)
            e = np.zeros((k, 1, len(self.columns)))
            e[np.arange(k), 0, [pos[int(c)] for c in cols]] = step
            pts.append((base[i] + sign * e).reshape(2 * k, -1))
            vals.append((cD[i] + sign * step * (J @ Q)[:, None, :]).reshape(2 * k, -1))
        try:
            self.interp = RBFInterpolator(np.concatenate(pts), np.concatenate(vals), kernel="cubic", degree=1)
            self._basis = (Q, mu)
        except (np.linalg.LinAlgError, ValueError):
            self.interp = None

    def predict(self, thetas: np.ndarray) -> np.ndarray | None:
        """(q, N, 3) float64 predicted local displacements of poses ``thetas (q, b, 3)``, or
        None when there are too few solved poses to fit."""
        if self.interp is None:
            return None
        th = np.asarray(thetas, np.float64)
        d = self.interp(th.reshape(len(th), -1)[:, self.columns])
        if self._basis is not None:
            Q, mu = self._basis
            d = d @ Q.T + mu
        return d.reshape(len(th), -1, 3)
