"""The ``/surface`` group every published file carries: faces, source vertices, uv."""
from __future__ import annotations

import numpy as np


def surface(model) -> dict:
    """/surface group: F, source, uv, face_uv of the region surface.

    A mesh face whose three vertices come from one character triangle takes
    that triangle's uv corners (seams stay split); cap faces, which have no
    texture, take the uv of the nearest textured surface vertex.
    """
    n = model.mesh.n_surface
    F = np.asarray(model.mesh.F, np.int64)
    src = np.asarray(model.surface_source, np.int64)
    ch = model.character
    cF, cuv, cfuv = np.asarray(ch.F), np.asarray(ch.uv, np.float64), np.asarray(ch.face_uv)
    # character triangle -> uv corners, keyed by its sorted vertex triple
    Fs = src[F]
    face_uv = np.full(F.shape, -1, np.int64)
    ok = (Fs >= 0).all(axis=1)
    order_c = np.argsort(cF, axis=1)
    key_c = np.take_along_axis(cF, order_c, 1)
    uv_sorted = np.take_along_axis(cfuv, order_c, 1)
    nv = len(ch.V) + 1
    code_c = (key_c[:, 0] * nv + key_c[:, 1]) * nv + key_c[:, 2]
    order_m = np.argsort(Fs[ok], axis=1)
    key_m = np.take_along_axis(Fs[ok], order_m, 1)
    code_m = (key_m[:, 0] * nv + key_m[:, 1]) * nv + key_m[:, 2]
    srt = np.argsort(code_c)
    pos = np.clip(np.searchsorted(code_c[srt], code_m), 0, len(code_c) - 1)
    hit = code_c[srt][pos] == code_m
    rows = np.flatnonzero(ok)[hit]
    uv_m = uv_sorted[srt][pos[hit]]
    inv = np.argsort(order_m[hit], axis=1)
    face_uv[rows] = np.take_along_axis(uv_m, inv, 1)
    # per-vertex fallback: first uv of each source vertex, caps -> nearest textured vertex
    vert_uv = np.full(len(ch.V), -1, np.int64)
    vert_uv[cF.ravel()[::-1]] = cfuv.ravel()[::-1]
    node_uv = np.where(src >= 0, vert_uv[np.maximum(src, 0)], -1)
    tex = np.flatnonzero(node_uv >= 0)
    if len(tex) and np.any(node_uv < 0):
        from scipy.spatial import cKDTree
        miss = np.flatnonzero(node_uv < 0)
        _, j = cKDTree(model.mesh.X[tex]).query(model.mesh.X[miss])
        node_uv[miss] = node_uv[tex[j]]
    rest = face_uv < 0
    face_uv[rest] = node_uv[F[rest]]
    if np.any(face_uv < 0):   # no texture at all (never for the shipped characters)
        cuv = np.vstack([cuv, [[0.0, 0.0]]])
        face_uv[face_uv < 0] = len(cuv) - 1
    return {"F": (F, np.int64), "source": (src[:n], np.int64), "uv": (cuv, np.float64),
            "face_uv": (face_uv, np.int64)}
