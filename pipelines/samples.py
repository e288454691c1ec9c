"""One sample's physics: compose the fem pieces for a scene model (what a task calls).

- ``solve_pose``: quasistatic equilibrium at pose θ — elasticity (invertible
  neo-Hookean by default) + penalty pins (``pins.mode = "spring"``) + self-contact,
  kinematic nodes (bone-pinned, caps) held on their skinned positions, one
  Newton (``fem.newton``; ``fem.contact.solve_with_contact`` with contact).
- ``simulate_segment``: backward Euler (``fem.dynamics.simulate``) over a run
  of frames, starting from the state the previous segment ended in, or from
  the quasistatic equilibrium of the first frame at rest.

The fem objects of a model come from ``pipelines.model_physics``.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from pipelines.model_physics import internal_potential, model_physics

# exact Hessians below residual 0.1 (fem's default 1e-2), guarded by NewtonSettings.exact_growth:
# fewer Newton iterations and failed poses on the bar and arm datasets (bench/dataset.py compares)
SOLVER = {"tol": 1e-6, "max_iters": 60, "exact_below": 0.1}


def load_model(scene, out: Path):
    """The scene model (``tetmesh.build.scene_model``), built once and then loaded."""
    from tetmesh.build import scene_model
    return scene_model(scene, Path(out), verbose=False)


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
    little off near the armpit would otherwise start inside the torso and need a penalty phase),
    and the energies compared include the barrier. Where the skinned pose interpenetrates and
    the warm start does not, the warm start is taken: the skin's elastic energy is low because
    the flesh passes through the torso instead of being pushed aside, and from it the solve
    needs a penalty phase first."""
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
    ph = model_physics(model)
    settings = settings or NewtonSettings(**SOLVER, raise_on_failure=False)
    xs = model.skin(np.asarray(theta, np.float64)[None])[0]
    pot = internal_potential(ph, xs, model.spring_nodes, model.scene.dynamics.gravity)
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

    The equilibrium's derivative comes from ``fem.sensitivity.equilibrium_sensitivity`` on the
    exact Hessian (elastic + pins + gravity + the contact barrier), the kinematic dofs moving
    with the skin; the skin's and its frames' derivatives by central differences of the
    skinning (step ``eps`` rad); D = R(θ)^T (x - x_skin(θ)) differentiated by
    ``tetmesh.skinning.local_displacement_derivative``.

    Parameters
    ----------
    model : tetmesh.build.SceneModel; theta : (b, 3); x : (N, 3) equilibrium.

    Returns
    -------
    (J (k, N, 3) float32, columns (k,) int64), or None when the equilibrium's Hessian is not
    positive definite or too ill-conditioned to refine (no derivative to trust).
    """
    from fem.linear import LinearSolveError
    from fem.potentials import Sum
    from fem.sensitivity import equilibrium_sensitivity
    from tetmesh.skinning import local_displacement_derivative
    cols = sensitivity_columns(model)
    if len(cols) == 0:
        return None
    ph = model_physics(model)
    theta = np.asarray(theta, np.float64)
    x = np.asarray(x, np.float64)
    xs = model.skin(theta[None])[0]
    pot = internal_potential(ph, xs, model.spring_nodes, model.scene.dynamics.gravity)
    if ph.contact is not None:
        pot = Sum([pot, ph.contact.barrier])
    A, x_skin, dA, dxs = _skin_differences(model, theta, cols, eps)
    try:                         # the k right-hand sides (one per sampled angle) in one solve
        dx = equilibrium_sensitivity(pot, x, ph.fixed, dxs.reshape(len(cols), -1)).reshape(dxs.shape)
    except LinearSolveError:     # indefinite, or too ill-conditioned to refine
        return None
    J = local_displacement_derivative(A, dA, x - x_skin, dx - dxs)
    if not np.isfinite(J).all():
        return None
    return J.astype(np.float32), cols


def _skin_differences(model, theta: np.ndarray, cols: np.ndarray, eps: float):
    """Skinning at θ and its central differences along the angles ``cols`` (step ``eps``):
    A (N, 3, 4) blended transforms, x_skin (N, 3), dA (k, N, 3, 4), dx_skin (k, N, 3)."""
    k = len(cols)
    plus = np.repeat(theta.ravel()[None], k + 1, axis=0)
    plus[np.arange(k), cols] += eps
    minus = plus[:k].copy()
    minus[np.arange(k), cols] -= 2 * eps
    both = np.concatenate([plus, minus]).reshape(2 * k + 1, *theta.shape)   # last of plus: θ itself
    T = model.skin_transforms(both)                                      # (2k + 1, N, 3, 4)
    x_skin = np.einsum("pnij,nj->pni", T[..., :3], model.mesh.X) + T[..., 3]
    return T[k], x_skin[k], (T[:k] - T[k + 1:]) / (2 * eps), (x_skin[:k] - x_skin[k + 1:]) / (2 * eps)


def simulate_segment(model, thetas: np.ndarray, fps: float, state: dict | None = None,
                     root_translation: np.ndarray | None = None, preset: str = "fast",
                     substeps: int | None = None, **overrides):
    """Backward-Euler (or BDF2, ``[dynamics] integrator``) frames of one motion segment.

    Parameters
    ----------
    model : tetmesh.build.SceneModel
    thetas : (F, b, 3) float64 poses of the segment's frames.
    fps : frame rate; ``scene.dynamics.substeps`` steps per frame.
    state : {"x": (N, 3), "v": (N, 3)} at the frame before the segment, or None
        to start at the quasistatic equilibrium of frame 0, at rest; optional "lead_theta"
        (L, b, 3) and "lead_root" (L, 3): the L <= 2 frames before the segment, whose skin
        guides the first frames' warm starts (``DynamicsSettings.predictor``); with BDF2 also
        "x_prev", "v_prev", "h_prev": the step before (``fem.dynamics.simulate``'s ``previous``).
    root_translation : (F, 3) float64 world translation per frame, or None.
    preset : ``fem.dynamics.DynamicsSettings.preset`` name: 'fast', or 'main' (the solver
        before issue 17, for benchmarks).
    substeps : steps per frame, default ``[dynamics] substeps``; ``overrides``: DynamicsSettings
        fields (``newton``, ``motion_fraction``; benchmarks and references).

    Returns
    -------
    X : (F, N, 3) float64 positions (NaN after a frame that failed).
    stats : dict of (F,) lists: iterations, residual, seconds, converged, substeps,
        contact_pairs, max_penetration, contact_ee_pairs (the edge-edge pairs among them).
    state : {"x", "v"} after the last frame (with BDF2 also the step before it).
    """
    from fem.dynamics import DynamicsSettings, MotionError, simulate
    from fem.newton import NewtonError
    ph = model_physics(model)
    dyn = model.scene.dynamics
    thetas = np.asarray(thetas, np.float64)
    F, N = len(thetas), model.mesh.n_nodes
    tr = np.zeros((F, 3)) if root_translation is None else np.asarray(root_translation, np.float64)
    lead = state or {}
    lead_th = np.asarray(lead.get("lead_theta", np.zeros((0,) + thetas.shape[1:])), np.float64)
    lead_tr = np.asarray(lead.get("lead_root", np.zeros((len(lead_th), 3))), np.float64)
    L = len(lead_th)
    XS_all = model.skin(np.concatenate([lead_th, thetas])) + np.concatenate([lead_tr, tr])[:, None]
    XS = XS_all[L:]
    kin = np.flatnonzero(model.kinematic)
    sub = int(substeps or dyn.substeps)
    settings = DynamicsSettings.preset(preset, 1.0 / (fps * sub), **{"gravity": (0.0, 0.0, -float(dyn.gravity)),
                                                                    "integrator": dyn.integrator, **overrides})
    X = np.full((F, N, 3), np.nan)
    st = {k: [] for k in ("iterations", "residual", "seconds", "converged", "substeps", "contact_pairs",
                          "max_penetration", "contact_ee_pairs")}

    def record(it, secs, ok, subs=0, pairs=0, pen=0.0, ee=0):
        for k, v in zip(st, (it, float("nan"), secs, ok, subs, pairs, pen, ee)):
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
        prev = None
    else:
        x, v = np.array(state["x"], np.float64), np.array(state["v"], np.float64)
        prev = (state["x_prev"], state["v_prev"], float(state["h_prev"])) if "x_prev" in state else None
    for f in range(start, F):
        t0 = time.perf_counter()
        a = np.linspace(0.0, 1.0, sub + 1)[:, None, None]
        frames = (1 - a) * x[kin][None] + a * XS[f, kin][None]
        i = L + f                       # frame f in XS_all: the skin before it guides the warm start
        guided = settings.predictor == "guided" and i >= 1
        guide = (1 - a) * XS_all[i - 1][None] + a * XS_all[i][None] if guided else None
        guide_v0 = None if i < 2 else (XS_all[i - 1] - XS_all[i - 2]) * fps
        try:
            traj = simulate(internal_potential(ph, XS[f], model.spring_nodes), ph.mass, x, kin, frames, settings,
                            contact=ph.contact, v0=v, mean_edge=ph.mean_edge, guess_frames=guide,
                            guess_v0=guide_v0, previous=prev)
        except (MotionError, NewtonError) as e:
            record(0, time.perf_counter() - t0, False)
            st.setdefault("message", []).append(f"frame {f}: {e}")
            break
        x, v = traj.positions[-1], traj.velocities[-1]
        prev = traj.previous
        X[f] = x
        fs = traj.stats[1:]
        record(int(sum(s.newton_iterations for s in fs)), time.perf_counter() - t0, True,
               int(sum(s.substeps for s in fs)), int(fs[-1].contact_pairs), float(fs[-1].max_penetration),
               int(fs[-1].contact_ee_pairs))
    out = {"x": x, "v": v}
    if prev is not None:
        out.update(x_prev=prev[0], v_prev=prev[1], h_prev=np.float64(prev[2]))
    return X, _pad(st, F), out


def _pad(st: dict, F: int) -> dict:
    """Stats lists padded to F frames (frames never reached: not converged)."""
    fill = {"iterations": 0, "residual": float("nan"), "seconds": 0.0, "converged": False, "substeps": 0,
            "contact_pairs": 0, "max_penetration": float("nan"), "contact_ee_pairs": 0}
    return {k: (v + [fill[k]] * (F - len(v)) if k in fill else v) for k, v in st.items()}
