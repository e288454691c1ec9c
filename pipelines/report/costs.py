"""Measured cost per frame of the runtime paths (skinning, + QNN, + springs)."""
from __future__ import annotations

import contextlib
import time

import numpy as np


def median_ms(fn, repeats: int = 7, inner: int = 10) -> float:
    """Median over ``repeats`` of the mean wall time of ``inner`` calls of ``fn``, ms."""
    return float(np.median(interleaved_ms({"fn": fn}, repeats, inner)["fn"]))


def interleaved_ms(fns: dict, repeats: int = 15, inner: int = 20) -> dict:
    """Per name, the mean wall time (ms) of ``inner`` calls of each ``fns[name]`` in each of
    ``repeats`` rounds, the functions taking turns within a round: on a machine whose speed
    drifts, a round's times share its state, so their ratio is steadier than either."""
    for fn in fns.values():
        fn()                  # warm up (numba compile, caches)
    ts = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t = time.perf_counter()
            for _ in range(inner):
                fn()
            ts[k].append(1000.0 * (time.perf_counter() - t) / inner)
    return {k: np.array(v) for k, v in ts.items()}


@contextlib.contextmanager
def one_torch_thread():
    """Torch on one thread inside (one core per character at runtime), the caller's count after."""
    import torch
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def spring_step(params, fps: float = 30.0):
    """A timed springs update: () -> advances a ``FrameStepper`` of ``params`` one frame from fixed
    random targets (the cost does not depend on their values)."""
    from springs.runtime import FrameStepper
    n = len(params.ks)
    st = FrameStepper(params.ks, params.kd, 1.0 / fps)
    x, v = np.zeros((n, 3)), np.zeros((n, 3))
    w = [np.ascontiguousarray(np.random.default_rng(i).normal(size=(n, 3)) * 1e-3) for i in range(4)]
    return lambda: st.advance(x, v, *w)


def frame_costs(model, qnn, params, theta: np.ndarray) -> dict:
    """Measured ms per frame: skinning, skinning + QNN, + springs update, on one pose."""
    from qnn.skin import local_frames, world_displacements
    from tetmesh.rig import forward_kinematics
    from tetmesh.skinning import lbs, lbs_transforms, polar_rotations
    n = model.mesh.n_surface
    th = theta[len(theta) // 2][None]
    X, W = model.mesh.X[:n], model.W[:n]

    def skin():   # the runtime skins only the region surface
        return lbs(X, W, forward_kinematics(model.skeleton, th))
    def newton_frames(M):   # the runtime's polar rotations
        return polar_rotations(M, method="newton")

    def with_qnn(frames=newton_frames):   # transforms once: positions and frames from A
        A = lbs_transforms(W, forward_kinematics(model.skeleton, th))
        xs = np.einsum("pnij,nj->pni", A[..., :3], X) + A[..., 3]
        return xs + world_displacements(frames(A[..., :3]), qnn.d_local(th))

    # the timed runtime path gives the evaluated positions (SVD polar frames) to round-off
    dev = float(np.abs(with_qnn() - with_qnn(local_frames)).max())
    if dev > 1e-9:
        raise RuntimeError(f"runtime QNN path deviates {dev:.3g} m from the evaluated one")

    with one_torch_thread():
        t_skin = median_ms(skin)
        t_qnn = median_ms(with_qnn)
        t_spr = median_ms(spring_step(params), inner=200)
    return {"skinning_ms": t_skin, "qnn_ms": t_qnn, "springs_step_ms": t_spr, "qnn_springs_ms": t_qnn + t_spr}
