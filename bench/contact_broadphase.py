"""Whole-surface broad phase: ours (k-d tree on bounding spheres) vs python-fcl vs IPC Toolkit.

    python3 bench/contact_broadphase.py [--runs 5] [--json]

Query: every vertex-triangle and edge-edge pair of one whole surface closer than r that shares
no vertex (the candidates of ``ContactSurface(F, None)``), on
- the procedural bar's surface (``tetmesh.procedural.bar()``), at rest;
- the arm scene's surface (the built model in ``--out``/arm, not remeshed), at rest and at the
  skinned armpit pose (upperarm_l -0.6 rad, where the surface intersects itself);
at r = d_hat (1 % of the mean tet edge: few or no pairs) and r = half the mean edge (many).

Every method's candidates go through the same exact distance filter and the pair sets must
agree. Positions change at every Newton iterate, so each query builds its structure from
scratch. Times are medians over ``--runs``, single-threaded (``ipctk.set_num_threads(1)``;
the k-d tree is single-threaded), as ratios to ours in the same process.

- ours (the baseline): ``ContactSurface(F, None, broad_phase="kdtree")`` ``candidates`` +
  ``edge_candidates`` (cKDTree over bounding-sphere centres, per-pair sphere test, exact filter).
- surface+ipctk: the same two calls with ``broad_phase="ipctk"`` (what ``"auto"`` picks when
  ipctk imports): one LBVH build shared by both queries, candidates read into arrays.
- fcl: ``DynamicAABBTreeCollisionManager`` over AABB boxes inflated by r/2 (vertex boxes
  against face boxes; edge boxes self-collide), pair ids from the contacts' geometries.
- ipctk <broad phase>: ``Candidates.build(mesh, x, r / 2, bp)`` for HashGrid, SpatialHash,
  LBVH, SweepAndPrune; "build" is the C++ call alone, "total" adds reading the candidate
  objects into arrays (a Python loop: ipctk returns objects) and the exact filter.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np

from fem.contact import ContactSurface
from fem.distance import point_triangle_distance
from fem.edge_distance import edge_edge_distance

from contact_compare import median_time  # noqa: E402 - bench/ is this script's sys.path[0]

ROOT = Path(__file__).resolve().parent.parent


def exact(S, x, vf, ee, r):
    """The common narrow phase: candidate (v, f) and (edge a, edge b) id pairs (ids into S.F and
    S.edges) -> sorted unique keys of those sharing no vertex and closer than r."""
    vf = np.unique(vf, axis=0) if len(vf) else np.zeros((0, 2), np.int64)
    vf = vf[np.all(S.F[vf[:, 1]] != vf[:, :1], axis=1)]
    t = x[S.F[vf[:, 1]]]
    s = point_triangle_distance(x[vf[:, 0]], t[:, 0], t[:, 1], t[:, 2])
    vf = vf[s < r * r]
    ee = np.unique(np.sort(ee, axis=1), axis=0) if len(ee) else np.zeros((0, 2), np.int64)
    nodes = S.edges[ee].reshape(-1, 4)
    ee = ee[~(nodes[:, :2, None] == nodes[:, None, 2:]).any(axis=(1, 2))]
    q = x[S.edges[ee].reshape(-1, 4)].transpose(1, 0, 2)
    ee = ee[edge_edge_distance(*q) < r * r]
    return np.sort(vf[:, 0] * len(S.F) + vf[:, 1]), np.sort(ee[:, 0] * len(S.edges) + ee[:, 1])


def ours(S, x, r):
    c, e = S.candidates(x, r), S.edge_candidates(x, r)
    return np.sort(c.v * len(S.F) + c.f), np.sort(e.e[:, 0] * len(S.edges) + e.e[:, 1])


def _aabb(x, prims, pad):
    p = x[prims]
    return p.min(axis=1) - pad, p.max(axis=1) + pad


def _fcl_manager(lo, hi):
    import fcl
    geoms = [fcl.Box(*(b - a)) for a, b in zip(lo, hi)]
    objs = [fcl.CollisionObject(g, fcl.Transform(0.5 * (a + b))) for g, a, b in zip(geoms, lo, hi)]
    m = fcl.DynamicAABBTreeCollisionManager()
    m.registerObjects(objs)
    m.setup()
    return m, {id(g): i for i, g in enumerate(geoms)}, (geoms, objs)


def fcl_pairs(S, x, r):
    import fcl
    vlo, vhi = _aabb(x, np.arange(len(x))[:, None], r / 2)
    flo, fhi = _aabb(x, S.F, r / 2)
    elo, ehi = _aabb(x, S.edges, r / 2)
    mv, iv, _ov = _fcl_manager(vlo, vhi)
    mf, if_, _of = _fcl_manager(flo, fhi)
    me, ie, _oe = _fcl_manager(elo, ehi)
    out = []
    for a, b, ia, ib in ((mv, mf, iv, if_), (me, None, ie, ie)):
        cd = fcl.CollisionData(request=fcl.CollisionRequest(num_max_contacts=10 ** 8, enable_contact=False))
        (a.collide(b, cd, fcl.defaultCollisionCallback) if b is not None
         else a.collide(cd, fcl.defaultCollisionCallback))
        out.append(np.array([(ia[id(c.o1)], ib[id(c.o2)]) for c in cd.result.contacts], np.int64).reshape(-1, 2))
    return exact(S, x, out[0], out[1], r)


class Ipc:
    """ipctk's broad phases on the surface of S (its own edge order, mapped to S.edges)."""

    def __init__(self, S, X):
        import ipctk
        self.ipctk = ipctk
        F = S.F.astype(np.int32)
        self.E = ipctk.edges(F)
        self.mesh = ipctk.CollisionMesh(X, self.E, F)
        keys = S.edges[:, 0] * (S.F.max() + 1) + S.edges[:, 1]
        e = np.sort(self.E, axis=1).astype(np.int64)
        self.to_ours = np.searchsorted(keys, e[:, 0] * (S.F.max() + 1) + e[:, 1])

    def build(self, x, r, bp):
        c = self.ipctk.Candidates()
        c.build(self.mesh, np.asfortranarray(x), r / 2, bp)
        return c

    def pairs(self, S, x, r, bp):
        c = self.build(x, r, bp)
        vf = np.array([(q.vertex_id, q.face_id) for q in c.fv_candidates], np.int64).reshape(-1, 2)
        ee = np.array([(q.edge0_id, q.edge1_id) for q in c.ee_candidates], np.int64).reshape(-1, 2)
        return exact(S, x, vf, self.to_ours[ee] if len(ee) else ee, r)


