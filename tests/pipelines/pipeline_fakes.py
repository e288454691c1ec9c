"""A fake scene model and solver for the pipeline's infrastructure tests.

The model is a real little tet bar (45 nodes) on a real two-bone skeleton with
LBS (``tetmesh.rig``/``tetmesh.skinning``); the "solver" is a Newton iteration
on a per-node cubic residual whose root depends on the pose and on the
material's Young's modulus, so warm starts save iterations, material changes
change results, and everything runs in milliseconds.

Behaviour switches live in ``OUT/fake.json`` (read by every worker):
``sleep`` seconds per solve, ``fail_above`` (poses with θ[1, 2] above it do not
converge), ``crash_dir`` (kill the worker process the first time each sample is
solved), ``raise_dir`` (raise the first time), ``dyn_fail_above`` (dynamics frames with
θ[1, 2] above it do not converge), ``bistable`` (a solve from the skin lands in a second
equilibrium, this far below the first, on poses with θ[1, 2] > 0).
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fem.problem import box_mesh
from tetmesh.mesh import TetMesh
from tetmesh.rig import Skeleton, bone_frames
from pipelines.tasks import Physics

PHYSICS = Physics(model="pipeline_fakes:model", solve="pipeline_fakes:solve", simulate="pipeline_fakes:simulate",
                  sensitivity="")


def _grid_mesh(nx=5, ny=3, nz=3, length=0.4, width=0.1) -> TetMesh:
    """An nx x ny x nz-node bar along x, boundary nodes first."""
    m = box_mesh((nx - 1, ny - 1, nz - 1), (length, width, width), (0.0, -width / 2, -width / 2))
    return TetMesh(m.X, m.T, m.F, m.n_surface)


@dataclass(frozen=True, eq=False)
class FakeCharacter:
    V: np.ndarray
    F: np.ndarray
    uv: np.ndarray
    face_uv: np.ndarray
    skeleton: Skeleton
    W: np.ndarray = None


@dataclass(frozen=True, eq=False)
class FakeModel:
    scene: object
    character: FakeCharacter
    mesh: TetMesh
    W: np.ndarray
    kinematic: np.ndarray
    surface_source: np.ndarray
    key: str
    config: dict
    cap: np.ndarray = None

    @property
    def skeleton(self):
        return self.character.skeleton

    def skin_transforms(self, theta):
        from tetmesh.rig import forward_kinematics
        from tetmesh.skinning import lbs_transforms
        return lbs_transforms(self.W, forward_kinematics(self.skeleton, theta))

    def skin(self, theta):
        """(P, n_nodes, 3) skinned positions, as ``tetmesh.build.SceneModel.skin`` (the motion checks read them)."""
        from tetmesh.rig import forward_kinematics
        from tetmesh.skinning import lbs
        return lbs(self.mesh.X, self.W, forward_kinematics(self.skeleton, theta))


def skeleton() -> Skeleton:
    heads = np.array([[0.0, 0, 0], [0.2, 0, 0]])
    tails = np.array([[0.2, 0, 0], [0.4, 0, 0]])
    frames = bone_frames(heads, tails, np.zeros(2))
    lim = np.radians(np.array([[[-10, 10]] * 3, [[-60, 60], [-20, 20], [-60, 60]]], float))
    return Skeleton(("upper", "lower"), np.array([-1, 0]), heads, tails, frames, lim)


def model(scene, out) -> FakeModel:
    cfg_path = Path(out) / "fake.json"
    cfg = json.loads(cfg_path.read_text()) if cfg_path.exists() else {}
    if cfg.get("unmeshable"):
        raise ValueError(f"scene '{scene.name}': tetgen failed (exit 134: fake); fix [mesh] settings")
    mesh = _grid_mesh()
    s = np.clip((mesh.X[:, 0] - 0.15) / 0.1, 0, 1)
    W = np.stack([1 - s, s], 1)
    kin = mesh.X[:, 0] < 1e-9
    n = mesh.n_surface
    uv = mesh.X[:n, :2] * 2
    ch = FakeCharacter(mesh.X[:n], mesh.F, uv, mesh.F.copy(), skeleton(), W[:n])
    # a region of one bone holds its half of the bar and a little more, capped where it ends
    x = mesh.X[:n, 0]
    keep, at = {("upper",): (x <= 0.3 + 1e-9, 0.3), ("lower",): (x >= 0.1 - 1e-9, 0.1)}.get(
        tuple(scene.region.bones), (np.ones(n, bool), None))
    source = np.where(keep, np.arange(n), -1)
    cap = np.zeros(mesh.n_nodes, bool)
    if at is not None:
        cap[:n] = np.isclose(x, at)
    return FakeModel(scene, ch, mesh, W, kin, source, "fakemesh-" + cfg.get("mesh", "1"), cfg, cap)


ALPHA = 1e9       # cubic stiffness: far from the root Newton crawls, near it it flies


def _target(m: FakeModel, theta) -> np.ndarray:
    T = m.skin_transforms(np.asarray(theta)[None])[0]
    xs = np.einsum("nij,nj->ni", T[:, :, :3], m.mesh.X) + T[:, :, 3]
    sag = (3e2 / m.scene.material.youngs) * m.mesh.X[:, 0] ** 2 * (1.5 + np.sin(3 * theta[1, 2]))
    return xs, xs + np.c_[0 * sag, 0 * sag, -sag]


def _marker(d: str | None, theta) -> Path | None:
    if not d:
        return None
    return Path(d) / (np.asarray(theta, np.float64).tobytes().hex()[:40] + ".marker")


def solve(m: FakeModel, theta, x0=None):
    cfg = m.config
    t0 = time.perf_counter()
    if cfg.get("sleep"):
        time.sleep(cfg["sleep"])
    for kind in ("crash_dir", "raise_dir"):
        mk = _marker(cfg.get(kind), theta)
        if mk is not None and not mk.exists():
            mk.parent.mkdir(parents=True, exist_ok=True)
            mk.write_text("x")
            if kind == "crash_dir":
                os._exit(13)
            raise RuntimeError("injected task failure")
    xs, xt = _target(m, theta)
    if cfg.get("bistable") and x0 is None and theta[1, 2] > 0:
        xt = xt - np.array([0.0, 0.0, cfg["bistable"]]) * (~m.kinematic)[:, None]
    x = xs.copy() if x0 is None else np.array(x0, float)
    x[m.kinematic] = xs[m.kinematic]
    free = ~m.kinematic
    res = []
    for it in range(200):
        e = x[free] - xt[free]
        r = e + ALPHA * e**3
        res.append(float(np.abs(r).max()))
        if res[-1] < 1e-12:
            break
        x[free] -= r / (1 + 3 * ALPHA * e**2)
    conv = res[-1] < 1e-12 and not (cfg.get("fail_above") is not None and theta[1, 2] > cfg["fail_above"])
    e = x[free] - xt[free]
    return x, {"iterations": it, "residual": res[-1], "converged": bool(conv),
               "energy": float(np.sum(e**2 / 2 + ALPHA * e**4 / 4)),
               "seconds": time.perf_counter() - t0, "message": "" if conv else "fake: no convergence"}


def sensitivity(m: FakeModel, theta, x):
    """A stand-in dD/dθ: a fixed field per sampled angle (the real one: pipelines.samples)."""
    N = len(x)
    return np.ones((2, N, 3), np.float32) * np.array([1.0, -1.0], np.float32)[:, None, None], np.array([0, 4])


def partial_sensitivity(m: FakeModel, theta, x):
    """``sensitivity`` where the elbow's z angle is <= 0, None (no usable Hessian) elsewhere."""
    return None if theta[1, 2] > 0 else sensitivity(m, theta, x)


