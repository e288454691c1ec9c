"""Procedural meshes and reference problems for verification, CI and benchmarks.

``grid_tets`` is the one box-to-tet mesher: a tensor grid of nodes, each hex cell split into
the six positively oriented tets sharing its (0,0,0)-(1,1,1) diagonal (the Kuhn split:
conforming, exact for affine fields). ``box_mesh`` adds the outward boundary faces (the tet
faces on the box's sides) and puts the surface nodes first (``BoxMesh``: the arrays of the mesh
conventions of ``tetmesh.mesh``, which fem does not import; the boundary of any other tet mesh
is ``tetmesh.mesh.boundary_faces``).
The reference problems are small quasistatic solves with known behaviour:
used by the tests, ``python3 -m fem.convergence`` and the benchmarks.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .materials import InvertibleNeoHookean
from .potentials import Elastic, Sum, Traction

# six tets of the unit cube sharing the diagonal 0-6 (corner numbering: x fastest ring, then z)
_CUBE_TETS = np.array([[0, 1, 2, 6], [0, 2, 3, 6], [0, 3, 7, 6], [0, 7, 4, 6], [0, 4, 5, 6], [0, 5, 1, 6]])


def _box_faces(X: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(k, 3) outward boundary triangles of a grid of positively oriented tets filling a box:
    the tet faces lying in one of the box's six side planes (a face there has no tet beyond it;
    every boundary face of a box lies there), in tet-face order. Meshes of other shapes get
    their boundary from ``tetmesh.mesh.boundary_faces``."""
    faces = T[:, [[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]]].reshape(-1, 3)
    P = X[faces]                                              # (4m, 3 corners, 3 coords)
    on_side = ((P == X.min(axis=0)).all(axis=1) | (P == X.max(axis=0)).all(axis=1)).any(axis=1)
    return faces[on_side]


@dataclass(frozen=True, eq=False)
class BoxMesh:
    """X : (n, 3) float64 nodes; T : (m, 4) int64 positively oriented tets; F : (k, 3) int64
    outward boundary faces; the first ``n_surface`` nodes are the boundary nodes."""
    X: np.ndarray
    T: np.ndarray
    F: np.ndarray
    n_surface: int

    @property
    def n_nodes(self) -> int:
        return len(self.X)

    @property
    def n_tets(self) -> int:
        return len(self.T)


