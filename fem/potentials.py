"""Potentials: scalar functions of the node-major flattened positions x (3n,).

Each potential has the triad ``energy(x) -> float``, ``gradient(x) -> (3n,)``,
``hessian(x) -> (3n, 3n) csr`` (symmetric, PSD-projected where applicable), and
optionally ``max_step(x, dx) -> float in (0, 1]`` (largest safe step fraction,
e.g. contact CCD). A quasistatic solve minimises ``Sum([Elastic, PinSprings,
Gravity, ...])``; a backward-Euler step adds an inertia term to the same sum.
"""
from __future__ import annotations

from typing import Protocol, Sequence, runtime_checkable

import numba
import numpy as np
import scipy.sparse as sp

from .assembly import pattern
from .elements import assembled_forces, deformation_gradients, rest_elements
from .materials import stiffness


@runtime_checkable
class Potential(Protocol):
    def energy(self, x: np.ndarray) -> float: ...
    def gradient(self, x: np.ndarray) -> np.ndarray: ...
    def hessian(self, x: np.ndarray) -> sp.csr_matrix: ...


def _positions(x: np.ndarray, n_nodes: int) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.shape != (3 * n_nodes,):
        raise ValueError(f"x must be (3n,) = ({3 * n_nodes},) node-major positions, got {x.shape}")
    return x


class Sum:
    """Sum of potentials; itself a potential. ``max_step`` is the min over members that define it."""

    def __init__(self, terms: Sequence[Potential]):
        terms = list(terms)
        if not terms:
            raise ValueError("Sum needs at least one potential")
        for t in terms:
            if not all(hasattr(t, k) for k in ("energy", "gradient", "hessian")):
                raise TypeError(f"{type(t).__name__} is not a Potential (needs energy/gradient/hessian)")
        self.terms = terms

    def energy(self, x):
        return float(sum(t.energy(x) for t in self.terms))

    def gradient(self, x):
        g = self.terms[0].gradient(x).copy()
        for t in self.terms[1:]:
            g += t.gradient(x)
        return g

    def hessian(self, x, project: bool = True):
        """Sum of member Hessians; ``project=False`` asks members with an exact one for it."""
        H = None
        for t in self.terms:
            Ht = t.hessian(x, project=False) if (not project and getattr(t, "has_exact_hessian", False)) \
                else t.hessian(x)
            H = Ht if H is None else H + Ht
        return H.tocsr()

    @property
    def has_exact_hessian(self) -> bool:
        return any(getattr(t, "has_exact_hessian", False) for t in self.terms)

    def max_step(self, x, dx):
        steps = [t.max_step(x, dx) for t in self.terms if hasattr(t, "max_step")]
        return float(min(steps)) if steps else 1.0

    @property
    def force_scale(self) -> float:
        """Largest characteristic nodal force of the members (N), for scaled residuals."""
        return max((float(getattr(t, "force_scale", 0.0)) for t in self.terms), default=0.0)

    @property
    def anchors(self) -> bool:
        """True when some member removes every rigid mode by itself (e.g. an inertia term)."""
        return any(getattr(t, "anchors", False) for t in self.terms)

    @property
    def anchor_nodes(self) -> np.ndarray:
        """(k,) nodes tied to the world by members (pin springs)."""
        parts = [np.asarray(t.anchor_nodes, dtype=np.int64) for t in self.terms if hasattr(t, "anchor_nodes")]
        return np.unique(np.concatenate(parts)) if parts else np.zeros(0, dtype=np.int64)


PARALLEL_MIN_TETS = 512     # fused threaded kernel from here: below it thread start-up outweighs the split