def surfaces(out: Path):
    """(name, F, rest, [(state name, x)], mean tet edge) of each benchmarked surface."""
    from tetmesh import procedural
    bar = procedural.bar()
    e = np.sort(bar.F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    yield "bar", bar.F, bar.V, [("rest", bar.V)], float(np.linalg.norm(bar.V[e[:, 0]] - bar.V[e[:, 1]], axis=1).mean())
    from tetmesh.build import load_model
    from tetmesh.scene import load
    m = load_model(load("arm"), out)
    if m is None:
        print(f"no built arm model under {out}/arm: skipping the arm surface", file=sys.stderr)
        return
    theta = np.zeros((len(m.skeleton.names), 3))
    theta[m.skeleton.names.index("upperarm_l"), 2] = -0.6
    n = int(m.mesh.F.max()) + 1
    yield ("arm", m.mesh.F, m.mesh.X[:n], [("rest", m.mesh.X[:n]), ("armpit", m.skin(theta)[0][:n])],
           m.mesh.mean_edge_length())


def run(out: Path, runs: int) -> dict:
    import ipctk
    ipctk.set_num_threads(1)
    rows = []
    for name, F, X, states, h in surfaces(out):
        S = ContactSurface(F, None, rest=X, broad_phase="kdtree")
        SI = ContactSurface(F, None, rest=X, broad_phase="ipctk")
        ipc = Ipc(S, X)
        for state, x in states:
            for label, r in (("dhat", 0.01 * h), ("half edge", 0.5 * h)):
                t0, ref = median_time(lambda: ours(S, x, r), runs)
                row = dict(surface=name, state=state, radius=label, r=r, vertices=int(len(np.unique(F))),
                           faces=int(len(F)), edges=int(len(S.edges)), vf_pairs=int(len(ref[0])),
                           ee_pairs=int(len(ref[1])), ours_s=t0)
                fresh = lambda: (setattr(SI, "_ipc_last", None), ours(SI, x, r))[1]   # no cached build
                t, got = median_time(fresh, runs)
                assert all(np.array_equal(a, b) for a, b in zip(got, ref)), "surface+ipctk pairs differ"
                row["surface_ipctk_ratio"] = t / t0
                t, got = median_time(lambda: fcl_pairs(S, x, r), max(1, runs // 2))
                assert all(np.array_equal(a, b) for a, b in zip(got, ref)), "fcl pairs differ"
                row["fcl_ratio"] = t / t0
                for bp in ("HashGrid", "SpatialHash", "LBVH", "SweepAndPrune"):
                    make = getattr(ipctk, bp)
                    tb, _ = median_time(lambda: ipc.build(x, r, make()), runs)
                    tt, got = median_time(lambda: ipc.pairs(S, x, r, make()), runs)
                    assert all(np.array_equal(a, b) for a, b in zip(got, ref)), f"ipctk {bp} pairs differ"
                    row[f"ipctk_{bp}_build_ratio"] = tb / t0
                    row[f"ipctk_{bp}_total_ratio"] = tt / t0
                rows.append(row)
    return dict(rows=rows, runs=runs, threads=1)


def table(res: dict) -> str:
    bps = ("HashGrid", "SpatialHash", "LBVH", "SweepAndPrune")
    head = (f"{'surface':8s} {'state':7s} {'r':10s} {'V/F/E':>16s} {'vf':>6s} {'ee':>6s} {'ours ms':>8s} {'fcl':>6s} "
            + f"{'surf+ipc':>9s} " + " ".join(f"{b[:8] + ' b/t':>15s}" for b in bps))
    lines = [f"whole-surface broad phase, median of {res['runs']} runs, 1 thread; method time / ours "
             "(ipctk: build alone / build + reading + exact filter)", head]
    for r in res["rows"]:
        vfe = f"{r['vertices']}/{r['faces']}/{r['edges']}"
        lines.append(f"{r['surface']:8s} {r['state']:7s} {r['radius']:10s} {vfe:>16s} {r['vf_pairs']:6d} "
                     f"{r['ee_pairs']:6d} {1e3 * r['ours_s']:8.1f} {r['fcl_ratio']:6.2f} "
                     f"{r['surface_ipctk_ratio']:9.2f} "
                     + " ".join(f"{r[f'ipctk_{b}_build_ratio']:7.2f}/{r[f'ipctk_{b}_total_ratio']:<7.2f}"
                                for b in bps))
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "out", help="where the built arm model lives")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    res = run(a.out, a.runs)
    print(table(res))
    if a.json:
        print(json.dumps(res))


if __name__ == "__main__":
    main()
