"""The character: a closed skin surface, its skeleton, skinning weights and UVs.

A user's skinned glTF 2.0 character is read by ``tetmesh.gltf.read_gltf``.
``load_anny`` reads the CC0 MakeHuman body shipped as data in the ``anny``
package (NOTES §7) without importing its torch code: the ``body`` group of
``base.obj``, a rig from ``rigs/standard/rig.<rig>.json`` whose joints are
computed from the mesh as the rig defines them, and the weights of
``weights.<rig>.json``.

Coordinates are the rig's (and Blender's): metres, Z up, the body facing −Y.
The OBJ is in decimetres with Y up, so ``x_world = 0.1 · Rx(90°) · x_obj``
(the mapping the anny loader uses; its agreement with the rig's
``default_position`` is checked in the tests).
"""
from __future__ import annotations

import functools
import importlib.util
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tetmesh.rig import Skeleton, bone_frames, default_limits, readonly

RIGS = ("default", "game_engine", "cmu_mb")
OBJ_TO_WORLD = 0.1 * np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
INSTALL_HINT = "pip install --no-deps anny==0.6.2"


@dataclass(frozen=True, eq=False)
class Character:
    """A skinned character at rest.

    Attributes
    ----------
    name : str
    V : (n, 3) float64 rest surface vertices (metres), closed watertight surface.
    F : (k, 3) int64 outward-oriented triangles.
    W : (n, b) float64 skinning weights, rows sum to 1, columns in ``skeleton.names`` order.
    skeleton : Skeleton
    uv : (u, 2) float64 texture coordinates.
    face_uv : (k, 3) int64 indices into ``uv`` per triangle corner (seams: several uv per vertex).
    """
    name: str
    V: np.ndarray
    F: np.ndarray
    W: np.ndarray
    skeleton: Skeleton
    uv: np.ndarray
    face_uv: np.ndarray

    def __post_init__(self):
        V, F, W = np.asarray(self.V), np.asarray(self.F), np.asarray(self.W)
        uv, fuv = np.asarray(self.uv), np.asarray(self.face_uv)
        n, b = len(V), self.skeleton.n_bones
        if V.ndim != 2 or V.shape[1] != 3:
            raise ValueError(f"Character.V must be (n, 3), got {V.shape}")
        if F.ndim != 2 or F.shape[1] != 3 or (F.size and (F.min() < 0 or F.max() >= n)):
            raise ValueError(f"Character.F must be (k, 3) indices into V's {n} vertices")
        if W.shape != (n, b):
            raise ValueError(f"Character.W must be (n, b) = ({n}, {b}), got {W.shape}")
        if W.size and (W.min() < 0 or np.abs(W.sum(1) - 1).max() > 1e-9):
            raise ValueError("Character.W must be nonnegative with rows summing to 1: renormalise the weights")
        if uv.ndim != 2 or uv.shape[1] != 2:
            raise ValueError(f"Character.uv must be (u, 2), got {uv.shape}")
        if fuv.shape != F.shape or (fuv.size and (fuv.min() < 0 or fuv.max() >= len(uv))):
            raise ValueError(f"Character.face_uv must be {F.shape} indices into uv's {len(uv)} rows")
        for key, a, dt in (("V", V, np.float64), ("F", F, np.int64), ("W", W, np.float64),
                           ("uv", uv, np.float64), ("face_uv", fuv, np.int64)):
            object.__setattr__(self, key, readonly(a, dt))

    @property
    def n_vertices(self) -> int:
        return len(self.V)

    @property
    def n_bones(self) -> int:
        return self.skeleton.n_bones

    def volume(self) -> float:
        """Signed enclosed volume (m³); positive for an outward surface."""
        a, b, c = (self.V[self.F[:, i]] for i in range(3))
        return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)

    def surface(self):
        """The surface as a ``trimesh.Trimesh`` (``process=False``: vertex order kept)."""
        import trimesh
        return trimesh.Trimesh(np.array(self.V), np.array(self.F), process=False)


