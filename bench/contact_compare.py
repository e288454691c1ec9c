"""Contact detection and barrier: ours (k-d tree + numpy) vs python-fcl BVHs vs IPC Toolkit.

    python3 bench/contact_compare.py [--scene arm] [--json]

Test configuration: the scene's arm/torso contact groups (``tetmesh.build``)
at the rest pose (the groups apart by a fraction of an edge) with a comparison
activation distance of 0.5 mean edge lengths so that there are pairs to find,
and the interpenetrating armpit pose (upperarm_l -0.6 rad) for CCD (the
linear path from rest into it) and penetration queries.

Compared (median of 5 runs each, in one process):
- near pairs (vertex of one group, triangle of the other, distance < d): ours
  ``ContactSurface.candidates``; fcl: one BVHModel of the other group's
  triangles against one BVHModel of octahedra around this group's vertices
  (``collide`` with ``num_max_contacts``, ``enable_contact``), then the exact
  distance filter; ipctk: ``Candidates.build`` (several broad phases) on a
  CollisionMesh of both groups, cross-group face-vertex candidates, exact filter.
  Accuracy = the pair sets agree.
- barrier energy + gradient + Hessian: ours vs ``NormalCollisions.build`` +
  ``BarrierPotential`` (ipctk adds edge-edge pairs and weights vertex-vertex /
  edge-vertex collisions by multiplicity: the values differ by design).
- CCD step: ours (additive CCD, point-triangle) vs ``compute_collision_free_stepsize``.
- penetration: ours (signed depth per vertex) vs fcl triangle-triangle ``collide``
  (intersecting pairs only, no depths).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np

from fem.contact import BarrierContact, ContactSurface, barrier_stiffness
from fem.distance import point_triangle_distance

ROOT = Path(__file__).resolve().parent.parent


def median_time(f, runs=5):
    ts, out = [], None
    for _ in range(runs):
        t = time.perf_counter()
        out = f()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts)), out


def _bvh(V, F):
    import fcl
    m = fcl.BVHModel()
    m.beginModel(len(V), len(F))
    m.addSubModel(np.ascontiguousarray(V, float), np.ascontiguousarray(F, np.int32))
    m.endModel()
    return fcl.CollisionObject(m, fcl.Transform())


_OCTA_V = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
_OCTA_F = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])


def fcl_pairs(x, F, directed, radius):
    """Vertex-triangle pairs within radius via fcl: octahedra (circumscribing the radius sphere)
    around the vertices against the other group's triangle BVH, then the exact filter."""
    import fcl
    out = []
    for verts, faces in directed:
        a = radius * np.sqrt(3.0)
        OV = (x[verts][:, None, :] + a * _OCTA_V[None]).reshape(-1, 3)
        OF = (np.arange(len(verts))[:, None, None] * 6 + _OCTA_F[None]).reshape(-1, 3)
        req = fcl.CollisionRequest(num_max_contacts=100 * len(verts) + 1000, enable_contact=True)
        res = fcl.CollisionResult()
        fcl.collide(_bvh(OV, OF), _bvh(x, F[faces]), req, res)
        if res.contacts:
            b = np.array([[c.b1, c.b2] for c in res.contacts])
            v, f = verts[b[:, 0] // 8], faces[b[:, 1]]
            out.append(np.unique(np.c_[v, f], axis=0))
    vf = np.unique(np.vstack(out), axis=0) if out else np.zeros((0, 2), int)
    return _exact(x, F, vf, radius)


def _exact(x, F, vf, radius):
    vf = vf[np.all(F[vf[:, 1]] != vf[:, :1], axis=1)]
    t = x[F[vf[:, 1]]]
    s = point_triangle_distance(x[vf[:, 0]], t[:, 0], t[:, 1], t[:, 2])
    return vf[s < radius ** 2]


def ipctk_mesh(x, F, groups):
    import ipctk
    faces = np.unique(np.concatenate(groups))
    verts = np.unique(F[faces])
    remap = np.full(len(x), -1)
    remap[verts] = np.arange(len(verts))
    CF = remap[F[faces]].astype(np.int32)
    mesh = ipctk.CollisionMesh(x[verts], ipctk.edges(CF), CF)
    return mesh, verts, faces


def ipctk_pairs(x, F, directed, mesh, verts, faces, radius, broad_phase):
    import ipctk
    c = ipctk.Candidates()
    c.build(mesh, x[verts], radius, broad_phase)
    fv = np.array([[verts[k.vertex_id], faces[k.face_id]] for k in c.fv_candidates], dtype=np.int64).reshape(-1, 2)
    keep = np.zeros(len(fv), bool)
    for vs, fs in directed:
        keep |= np.isin(fv[:, 0], vs) & np.isin(fv[:, 1], fs)
    return _exact(x, F, fv[keep], radius), len(c.fv_candidates), len(c.ee_candidates)


def _set(a):
    return {tuple(r) for r in np.asarray(a).tolist()}


def problem(scene):
    from tetmesh.build import scene_model
    m = scene_model(scene, ROOT / "out", verbose=False)
    names = m.skeleton.names
    th = np.zeros((2, len(names), 3))
    th[1, names.index("upperarm_l"), 2] = -0.6
    XS = m.skin(th)
    return m.mesh, m.contact_faces, XS, m.scene.material.youngs


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="arm")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    import fcl  # noqa: F401  (fail early if missing)
    import ipctk
    mesh, pairs, XS, E = problem(a.scene)
    F = mesh.F
    h = mesh.mean_edge_length()
    S = ContactSurface(F, pairs)
    x = XS[0]
    radius = 0.5 * h
    res = {"surface_triangles_in_groups": int(sum(len(p) for pr in pairs for p in pr)),
           "group_vertices": int(len(S.vertices)), "radius_over_edge": 0.5}

    # near pairs
    t_ours, c = median_time(lambda: S.candidates(x, radius))
    ours = np.c_[c.v, c.f]
    t_fcl, fp = median_time(lambda: fcl_pairs(x, F, S.directed, radius))
    cm, cv, cf = ipctk_mesh(x, F, [g for pr in pairs for g in pr])
    res.update(pairs_ours=len(ours), pairs_ours_s=t_ours, pairs_fcl=len(fp), pairs_fcl_s=t_fcl,
               pairs_fcl_agree=_set(ours) == _set(fp))
    for name, bp in (("lbvh", ipctk.LBVH()), ("hashgrid", ipctk.HashGrid()), ("sweep_and_prune", ipctk.SweepAndPrune())):
        t, (ip, nfv, nee) = median_time(lambda: ipctk_pairs(x, F, S.directed, cm, cv, cf, radius, bp))
        t_build, _ = median_time(lambda: ipctk.Candidates().build(cm, x[cv], radius, bp))
        res.update({f"pairs_ipctk_{name}": len(ip), f"pairs_ipctk_{name}_s": t,
                    f"pairs_ipctk_{name}_build_only_s": t_build,
                    f"pairs_ipctk_{name}_agree": _set(ours) == _set(ip),
                    f"ipctk_{name}_raw_fv_candidates": nfv, f"ipctk_{name}_raw_ee_candidates": nee})

    # barrier energy + gradient + Hessian at the comparison d_hat
    kappa = barrier_stiffness(E * h * h, radius)
    B = BarrierContact(S, radius, kappa)
    xx = x.ravel()

    def ours_eval():
        B._cache = type(B._cache)()            # no reuse between runs: detection included
        return B.energy(xx), B.gradient(xx), B.hessian(xx)

    t_b, (e_o, g_o, H_o) = median_time(ours_eval)
    V = x[cv]
    bpot = ipctk.BarrierPotential(radius, kappa)

    def ipc_eval():
        col = ipctk.NormalCollisions()
        col.build(cm, V, radius, 0.0, ipctk.LBVH())
        return col, bpot(col, cm, V), bpot.gradient(col, cm, V), bpot.hessian(col, cm, V)

    t_i, (col, e_i, g_i, H_i) = median_time(ipc_eval)
    # the same restricted to cross-group pairs (patch filter: border vertices count as group A)
    patch = np.zeros(len(cv), np.int32)
    patch[np.isin(cv, np.unique(F[pairs[0][1]]))] = 1
    patch[np.isin(cv, np.unique(F[pairs[0][0]]))] = 0
    cm.can_collide = ipctk.make_vertex_patches_filter(patch)
    t_x, (colx, e_x, _, _) = median_time(ipc_eval)
    res.update(barrier_ipctk_cross_s=t_x, energy_ipctk_cross=e_x,
               ipctk_cross_collisions=dict(vv=len(colx.vv_collisions), ev=len(colx.ev_collisions),
                                           fv=len(colx.fv_collisions), ee=len(colx.ee_collisions)))
    res.update(barrier_ours_s=t_b, barrier_ipctk_s=t_i, energy_ours=e_o, energy_ipctk=e_i,
               ipctk_collisions=dict(vv=len(col.vv_collisions), ev=len(col.ev_collisions),
                                     fv=len(col.fv_collisions), ee=len(col.ee_collisions)),
               barrier_pairs_ours=int(B.stats(xx).pairs))

    # CCD from rest into the interpenetrating armpit pose
    dx = XS[1] - XS[0]
    t_c, a_o = median_time(lambda: S.max_step(x, dx))
    t_ci, a_i = median_time(lambda: ipctk.compute_collision_free_stepsize(cm, x[cv], XS[1][cv], 0.0, ipctk.LBVH()))
    # (cm carries the cross-group filter here: same pair set as ours plus edge-edge)
    res.update(ccd_ours=a_o, ccd_ours_s=t_c, ccd_ipctk=a_i, ccd_ipctk_s=t_ci)

    # penetration at the interpenetrating armpit pose
    xp = XS[1]
    t_p, (pv, pd) = median_time(lambda: S.penetration(xp, 3 * h))
    import fcl

    def fcl_tri_tri():
        req = fcl.CollisionRequest(num_max_contacts=100000, enable_contact=True)
        r = fcl.CollisionResult()
        fa, fb = pairs[0]
        fcl.collide(_bvh(xp, F[fa]), _bvh(xp, F[fb]), req, r)
        return len(r.contacts)

    t_pf, nf = median_time(fcl_tri_tri)
    t_has, has = median_time(lambda: ipctk.has_intersections(cm, xp[cv]))
    res.update(penetrating_vertices_ours=int(len(pv)), max_depth_over_edge_ours=float(pd.max(initial=0) / h),
               penetration_ours_s=t_p, fcl_intersecting_triangle_pairs=int(nf), penetration_fcl_s=t_pf,
               ipctk_has_intersections=bool(has), ipctk_has_intersections_s=t_has)

    rows = [
        ("near pairs < 0.5 edge: ours kd-tree", f"{res['pairs_ours']} pairs  {1e3 * t_ours:.1f} ms"),
        ("  python-fcl BVH (octahedra)", f"{res['pairs_fcl']} pairs  {1e3 * t_fcl:.1f} ms  "
                                        f"agree={res['pairs_fcl_agree']}  ratio {t_fcl / t_ours:.1f}x"),
    ] + [(f"  ipctk {n}", f"{res[f'pairs_ipctk_{n}']} pairs  {1e3 * res[f'pairs_ipctk_{n}_s']:.1f} ms "
                           f"(build alone {1e3 * res[f'pairs_ipctk_{n}_build_only_s']:.1f} ms, all-pairs: "
                           f"{res[f'ipctk_{n}_raw_fv_candidates']} fv + {res[f'ipctk_{n}_raw_ee_candidates']} ee)  "
                           f"agree={res[f'pairs_ipctk_{n}_agree']}  ratio {res[f'pairs_ipctk_{n}_s'] / t_ours:.1f}x")
         for n in ("lbvh", "hashgrid", "sweep_and_prune")] + [
        ("barrier E+g+H: ours", f"{1e3 * t_b:.1f} ms  E={e_o:.4g}  ({res['barrier_pairs_ours']} point-triangle pairs)"),
        ("  ipctk (build + E+g+H)", f"{1e3 * t_i:.1f} ms  E={e_i:.4g}  {res['ipctk_collisions']}  "
                                    f"ratio {t_i / t_b:.2f}x"),
        ("  ipctk, cross-group only (patch filter)", f"{1e3 * t_x:.1f} ms  E={e_x:.4g}  {res['ipctk_cross_collisions']}"),
        ("CCD step rest -> -0.6 rad: ours (ACCD)", f"alpha={a_o:.4f}  {1e3 * t_c:.1f} ms"),
        ("  ipctk compute_collision_free_stepsize", f"alpha={a_i:.4f}  {1e3 * t_ci:.1f} ms"),
        ("penetration at -0.6 rad: ours", f"{len(pv)} vertices, deepest {pd.max(initial=0) / h:.3f} edge, "
                                          f"{1e3 * t_p:.1f} ms"),
        ("  fcl tri-tri collide", f"{nf} intersecting triangle pairs (no depth), {1e3 * t_pf:.1f} ms"),
        ("  ipctk has_intersections", f"{has}, {1e3 * t_has:.1f} ms"),
    ]
    for k, v in rows:
        print(f"{k:42s} {v}")
    if a.json:
        print(json.dumps(res))
    return res


if __name__ == "__main__":
    main()