class Elastic:
    """Hyperelastic energy sum_e V_e Psi(F_e) over P1 tets.

    Parameters
    ----------
    X : (n, 3) float64 rest positions.
    T : (m, 4) int tets, positively oriented.
    material : NeoHookean | InvertibleNeoHookean (anything with the F-level triad).
    project : bool, PSD-project the element stiffness (Newton needs it; False for FD checks).
    """

    anchors = False

    def __init__(self, X: np.ndarray, T: np.ndarray, material, project: bool = True):
        self.elements = rest_elements(X, T)
        self.material = material
        self.project = project
        self.n_nodes = self.elements.n_nodes
        self.pattern = pattern(self.elements.T, self.n_nodes)
        # characteristic nodal force: modulus x (element size)^2, i.e. a unit strain on one element
        self.force_scale = float(material.stiffness_scale * np.mean(self.elements.volumes) ** (2.0 / 3.0))

    def deformation_gradients(self, x):
        return deformation_gradients(self.elements, _positions(x, self.n_nodes))

    def energy(self, x):
        F = self.deformation_gradients(x)
        return float(self.elements.volumes @ self.material.energy(F))

    def element_energies(self, x):
        """(m,) V_e Psi(F_e)."""
        return self.elements.volumes * self.material.energy(self.deformation_gradients(x))

    def gradient(self, x):
        P = self.material.gradient(self.deformation_gradients(x))
        return assembled_forces(self.elements, P)

    has_exact_hessian = True

    def hessian(self, x, project: bool | None = None):
        """(3n, 3n) CSR stiffness; PSD-projected per element unless ``project`` (default
        ``self.project``) is False."""
        F = self.deformation_gradients(x)
        e = self.elements
        project = self.project if project is None else project
        mu, h1, h2 = self.material.stiffness_parameters(F)
        pat = self.pattern
        args = (F, e.gradients, e.volumes, mu, h1, h2, bool(project), e.T, pat.indptr, pat.block_slot, pat.nnz)
        threads = numba.get_num_threads()
        if threads == 1 or e.n_tets < PARALLEL_MIN_TETS:
            return pat.matrix(stiffness.assemble_hessian(*args))
        return pat.matrix(stiffness.assemble_hessian_threads(*args, threads))


def _diagonal(values: np.ndarray, n_dofs: int) -> sp.csr_matrix:
    return sp.csr_matrix((values, np.arange(n_dofs), np.arange(n_dofs + 1)), shape=(n_dofs, n_dofs))


class PinSprings:
    """Zero-restlength penalty springs k/2 |x_i - t_i|^2 from ``nodes`` to ``targets``.

    Parameters
    ----------
    nodes : (p,) int node indices.
    targets : (p, 3) float64 target positions (e.g. skinned positions); settable.
    stiffness : float or (p,) spring constants (N/m), > 0.
    n_nodes : int, optional; number of mesh nodes (else taken from len(x) // 3).
    """

    anchors = False          # ties only its nodes: the rigid-mode check uses anchor_nodes
    force_scale = 0.0

    def __init__(self, nodes, targets, stiffness, n_nodes: int | None = None):
        nodes = np.asarray(nodes, dtype=np.int64).ravel()
        if nodes.size == 0:
            raise ValueError("PinSprings needs at least one node")
        if nodes.min() < 0 or (n_nodes is not None and nodes.max() >= n_nodes):
            raise ValueError(f"pin nodes outside [0, {n_nodes})")
        if len(np.unique(nodes)) != len(nodes):
            raise ValueError("pin nodes must be unique (merge duplicate springs into one stiffness)")
        k = np.broadcast_to(np.asarray(stiffness, dtype=np.float64), nodes.shape).copy()
        if not (np.isfinite(k).all() and (k > 0).all()):
            raise ValueError("pin stiffness must be finite and > 0")
        self.nodes, self.k, self.n_nodes = nodes, k, n_nodes
        self.anchor_nodes = nodes
        self._dofs = (3 * nodes[:, None] + np.arange(3)).ravel()
        self._H = {}
        self.targets = targets

    @property
    def targets(self) -> np.ndarray:
        return self._targets

    @targets.setter
    def targets(self, t):
        t = np.array(t, dtype=np.float64)
        if t.shape != (len(self.nodes), 3):
            raise ValueError(f"targets must be (p, 3) = ({len(self.nodes)}, 3), got {t.shape}")
        if not np.isfinite(t).all():
            bad = np.flatnonzero(~np.isfinite(t).all(axis=1))
            raise ValueError(f"{bad.size} pin target(s) are NaN/inf (first rows {bad[:5].tolist()}); "
                             f"fix the skinning/pose that produced them")
        self._targets = t

    def with_targets(self, targets) -> "PinSprings":
        """A copy sharing nodes and stiffness, with new ``targets`` (p, 3)."""
        new = object.__new__(PinSprings)
        new.__dict__.update(self.__dict__)
        new.targets = targets
        return new

    def _points(self, x):
        x = np.asarray(x, dtype=np.float64)
        n = self.n_nodes if self.n_nodes is not None else len(x) // 3
        x = _positions(x, n)
        if self.nodes.max() >= n:
            raise ValueError(f"pin node {self.nodes.max()} outside a mesh of {n} nodes")
        return x.reshape(-1, 3)

    def energy(self, x):
        r = self._points(x)[self.nodes] - self._targets
        return float(0.5 * np.einsum("p,pi,pi->", self.k, r, r))

    def gradient(self, x):
        p = self._points(x)
        g = np.zeros(p.size)
        g[self._dofs] = (self.k[:, None] * (p[self.nodes] - self._targets)).ravel()
        return g

    def hessian(self, x):
        n_dofs = self._points(x).size
        if n_dofs not in self._H:
            diag = np.zeros(n_dofs)
            diag[self._dofs] = np.repeat(self.k, 3)
            self._H[n_dofs] = _diagonal(diag, n_dofs)
        return self._H[n_dofs].copy()