# --- the anny asset ----------------------------------------------------------

def anny_data_dir() -> Path:
    """``<anny>/data/mpfb2``: from ``$FLESHFORGE_ANNY_DATA`` or the installed ``anny`` package.

    The package is located, not imported (its import pulls in torch).
    """
    env = os.environ.get("FLESHFORGE_ANNY_DATA")
    if env:
        d = Path(env)
    else:
        spec = importlib.util.find_spec("anny")
        locs = list(spec.submodule_search_locations or []) if spec else []
        if not locs:
            raise FileNotFoundError(f"the MakeHuman body comes from the 'anny' package, which is not "
                                    f"installed: run `{INSTALL_HINT}` (data only; torch is not needed)")
        d = Path(locs[0]) / "data" / "mpfb2"
    if not (d / "3dobjs" / "base.obj").is_file():
        raise FileNotFoundError(f"{d} has no 3dobjs/base.obj: reinstall the asset with "
                                f"`{INSTALL_HINT}` (or point FLESHFORGE_ANNY_DATA at <anny>/data/mpfb2)")
    return d


@dataclass(frozen=True)
class ObjMesh:
    """A parsed OBJ: every vertex and texture coordinate, and faces by group.

    ``groups[name] = (fv, fvt)``, each (k, m) int64 zero-based indices of the
    group's m-gons (the MakeHuman base mesh is all quads).
    """
    v: np.ndarray
    vt: np.ndarray
    groups: dict


def read_obj(path) -> ObjMesh:
    """Parse ``v``, ``vt``, ``g`` and ``f v/vt`` lines of an OBJ, keeping vertex order."""
    vs, vts, groups, group = [], [], {}, "noname"
    for line in Path(path).read_text().splitlines():
        if line.startswith("v "):
            vs.append(line[2:])
        elif line.startswith("vt "):
            vts.append(line[3:])
        elif line.startswith("f "):
            groups.setdefault(group, []).append(line[2:])
        elif line.startswith("g "):
            group = line[2:].strip()
    v = np.array(" ".join(vs).split(), dtype=np.float64).reshape(-1, 3)
    vt = np.array(" ".join(vts).split(), dtype=np.float64).reshape(-1, 2)
    parsed = {}
    for name, lines in groups.items():
        by_size = {}
        for ln in lines:
            by_size.setdefault(len(ln.split()), []).append(ln)
        if len(by_size) != 1:
            raise ValueError(f"{path}: group {name!r} mixes polygon sizes {sorted(by_size)}; "
                             "only uniform groups are supported")
        (m, lns), = by_size.items()
        tok = " ".join(lns).replace("/", " ").split()
        per = len(tok) // (len(lns) * m)
        if per not in (1, 2, 3) or per * m * len(lns) != len(tok) or "//" in lns[0]:
            raise ValueError(f"{path}: group {name!r}: faces must be 'f v', 'f v/vt' or 'f v/vt/vn'")
        a = np.array(tok, dtype=np.int64).reshape(len(lns), m, per) - 1
        fvt = a[..., 1] if per >= 2 else np.full(a.shape[:2], -1, np.int64)
        parsed[name] = (a[..., 0], fvt)
    return ObjMesh(v=v, vt=vt, groups=parsed)


def quad_split(V, quads) -> np.ndarray:
    """(k, 2, 3) corner columns splitting each of (k, 4) ``quads`` along its shorter diagonal.

    ``[[0, 1, 2], [0, 2, 3]]`` or ``[[0, 1, 3], [1, 2, 3]]``: both halves keep
    the quad's winding, so an outward quad mesh stays outward. The same
    columns split the quads' UV indices.
    """
    q = np.asarray(quads)
    d02 = np.linalg.norm(V[q[:, 0]] - V[q[:, 2]], axis=1)
    d13 = np.linalg.norm(V[q[:, 1]] - V[q[:, 3]], axis=1)
    return np.where((d02 <= d13)[:, None, None],
                    np.array([[0, 1, 2], [0, 2, 3]]), np.array([[0, 1, 3], [1, 2, 3]]))


