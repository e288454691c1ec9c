"""Per-vertex spring parameters fitted to dynamic ground truth (paper §6).

Loss per vertex ``L_i = Σ_n w_n ‖x_i(t_n) − x_D,i^n‖²`` (w_n frame weights, 1 by
default; the robust refit zeroes the worst 10 %). Vertices are independent, so
the Jacobian is block diagonal with 2x2 blocks. Parameters are fitted in
θ = (log ks, log kd): positive by construction.

Two optimisers on the same loss and the same exact gradients
(``springs.sensitivity``): Levenberg-Marquardt on the Gauss-Newton 2x2 blocks,
all vertices at once, and Adam (the paper's baseline).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from springs.closed_form import simulate, validated_params
from springs.cubic import CubicTarget, cubic_target, validated_dt, validated_samples
from springs.fused import PackedSequence, fused_loss_terms, packed_sequence
from springs.sensitivity import trajectory_sensitivity


@dataclass(frozen=True)
class SpringParams:
    """Per-vertex spring parameters (per unit mass).

    Attributes
    ----------
    ks : (n,) float64 stiffness, > 0.
    kd : (n,) float64 damping, >= 0.
    """

    ks: np.ndarray
    kd: np.ndarray

    def __post_init__(self):
        ks, kd = validated_params(self.ks, self.kd, int(np.size(self.ks)))
        object.__setattr__(self, "ks", ks)
        object.__setattr__(self, "kd", kd)

    @property
    def discriminant(self) -> np.ndarray:
        """(n,) kd² − 4 ks: > 0 overdamped, < 0 underdamped (paper Fig. 7)."""
        return self.kd ** 2 - 4.0 * self.ks

    def save(self, path) -> None:
        """Write ``ks`` and ``kd`` to an .npz file."""
        np.savez(path, ks=self.ks, kd=self.kd)

    @classmethod
    def load(cls, path) -> "SpringParams":
        """Read parameters written by ``save``."""
        with np.load(path) as z:
            missing = {"ks", "kd"} - set(z.files)
            if missing:
                raise ValueError(f"{path} lacks arrays {sorted(missing)}; write it with "
                                 "SpringParams.save")
            return cls(ks=z["ks"].copy(), kd=z["kd"].copy())


@dataclass(frozen=True)
class LMSettings:
    """Levenberg-Marquardt settings (θ = log params)."""

    max_iter: int = 100
    lam0: float = 1e-3          # initial damping, relative to diag(H)
    step_tol: float = 1e-9      # a vertex is done when its accepted |δθ|∞ falls below this
    max_step: float = 1.0       # |δθ|∞ cap per iteration (factor e in ks or kd)
    max_lam: float = 1e12       # a vertex is done when rejections push λ past this


@dataclass(frozen=True)
class AdamSettings:
    """Adam settings (θ = log params); stops at target_loss, max_iter or max_seconds."""

    lr: float = 0.05
    beta1: float = 0.9
    beta2: float = 0.999
    eps: float = 1e-12
    lr_decay: float = 0.999     # lr multiplied by this every iteration
    max_iter: int = 2000
    max_seconds: float = float("inf")
    target_loss: float = 0.0


@dataclass(frozen=True)
class FitResult:
    """Outcome of one fit.

    Attributes
    ----------
    params : SpringParams
    loss : float final total loss Σ_i L_i.
    loss_history : (k,) float64 total loss after each iteration (index 0: the start).
    time_history : (k,) float64 seconds since the start at each history entry.
    seconds : float wall time.
    iterations : int
    converged : bool  LM: every vertex met its stop test; Adam: reached target_loss.
    method : str
    """

    params: SpringParams
    loss: float
    loss_history: np.ndarray
    time_history: np.ndarray
    seconds: float
    iterations: int
    converged: bool
    method: str


@dataclass(frozen=True)
class RobustFitResult:
    """A fit, then a refit without the worst frames.

    Attributes
    ----------
    first, refit : FitResult
    kept : (N,) bool frames used by the refit.
    frame_error : (N,) float64 per-frame squared error of the first fit, summed over vertices.
    """

    first: FitResult
    refit: FitResult
    kept: np.ndarray
    frame_error: np.ndarray


@dataclass(frozen=True)
class FitProblem:
    """A target, ground truth, initial state and frame weights, validated once.

    Attributes
    ----------
    target : CubicTarget through x_net.
    x_D : (N, n, 3) float64 ground truth.
    x0, v0 : (n, 3) float64 initial state.
    weights : (N,) float64 frame weights >= 0.
    packed : PackedSequence, the same data vertex-major for the fused kernel.
    """

    target: CubicTarget
    x_D: np.ndarray
    x0: np.ndarray
    v0: np.ndarray
    weights: np.ndarray = field(repr=False)
    packed: PackedSequence = field(repr=False)


def fit_problem(x_net, x_D, dt, x0=None, v0=None, frame_weights=None) -> FitProblem:
    """Validate inputs and build a FitProblem.

    Parameters
    ----------
    x_net : (N, n, 3) float target samples (QNN output), N >= 2.
    x_D : (N, n, 3) float ground-truth positions at the same times.
    dt : float sample spacing.
    x0 : (n, 3) float, optional; default x_D[0] (start on the ground truth).
    v0 : (n, 3) float, optional; default the target's velocity at t_0.
    frame_weights : (N,) float >= 0, optional; default ones.
    """
    xn = validated_samples(x_net, "x_net")
    xd = validated_samples(x_D, "x_D")
    if xd.shape != xn.shape:
        raise ValueError(f"x_D {xd.shape} must match x_net {xn.shape} frame for frame; "
                         "resample the ground truth at the target's sample times")
    target = cubic_target(xn, validated_dt(dt))
    x0 = xd[0].copy() if x0 is None else np.asarray(x0, dtype=np.float64)
    v0 = target.b[0] / target.dt if v0 is None else np.asarray(v0, dtype=np.float64)
    for name, u in (("x0", x0), ("v0", v0)):
        if u.shape != xn.shape[1:] or not np.all(np.isfinite(u)):
            raise ValueError(f"{name} must be finite (n, 3) = {xn.shape[1:]}, got {u.shape}")
    N = xn.shape[0]
    w = np.ones(N) if frame_weights is None else np.asarray(frame_weights, dtype=np.float64)
    if w.shape != (N,) or not np.all(np.isfinite(w)) or np.any(w < 0) or not np.any(w > 0):
        raise ValueError(f"frame_weights must be (N,) = ({N},) finite, >= 0, not all zero")
    return FitProblem(target=target, x_D=xd, x0=x0, v0=v0, weights=w,
                      packed=packed_sequence(target, xd, x0, v0))


def _params(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.exp(theta[:, 0]), np.exp(theta[:, 1])


def _indices(problem: FitProblem, theta: np.ndarray, idx) -> np.ndarray:
    idx = np.arange(problem.x0.shape[0]) if idx is None else np.asarray(idx, np.int64)
    if theta.shape != (idx.shape[0], 2):
        raise ValueError(f"theta must be (m, 2) for m = {idx.shape[0]} vertices, "
                         f"got {theta.shape}")
    return idx


def vertex_loss(problem: FitProblem, theta: np.ndarray, idx=None) -> np.ndarray:
    """(m,) per-vertex loss L_i at θ (m, 2) = (log ks, log kd) of vertices idx (all)."""
    idx = _indices(problem, theta, idx)
    ks, kd = _params(theta)
    return fused_loss_terms(problem.packed, problem.weights, ks, kd, idx, with_grad=False)[0]


@dataclass(frozen=True)
class LossTerms:
    """Per-vertex loss, gradient and Gauss-Newton Hessian in θ = (log ks, log kd).

    loss (n,), gradient (n, 2), hessian (n, 2, 2) (= 2 JᵀWJ, PSD).
    """

    loss: np.ndarray
    gradient: np.ndarray
    hessian: np.ndarray


def loss_terms(problem: FitProblem, theta: np.ndarray, idx=None) -> LossTerms:
    """Loss, exact gradient and Gauss-Newton Hessian per vertex at θ (m, 2).

    idx : (m,) int, the vertices θ belongs to (default all). Fused numba
    kernel; ``loss_terms_reference`` is the same from stored trajectories.
    """
    idx = _indices(problem, theta, idx)
    ks, kd = _params(theta)
    L, g, H = fused_loss_terms(problem.packed, problem.weights, ks, kd, idx)
    return LossTerms(loss=L, gradient=g, hessian=H)


def loss_terms_reference(problem: FitProblem, theta: np.ndarray) -> LossTerms:
    """``loss_terms`` for all vertices via ``trajectory_sensitivity`` (numpy reference)."""
    ks, kd = _params(theta)
    s = trajectory_sensitivity(ks, kd, problem.target, problem.x0, problem.v0)
    w = problem.weights
    r = s.x - problem.x_D
    # chain rule to log parameters: dx/dlog k = k dx/dk
    j0 = s.dx_dks * ks[None, :, None]
    j1 = s.dx_dkd * kd[None, :, None]
    loss = np.einsum("t,tia,tia->i", w, r, r)
    g = 2.0 * np.stack([np.einsum("t,tia,tia->i", w, r, j0),
                        np.einsum("t,tia,tia->i", w, r, j1)], axis=1)
    h00 = np.einsum("t,tia,tia->i", w, j0, j0)
    h01 = np.einsum("t,tia,tia->i", w, j0, j1)
    h11 = np.einsum("t,tia,tia->i", w, j1, j1)
    H = 2.0 * np.stack([np.stack([h00, h01], 1), np.stack([h01, h11], 1)], 1)
    return LossTerms(loss=loss, gradient=g, hessian=H)


def _theta0(problem: FitProblem, init) -> np.ndarray:
    n = problem.target.n_vertices
    if init is None:
        init = grid_guess(problem)
    if not isinstance(init, SpringParams):
        raise ValueError("init must be a SpringParams (or None for a grid guess)")
    if init.ks.shape != (n,):
        raise ValueError(f"init has {init.ks.shape[0]} vertices, the data {n}")
    # log kd needs kd > 0: a zero-damping start is nudged to a tiny damping.
    return np.stack([np.log(init.ks), np.log(np.maximum(init.kd, 1e-8))], axis=1)


def grid_guess(problem: FitProblem, ks_grid=None, kd_grid=None) -> SpringParams:
    """Best (ks, kd) per vertex over a log-spaced grid (a start for either optimiser).

    ks_grid, kd_grid : (g,) float, optional; default 10..10^4 and 0.3..300 (1/s², 1/s).
    """
    ks_grid = np.geomspace(10.0, 1e4, 13) if ks_grid is None else np.asarray(ks_grid, float)
    kd_grid = np.geomspace(0.3, 300.0, 6) if kd_grid is None else np.asarray(kd_grid, float)
    n = problem.target.n_vertices
    best = np.full(n, np.inf)
    ks_best = np.empty(n)
    kd_best = np.empty(n)
    for ks in ks_grid:
        for kd in kd_grid:
            theta = np.log(np.array([[ks, kd]]).repeat(n, 0))
            L = vertex_loss(problem, theta)
            better = L < best
            best[better], ks_best[better], kd_best[better] = L[better], ks, kd
    return SpringParams(ks=ks_best, kd=kd_best)


def _solve2x2(H: np.ndarray, g: np.ndarray) -> np.ndarray:
    """δ = −H⁻¹ g for (n, 2, 2) symmetric positive semi-definite H, (n, 2) g (0 where H is singular)."""
    a, b, d = H[:, 0, 0], H[:, 0, 1], H[:, 1, 1]
    det = a * d - b * b
    num = np.stack([d * g[:, 0] - b * g[:, 1], a * g[:, 1] - b * g[:, 0]], 1)
    # a vertex whose loss does not depend on (ks, kd) (zero sensitivities, e.g. one that never
    # moves relative to its target) has a singular H: it takes no step
    ok = det > 1e-300
    return -np.divide(num, det[:, None], out=np.zeros_like(num), where=ok[:, None])


def fit_lm(x_net, x_D, dt, init: SpringParams | None = None,
           settings: LMSettings = LMSettings(), x0=None, v0=None,
           frame_weights=None) -> FitResult:
    """Levenberg-Marquardt fit of per-vertex (ks, kd), all vertices at once.

    Parameters
    ----------
    x_net : (N, n, 3) float target samples; x_D : (N, n, 3) float ground truth.
    dt : float sample spacing.
    init : SpringParams, optional; default ``grid_guess``.
    settings : LMSettings
    x0, v0, frame_weights : see ``fit_problem``.

    Returns
    -------
    FitResult
    """
    problem = fit_problem(x_net, x_D, dt, x0, v0, frame_weights)
    return lm(problem, _theta0(problem, init), settings)


def lm(problem: FitProblem, theta: np.ndarray, settings: LMSettings = LMSettings()
       ) -> FitResult:
    """LM iterations from θ (n, 2) on a FitProblem (see ``fit_lm``).

    Each vertex has its own damping λ and its own stop test; only vertices
    still iterating are simulated (their problems are independent).
    """
    start = time.perf_counter()
    theta = theta.copy()
    n = theta.shape[0]
    lam = np.full(n, settings.lam0)
    done = np.zeros(n, bool)
    terms = loss_terms(problem, theta)
    loss, grad, hess = terms.loss.copy(), terms.gradient.copy(), terms.hessian.copy()
    hist, times = [loss.sum()], [0.0]
    it = 0
    for it in range(1, settings.max_iter + 1):
        act = np.flatnonzero(~done)
        H = hess[act].copy()
        diag = np.maximum(H[:, [0, 1], [0, 1]], 1e-300)
        H[:, [0, 1], [0, 1]] = diag * (1.0 + lam[act, None])
        delta = np.nan_to_num(_solve2x2(H, grad[act]), nan=0.0, posinf=0.0, neginf=0.0)
        big = np.abs(delta).max(1)
        delta *= np.minimum(1.0, settings.max_step / np.maximum(big, 1e-300))[:, None]
        trial = theta[act] + delta
        # one sensitivity pass at the trial point: its loss decides, its
        # gradient and Hessian are kept where the step is accepted
        new = loss_terms(problem, trial, act)
        ok = new.loss < loss[act]
        acc = act[ok]
        theta[acc] = trial[ok]
        loss[acc], grad[acc], hess[acc] = new.loss[ok], new.gradient[ok], new.hessian[ok]
        lam[act] = np.where(ok, lam[act] / 3.0, lam[act] * 4.0)
        step = np.abs(delta).max(1)
        done[act] = (ok & (step < settings.step_tol)) | (lam[act] > settings.max_lam) \
            | (grad[act] == 0.0).all(1)
        hist.append(loss.sum())
        times.append(time.perf_counter() - start)
        if done.all():
            break
    ks, kd = _params(theta)
    return FitResult(params=SpringParams(ks=ks, kd=kd), loss=float(hist[-1]),
                     loss_history=np.array(hist), time_history=np.array(times),
                     seconds=time.perf_counter() - start, iterations=it,
                     converged=bool(done.all()), method="lm")


def fit_adam(x_net, x_D, dt, init: SpringParams | None = None,
             settings: AdamSettings = AdamSettings(), x0=None, v0=None,
             frame_weights=None) -> FitResult:
    """Adam on the same loss and exact gradients (the paper's optimiser).

    Parameters as ``fit_lm``; stops at ``settings.target_loss`` (converged=True),
    ``max_iter`` or ``max_seconds`` (converged=False).
    """
    problem = fit_problem(x_net, x_D, dt, x0, v0, frame_weights)
    return adam(problem, _theta0(problem, init), settings)


def adam(problem: FitProblem, theta: np.ndarray, settings: AdamSettings = AdamSettings()
         ) -> FitResult:
    """Adam iterations from θ (n, 2) on a FitProblem (see ``fit_adam``)."""
    start = time.perf_counter()
    theta = theta.copy()
    m = np.zeros_like(theta)
    v = np.zeros_like(theta)
    lr = settings.lr
    hist, times = [], []
    best_theta, best = theta.copy(), np.inf
    converged = False
    it = 0
    while True:
        terms = loss_terms(problem, theta)
        total = float(terms.loss.sum())
        hist.append(total)
        times.append(time.perf_counter() - start)
        if total < best:
            best, best_theta = total, theta.copy()
        if total <= settings.target_loss:
            converged = True
            break
        if it >= settings.max_iter or times[-1] >= settings.max_seconds:
            break
        it += 1
        g = terms.gradient
        m = settings.beta1 * m + (1.0 - settings.beta1) * g
        v = settings.beta2 * v + (1.0 - settings.beta2) * g * g
        mh = m / (1.0 - settings.beta1 ** it)
        vh = v / (1.0 - settings.beta2 ** it)
        theta = theta - lr * mh / (np.sqrt(vh) + settings.eps)
        lr *= settings.lr_decay
    ks, kd = _params(best_theta)
    return FitResult(params=SpringParams(ks=ks, kd=kd), loss=best,
                     loss_history=np.array(hist), time_history=np.array(times),
                     seconds=time.perf_counter() - start, iterations=it,
                     converged=converged, method="adam")


def robust_fit(x_net, x_D, dt, drop: float = 0.1, init: SpringParams | None = None,
               settings: LMSettings = LMSettings(), x0=None, v0=None) -> RobustFitResult:
    """Fit, drop the worst ``drop`` fraction of frames, fit again (LM).

    Frames are ranked by their squared error summed over all vertices after the
    first fit (badly converged collisions in the ground truth spoil whole
    frames); the refit weights those frames 0 and starts each vertex from the
    better of the first fit and a fresh ``grid_guess``.
    Frame 0 (the fixed initial state) is never dropped.
    """
    if not 0.0 <= drop < 1.0:
        raise ValueError(f"drop must be a fraction in [0, 1), got {drop}")
    problem = fit_problem(x_net, x_D, dt, x0, v0)
    first = lm(problem, _theta0(problem, init), settings)
    p = first.params
    x = simulate(p.ks, p.kd, problem.target, problem.x0, problem.v0).x
    err = ((x - problem.x_D) ** 2).sum(axis=(1, 2))
    N = err.shape[0]
    n_drop = int(np.floor(drop * N))
    kept = np.ones(N, bool)
    if n_drop:
        kept[np.argsort(err[1:])[::-1][:n_drop] + 1] = False
    problem2 = replace(problem, weights=kept.astype(np.float64))
    # start each vertex from the better of the first fit and a fresh grid guess:
    # corrupted frames can pull the first fit into a far basin (e.g. ks -> 0)
    a, b = _theta0(problem2, p), _theta0(problem2, grid_guess(problem2))
    better = vertex_loss(problem2, b) < vertex_loss(problem2, a)
    refit = lm(problem2, np.where(better[:, None], b, a), settings)
    return RobustFitResult(first=first, refit=refit, kept=kept, frame_error=err)


def evaluate(params: SpringParams, x_net, x_D, dt, x0=None, v0=None) -> np.ndarray:
    """Per-frame error of fitted springs on a (possibly unseen) sequence.

    Parameters
    ----------
    params : SpringParams with n vertices.
    x_net, x_D : (N, n, 3) float target samples and ground truth.
    dt : float; x0, v0 as in ``fit_problem``.

    Returns
    -------
    (N,) float64 mean over vertices of ‖x(t_n) − x_D^n‖ (distance units).
    """
    problem = fit_problem(x_net, x_D, dt, x0, v0)
    if params.ks.shape[0] != problem.target.n_vertices:
        raise ValueError(f"params have {params.ks.shape[0]} vertices, the sequence "
                         f"{problem.target.n_vertices}; fit on the same surface")
    x = simulate(params.ks, params.kd, problem.target, problem.x0, problem.v0).x
    return np.linalg.norm(x - problem.x_D, axis=2).mean(axis=1)