def simulate(m: FakeModel, thetas, fps, state=None, root_translation=None):
    """Backward Euler of unit masses on springs to their skinned targets (closed form)."""
    h, k, c = 1.0 / fps, 400.0, 4.0
    T = m.skin_transforms(np.asarray(thetas))
    xs = np.einsum("fnij,nj->fni", T[..., :3], m.mesh.X) + T[..., 3]
    if root_translation is not None:
        xs = xs + np.asarray(root_translation)[:, None]
    if m.config.get("sleep"):
        time.sleep(m.config["sleep"])
    x = xs[0].copy() if state is None else state["x"].copy()
    v = np.zeros_like(x) if state is None else state["v"].copy()
    X = np.empty_like(xs)
    for f in range(len(xs)):
        v = (v + h * k * (xs[f] - x)) / (1 + h * c + h * h * k)
        x = x + h * v
        x[m.kinematic] = xs[f][m.kinematic]
        X[f] = x
    n = len(xs)
    conv = [True] * n
    bad = m.config.get("dyn_fail_above")
    stats = {"iterations": [1] * n, "residual": [0.0] * n, "seconds": [0.0] * n, "converged": conv}
    if bad is not None and (np.asarray(thetas)[:, 1, 2] > bad).any():
        f = int(np.argmax(np.asarray(thetas)[:, 1, 2] > bad))
        X[f:] = np.nan
        stats["converged"] = [i < f for i in range(n)]
        stats["message"] = [f"frame {f}: fake: no convergence"]
    return X, stats, {"x": x, "v": v}


def crash_once(marker: str) -> int:
    """Kill this worker process the first time (marker absent); return 42 after."""
    p = Path(marker)
    if not p.exists():
        p.write_text("crashed")
        os._exit(13)
    return 42


def raise_once(marker: str) -> int:
    p = Path(marker)
    if not p.exists():
        p.write_text("raised")
        raise RuntimeError("injected failure")
    return 7


def thread_env(_=None) -> str:
    return os.environ.get("OMP_NUM_THREADS", "")


def page_faults(_=None) -> int:
    """In a worker: minor page faults of allocating, filling and freeing a 4 MiB array 20 times
    (about 20,000 where each allocation is a fresh mmap, a few hundred where the heap reuses it)."""
    import resource

    import numpy as np
    np.ones(1 << 19)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(20):
        a = np.ones(1 << 19)
        b = np.ones(1000)
        del a, b
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before


def mkl_sequential(_=None) -> bool:
    """In a worker: does fem.linear run MKL on its sequential layer (one thread)?"""
    from fem.linear import one_thread
    return one_thread()