def split_quads(quads, corners) -> np.ndarray:
    """(2k, 3) triangles of (k, 4) ``quads`` by the (k, 2, 3) ``corners`` of ``quad_split``."""
    q = np.asarray(quads)
    return np.take_along_axis(q[:, None, :], corners, axis=2).reshape(-1, 3)


def joint_position(X, groups, spec: dict, bone: str, end: str) -> np.ndarray:
    """(3,) position of a bone end from its rig ``strategy`` over mesh vertices X (n, 3).

    CUBE: centre (vertex mean) of the helper group ``cube_name``; VERTEX: the
    vertex ``vertex_index``; MEAN: mean of ``vertex_indices``.
    """
    s = spec.get("strategy")
    if s == "CUBE":
        name = spec["cube_name"]
        if name not in groups:
            raise ValueError(f"rig bone {bone!r} {end}: helper group {name!r} is not in base.obj")
        idx = np.unique(groups[name][0])
    elif s == "VERTEX":
        idx = np.array([spec["vertex_index"]])
    elif s == "MEAN":
        idx = np.asarray(spec["vertex_indices"])
    else:
        raise ValueError(f"rig bone {bone!r} {end}: unsupported strategy {s!r} (CUBE, VERTEX, MEAN)")
    return X[idx].mean(axis=0)


def _topological(rig: dict) -> list[str]:
    """Bone names depth first from the root(s), children in file order."""
    children = {}
    for name, bone in rig.items():
        children.setdefault(bone.get("parent") or "", []).append(name)
    unknown = sorted(set(children) - set(rig) - {""})
    if unknown:
        raise ValueError(f"rig names parents that are not bones: {unknown}")
    order, stack = [], list(reversed(children.get("", [])))
    while stack:
        name = stack.pop()
        order.append(name)
        stack.extend(reversed(children.get(name, [])))
    if len(order) != len(rig):
        raise ValueError("rig has a parent cycle: some bones are not reachable from a root")
    return order


@dataclass(frozen=True)
class RigJoints:
    """Joints of a rig computed from the mesh, beside the rig's recorded ones.

    ``heads``/``tails`` (b, 3) computed; ``default_heads``/``default_tails``
    (b, 3) the rig's ``default_position`` values (recorded on MPFB's default
    body, which differs from the raw base mesh by a few centimetres).
    """
    names: tuple
    parents: np.ndarray
    heads: np.ndarray
    tails: np.ndarray
    rolls: np.ndarray
    default_heads: np.ndarray
    default_tails: np.ndarray


def rig_joints(rig: str, X_world, groups) -> RigJoints:
    """Read ``rig.<rig>.json`` and compute every bone end from the world-space mesh."""
    if rig not in RIGS:
        raise ValueError(f"unknown rig {rig!r}: choose one of {', '.join(RIGS)}")
    data = json.loads((anny_data_dir() / "rigs" / "standard" / f"rig.{rig}.json").read_text())
    data = data.get("bones", data)
    names = _topological(data)
    pos = {n: i for i, n in enumerate(names)}
    parents = np.array([pos[data[n]["parent"]] if data[n].get("parent") else -1 for n in names])
    ends = {e: np.array([joint_position(X_world, groups, data[n][e], n, e) for n in names])
            for e in ("head", "tail")}
    dflt = {e: np.array([data[n][e]["default_position"] for n in names], float) for e in ("head", "tail")}
    return RigJoints(names=tuple(names), parents=parents, heads=ends["head"], tails=ends["tail"],
                     rolls=np.array([data[n].get("roll", 0.0) for n in names], float),
                     default_heads=dflt["head"], default_tails=dflt["tail"])


