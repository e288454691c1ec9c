"""One sample's physics: compose the fem pieces for a scene model (what a task calls).

- ``solve_pose``: quasistatic equilibrium at pose θ — elasticity (invertible
  neo-Hookean by default) + penalty pins (``pins.mode = "spring"``) + self-contact,
  kinematic nodes (bone-pinned, caps) held on their skinned positions, one
  Newton (``fem.newton``; ``fem.contact.solve_with_contact`` with contact).
- ``simulate_segment``: backward Euler (``fem.dynamics.simulate``) over a run
  of frames, starting from the state the previous segment ended in, or from
  the quasistatic equilibrium of the first frame at rest.

The fem objects of a model are built once per process (``_physics``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# exact Hessians below residual 0.1 (fem's default 1e-2), guarded by NewtonSettings.exact_growth:
# on `make dataset SCENE=bar` 48/48 poses converged in 19.3 Newton iterations a pose against 47/48
# in 25.0 at 1e-2; on 8 arm poses from the skin 82 against 89 iterations
SOLVER = {"tol": 1e-6, "max_iters": 60, "exact_below": 0.1}


def load_model(scene, out: Path):
    """The scene model (``tetmesh.build.scene_model``), built once and then loaded."""
    from tetmesh.build import scene_model
    return scene_model(scene, Path(out), verbose=False)


def material(spec):
    """The fem material of a ``tetmesh.scene.MaterialSpec``."""
    from fem.materials import InvertibleNeoHookean, NeoHookean
    if spec.model == "neohookean":
        return NeoHookean(mu=spec.mu, lam=spec.lam)
    return InvertibleNeoHookean(mu=spec.mu, lam=spec.lam, compression_threshold=spec.compression_threshold)


@dataclass(frozen=True, eq=False)
class ModelPhysics:
    """The fem pieces of one model: elastic term, pins, contact, masses, edge length."""
    elastic: object
    pins: object | None
    contact: object | None
    mass: np.ndarray
    mean_edge: float
    fixed: np.ndarray          # (3N,) bool kinematic dofs


_CACHE: dict = {}


def contact_settings(scene, mesh, mean_edge: float):
    """Contact controls from ``[contact]``; zeros mean "derive from the mesh and material"."""
    from fem.contact import ContactSettings, barrier_stiffness
    c, E = scene.contact, scene.material.youngs
    dhat = c.dhat or 0.01 * mean_edge
    # an element-scale force E h^2 at a quarter of d_hat (fem.contact.barrier_stiffness)
    kappa = c.stiffness or barrier_stiffness(E * mean_edge**2, dhat)
    # no CCD in the penalty phase: on skinned armpit poses it held the steps near zero
    # (fem.contact.ContactSettings.penalty_ccd)
    return ContactSettings(dhat=dhat, stiffness=kappa, penalty_stiffness=E * mean_edge,
                           depth=3.0 * mean_edge, penalty_ccd=False)


def _physics(model) -> ModelPhysics:
    key = (id(model), model.key, model.scene.digest())
    if key in _CACHE:
        return _CACHE[key]
    from fem.contact import ContactSurface, SelfContact
    from fem.dynamics import lumped_mass
    from fem.potentials import Elastic, PinSprings
    scene, mesh = model.scene, model.mesh
    h = mesh.mean_edge_length()
    elastic = Elastic(mesh.X, mesh.T, material(scene.material))
    pins = None
    if len(model.spring_nodes):
        pins = PinSprings(model.spring_nodes, mesh.X[model.spring_nodes], scene.pins.stiffness, mesh.n_nodes)
    contact = None
    if len(model.contact_faces):
        contact = SelfContact(ContactSurface(mesh.F, model.contact_faces), contact_settings(scene, mesh, h))
    fixed = np.repeat(np.asarray(model.kinematic, bool), 3)
    _CACHE.clear()
    _CACHE[key] = ModelPhysics(elastic, pins, contact, lumped_mass(mesh.X, mesh.T, scene.material.density),
                               h, fixed)
    return _CACHE[key]


def skin_penetration(model, thetas: np.ndarray, batch: int = 256) -> np.ndarray:
    """(P,) deepest interpenetration (m) of the contact parts in the skinned pose, per pose
    (0 where they are apart or the model has no contact regions)."""
    thetas = np.asarray(thetas, np.float64)
    out = np.zeros(len(thetas))
    ph = _physics(model)
    if ph.contact is None:
        return out
    surf, depth = ph.contact.surface, ph.contact.settings.depth
    for s in range(0, len(thetas), batch):      # a loop over poses; each pose is vectorised
        for i, x in enumerate(model.skin(thetas[s:s + batch]), start=s):
            _, d = surf.penetration(x, depth)
            out[i] = d.max() if len(d) else 0.0
    return out


def _internal(ph: ModelPhysics, x_skin: np.ndarray, spring_nodes: np.ndarray, gravity: float = 0.0):
    """Elastic + pin springs (+ gravity along -z for the quasistatic solve:
    the dynamics add it through the incremental potential instead, and both
    ground truths must sag under the same load)."""
    from fem.potentials import Gravity, Sum
    terms = [ph.elastic]
    if ph.pins is not None:
        terms.append(ph.pins.with_targets(x_skin[spring_nodes]))
    if gravity:
        terms.append(Gravity(ph.mass, (0.0, 0.0, -float(gravity))))
    return Sum(terms)


def _stats(r, seconds: float) -> dict:
    s = r.stats
    return {"iterations": int(s.iterations), "residual": float(s.residuals[-1]) if s.residuals else float("nan"),
            "converged": bool(s.converged), "message": s.message, "seconds": seconds,
            "line_search_steps": int(np.sum(s.line_search_steps)) if s.line_search_steps else 0,
            "linear_iterations": int(np.sum(s.linear_iterations)) if s.linear_iterations else 0,
            "linear_solver": s.linear_solver}


def _safe_start(pot, contact, xs: np.ndarray, xw: np.ndarray) -> tuple[np.ndarray, bool, np.ndarray]:
    """The start of a quasistatic solve: the offered warm start ``xw (N, 3)`` or the skinned
    positions ``xs (N, 3)``, whichever has the lower energy (a far neighbour's transported
    solution can be worse than plain skinning); returns (start, warm used, the other one).

    With contact and a skinned pose that is intersection-free, the warm start is first moved
    only as far as continuous collision detection allows, vertex by vertex (a prediction a
    millimetre off near the armpit would otherwise start inside the torso and cost a penalty
    phase of ~8 Newton iterations), and the energies compared include the barrier. Where the
    skinned pose interpenetrates and the warm start does not, the warm start is taken: the
    skin's elastic energy is low because the flesh passes through the torso instead of being
    pushed aside, and from it the solve needs a penalty phase first (on the arm's extreme poses
    the skin won that comparison against a predicted start and took 30 Newton iterations)."""
    from fem.potentials import Sum
    if contact is not None and contact.penetrating(xs.ravel()):
        if np.isfinite(xw).all() and not contact.penetrating(xw.ravel()) and np.isfinite(pot.energy(xw.ravel())):
            return xw, True, xs.copy()
    elif contact is not None:
        surf, dhat = contact.surface, contact.settings.dhat
        dx = xw - xs
        local = dx * surf.vertex_steps(xs, dx, min_distance=dhat)[:, None]
        if surf.max_step(xs, local) >= 1.0:
            xw = xs + local
        else:
            xw = xs + surf.max_step(xs, dx, min_distance=dhat) * dx
        pot = Sum([pot, contact.barrier])
    ew, ec = pot.energy(xw.ravel()), pot.energy(xs.ravel())
    if np.isfinite(ew) and ew < ec:
        return xw, True, xs.copy()
    return xs.copy(), False, xw


def solve_pose(model, theta: np.ndarray, x0: np.ndarray | None = None, settings=None):
    """Quasistatic equilibrium of ``model`` at pose ``theta``.

    Parameters
    ----------
    model : tetmesh.build.SceneModel
    theta : (b, 3) float64 Euler XYZ radians per bone.
    x0 : (N, 3) float64 start (a warm start), default the skinned positions;
        kinematic nodes are put on their targets either way, and the warm start
        is used only if its energy is below the skinned start's.
    settings : fem.newton.NewtonSettings (default tol 1e-6, 60 iterations).

    Returns
    -------
    x : (N, 3) float64 equilibrium (the last iterate if not converged).
    stats : dict with iterations (of every attempt), residual, converged, message, seconds,
        line_search_steps, linear_iterations, linear_solver, warm_used (the start that produced
        the answer), retried (the first start did not converge and the other one was tried),
        energy (the total potential at the answer, contact barrier included).
    """
    from fem.contact import PenetrationError, solve_with_contact
    from fem.newton import NewtonError, NewtonSettings, newton
    from fem.potentials import Sum
    t0 = time.perf_counter()
    ph = _physics(model)
    settings = settings or NewtonSettings(**SOLVER, raise_on_failure=False)
    xs = model.skin(np.asarray(theta, np.float64)[None])[0]
    pot = _internal(ph, xs, model.spring_nodes, model.scene.dynamics.gravity)
    starts = [(xs.copy(), False)]
    if x0 is not None:
        xw = np.array(x0, np.float64)
        xw[model.kinematic] = xs[model.kinematic]
        x, warm, other = _safe_start(pot, ph.contact, xs, xw)
        # a solve that does not converge from the chosen start is tried once from the other: on
        # the bent bar some poses stall from the skin and converge from a solved neighbour
        starts = [(x, warm)] + ([(other, not warm)] if np.isfinite(other).all() else [])
    done = 0
    for k, (x, warm) in enumerate(starts):
        try:
            if ph.contact is None:
                r = newton(pot, x.ravel(), ph.fixed, settings)
            else:
                r, _ = solve_with_contact(pot, x.ravel(), ph.contact, ph.fixed, settings)
        except NewtonError as e:
            if e.result is None:
                raise
            r = e.result
        except PenetrationError as e:
            if k + 1 < len(starts):
                continue
            return x, {"iterations": done, "residual": float("nan"), "converged": False, "message": str(e),
                       "seconds": time.perf_counter() - t0, "line_search_steps": 0, "linear_iterations": 0,
                       "linear_solver": "", "warm_used": warm, "retried": k > 0}
        done += r.stats.iterations
        if r.stats.converged:
            break
    # the energy the equilibrium is judged by (with the contact barrier where there is contact)
    total = pot if ph.contact is None else Sum([pot, ph.contact.barrier])
    st = dict(_stats(r, time.perf_counter() - t0), warm_used=warm, retried=k > 0,
              energy=float(total.energy(r.x)))
    st["iterations"] = done
    return r.x.reshape(-1, 3), st


def sensitivity_columns(model) -> np.ndarray:
    """(k,) indices into θ.ravel() of the angles the scene's random poses sample
    (``tetmesh.rig.random_poses``: the bones of ``poses.joints``, or every bone with an
    anatomical range; the axes whose range is not empty)."""
    from tetmesh.rig import sampled_bones
    bones = sampled_bones(model.skeleton, model.scene.poses.joints)
    lim = model.skeleton.limits[bones]
    b, a = np.nonzero(lim[..., 1] - lim[..., 0] > 1e-12)
    return (3 * bones[b] + a).astype(np.int64)


def displacement_sensitivity(model, theta: np.ndarray, x: np.ndarray, eps: float = 1e-4):
    """d D / d θ at a solved equilibrium: how the local-frame displacement field moves with the
    sampled joint angles (``pipelines.warmstart`` fits it as gradient data).

    Implicit-function theorem at the equilibrium x*(θ) of the free dofs f with the kinematic
    dofs k on their skinned targets: H_ff dx_f = -H_fk dx_k, one solve per angle on the
    exact Hessian (elastic + pins + gravity + the contact barrier); dx_k and the derivative of
    D = R(θ)^T (x - x_skin(θ)) by central differences of the skinning (step ``eps`` rad).

    Parameters
    ----------
    model : tetmesh.build.SceneModel; theta : (b, 3); x : (N, 3) equilibrium.

    Returns
    -------
    (J (k, N, 3) float32, columns (k,) int64), or None when the equilibrium's Hessian is not
    positive definite (no derivative to trust).
    """
    import scipy.sparse as sp
    from fem.linear import PARDISO_POOL, LinearSolveError, factorisation
    from fem.potentials import Sum
    from tetmesh.skinning import polar_rotations
    cols = sensitivity_columns(model)
    if len(cols) == 0:
        return None
    ph = _physics(model)
    theta = np.asarray(theta, np.float64)
    x = np.asarray(x, np.float64)
    xs = model.skin(theta[None])[0]
    pot = _internal(ph, xs, model.spring_nodes, model.scene.dynamics.gravity)
    if ph.contact is not None:
        pot = Sum([pot, ph.contact.barrier])
    H = sp.csr_matrix(pot.hessian(x.ravel(), project=False))
    free = ~ph.fixed
    rows = H[free]
    try:
        lu = factorisation(rows[:, free].tocsr(), spd=True, single=True)
    except LinearSolveError:
        return None
    k = len(cols)
    plus = np.repeat(theta.ravel()[None], k + 1, axis=0)
    plus[np.arange(k), cols] += eps
    minus = plus[:k].copy()
    minus[np.arange(k), cols] -= 2 * eps
    both = np.concatenate([plus, minus]).reshape(2 * k + 1, *theta.shape)   # last of plus: θ itself
    T = model.skin_transforms(both)                                      # (2k + 1, N, 3, 4)
    x_skin = np.einsum("pnij,nj->pni", T[..., :3], model.mesh.X) + T[..., 3]
    dxs = (x_skin[:k] - x_skin[k + 1:]) / (2 * eps)                      # (k, N, 3)
    dA = (T[:k, ..., :3] - T[k + 1:, ..., :3]) / (2 * eps)               # (k, N, 3, 3)
    H_fk = rows[:, ph.fixed].tocsr()
    dx = dxs.copy()
    try:                         # the k (6 on the arm) right-hand sides in one solve
        rhs = -(H_fk @ dxs.reshape(k, -1)[:, ph.fixed].T)
        dx.reshape(k, -1)[:, free] = np.asarray(lu.solve(rhs)).T
    except LinearSolveError:     # too ill-conditioned to refine: no derivative to trust
        return None
    finally:
        PARDISO_POOL.give(lu)    # the next pose's sensitivity reuses the analysis
    # D = R^T (x - x_skin) with R the polar rotation of the blended A = R S: dR = R [w]x with
    # (tr S I - S) w = axial(R^T dA - dA^T R), so dD = -w x D + R^T (dx - dx_skin)
    A = T[k, :, :, :3]
    R = polar_rotations(A)
    S = np.einsum("nji,njk->nik", R, A)
    S = 0.5 * (S + np.swapaxes(S, 1, 2))
    G = np.trace(S, axis1=1, axis2=2)[:, None, None] * np.eye(3) - S     # (N, 3, 3)
    D = np.einsum("nji,nj->ni", R, x - x_skin[k])
    M = np.einsum("nji,cnjk->cnik", R, dA)
    axial = np.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1)
    w = np.linalg.solve(G[None], axial[..., None])[..., 0]               # (k, N, 3)
    J = -np.cross(w, D[None]) + np.einsum("nji,cnj->cni", R, dx - dxs)
    if not np.isfinite(J).all():
        return None
    return J.astype(np.float32), cols


def simulate_segment(model, thetas: np.ndarray, fps: float, state: dict | None = None,
                     root_translation: np.ndarray | None = None):
    """Backward-Euler frames of one motion segment.

    Parameters
    ----------
    model : tetmesh.build.SceneModel
    thetas : (F, b, 3) float64 poses of the segment's frames.
    fps : frame rate; ``scene.dynamics.substeps`` steps per frame.
    state : {"x": (N, 3), "v": (N, 3)} at the frame before the segment, or None
        to start at the quasistatic equilibrium of frame 0, at rest.
    root_translation : (F, 3) float64 world translation per frame, or None.

    Returns
    -------
    X : (F, N, 3) float64 positions (NaN after a frame that failed).
    stats : dict of (F,) lists: iterations, residual, seconds, converged, substeps,
        contact_pairs, max_penetration.
    state : {"x", "v"} after the last frame.
    """
    from fem.dynamics import DynamicsSettings, MotionError, simulate
    from fem.newton import NewtonError
    ph = _physics(model)
    dyn = model.scene.dynamics
    thetas = np.asarray(thetas, np.float64)
    F, N = len(thetas), model.mesh.n_nodes
    tr = np.zeros((F, 3)) if root_translation is None else np.asarray(root_translation, np.float64)
    XS = model.skin(thetas) + tr[:, None]
    kin = np.flatnonzero(model.kinematic)
    sub = int(dyn.substeps)
    settings = DynamicsSettings(dt=1.0 / (fps * sub), gravity=(0.0, 0.0, -float(dyn.gravity)))
    X = np.full((F, N, 3), np.nan)
    st = {k: [] for k in ("iterations", "residual", "seconds", "converged", "substeps", "contact_pairs",
                          "max_penetration")}

    def record(it, secs, ok, subs=0, pairs=0, pen=0.0):
        for k, v in zip(st, (it, float("nan"), secs, ok, subs, pairs, pen)):
            st[k].append(v)

    start = 0
    if state is None:
        t0 = time.perf_counter()
        x, s0 = solve_pose(model, thetas[0])
        x = x + tr[0]
        v = np.zeros_like(x)
        X[0] = x
        record(s0["iterations"], time.perf_counter() - t0, s0["converged"])
        st["residual"][-1] = s0["residual"]
        if not s0["converged"]:
            return X, _pad(st, F), {"x": x, "v": v}
        start = 1
    else:
        x, v = np.array(state["x"], np.float64), np.array(state["v"], np.float64)
    for f in range(start, F):
        t0 = time.perf_counter()
        a = np.linspace(0.0, 1.0, sub + 1)[:, None, None]
        frames = (1 - a) * x[kin][None] + a * XS[f, kin][None]
        try:
            traj = simulate(_internal(ph, XS[f], model.spring_nodes), ph.mass, x, kin, frames, settings,
                            contact=ph.contact, v0=v, mean_edge=ph.mean_edge)
        except (MotionError, NewtonError) as e:
            record(0, time.perf_counter() - t0, False)
            st.setdefault("message", []).append(f"frame {f}: {e}")
            break
        x, v = traj.positions[-1], traj.velocities[-1]
        X[f] = x
        fs = traj.stats[1:]
        record(int(sum(s.newton_iterations for s in fs)), time.perf_counter() - t0, True,
               int(sum(s.substeps for s in fs)), int(fs[-1].contact_pairs), float(fs[-1].max_penetration))
    return X, _pad(st, F), {"x": x, "v": v}


def _pad(st: dict, F: int) -> dict:
    """Stats lists padded to F frames (frames never reached: not converged)."""
    fill = {"iterations": 0, "residual": float("nan"), "seconds": 0.0, "converged": False, "substeps": 0,
            "contact_pairs": 0, "max_penetration": float("nan")}
    return {k: (v + [fill[k]] * (F - len(v)) if k in fill else v) for k, v in st.items()}
