"""UV displacement images (Jin et al. 2020; NOTES §3).

Rasterisation stores per pixel a triangle id and barycentric weights, so a
per-vertex field becomes an image by ``image(p) = Σ_k w_k d_{v_k}``; read-back
samples the image bilinearly at every UV entry and averages the copies a
vertex has on UV seams. Pixels no triangle covers take the triangle of the
nearest covered pixel with *extrapolated* barycentrics (linear extension), so
bilinear read-back at border vertices sees a smooth continuation instead of
zeros; far from the layout (> ``extrapolate`` px) the value is held constant.

Conventions (shared with ``torch.nn.functional.grid_sample(align_corners=False)``):
row i, column j has its centre at uv = ((j + 0.5) / R, (i + 0.5) / R).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage


@dataclass(frozen=True, eq=False)
class Rasterisation:
    """Per-pixel triangle and barycentric weights of a UV layout.

    tri : (R, R) int64 face index (every pixel, after filling)
    bary : (R, R, 3) float64 weights of the face's corners (sum 1; may be
        negative outside the layout, where they extrapolate)
    covered : (R, R) bool pixels whose centre lies in a UV triangle
    """
    resolution: int
    tri: np.ndarray
    bary: np.ndarray
    covered: np.ndarray


@dataclass(frozen=True, eq=False)
class UVSamples:
    """Where each vertex is read back: one point per distinct (vertex, UV entry)
    pair of the face corners, so a seam vertex has several.

    uv : (s, 2) float64 sample positions, vertex : (s,) int64 their vertices.
    """
    uv: np.ndarray
    vertex: np.ndarray


def uv_samples(F: np.ndarray, face_uv: np.ndarray, uv: np.ndarray, n: int | None = None) -> UVSamples:
    """Read-back points of a layout.

    F, face_uv : (k, 3) int64 corners (vertex, UV entry), uv : (u, 2).
    UV entries no face uses are ignored; one entry may serve several vertices
    (the pipeline gives untextured cap vertices their nearest textured uv).
    Raises if one of the n vertices has no UV at all.
    """
    F, face_uv = np.asarray(F, np.int64), np.asarray(face_uv, np.int64)
    if F.shape != face_uv.shape or F.ndim != 2 or F.shape[1] != 3:
        raise ValueError(f"F {F.shape} and face_uv {face_uv.shape} must both be (k, 3)")
    n = int(F.max()) + 1 if n is None else int(n)
    pairs = np.unique(np.stack([F.ravel(), face_uv.ravel()], 1), axis=0)
    missing = np.setdiff1d(np.arange(n), pairs[:, 0])
    if len(missing):
        raise ValueError(f"{len(missing)} vertices (e.g. {missing[:5].tolist()}) are in no face and have no UV; "
                         f"drop them from the surface or give them a face")
    return UVSamples(np.asarray(uv, np.float64)[pairs[:, 1]], pairs[:, 0])


def _pixel_coords(uv: np.ndarray, R: int) -> np.ndarray:
    """UV in [0, 1]² -> continuous pixel coordinates (x = column, y = row)."""
    return np.asarray(uv, np.float64) * R - 0.5


def _barycentric(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Barycentric weights (..., 3) of points p (..., 2) in triangles a, b, c (..., 2)."""
    v0, v1, v2 = b - a, c - a, p - a
    den = v0[..., 0] * v1[..., 1] - v1[..., 0] * v0[..., 1]
    den = np.where(np.abs(den) < 1e-300, np.nan, den)
    l1 = (v2[..., 0] * v1[..., 1] - v1[..., 0] * v2[..., 1]) / den
    l2 = (v0[..., 0] * v2[..., 1] - v2[..., 0] * v0[..., 1]) / den
    return np.stack([1.0 - l1 - l2, l1, l2], axis=-1)


