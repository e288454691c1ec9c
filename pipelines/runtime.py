"""The reference runtime of an exported deformer: numpy + onnxruntime, no torch.

It steps what an engine would, per frame: forward kinematics and linear blend
skinning of the surface (``tetmesh.rig``, ``tetmesh.skinning``), the QNN in
ONNX on the frame's joint rotations, ``x_net = x_skin + R d_net`` with R the
polar rotation of each vertex's blended transform (``polar_rotations``), then the
zero-restlength springs over the sequence (the closed form, two frames of
look-ahead for the cubic target). A bundle is the directory
``pipelines.export.write_deformer`` writes (``manifest.json`` describes it).

    python -m pipelines.runtime BUNDLE [--bvh CLIP.bvh] [--json]

plays the bundle's reference motion (or a BVH, retargeted by the bundle's
joint map) and prints the errors against the bundled ground truth.

``BodyRuntime`` steps a whole multi-region character the same way, streamed a
frame at a time: every vertex skinned, each region's QNN and springs on the rows
its composition weighs, the regions blended by ``tetmesh.compose``'s weights.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

MANIFEST_FORMAT = "fleshforge.deformer/1"


class BundleError(ValueError):
    """A deformer bundle that cannot be used; the message names the fix."""


@dataclass(frozen=True)
class Playback:
    """Positions of one motion: skinning, skinning + QNN, + springs, each (N, n, 3) float64;
    ``seconds`` the wall time of the whole playback."""
    skinning: np.ndarray
    qnn: np.ndarray
    springs: np.ndarray
    seconds: float


class Deformer:
    """Skinning + ONNX QNN + springs of one exported scene.

    Attributes
    ----------
    manifest : dict (``manifest.json``)
    skeleton : tetmesh.rig.Skeleton of the rig (b bones)
    V : (n, 3) rest surface; F : (k, 3) its triangles; W : (n, b) weights
    ks, kd : (n,) spring parameters; joint_index : (J,) bones feeding the QNN
    fps : frame rate the springs were fitted at
    """

    def __init__(self, path):
        from tetmesh.rig import Skeleton
        from qnn.onnxrt import onnx_session
        self.path = Path(path)
        mf = self.path / "manifest.json"
        if not mf.is_file():
            raise BundleError(f"{self.path} has no manifest.json: write the bundle with "
                              "pipelines.export.write_deformer (or bench/export.py)")
        self.manifest = json.loads(mf.read_text())
        if self.manifest.get("format") != MANIFEST_FORMAT:
            raise BundleError(f"{mf}: format {self.manifest.get('format')!r}, this runtime reads "
                              f"{MANIFEST_FORMAT!r}; re-export the bundle with this version")
        a = np.load(self.path / self.manifest["files"]["arrays"])
        self.skeleton = Skeleton(names=tuple(self.manifest["bones"]), parents=a["parents"], heads=a["heads"],
                                 tails=a["tails"], frames=a["frames"], limits=a["limits"])
        import scipy.sparse as sp
        self.V, self.F, self.W = a["rest"], a["F"], sp.csr_matrix(a["W"])    # a few bones per vertex
        self.ks, self.kd, self.joint_index = a["ks"], a["kd"], a["joint_index"]
        self.fps = float(self.manifest["fps"])
        self.session = onnx_session(self.path / self.manifest["files"]["qnn"])

    @property
    def n_vertices(self) -> int:
        return len(self.V)

    def frame(self, theta, root_translation=None) -> tuple[np.ndarray, np.ndarray]:
        """(skinned, skinned + QNN) positions, each (n, 3), of one pose theta (b, 3)."""
        from qnn.onnxrt import onnx_d_local
        from qnn.skin import rotation_features
        from tetmesh.rig import forward_kinematics
        from tetmesh.skinning import lbs_transforms
        th = np.asarray(theta, np.float64)[None]
        tr = None if root_translation is None else np.asarray(root_translation, np.float64).reshape(1, 3)
        A = lbs_transforms(self.W, forward_kinematics(self.skeleton, th, tr))[0]
        x = np.einsum("nij,nj->ni", A[:, :, :3], self.V) + A[:, :, 3]
        d = onnx_d_local(self.session, rotation_features(th, self.joint_index))[0].astype(np.float64)
        return x, x + np.einsum("nij,nj->ni", polar_rotations(A[:, :, :3]), d)

    def play(self, theta, root_translation=None, x0=None, v0=None, stepper: bool = False) -> Playback:
        """Every frame of a motion theta (N, b, 3), root_translation (N, 3) or None.

        The springs start at ``x0`` (default the first QNN frame) with velocity
        ``v0`` (default 0), the state the report's evaluation starts from. They
        advance by the closed form of ``springs.closed_form.simulate`` (the
        report's evaluation), or with ``stepper`` by the precomputed per-frame
        coefficients of ``springs.runtime.FrameStepper`` (the timed fast path;
        the two part where ks ≪ kd², whose closed form is ill-conditioned).
        """
        from springs.closed_form import simulate
        from springs.cubic import cubic_target
        from springs.runtime import FrameStepper, run
        t0 = time.perf_counter()
        theta = np.asarray(theta, np.float64)
        if theta.ndim != 3 or theta.shape[1:] != (self.skeleton.n_bones, 3):
            raise BundleError(f"theta must be (N, {self.skeleton.n_bones}, 3) Euler XYZ radians of the "
                              f"bundle's bones, got {theta.shape}")
        N, n = len(theta), self.n_vertices
        skin, net = np.empty((N, n, 3)), np.empty((N, n, 3))
        for i in range(N):
            skin[i], net[i] = self.frame(theta[i], None if root_translation is None else root_translation[i])
        x0 = net[0] if x0 is None else x0
        v0 = np.zeros((n, 3)) if v0 is None else v0
        if stepper:
            spr = run(FrameStepper(self.ks, self.kd, 1.0 / self.fps), net, x0, v0).x
        else:
            spr = simulate(self.ks, self.kd, cubic_target(net, 1.0 / self.fps), x0, v0).x
        return Playback(skin, net, spr, time.perf_counter() - t0)

    def bvh_motion(self, path, seconds: float | None = None):
        """A BVH clip retargeted onto the bundle's rig with its joint map (``pipelines.motion.Motion``)."""
        from pipelines.bvh import read_bvh
        from pipelines.retarget import retarget_bvh
        jm = self.manifest.get("joint_map")
        if not jm:
            raise BundleError(f"{self.path}: the bundle has no joint_map (BVH joint -> bone); add one to "
                              "manifest.json to play BVH clips")
        return retarget_bvh(read_bvh(path), self.skeleton, mapping=jm["map"], ignore=tuple(jm.get("ignore", ())),
                            fps=self.fps, seconds=seconds)

    def reference(self) -> dict:
        """The bundled test motion: theta (N, b, 3), root_translation (N, 3), x_D (N, n, 3) ground truth."""
        if "reference" not in self.manifest["files"]:
            raise BundleError(f"{self.path} carries no reference motion; play a BVH (--bvh) instead")
        r = np.load(self.path / self.manifest["files"]["reference"])
        return {k: r[k] for k in r.files}


@dataclass(frozen=True)
class RegionRuntime:
    """One simulated region at runtime: the bones feeding its QNN (``joint_index``), the QNN
    ``d_local``: (1, J*9) float32 rotation features -> (1, n_r, 3) local displacements of its
    surface rows (an ONNX session's ``qnn.onnxrt.onnx_d_local``, or ``qnn.infer.predict``),
    and its springs ``ks``, ``kd`` (n_r,)."""
    joint_index: np.ndarray
    d_local: object
    ks: np.ndarray
    kd: np.ndarray


class BodyRuntime:
    """Skinning + QNN + springs of a whole character, a frame at a time on one core.

    Every vertex is skinned; each region's QNN displaces, and its springs follow, only
    the rows its composition weighs (``tetmesh.compose.Composition``, weight > 0); the
    regions' displacements are blended by the composition's weights in one sparse
    product. The springs' cubic needs two frames of look-ahead, so ``push(theta)``
    returns the frame two before (None for the first), and ``flush()`` the last one;
    the frames equal ``comp.compose`` of each region's springs trajectory
    (``springs.runtime.run``) to round-off.

    The regions' weighed rows are stacked into one array (an overlapped vertex once per
    region holding it), so a frame is one skinning product, one polar decomposition, one
    rotation of the QNNs' displacements, one spring update and one blend.
    """

    def __init__(self, skeleton, V, W, comp, regions, fps: float):
        import scipy.sparse as sp
        from springs.runtime import FrameStepper
        from tetmesh.skinning import FrameSkinner
        if len(regions) != len(comp.rows):
            raise ValueError(f"{len(regions)} region runtimes for a composition of {len(comp.rows)} regions")
        self.skeleton, self.V, self.W = skeleton, np.asarray(V, np.float64), sp.csr_matrix(W)
        self.regions, self.dt = tuple(regions), 1.0 / float(fps)
        den = comp.total_weight()
        keep = [w > 0 for w in comp.weight]
        self.rows = [r[k] for r, k in zip(comp.rows, keep)]
        targets = [t[k] for t, k in zip(comp.target, keep)]
        self.simulated = np.unique(np.concatenate(targets)) if targets else np.zeros(0, np.int64)
        pos = [np.searchsorted(self.simulated, t) for t in targets]
        self.stacked = np.concatenate(pos) if pos else np.zeros(0, np.int64)   # into simulated
        self._stacked_vertex = self.simulated[self.stacked]                     # into the surface
        alpha = np.concatenate([w[k] / den[t] for w, k, t in zip(comp.weight, keep, targets)]) if targets \
            else np.zeros(0)
        self.blend = sp.csr_matrix((alpha, (self.stacked, np.arange(len(alpha)))),
                                   shape=(len(self.simulated), len(alpha)))
        self._skinner = FrameSkinner(self.V, self.W, self.simulated)
        def stacked(name):      # a spring parameter over the stacked rows
            return (np.concatenate([np.asarray(getattr(g, name))[r] for g, r in zip(self.regions, self.rows)])
                    if self.regions else np.zeros(0))
        self.stepper = FrameStepper(stacked("ks"), stacked("kd"), self.dt)
        self.reset()

    def reset(self) -> None:
        """Forget the motion: the next ``push`` starts a new one."""
        self._hist, self._state = [], None

    def skin(self, theta) -> tuple[np.ndarray, np.ndarray]:
        """Skinned positions (n, 3) of every vertex and the blended transforms (k, 3, 4) of the
        simulated ones, pose theta (b, 3)."""
        from tetmesh.rig import forward_kinematics
        return self._skinner(forward_kinematics(self.skeleton, np.asarray(theta, np.float64)[None])[0])

    def pose(self, theta) -> tuple[np.ndarray, np.ndarray]:
        """Skinned positions (n, 3) of every vertex and the regions' weighed rows stacked,
        skinning + QNN (m, 3), for one pose theta (b, 3)."""
        from qnn.skin import flat_features
        from tetmesh.rig import euler_xyz
        x, A = self.skin(theta)
        R = polar_rotations(A)[self.stacked]
        E = euler_xyz(np.asarray(theta, np.float64))[None]       # every joint's rotation, once a frame
        d = np.concatenate([np.asarray(g.d_local(flat_features(E[:, g.joint_index]))[0], np.float64)[rows]
                            for g, rows in zip(self.regions, self.rows)]) if self.regions else np.zeros((0, 3))
        return x, x[self._stacked_vertex] + np.einsum("nij,nj->ni", R, d)

    def push(self, theta) -> np.ndarray | None:
        """Take the next frame's pose; return the whole surface (n, 3) two frames before it."""
        h = self._hist
        h.append(self.pose(theta))
        if len(h) == 1:
            return None
        if len(h) == 2:                  # the springs start on the QNN, at its first difference
            self._state = (h[0][1].copy(), (h[1][1] - h[0][1]) / self.dt)
            return self._emit(h[0])
        if len(h) == 3:                  # the first interval: a ghost sample before frame 0
            return self._advance(_ghost(h[0], h[1]), h[0], h[1], h[2][1])
        out = self._advance(h[0][1], h[1], h[2], h[3][1])
        h.pop(0)
        return out

    def flush(self) -> np.ndarray | None:
        """The last frame of the motion (its interval takes a ghost sample after it)."""
        h = self._hist
        if len(h) < 2:
            return None
        before = h[-3][1] if len(h) >= 3 else _ghost(h[0], h[1])
        out = self._advance(before, h[-2], h[-1], _ghost(h[-1], h[-2]))
        self._hist = []
        return out

    def _advance(self, w0, w1, w2, w3) -> np.ndarray:
        """Springs one interval on the window (w0, w1, w2, w3): w1, w2 (skin, nets) samples,
        w0, w3 nets; the frame of w2."""
        x, v = self._state
        self.stepper.advance(x, v, w0, w1[1], w2[1], w3)
        return self._emit(w2)

    def _emit(self, sample) -> np.ndarray:
        x = sample[0]
        out = x.copy()
        if len(self.stacked):
            out[self.simulated] += self.blend @ (self._state[0] - x[self._stacked_vertex])
        return out

    def play(self, theta) -> np.ndarray:
        """(N, n, 3) whole-surface positions of a motion theta (N, b, 3), N >= 2."""
        theta = np.asarray(theta, np.float64)
        b = self.skeleton.n_bones
        if theta.ndim != 3 or theta.shape[0] < 2 or theta.shape[1:] != (b, 3) or not np.isfinite(theta).all():
            raise BundleError(f"theta must be (N >= 2, {b}, 3) finite Euler XYZ radians of the rig's bones, "
                              f"got {theta.shape}{'' if np.isfinite(theta).all() else ' with NaN/inf'}")
        self.reset()
        out = [f for f in (self.push(t) for t in theta) if f is not None]
        out.append(self.flush())
        self.reset()
        return np.stack(out)


def _ghost(a, b) -> np.ndarray:
    """The stacked rows mirrored past ``a`` from ``b`` (2 a − b) of two (skin, nets) samples."""
    return 2.0 * a[1] - b[1]


def polar_rotations(M) -> np.ndarray:
    """(..., 3, 3) rotation factors of blended skinning transforms (``tetmesh.skinning``'s Newton
    polar iteration); a transform without one (det <= 0) is a ``BundleError``."""
    from tetmesh.skinning import polar_rotations as polar
    try:
        return polar(M, method="newton")
    except ValueError as e:
        raise BundleError(f"{e} (a blended skinning transform has det <= 0: check the bundle's weights)") from e


def errors_mm(play: Playback, x_D: np.ndarray) -> dict:
    """Mean vertex error (mm) over frames and vertices of each playback against x_D (N, n, 3)."""
    return {k: float(1000.0 * np.linalg.norm(getattr(play, k) - x_D, axis=-1).mean())
            for k in ("skinning", "qnn", "springs")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipelines.runtime", description=__doc__.split("\n\n")[0])
    ap.add_argument("bundle", type=Path)
    ap.add_argument("--bvh", type=Path, help="play this clip instead of the bundled reference motion")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    d = Deformer(a.bundle)
    if a.bvh:
        m = d.bvh_motion(a.bvh)
        p = d.play(m.theta, m.root_translation)
        out = {"frames": len(m.theta), "ms_per_frame": 1000.0 * p.seconds / len(m.theta)}
    else:
        ref = d.reference()
        p = d.play(ref["theta"], ref["root_translation"], ref["x_D"][0])
        out = {"frames": len(ref["theta"]), "ms_per_frame": 1000.0 * p.seconds / len(ref["theta"]),
               **{f"{k}_err_mm": v for k, v in errors_mm(p, ref["x_D"]).items()},
               "expected": d.manifest.get("expected", {})}
    print(json.dumps(out) if a.json else "\n".join(f"{k:>20}: {v}" for k, v in out.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
