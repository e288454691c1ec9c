"""Energy + gradient + Hessian assembly: fleshforge's invertible neo-Hookean vs pbatoolkit.

Both evaluate the same deformed state of the same TetGen mesh (an icosphere, >= 50k tets)
in this process: ours = Elastic.energy + gradient + hessian (PSD-projected, assembled into
CSR), pbatoolkit = hyper_elastic_potential(StableNeoHookean, Potential|Gradient|Hessian,
Projection). Per-mesh precomputation (rest shapes, CSR pattern, shape gradients) is excluded
for both. Median of --repeats runs.

    python3 bench/fem_eval.py [--json] [--max-volume 2e-5] [--repeats 7]
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from fem.materials import InvertibleNeoHookean  # noqa: E402
from fem.potentials import Elastic  # noqa: E402


def tetgen_sphere(max_volume: float, subdivisions: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """(X (n, 3), T (m, 4)) TetGen quality mesh of a unit icosphere."""
    import trimesh
    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    with tempfile.TemporaryDirectory() as d:
        off = Path(d) / "sphere.off"
        with open(off, "w") as f:
            f.write(f"OFF\n{len(s.vertices)} {len(s.faces)} 0\n")
            np.savetxt(f, s.vertices, fmt="%.17g")
            np.savetxt(f, np.c_[np.full(len(s.faces), 3), s.faces], fmt="%d")
        cmd = ["stdbuf", "-o0", "tetgen", f"-pq1.5a{max_volume:g}Q", str(off)]
        p = subprocess.run(cmd, capture_output=True, text=True)
        if p.returncode != 0:
            raise RuntimeError(f"tetgen failed (exit {p.returncode}): {p.stdout[-2000:]} {p.stderr[-2000:]}")
        X = np.loadtxt(off.with_suffix(".1.node"), skiprows=1, comments="#")[:, 1:4]
        T = np.loadtxt(off.with_suffix(".1.ele"), skiprows=1, comments="#", dtype=np.int64)[:, 1:5]
    T -= T.min()                        # tetgen numbers from 0 or 1 depending on the input
    vol = np.linalg.det(X[T[:, 1:]] - X[T[:, :1]])
    T[vol < 0] = T[vol < 0][:, [0, 2, 1, 3]]
    return X, T


def deformed(X: np.ndarray) -> np.ndarray:
    """A smooth large deformation (twist + squash) of X (n, 3): (3n,)."""
    a = 0.8 * X[:, 2]
    x = np.c_[np.cos(a) * X[:, 0] - np.sin(a) * X[:, 1], np.sin(a) * X[:, 0] + np.cos(a) * X[:, 1],
              0.7 * X[:, 2] + 0.1 * X[:, 0] ** 2]
    return x.ravel()


def median_seconds(f, repeats: int) -> float:
    f()                                   # warm-up (numba compile, caches)
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--max-volume", type=float, default=1.5e-4)
    ap.add_argument("--repeats", type=int, default=7)
    a = ap.parse_args(argv)
    import pbatoolkit as pbat

    X, T = tetgen_sphere(a.max_volume)
    mat = InvertibleNeoHookean.from_youngs(3e4, 0.45)
    ours = Elastic(X, T, mat)
    x = deformed(X)

    def run_ours():
        return ours.energy(x), ours.gradient(x), ours.hessian(x)

    P = pbat.pbat.fem
    el = P.Element.Tetrahedron
    Xp, Ep = P.mesh(np.asfortranarray(X.T), np.asfortranarray(T.T), element=el, order=1)
    wg = P.mesh_quadrature_weights(Ep, Xp, el, order=1, quadrature_order=1).flatten(order="F")
    eg = np.arange(Ep.shape[1], dtype=np.int64)     # one quadrature point per tet
    GNeg = P.shape_function_gradients(Ep, Xp, el, order=1, dims=3, quadrature_order=1)
    mug, lamg = np.full(len(wg), mat.mu), np.full(len(wg), mat.lam)
    xp = np.asfortranarray(x.reshape(-1, 3).T).flatten(order="F")
    flags = P.ElementElasticityComputationFlags
    fl = flags.Potential | flags.Gradient | flags.Hessian

    def run_pbat():
        return P.hyper_elastic_potential(Ep, Xp.shape[1], eg, wg, GNeg, mug, lamg, xp,
                                         energy=P.HyperElasticEnergy.StableNeoHookean, flags=fl,
                                         spd_correction=P.HyperElasticSpdCorrection.Projection,
                                         element=el, order=1, dims=3)

    e1, g1, H1 = run_ours()
    e2, g2, H2 = run_pbat()
    ours_s = median_seconds(run_ours, a.repeats)
    pbat_s = median_seconds(run_pbat, a.repeats)
    # components of ours, for the table
    t_e = median_seconds(lambda: ours.energy(x), a.repeats)
    t_g = median_seconds(lambda: ours.gradient(x), a.repeats)
    t_h = median_seconds(lambda: ours.hessian(x), a.repeats)
    out = dict(tets=int(len(T)), nodes=int(len(X)), ours_s=ours_s, pbat_s=pbat_s, ratio=ours_s / pbat_s,
               ours_energy_s=t_e, ours_gradient_s=t_g, ours_hessian_s=t_h,
               ours_nnz=int(H1.nnz), pbat_nnz=int(H2.nnz), repeats=a.repeats,
               note="pbatoolkit is stable neo-Hookean (Smith 2018), ours invertible neo-Hookean: energies differ")
    print(f"mesh: TetGen icosphere, {len(T)} tets, {len(X)} nodes")
    print(f"{'':<28}{'seconds':>10}")
    print(f"{'ours  E+g+H (projected)':<28}{ours_s:>10.4f}   (E {t_e:.4f}, g {t_g:.4f}, H {t_h:.4f})")
    print(f"{'pbatoolkit E+g+H (proj.)':<28}{pbat_s:>10.4f}")
    print(f"ratio ours/pbat = {ours_s / pbat_s:.3f}  (median of {a.repeats}; goal <= 0.5)")
    if a.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