def rasterise(uv: np.ndarray, face_uv: np.ndarray, resolution: int, extrapolate: float = 2.0,
              faces: np.ndarray | None = None, budget: int = 2_000_000) -> Rasterisation:
    """Rasterise a UV layout into an R x R image of triangle ids and weights.

    uv : (u, 2) float in [0, 1]², face_uv : (k, 3) int64; ``faces`` : optional
    (f,) indices of the faces to draw (e.g. leave out untextured cap faces).
    Triangles are binned by bounding-box size (powers of two) and each bin is
    processed in chunks of at most ``budget`` candidate pixels, vectorised.
    Zero-area UV triangles cover nothing.
    """
    R = int(resolution)
    P = _pixel_coords(uv, R)[np.asarray(face_uv, np.int64)]        # (k, 3, 2)
    lo = np.clip(np.ceil(P.min(1) - 1e-9), 0, R - 1).astype(np.int64)
    hi = np.clip(np.floor(P.max(1) + 1e-9), 0, R - 1).astype(np.int64)
    ext = hi - lo + 1                                               # (k, 2) bbox size in px
    empty = np.any(P.max(1) < -1e-9, 1) | np.any(P.min(1) > R - 1 + 1e-9, 1)
    if faces is not None:
        empty |= ~np.isin(np.arange(len(P)), faces)
    tri = np.full((R, R), -1, np.int64)
    bary = np.zeros((R, R, 3))
    bins = np.ceil(np.log2(np.maximum(ext, 1))).astype(np.int64)
    keys = bins[:, 0] * 64 + bins[:, 1]
    for key in np.unique(keys[~empty]):
        ids = np.flatnonzero((keys == key) & ~empty)
        wx, wy = 2 ** (key // 64), 2 ** (key % 64)
        oy, ox = np.meshgrid(np.arange(wy), np.arange(wx), indexing="ij")
        step = max(1, budget // (wx * wy))
        for s in range(0, len(ids), step):
            t = ids[s:s + step]
            px = lo[t, 0, None, None] + ox                          # (c, wy, wx)
            py = lo[t, 1, None, None] + oy
            ok = (px <= hi[t, 0, None, None]) & (py <= hi[t, 1, None, None])
            q = np.stack([px, py], -1).astype(np.float64)
            w = _barycentric(q, *(P[t, i, None, None, :] for i in range(3)))
            ok &= np.all(w >= -1e-9, axis=-1)
            c, yy, xx = np.nonzero(ok)
            tri[py[c, yy, xx], px[c, yy, xx]] = t[c]
            bary[py[c, yy, xx], px[c, yy, xx]] = w[c, yy, xx]
    covered = tri >= 0
    if not covered.any():
        raise ValueError("no pixel centre falls inside any UV triangle: check uv is in [0, 1]² "
                         "or raise the resolution")
    _fill(tri, bary, covered, P, extrapolate)
    return Rasterisation(R, tri, bary, covered)


def _fill(tri, bary, covered, P, extrapolate: float) -> None:
    """Give uncovered pixels the nearest covered pixel's triangle (in place)."""
    dist, (iy, ix) = ndimage.distance_transform_edt(~covered, return_indices=True)
    hole = ~covered
    near_tri = tri[iy[hole], ix[hole]]
    tri[hole] = near_tri
    yy, xx = np.nonzero(hole)
    q = np.stack([xx, yy], -1).astype(np.float64)
    w = _barycentric(q, P[near_tri, 0], P[near_tri, 1], P[near_tri, 2])
    far = dist[hole] > extrapolate
    w[far] = bary[iy[hole][far], ix[hole][far]]
    bary[hole] = w


def image(raster: Rasterisation, F: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Displacement image of a per-vertex field.

    F : (k, 3) int64 vertex triangles (same faces as face_uv), values : (n, C)
    -> (R, R, C): image(p) = Σ_k bary_k(p) values[F[tri(p), k]].
    """
    corners = np.asarray(values)[np.asarray(F)[raster.tri]]         # (R, R, 3, C)
    return np.einsum("ijk,ijkc->ijc", raster.bary, corners)


def sample(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples of an image at UV points (border clamping, like grid_sample).

    img : (R, R, C), uv : (u, 2) -> (u, C)
    """
    R = img.shape[0]
    p = np.clip(_pixel_coords(uv, R), 0.0, R - 1.0)
    j0 = np.clip(np.floor(p).astype(np.int64), 0, R - 2)
    f = p - j0
    fx, fy = f[:, 0:1], f[:, 1:2]
    x0, y0 = j0[:, 0], j0[:, 1]
    return ((1 - fy) * ((1 - fx) * img[y0, x0] + fx * img[y0, x0 + 1])
            + fy * ((1 - fx) * img[y0 + 1, x0] + fx * img[y0 + 1, x0 + 1]))


def vertex_average(samples: np.ndarray, uv_vertex: np.ndarray, n: int) -> np.ndarray:
    """Per-vertex mean of the UV copies: samples (s, C), uv_vertex (s,) -> (n, C)."""
    out = np.zeros((n,) + samples.shape[1:])
    np.add.at(out, uv_vertex, samples)
    count = np.bincount(uv_vertex, minlength=n).astype(np.float64)
    if np.any(count == 0):
        raise ValueError(f"{int((count == 0).sum())} vertices have no UV entry; every vertex needs one")
    return out / count.reshape((-1,) + (1,) * (samples.ndim - 1))


def readback(img: np.ndarray, points: UVSamples, n: int) -> np.ndarray:
    """Per-vertex field read back from an image: (R, R, C) -> (n, C)."""
    return vertex_average(sample(img, points.uv), points.vertex, n)
