"""TetGen (Debian CLI, 1.5) wrapper: closed triangle surface → tet mesh.

The surface is preserved (``-Y``): the first ``n`` output nodes are the input
vertices in order and the boundary faces are the input faces, so surface
arrays (weights, UVs, contact sets) index the mesh directly.

TetGen traps (NOTES §8): it reads ASCII only; on any error it aborts with exit
134 and, with block-buffered stdout, loses its own message — so it runs under
``stdbuf -o0`` and its captured output travels in the exception. ``-Q`` is never
passed because it also silences the error text; ``quiet`` only stops echoing.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tetmesh.mesh import TetMesh, boundary_faces, face_keys

#: binary looked up on PATH (tests monkeypatch it to simulate a missing install)
TETGEN = "tetgen"
INSTALL_HINT = "install it with `apt-get install tetgen` (Debian/Ubuntu) or `make install`"
class TetgenError(RuntimeError):
    """TetGen failed. ``returncode`` (None if it never ran), ``message`` (its own
    output, stdout+stderr) and ``command`` (the argv list) say how."""

    def __init__(self, summary: str, returncode=None, message: str = "", command=()):
        self.returncode = returncode
        self.message = message
        self.command = list(command)
        text = summary
        if command:
            text += f"\ncommand: {' '.join(map(str, command))} (exit {returncode})"
        if message:
            tail = "\n".join(message.strip().splitlines()[-25:])
            text += f"\ntetgen said:\n{tail}"
        super().__init__(text)


class SelfIntersectionError(TetgenError):
    """The input surface intersects itself; ``faces`` are the offending input
    face indices (``tetgen -d``)."""

    def __init__(self, faces, returncode=None, message: str = "", command=()):
        self.faces = np.asarray(faces, dtype=np.int64)
        shown = ", ".join(map(str, self.faces[:20])) + (" ..." if len(self.faces) > 20 else "")
        super().__init__(
            f"the surface intersects itself: {len(self.faces)} faces cross others "
            f"(faces {shown}); separate or remesh the overlapping parts before meshing",
            returncode, message, command)


class SurfaceError(ValueError):
    """The input surface cannot be meshed (not closed, duplicated or unused vertices)."""


@dataclass(frozen=True)
class TetgenSettings:
    """TetGen controls.

    max_volume : ``-a`` volume bound per tet (m^3); 0 = no bound.
    radius_edge, min_dihedral : ``-q{radius_edge}/{min_dihedral}`` quality bound
        (circumradius / shortest edge, degrees).
    check_intersections : run ``tetgen -d`` first and raise ``SelfIntersectionError``.
    quiet : do not echo TetGen's output (it is always captured for errors).
    """
    max_volume: float = 0.0
    radius_edge: float = 1.5
    min_dihedral: float = 10.0
    check_intersections: bool = True
    quiet: bool = True

    def switches(self) -> str:
        if self.radius_edge < 1.0:
            raise ValueError(f"radius_edge={self.radius_edge} < 1: tetgen -q needs >= 1.0 "
                             "(1.5-2.0 is usual)")
        if not 0.0 <= self.min_dihedral < 30.0:
            raise ValueError(f"min_dihedral={self.min_dihedral} must be in [0, 30) degrees")
        if self.max_volume < 0:
            raise ValueError(f"max_volume={self.max_volume} must be >= 0 (0 disables the bound)")
        # -F: no .face/.edge output (F is derived from the tets; TetGen writes less)
        s = f"-pYzFq{self.radius_edge:g}/{self.min_dihedral:g}"
        if self.max_volume > 0:
            s += f"a{self.max_volume:.6g}"
        return s


def tetgen_binary() -> str:
    """Absolute path of the TetGen executable, or a ``TetgenError`` saying how to install it."""
    path = shutil.which(TETGEN)
    if path is None:
        raise TetgenError(f"the TetGen binary '{TETGEN}' is not on PATH; {INSTALL_HINT}")
    return path


def open_edges(F: np.ndarray) -> tuple[int, int]:
    """(boundary edges used by one face, non-manifold edges used by > 2 faces)."""
    e = np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return int((counts == 1).sum()), int((counts > 2).sum())


def checked_surface(V, F) -> tuple[np.ndarray, np.ndarray]:
    """Validate a closed triangle surface; ``SurfaceError`` names the defect and the fix.

    Parameters
    ----------
    V : (n, 3) float vertices; F : (k, 3) int faces.
    """
    import trimesh
    V = np.ascontiguousarray(V, dtype=np.float64)
    F = np.ascontiguousarray(F, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or len(V) < 4:
        raise SurfaceError(f"V must be (n >= 4, 3) vertices, got {V.shape}")
    if F.ndim != 2 or F.shape[1] != 3 or len(F) < 4:
        raise SurfaceError(f"F must be (k >= 4, 3) triangles, got {F.shape}")
    if not np.all(np.isfinite(V)):
        raise SurfaceError("V has non-finite coordinates; fix the surface before meshing")
    if F.min() < 0 or F.max() >= len(V):
        raise SurfaceError(f"F indexes vertices outside [0, {len(V)})")
    unused = len(V) - len(np.unique(F))
    if unused:
        raise SurfaceError(f"{unused} vertices are used by no face; drop them (they would become "
                           "interior points and break the surface-first node order)")
    if len(np.unique(V, axis=0)) != len(V):
        raise SurfaceError("V has duplicated vertex positions; merge them "
                           "(trimesh merge_vertices) so the surface is closed")
    if np.any(np.sort(F, axis=1)[:, 1:] == np.sort(F, axis=1)[:, :-1]):
        raise SurfaceError("F has degenerate faces repeating a vertex; remove them")
    if not trimesh.Trimesh(V, F, process=False).is_watertight:
        n_open, n_nm = open_edges(F)
        raise SurfaceError(f"the surface is not watertight: {n_open} open edges and {n_nm} "
                           "non-manifold edges; close the holes (cap cuts, "
                           "trimesh fill_holes) before meshing")
    return V, F


def write_smesh(path: Path, V: np.ndarray, F: np.ndarray) -> None:
    """ASCII ``.smesh`` (nodes + triangle facets, zero-based, no holes/regions)."""
    # repr() is the shortest exact round trip of a float64: -Y then gives V back bit for bit
    nodes = "\n".join(f"{i} {x!r} {y!r} {z!r}" for i, (x, y, z) in enumerate(V.tolist()))
    facets = "\n".join(f"3 {a} {b} {c}" for a, b, c in F.tolist())
    path.write_text(f"{len(V)} 3 0 0\n{nodes}\n{len(F)} 0\n{facets}\n0\n0\n")


def _table(path: Path) -> tuple[list[int], np.ndarray]:
    """Header ints and the numeric body of a TetGen ``.node``/``.ele``/``.face`` file
    (TetGen writes comments only after the data, and no other ``#``)."""
    text = path.read_text()
    cut = text.find("#")
    first, _, rest = (text if cut < 0 else text[:cut]).lstrip().partition("\n")
    return [int(x) for x in first.split()], np.fromstring(rest, dtype=np.float64, sep=" ")


def read_node(path: Path) -> np.ndarray:
    """(n, 3) float64 nodes of a TetGen ``.node`` file."""
    (n, dim, nattr, nbound), body = _table(path)
    return body.reshape(n, 1 + dim + nattr + nbound)[:, 1:4].copy()


def read_ele(path: Path) -> np.ndarray:
    """(m, 4) int64 tets of a TetGen ``.ele`` file (zero-based, as written with ``-z``)."""
    (m, npt, nattr), body = _table(path)
    return body.reshape(m, 1 + npt + nattr)[:, 1:5].astype(np.int64)


def _run(args: list[str], cwd: Path, quiet: bool) -> subprocess.CompletedProcess:
    stdbuf = shutil.which("stdbuf")
    cmd = ([stdbuf, "-o0", "-e0"] if stdbuf else []) + args
    p = subprocess.run(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    if not quiet:
        print(p.stdout, end="")
    if p.returncode != 0:
        raise TetgenError(f"tetgen failed (exit {p.returncode}"
                          + (", an abort: its message is below" if p.returncode in (134, -6) else "") + ")",
                          p.returncode, p.stdout, cmd)
    return p


def _intersecting_faces(V, F, cwd: Path, quiet: bool) -> tuple[np.ndarray, subprocess.CompletedProcess]:
    write_smesh(cwd / "check.smesh", V, F)
    p = _run([tetgen_binary(), "-dz", "check.smesh"], cwd, quiet)
    out = cwd / "check.1.face"
    if not out.exists():
        return np.zeros(0, np.int64), p
    (k, _), body = _table(out)
    tris = body.reshape(k, -1)[:, 1:4].astype(np.int64)
    hit = np.isin(face_keys(F, len(V)), face_keys(tris, len(V)))
    return np.flatnonzero(hit).astype(np.int64), p


def self_intersections(V, F) -> np.ndarray:
    """(j,) int64 sorted indices of faces of ``(V, F)`` that intersect other faces (``tetgen -d``)."""
    V, F = checked_surface(V, F)
    with tempfile.TemporaryDirectory(prefix="ff_tetgen_") as tmp:
        faces, _ = _intersecting_faces(V, F, Path(tmp), True)
    return faces


def tetrahedralize(V, F, settings: TetgenSettings = TetgenSettings(), workdir=None) -> TetMesh:
    """Tetrahedralize the closed surface ``(V, F)`` with TetGen, preserving it.

    Parameters
    ----------
    V : (n, 3) float vertices; F : (k, 3) int triangles of a closed 2-manifold.
    settings : TetgenSettings.
    workdir : optional directory that receives the TetGen files
        (``surface.smesh``, ``surface.1.node``, ``surface.1.ele``) on success;
        nothing is written there on failure.

    Returns
    -------
    TetMesh with ``X[:n] == V``, ``n_surface = n``, ``T`` positively oriented and
    ``F`` the input faces in input order, oriented outward.

    Raises
    ------
    SurfaceError (a ValueError) for open/invalid surfaces, SelfIntersectionError,
    TetgenError (missing binary, tetgen failure, broken boundary).
    """
    V, F = checked_surface(V, F)
    switches = settings.switches()
    binary = tetgen_binary()
    with tempfile.TemporaryDirectory(prefix="ff_tetgen_") as tmp:
        tmp = Path(tmp)
        if settings.check_intersections:
            faces, p = _intersecting_faces(V, F, tmp, settings.quiet)
            if len(faces):
                raise SelfIntersectionError(faces, p.returncode, p.stdout, p.args)
        write_smesh(tmp / "surface.smesh", V, F)
        p = _run([binary, switches, "surface.smesh"], tmp, settings.quiet)
        try:
            X = read_node(tmp / "surface.1.node")
            T = read_ele(tmp / "surface.1.ele")
        except (OSError, ValueError, IndexError) as e:
            raise TetgenError(f"tetgen exited 0 but its output could not be read ({e})",
                              p.returncode, p.stdout, p.args) from None
        mesh = _checked_mesh(V, F, X, T, p)
        if workdir is not None:
            workdir = Path(workdir)
            workdir.mkdir(parents=True, exist_ok=True)
            for name in ("surface.smesh", "surface.1.node", "surface.1.ele"):
                os.replace(tmp / name, workdir / name) if _same_fs(tmp, workdir) \
                    else shutil.copyfile(tmp / name, workdir / name)
    return mesh


def _same_fs(a: Path, b: Path) -> bool:
    return os.stat(a).st_dev == os.stat(b).st_dev


def _checked_mesh(V, F, X, T, p) -> TetMesh:
    """Orient tets positively, check the -Y promises, and take F from the tet boundary."""
    n = len(V)
    fail = lambda why: TetgenError(why, p.returncode, p.stdout, p.args)  # noqa: E731
    scale = max(float(np.abs(V).max()), 1.0)
    if len(X) < n or not np.allclose(X[:n], V, rtol=0, atol=1e-12 * scale):
        raise fail("tetgen did not keep the input vertices as the first nodes (-Y broken)")
    X[:n] = V  # bit-exact: the 17-digit text round trip is exact, this guards the last ulp
    e = X[T[:, 1:]] - X[T[:, :1]]
    vol = np.linalg.det(e)
    T = np.where((vol < 0)[:, None], T[:, [0, 2, 1, 3]], T)
    if np.any(vol == 0):
        raise fail(f"tetgen produced {int((vol == 0).sum())} zero-volume tets")
    B = boundary_faces(T)
    if len(B) != len(F) or B.max() >= n:
        raise fail(f"the mesh boundary ({len(B)} faces) is not the input surface ({len(F)} faces)")
    kF, kB = face_keys(F, n), face_keys(B, n)
    order = np.argsort(kF)
    idx = order[np.clip(np.searchsorted(kF[order], kB), 0, len(F) - 1)]
    if np.any(kF[idx] != kB):
        raise fail("the mesh boundary has faces that are not input faces (-Y broken)")
    if len(np.unique(idx)) != len(F):
        raise fail("the mesh boundary does not cover every input face")
    Fout = np.empty_like(F)
    Fout[idx] = B
    return TetMesh(X, T, _same_rotation(F, Fout), n)


def _same_rotation(F: np.ndarray, Fout: np.ndarray) -> np.ndarray:
    """Write each outward face starting at the input face's first vertex, so an
    outward input surface comes back unchanged."""
    r = np.argmax(Fout == F[:, :1], axis=1)
    return Fout[np.arange(len(F))[:, None], (r[:, None] + np.arange(3)) % 3]
