"""Regions composed onto the whole character surface.

Each simulated region holds some of the character's vertices (its surface rows
with a ``source``). A region's weight on a vertex rises smoothly from 0 at the
region's caps to 1 at ``width`` metres from them, measured along the region
surface (shortest paths over its edges). A character vertex moves by the
weighted mean of the displacements (from skinning) of the regions holding it,
and by nothing where no region holds it. The result is continuous: a region's
weight and its displacement both vanish at its caps (caps follow skinning), and
inside one region, away from any other, the vertex takes that region's solved
position exactly.

>>> import numpy as np
>>> c = Composition(4, (np.array([0, 1]),), (np.array([2, 3]),), (np.array([1.0, 0.5]),), ("a",))
>>> c.compose(np.zeros((4, 3)), [np.ones((2, 3))])[:, 0].tolist()
[0.0, 0.0, 1.0, 1.0]
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra


def cap_distance(V: np.ndarray, F: np.ndarray, cap: np.ndarray, limit: float = np.inf) -> np.ndarray:
    """(n,) shortest distance along the edges of the surface ``(V, F)`` from its ``cap``
    vertices (inf beyond ``limit``, or everywhere when there is no cap)."""
    V, F = np.asarray(V, np.float64), np.asarray(F, np.int64)
    n = len(V)
    src = np.flatnonzero(cap)
    if len(src) == 0:
        return np.full(n, np.inf)
    E = np.unique(np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
    w = np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1)
    # a virtual source joined to every cap vertex at zero length: one single-source run
    G = sp.coo_matrix((np.r_[w, np.full(len(src), 1e-300)],
                       (np.r_[E[:, 0], np.full(len(src), n)], np.r_[E[:, 1], src])), shape=(n + 1, n + 1))
    d = dijkstra(G.tocsr(), directed=False, indices=n, limit=limit)
    return d[:n]


def blend_weight(distance: np.ndarray, width: float) -> np.ndarray:
    """C1 ramp of ``distance`` from 0 (at a cap) to 1 (``width`` and beyond): 3t² − 2t³."""
    t = np.clip(np.asarray(distance, np.float64) / width, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


@dataclass(frozen=True, eq=False)
class Composition:
    """How region surfaces map onto the ``n`` character vertices.

    rows[r] : (k,) rows of region r's surface that are character vertices;
    target[r] : (k,) the character vertex of each row; weight[r] : (k,) its blend weight;
    names[r] : region r's name.
    """
    n: int
    rows: tuple
    target: tuple
    weight: tuple
    names: tuple

    @classmethod
    def of(cls, n_vertices: int, regions, width: float) -> "Composition":
        """From ``regions``: (name, V, F, source, cap) of each region surface."""
        rows, target, weight, names = [], [], [], []
        for name, V, F, source, cap in regions:
            source = np.asarray(source, np.int64)
            keep = np.flatnonzero(source >= 0)
            if len(np.unique(source[keep])) != len(keep):
                raise ValueError(f"region '{name}': a character vertex appears twice on its surface")
            d = cap_distance(V, F, cap, limit=width)
            rows.append(keep)
            target.append(source[keep])
            weight.append(blend_weight(d[keep], width))
            names.append(name)
        return cls(int(n_vertices), tuple(rows), tuple(target), tuple(weight), tuple(names))

    def total_weight(self) -> np.ndarray:
        """(n,) summed region weight of each character vertex (0: follows skinning)."""
        s = np.zeros(self.n)
        for t, w in zip(self.target, self.weight):
            s[t] += w
        return s

    @property
    def simulated(self) -> np.ndarray:
        """(n,) bool: vertices some region moves (positive total weight)."""
        return self.total_weight() > 0

    def compose(self, base: np.ndarray, displacements) -> np.ndarray:
        """Character positions: ``base (..., n, 3)`` (skinned) plus the weighted mean of the
        regions' ``displacements[r] (..., n_surface_r, 3)`` (solved minus skinned, region rows)."""
        base = np.asarray(base, np.float64)
        num = np.zeros(base.shape)
        den = np.zeros(self.n)
        for rows, t, w, u in zip(self.rows, self.target, self.weight, displacements):
            num[..., t, :] += w[:, None] * np.asarray(u)[..., rows, :]   # a target appears once per region
            den[t] += w
        on = den > 0
        out = base.copy()
        out[..., on, :] += num[..., on, :] / den[on, None]
        return out

    def overlap(self, displacements) -> tuple[float, str]:
        """Largest disagreement (m) of two regions' displacements on vertices both weigh,
        and which two; (0.0, "") when no two regions share a weighted vertex."""
        worst, which = -1.0, ""
        for a in range(len(self.names)):
            for b in range(a + 1, len(self.names)):
                ta, tb = self.target[a], self.target[b]
                common, ia, ib = np.intersect1d(ta, tb, assume_unique=True, return_indices=True)
                both = (self.weight[a][ia] > 0) & (self.weight[b][ib] > 0)
                if not both.any():
                    continue
                ua = np.asarray(displacements[a])[..., self.rows[a][ia[both]], :]
                ub = np.asarray(displacements[b])[..., self.rows[b][ib[both]], :]
                d = float(np.linalg.norm(ua - ub, axis=-1).max())
                if d > worst:
                    worst, which = d, f"{self.names[a]} / {self.names[b]}"
        return max(worst, 0.0), which