def grid_tets(axes, x_fastest: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Tets of the tensor grid of node coordinates ``axes = (xs, ys, zs)``, six a hex cell.

    x_fastest : node numbering with x fastest (else x slowest, numpy's C order of (x, y, z)).
    Returns X (N, 3) float64, N = len(xs) len(ys) len(zs), and T (6 cells, 4) int64 positively
    oriented, cells in C order of (x, y, z).
    """
    axes = [np.asarray(a, dtype=np.float64) for a in axes]
    shape = tuple(len(a) for a in axes)
    if len(axes) != 3 or min(shape) < 2:
        raise ValueError(f"axes must be three coordinate arrays of >= 2 nodes each, got lengths {shape}")
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)          # (nx, ny, nz, 3)
    if x_fastest:
        X = grid.transpose(2, 1, 0, 3).reshape(-1, 3)
        idx = np.arange(len(X)).reshape(shape[::-1]).transpose(2, 1, 0)
    else:
        X = grid.reshape(-1, 3)
        idx = np.arange(len(X)).reshape(shape)
    corners = np.stack([idx[:-1, :-1, :-1], idx[1:, :-1, :-1], idx[1:, 1:, :-1], idx[:-1, 1:, :-1],
                        idx[:-1, :-1, 1:], idx[1:, :-1, 1:], idx[1:, 1:, 1:], idx[:-1, 1:, 1:]], axis=-1)
    T = corners.reshape(-1, 8)[:, _CUBE_TETS].reshape(-1, 4).astype(np.int64)
    neg = np.linalg.det(X[T[:, 1:]] - X[T[:, :1]]) < 0
    T[neg] = T[neg][:, [0, 2, 1, 3]]
    return X, T


def box_mesh(cells=(4, 4, 4), size=(1.0, 1.0, 1.0), origin=(0.0, 0.0, 0.0),
             x_fastest: bool = False) -> BoxMesh:
    """Structured tet mesh of the box [origin, origin + size] with ``cells`` (nx, ny, nz) hex cells,
    boundary nodes first (in the grid numbering of ``grid_tets(axes, x_fastest)``)."""
    nx, ny, nz = (int(c) for c in cells)
    if min(nx, ny, nz) < 1:
        raise ValueError(f"cells must be >= 1 in every direction, got {cells}")
    X, T = grid_tets([np.linspace(o, o + s, n + 1) for o, s, n in zip(origin, size, (nx, ny, nz))], x_fastest)
    F = _box_faces(X, T)
    on_surface = np.zeros(len(X), dtype=bool)
    on_surface[F.ravel()] = True
    order = np.concatenate([np.flatnonzero(on_surface), np.flatnonzero(~on_surface)])
    new = np.empty(len(X), dtype=np.int64)
    new[order] = np.arange(len(X))
    return BoxMesh(X[order], new[T], new[F], int(on_surface.sum()))


@dataclass(frozen=True, eq=False)
class ReferenceProblem:
    """A quasistatic solve: minimise ``potential`` from ``x0`` with ``fixed`` dofs held.

    mesh : BoxMesh; potential : Sum; x0 : (3n,) start (fixed dofs at their targets);
    fixed : (3n,) bool; rest : (3n,) rest positions.
    """
    name: str
    mesh: BoxMesh
    potential: Sum
    x0: np.ndarray
    fixed: np.ndarray
    rest: np.ndarray


def _fixed_nodes(n_nodes, nodes) -> np.ndarray:
    fixed = np.zeros((n_nodes, 3), dtype=bool)
    fixed[nodes] = True
    return fixed.ravel()


def default_material() -> InvertibleNeoHookean:
    """E = 1, nu = 0.3 (NOTES §6 units) invertible neo-Hookean."""
    return InvertibleNeoHookean.from_youngs(1.0, 0.3)


def compressed_block(cells=(8, 4, 4), strain=0.3, material=None) -> ReferenceProblem:
    """2x1x1 block clamped at x = 0 and x = 2, the right face pushed in by ``strain`` x length.

    The interior starts at rest, so the elements next to the moved face start crushed."""
    mesh = box_mesh(cells, (2.0, 1.0, 1.0))
    X = mesh.X
    left, right = np.flatnonzero(X[:, 0] < 1e-9), np.flatnonzero(X[:, 0] > 2.0 - 1e-9)
    x0 = X.copy()
    x0[right, 0] -= 2.0 * strain
    pot = Sum([Elastic(X, mesh.T, material or default_material())])
    return ReferenceProblem("compressed_block", mesh, pot, x0.ravel(),
                            _fixed_nodes(len(X), np.concatenate([left, right])), X.ravel().copy())


def twisted_bar(cells=(12, 3, 3), angle=np.pi / 2, material=None) -> ReferenceProblem:
    """4x1x1 bar clamped at x = 0, the face at x = 4 rotated by ``angle`` about the bar axis."""
    mesh = box_mesh(cells, (4.0, 1.0, 1.0), origin=(0.0, -0.5, -0.5))
    X = mesh.X
    left, right = np.flatnonzero(X[:, 0] < 1e-9), np.flatnonzero(X[:, 0] > 4.0 - 1e-9)
    c, s = np.cos(angle), np.sin(angle)
    x0 = X.copy()
    y, z = X[right, 1], X[right, 2]
    x0[right, 1], x0[right, 2] = c * y - s * z, s * y + c * z
    pot = Sum([Elastic(X, mesh.T, material or default_material())])
    return ReferenceProblem("twisted_bar", mesh, pot, x0.ravel(),
                            _fixed_nodes(len(X), np.concatenate([left, right])), X.ravel().copy())


def inverted_start(cells=(4, 4, 4), mode="reflect", material=None) -> ReferenceProblem:
    """Unit cube with its bottom face z = 0 held at rest and every other node reflected
    through z = 0 (``mode='reflect'``: all elements inverted) or flattened onto it
    (``'collapse'``: all elements of zero volume). No load: the solution is the rest state."""
    mesh = box_mesh(cells)
    X = mesh.X
    bottom = np.flatnonzero(X[:, 2] < 1e-9)
    x0 = X.copy()
    if mode == "reflect":
        x0[:, 2] = -X[:, 2]
    elif mode == "collapse":
        x0[:, 2] = 0.0
    else:
        raise ValueError(f"mode must be 'reflect' or 'collapse', got {mode!r}")
    pot = Sum([Elastic(X, mesh.T, material or default_material())])
    return ReferenceProblem(f"inverted_start_{mode}", mesh, pot, x0.ravel(),
                            _fixed_nodes(len(X), bottom), X.ravel().copy())


def bending_bar(cells=(16, 4, 4), load=0.02, material=None) -> ReferenceProblem:
    """4x1x1 cantilever clamped at x = 0 with a downward dead traction ``load`` (x E) on its
    free end face x = 4: large-deflection bending."""
    mesh = box_mesh(cells, (4.0, 1.0, 1.0), origin=(0.0, -0.5, -0.5))
    X = mesh.X
    left = np.flatnonzero(X[:, 0] < 1e-9)
    end = mesh.F[(X[mesh.F][:, :, 0] > 4.0 - 1e-9).all(axis=1)]
    material = material or default_material()
    pot = Sum([Elastic(X, mesh.T, material), Traction(X, end, (0.0, 0.0, -load))])
    return ReferenceProblem("bending_bar", mesh, pot, X.ravel().copy(),
                            _fixed_nodes(len(X), left), X.ravel().copy())


def grid_bar(n: int = 3, h: float = 0.1):
    """A (n x 1 x 1)-cell bar of cube side h, 6n tets, nodes numbered x fastest: X (4(n+1), 3), T (6n, 4)."""
    return grid_tets((np.arange(n + 1) * h, np.array([0.0, h]), np.array([0.0, h])), x_fastest=True)
