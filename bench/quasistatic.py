"""One quasistatic pose: fleshforge Newton vs a plain scikit-fem form-assembly Newton.

Scene (default ``arm``, from ``tetmesh.build.scene_model``): one random pose within the
joint limits; Dirichlet nodes (bone pins and caps) at their skinned positions, the rest
starting at the skinned positions. ``--mesh file.npz`` (``TetMesh.save_npz``; optional
fields ``fixed`` (n,) bool and ``targets`` (n, 3)) solves a given mesh instead; without those
fields it clamps the lowest 10 % of nodes along the longest axis and turns the top 10 % by
20 degrees.

Ours: invertible neo-Hookean, fixed-pattern assembly, Newton with line search ('auto' linear
solver). Baseline: scikit-fem's own way of writing hyperelasticity -- BilinearForm/LinearForm
with ``skfem.helpers`` for the plain neo-Hookean stress and tangent, ``condense`` + ``solve``
(its default direct solver) per Newton step, 1-point quadrature (exact for P1; a stronger
baseline than the 4-point default). Both stop at the same force-scaled residual. The runs are
interleaved in --baseline-repeats rounds (--repeats of ours, as many of ours in double
precision, one baseline): ``speedup`` is the median over rounds of baseline / median(ours in
the round), so each ratio compares runs made close together (the load of a shared machine
drifts); wall and CPU time (CPU time is the steadier number under load). ``mixed_precision_gain``: double /
mixed seconds of ours.

    python3 bench/quasistatic.py [--json] [--scene arm | --mesh file.npz] [--tol 1e-6]
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

from fem.linear import direct_backend  # noqa: E402
from fem.materials import InvertibleNeoHookean  # noqa: E402
from fem.newton import NewtonSettings, newton  # noqa: E402
from fem.potentials import Elastic  # noqa: E402


def scene_pose(name: str, seed: int):
    """(X, T, fixed (n,) bool, x0 (n, 3), material, info) for one random pose of a scene.

    The plain neo-Hookean baseline cannot start from inverted elements, and skinning inverts
    elements in the scene's random poses (every seed tried on ``arm``): the pose angles are
    scaled down by the largest factor in 1, 0.9, ..., 0.1 whose skinned state keeps every
    det F above 0.2 (``info['pose_scale']``); ``info['theta_full']`` is the unscaled pose."""
    from pipelines.poses import random_poses
    from tetmesh.build import scene_model
    m = scene_model(name, verbose=False)
    sc = m.scene
    T, X = m.mesh.T, m.mesh.X
    rest = np.linalg.det(X[T[:, 1:]] - X[T[:, :1]])
    theta = random_poses(m.skeleton, 1, joints=sc.poses.joints, amplitude=sc.poses.amplitude, seed=seed)
    for scale in np.linspace(1.0, 0.1, 10):
        x0 = m.skin(scale * theta)[0]
        if (np.linalg.det(x0[T[:, 1:]] - x0[T[:, :1]]) / rest).min() > 0.2:
            break
    else:
        raise RuntimeError(f"pose {seed}: even 0.1 x the angles inverts skinned elements")
    mat = InvertibleNeoHookean.from_youngs(sc.material.youngs, sc.material.poisson,
                                           sc.material.compression_threshold)
    info = dict(seed=seed, pose_scale=float(scale), x_full=m.skin(theta)[0])
    return X, T, np.asarray(m.kinematic, dtype=bool), x0, mat, info


def mesh_pose(path: Path):
    from tetmesh.mesh import TetMesh
    mesh, extra = TetMesh.load_npz(path)
    X = mesh.X
    if "fixed" in extra and "targets" in extra:
        fixed = np.asarray(extra["fixed"], dtype=bool)
        x0 = np.where(fixed[:, None], extra["targets"], X)
    else:
        ax = int(np.argmax(np.ptp(X, axis=0)))
        s = (X[:, ax] - X[:, ax].min()) / np.ptp(X[:, ax])
        low, high = s < 0.1, s > 0.9
        fixed = low | high
        c = X[high].mean(axis=0)
        t = np.deg2rad(20.0)
        other = (ax + 1) % 3
        R = np.eye(3)
        R[[ax, ax, other, other], [ax, other, ax, other]] = [np.cos(t), -np.sin(t), np.sin(t), np.cos(t)]
        x0 = X.copy()
        # smooth 'skinned' guess: rotation blended along the axis
        w = np.clip((s - 0.1) / 0.8, 0.0, 1.0)[:, None]
        x0 = (1 - w) * X + w * ((X - c) @ R.T + c)
    return X, mesh.T, fixed, x0, InvertibleNeoHookean.from_youngs(3e4, 0.45), {}


class SkfemNeoHookean:
    """Plain neo-Hookean Newton written the scikit-fem way (forms + condense + solve)."""

    def __init__(self, X, T, mu, lam):
        import skfem
        from skfem.helpers import ddot, det, grad, identity, inv, transpose
        self.skfem = skfem
        self.mesh = skfem.MeshTet(np.ascontiguousarray(X.T), np.ascontiguousarray(T.T))
        self.basis = skfem.Basis(self.mesh, skfem.ElementVector(skfem.ElementTetP1()), intorder=1)
        self.dofs = self.basis.nodal_dofs.T          # (n, 3) global dof of node, axis

        def F_of(w):
            return grad(w["u"]) + identity(grad(w["u"]))

        @skfem.LinearForm
        def residual(v, w):
            F = F_of(w)
            J = det(F)
            FinvT = transpose(inv(F))
            P = mu * F + (lam * np.log(J) - mu) * FinvT
            return ddot(P, grad(v))

        @skfem.BilinearForm
        def tangent(du, v, w):
            F = F_of(w)
            J = det(F)
            FinvT = transpose(inv(F))
            dF = grad(du)
            # dP = mu dF + (mu - lam ln J) F^-T dF^T F^-T + lam (F^-T : dF) F^-T
            A = np.einsum("ij...,kj...,kl...->il...", FinvT, dF, FinvT)
            dP = mu * dF + (mu - lam * np.log(J)) * A + lam * ddot(FinvT, dF) * FinvT
            return ddot(dP, grad(v))

        self.residual, self.tangent = residual, tangent

    def _min_det(self, u):
        x = self.mesh.p.T + u[self.dofs]
        T = self.mesh.t.T
        return float(np.linalg.det(x[T[:, 1:]] - x[T[:, :1]]).min())

    def solve(self, x0, fixed, force_scale, tol, max_iters=50):
        """Newton from x0 (n, 3) with fixed (n,) nodes held; returns (x (n, 3), iterations)."""
        sk = self.skfem
        X = self.mesh.p.T
        u = np.zeros(self.basis.N)
        u[self.dofs] = x0 - X
        D = self.dofs[fixed].ravel()
        free = np.setdiff1d(np.arange(self.basis.N), D)
        for it in range(max_iters + 1):
            w = self.basis.interpolate(u)
            r = self.residual.assemble(self.basis, u=w)
            if np.abs(r[free]).max() / force_scale <= tol:
                return X + u[self.dofs], it
            if it == max_iters:
                break
            K = self.tangent.assemble(self.basis, u=w)
            du = sk.solve(*sk.condense(K, -r, D=D))
            # minimal safeguard (plain Newton diverges from skinned starts): halve the step
            # until every element keeps det F > 0 and the residual norm decreases
            r0 = np.linalg.norm(r[free])
            for _ in range(30):
                trial = u + du
                if self._min_det(trial) > 0:
                    rt = self.residual.assemble(self.basis, u=self.basis.interpolate(trial))
                    if np.linalg.norm(rt[free]) < r0:
                        break
                du = 0.5 * du
            u = trial
        raise RuntimeError(f"scikit-fem Newton did not converge in {max_iters} iterations")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--scene", default="arm")
    ap.add_argument("--mesh", type=Path, default=None)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--tol", type=float, default=1e-6)
    ap.add_argument("--repeats", type=int, default=3, help="our solves per round")
    ap.add_argument("--baseline-repeats", type=int, default=5, help="rounds (one baseline solve each)")
    ap.add_argument("--baseline-blas-threads", type=int, default=os.cpu_count(),
                    help="BLAS threads for the scikit-fem baseline (default: all cores, OpenBLAS's default)")
    a = ap.parse_args(argv)
    X, T, fixed_nodes, x0, mat, info = mesh_pose(a.mesh) if a.mesh else scene_pose(a.scene, a.seed)
    fixed = np.repeat(fixed_nodes, 3)

    el = Elastic(X, T, mat)
    settings = NewtonSettings(tol=a.tol)
    double = NewtonSettings(tol=a.tol, precision="double")
    newton(el, x0.ravel(), fixed, settings)                 # warm-up (numba compile)
    newton(el, x0.ravel(), fixed, double)
    base = SkfemNeoHookean(X, T, mat.mu, mat.lam)
    # interleaved rounds (ours x repeats, ours in double precision x repeats, baseline x 1): the
    # speed of this shared machine drifts over tens of seconds, so each round's ratio compares
    # runs made within seconds of each other, and the speedups are the medians over rounds
    times, cpu, dtimes, btimes, bcpu, ratios, cpu_ratios, res, bx, biters = [], [], [], [], [], [], [], None, None, 0
    for _ in range(a.baseline_repeats):
        t_round, c_round = [], []
        for _ in range(a.repeats):
            c = time.process_time()
            res = newton(el, x0.ravel(), fixed, settings)
            c_round.append(time.process_time() - c)
            t_round.append(res.stats.seconds)
            dtimes.append(newton(el, x0.ravel(), fixed, double).stats.seconds)
        # the baseline as the library runs it: BLAS at its default thread count (importing fem
        # limits BLAS to one thread for our solver; SuperLU's dense kernels are BLAS calls)
        with threadpool_limits(a.baseline_blas_threads, user_api="blas"):
            t, c = time.perf_counter(), time.process_time()
            bx, biters = base.solve(x0, fixed_nodes, el.force_scale, a.tol)
            btimes.append(time.perf_counter() - t)
            bcpu.append(time.process_time() - c)
        ratios.append(btimes[-1] / float(np.median(t_round)))
        cpu_ratios.append(bcpu[-1] / float(np.median(c_round)))
        times += t_round
        cpu += c_round
    pose_s, pose_cpu = float(np.median(times)), float(np.median(cpu))
    baseline_s, baseline_cpu = float(np.median(btimes)), float(np.median(bcpu))
    x = res.x.reshape(-1, 3)
    # 'direct' names the method; the factorisation library behind it (PARDISO or SuperLU)
    solver_name = res.stats.linear_solver
    if solver_name == "direct":
        solver_name = f"direct/{direct_backend()}"
    rel_diff = float(np.linalg.norm(x - bx) / max(np.linalg.norm(x - X), 1e-300))
    out = dict(tets=int(len(T)), nodes=int(len(X)), fixed_nodes=int(fixed_nodes.sum()),
               pose_s=pose_s, newton_iters=res.stats.iterations, linear_solver=solver_name,
               baseline_s=baseline_s, baseline_iters=int(biters), baseline_blas_threads=a.baseline_blas_threads,
               speedup=float(np.median(ratios)), speedup_rounds=[round(r, 2) for r in ratios],
               rel_diff=rel_diff, pose_cpu_s=pose_cpu, baseline_cpu_s=baseline_cpu,
               speedup_cpu=float(np.median(cpu_ratios)), pose_double_s=float(np.median(dtimes)),
               mixed_precision_gain=float(np.median(dtimes)) / pose_s, tol=a.tol, source=str(a.mesh) if a.mesh else a.scene,
               seed=info.get("seed"), pose_scale=info.get("pose_scale"))
    if "x_full" in info:   # the unscaled pose (inverted skinned elements): ours only
        full = newton(el, info["x_full"].ravel(), fixed, settings)
        out.update(full_pose_s=full.stats.seconds, full_pose_iters=full.stats.iterations)
    print(f"{out['source']}: {out['tets']} tets, {out['nodes']} nodes, {out['fixed_nodes']} Dirichlet nodes")
    print(f"{'':<26}{'seconds':>9}{'iters':>7}")
    print(f"{'ours (Newton, ' + solver_name + ')':<26}{pose_s:>9.3f}{res.stats.iterations:>7}")
    print(f"{'  same, double precision':<26}{out['pose_double_s']:>9.3f}{res.stats.iterations:>7}")
    print(f"{'scikit-fem forms':<26}{baseline_s:>9.3f}{biters:>7}")
    print(f"CPU seconds: ours {pose_cpu:.3f}, scikit-fem {baseline_cpu:.3f} (speedup {out['speedup_cpu']:.1f}x; "
          f"wall time is noisy on a shared machine)")
    print(f"speedup {out['speedup']:.1f}x (median of the rounds {out['speedup_rounds']}), solutions differ by "
          f"{rel_diff:.2e} (relative to the displacement)")
    if "full_pose_s" in out:
        print(f"pose angles scaled by {out['pose_scale']:.1f} for the baseline (plain neo-Hookean needs an "
              f"uninverted start); the full pose: ours {out['full_pose_s']:.3f} s, {out['full_pose_iters']} iterations")
    if a.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