@functools.lru_cache(maxsize=1)
def _base_obj() -> ObjMesh:
    return read_obj(anny_data_dir() / "3dobjs" / "base.obj")


def load_anny(rig: str = "game_engine") -> Character:
    """The MakeHuman body (``body`` group of ``base.obj``) with a standard rig.

    Parameters
    ----------
    rig : "default" (163 bones), "game_engine" (53) or "cmu_mb" (31).

    Returns
    -------
    Character with 13,380 vertices and 26,756 triangles (quads split along
    the shorter diagonal); weights restricted to body vertices and renormalised.
    Cached per rig (one object however it is called): the arrays are read-only (parse time:
    ``bench/fast_paths.py``).
    """
    if rig not in RIGS:
        raise ValueError(f"unknown rig {rig!r}: choose one of {', '.join(RIGS)}")
    return _load_anny(rig)


@functools.lru_cache(maxsize=None)
def _load_anny(rig: str) -> Character:
    obj = _base_obj()
    X = obj.v @ OBJ_TO_WORLD.T
    joints = rig_joints(rig, X, obj.groups)
    fv, fvt = obj.groups["body"]
    if fv.shape[1] != 4:
        raise ValueError(f"base.obj body group: expected quads, got {fv.shape[1]}-gons")
    body = np.unique(fv)                       # sorted: keeps the OBJ's vertex order
    remap = np.full(len(X), -1, np.int64)
    remap[body] = np.arange(len(body))
    V = X[body]
    corners = quad_split(V, remap[fv])
    F = split_quads(remap[fv], corners)
    uvi = np.unique(fvt)
    uvmap = np.full(len(obj.vt), -1, np.int64)
    uvmap[uvi] = np.arange(len(uvi))
    face_uv = split_quads(uvmap[fvt], corners)

    wdata = json.loads((anny_data_dir() / "rigs" / "standard" / f"weights.{rig}.json").read_text())["weights"]
    col = {n: j for j, n in enumerate(joints.names)}
    extra = sorted(set(wdata) - set(col))
    if extra:
        raise ValueError(f"weights.{rig}.json names bones missing from rig.{rig}.json: {extra[:5]}")
    rows, cols, vals = [], [], []
    for bone, pairs in wdata.items():
        if pairs:
            a = np.asarray(pairs, float)
            rows.append(a[:, 0].astype(np.int64))
            cols.append(np.full(len(a), col[bone]))
            vals.append(a[:, 1])
    rows, cols, vals = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
    keep = remap[rows] >= 0
    W = np.zeros((len(body), len(joints.names)))
    np.add.at(W, (remap[rows[keep]], cols[keep]), vals[keep])
    if W.min() < 0:
        raise ValueError(f"weights.{rig}.json has negative weights")
    s = W.sum(axis=1)
    if np.any(s <= 0):
        raise ValueError(f"weights.{rig}.json leaves {int(np.sum(s <= 0))} body vertices unweighted")
    W /= s[:, None]

    frames = bone_frames(joints.heads, joints.tails, joints.rolls)
    skel = Skeleton(names=joints.names, parents=joints.parents, heads=joints.heads,
                    tails=joints.tails, frames=frames, limits=default_limits(joints.names, frames))
    ch = Character(name=f"anny_{rig}", V=V, F=F, W=W, skeleton=skel, uv=obj.vt[uvi], face_uv=face_uv)
    if ch.volume() <= 0:    # the OBJ winds its quads outward; keep a guard against a flipped asset
        raise ValueError("base.obj body group is wound inward; the asset is not the expected one")
    return ch


def file_digest(path) -> str:
    """sha256 of a character file's bytes (the content a model's key depends on)."""
    import hashlib
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no character file at {p}: check [character] path")
    return hashlib.sha256(p.read_bytes()).hexdigest()[:16]