class _ConstantForce:
    """Energy -f.x of a dead load f (3n,)."""

    anchors = False
    force_scale = 0.0

    def __init__(self, f: np.ndarray):
        self.f = f
        self._H = sp.csr_matrix((len(f), len(f)))

    def energy(self, x):
        return float(-self.f @ _positions(x, len(self.f) // 3))

    def gradient(self, x):
        _positions(x, len(self.f) // 3)
        return -self.f.copy()

    def hessian(self, x):
        return self._H.copy()


class Gravity(_ConstantForce):
    """Gravity on lumped nodal masses: energy -sum_i m_i g.x_i.

    Parameters
    ----------
    masses : (n,) float64 nodal masses (kg).
    g : (3,) gravitational acceleration (m/s^2).
    """

    def __init__(self, masses, g):
        masses = np.asarray(masses, dtype=np.float64).ravel()
        g = np.asarray(g, dtype=np.float64).reshape(3)
        if not (np.isfinite(masses).all() and (masses >= 0).all()):
            raise ValueError("masses must be finite and >= 0")
        if not np.isfinite(g).all():
            raise ValueError("g must be finite")
        super().__init__((masses[:, None] * g).ravel())


class Traction(_ConstantForce):
    """Dead surface traction ``traction`` (3,) (Pa, per rest area) on triangles ``faces`` (f, 3).

    Each face gives a third of traction * area to each of its corners.
    """

    def __init__(self, X, faces, traction):
        X = np.asarray(X, dtype=np.float64)
        faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        t = np.asarray(traction, dtype=np.float64).reshape(3)
        if not np.isfinite(t).all():
            raise ValueError("traction must be finite")
        if faces.size and (faces.min() < 0 or faces.max() >= len(X)):
            raise ValueError(f"faces index nodes outside [0, {len(X)})")
        area = 0.5 * np.linalg.norm(np.cross(X[faces[:, 1]] - X[faces[:, 0]], X[faces[:, 2]] - X[faces[:, 0]]), axis=1)
        f = np.zeros((len(X), 3))
        np.add.at(f, faces.ravel(), np.repeat(area / 3.0, 3)[:, None] * t)
        super().__init__(f.ravel())


def lumped_masses(X: np.ndarray, T: np.ndarray, density: float) -> np.ndarray:
    """(n,) lumped nodal masses: a quarter of each tet's mass to each corner."""
    e = rest_elements(X, T)
    return np.bincount(e.T.ravel(), weights=np.repeat(density * e.volumes / 4.0, 4), minlength=len(X))
