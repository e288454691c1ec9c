"""glTF 2.0 skinned characters in and out (``pygltflib`` reads and writes the file).

``read_gltf`` turns a file with one skinned mesh into a ``Character``: the
mesh node's primitives (triangles) are joined, the vertices a DCC split at
UV seams are welded back by position, the weights of ``JOINTS_n/WEIGHTS_n``
become ``W (n, b)`` and the skin's joints the ``Skeleton``.

The rig mapping (see ``tetmesh.rig``): a joint node's rest world transform
``J = [s·B | h]`` gives the bone head ``h`` and rest frame ``B`` (a uniform
scale ``s`` cancels out of every skinning transform ``G = J_posed J_rest⁻¹``).
Our pose ``θ_j`` is then the glTF local rotation ``L_j = L_j^rest · Rxyz(θ_j)``,
so Euler angles in the bone frame mean the same thing on both sides. glTF has
no bone tails: the exporter stores ours in the node ``extras``
(``fleshforge_tail``, with the joint limits ``fleshforge_limits_deg``); a
foreign file gets tails along the bone's y at the distance to its nearest
child joint. The rest surface is the mesh skinned by the nodes' rest pose
(the bind pose itself when the nodes sit at their inverse bind matrices).

Coordinates are taken as they are in the file (glTF is Y up; the MakeHuman
body exported here keeps its Z up, so a round trip is exact).
"""
from __future__ import annotations

import base64
from pathlib import Path

import numpy as np

from tetmesh.character import Character
from tetmesh.rig import Skeleton, default_limits

_COMPONENT = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}
WEIGHT_TOL = 2e-3


class GltfError(ValueError):
    """A glTF file that cannot be used as a character; the message names the fix."""


# --- small rotation helpers ---------------------------------------------------

def quaternion_matrix(q) -> np.ndarray:
    """(…, 3, 3) rotations of (…, 4) unit quaternions stored glTF-style (x, y, z, w)."""
    q = np.asarray(q, float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)


def matrix_quaternion(R) -> np.ndarray:
    """(…, 4) glTF quaternions (x, y, z, w) of (…, 3, 3) rotations."""
    from tetmesh.skinning import rotation_quaternions
    q = rotation_quaternions(R)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def node_matrix(node) -> np.ndarray:
    """(4, 4) local transform of a pygltflib ``Node`` (``matrix`` or T·R·S)."""
    if node.matrix is not None:
        return np.asarray(node.matrix, float).reshape(4, 4).T      # column-major in the file
    M = np.eye(4)
    R = quaternion_matrix(node.rotation) if node.rotation is not None else np.eye(3)
    S = np.asarray(node.scale, float) if node.scale is not None else np.ones(3)
    M[:3, :3] = R * S[None, :]
    if node.translation is not None:
        M[:3, 3] = node.translation
    return M


# --- writing --------------------------------------------------------------------

def _split_seams(F, face_uv, n):
    """Vertex copies per (vertex, uv) pair: the first n are the vertices in order."""
    pairs = np.stack([F.ravel(), face_uv.ravel()], 1)
    uniq, inv = np.unique(pairs, axis=0, return_inverse=True)
    first = np.r_[True, uniq[1:, 0] != uniq[:-1, 0]]              # one primary copy per vertex
    if not np.array_equal(np.sort(uniq[first, 0]), np.arange(n)):
        raise GltfError("every vertex must be used by a triangle to be exported; drop the loose vertices")
    index = np.empty(len(uniq), np.int64)
    index[first] = uniq[first, 0]
    index[~first] = n + np.arange(int((~first).sum()))
    order = np.argsort(index)
    return uniq[order, 0], uniq[order, 1], index[inv.ravel()].reshape(F.shape)


def write_gltf(ch: Character, path) -> Path:
    """Write ``ch`` as a glTF 2.0 file (``.glb`` binary or ``.gltf`` with embedded buffer).

    One mesh with POSITION, TEXCOORD_0 (v flipped: glTF's origin is top left),
    JOINTS_n / WEIGHTS_n (4 influences a set, by decreasing weight), a skin
    whose joints are the bones in ``skeleton.names`` order with their inverse
    bind matrices, and joint nodes at the rest pose (TRS, so they can be animated).
    """
    import pygltflib as g
    from tetmesh.skinning import sparse_influences
    sk = ch.skeleton
    vid, uid, tri = _split_seams(ch.F, ch.face_uv, ch.n_vertices)
    pos = ch.V[vid].astype(np.float32)
    uv = ch.uv[uid] * [1.0, -1.0] + [0.0, 1.0]
    bones, w = sparse_influences(ch.W)
    sets = -(-bones.shape[1] // 4)
    pad = 4 * sets - bones.shape[1]
    bones = np.pad(bones, ((0, 0), (0, pad)))[vid].astype(np.uint16)
    w = np.pad(w, ((0, 0), (0, pad)))[vid].astype(np.float32)
    J = np.tile(np.eye(4), (sk.n_bones, 1, 1))
    J[:, :3, :3], J[:, :3, 3] = sk.frames, sk.heads
    ibm = np.linalg.inv(J).transpose(0, 2, 1).astype(np.float32)    # column-major

    blob, views, accessors = bytearray(), [], []

    def add(a, ctype, kind, target=None, minmax=False):
        a = np.ascontiguousarray(a)
        while len(blob) % 4:
            blob.append(0)
        views.append(g.BufferView(buffer=0, byteOffset=len(blob), byteLength=a.nbytes, target=target))
        blob.extend(a.tobytes())
        acc = g.Accessor(bufferView=len(views) - 1, componentType=ctype, count=len(a), type=kind)
        if minmax:
            acc.min, acc.max = a.min(0).tolist(), a.max(0).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    attrs = {"POSITION": add(pos, g.FLOAT, g.VEC3, g.ARRAY_BUFFER, minmax=True),
             "TEXCOORD_0": add(uv.astype(np.float32), g.FLOAT, g.VEC2, g.ARRAY_BUFFER)}
    for s in range(sets):
        attrs[f"JOINTS_{s}"] = add(bones[:, 4 * s:4 * s + 4], g.UNSIGNED_SHORT, g.VEC4, g.ARRAY_BUFFER)
        attrs[f"WEIGHTS_{s}"] = add(w[:, 4 * s:4 * s + 4], g.FLOAT, g.VEC4, g.ARRAY_BUFFER)
    indices = add(tri.reshape(-1).astype(np.uint32), g.UNSIGNED_INT, g.SCALAR, g.ELEMENT_ARRAY_BUFFER)
    ibm_acc = add(ibm.reshape(sk.n_bones, 16), g.FLOAT, g.MAT4)

    nodes = []
    for j in range(sk.n_bones):
        p = sk.parents[j]
        L = J[j] if p < 0 else np.linalg.inv(J[p]) @ J[j]
        nodes.append(g.Node(name=sk.names[j], translation=L[:3, 3].tolist(),
                            rotation=matrix_quaternion(L[:3, :3]).tolist(),
                            children=[int(c) for c in np.flatnonzero(sk.parents == j)],
                            extras={"fleshforge_tail": sk.tails[j].tolist(),
                                    "fleshforge_limits_deg": np.degrees(sk.limits[j]).tolist()}))
    nodes.append(g.Node(name=ch.name, mesh=0, skin=0))
    roots = [int(r) for r in sk.roots]
    gl = g.GLTF2(asset=g.Asset(generator="fleshforge tetmesh.gltf", version="2.0"),
                 scene=0, scenes=[g.Scene(nodes=roots + [len(nodes) - 1])], nodes=nodes,
                 meshes=[g.Mesh(name=ch.name, primitives=[g.Primitive(attributes=g.Attributes(**attrs),
                                                                       indices=indices, mode=g.TRIANGLES)])],
                 skins=[g.Skin(name="skin", joints=list(range(sk.n_bones)), skeleton=roots[0],
                               inverseBindMatrices=ibm_acc)],
                 accessors=accessors, bufferViews=views, buffers=[g.Buffer(byteLength=len(blob))])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".glb":
        gl.set_binary_blob(bytes(blob))
        gl.save_binary(str(path))
    elif path.suffix.lower() == ".gltf":
        gl.buffers[0].uri = "data:application/octet-stream;base64," + base64.b64encode(bytes(blob)).decode()
        gl.save_json(str(path))
    else:
        raise GltfError(f"{path}: name the file .glb (binary) or .gltf (JSON)")
    return path


# --- reading --------------------------------------------------------------------

def _buffers(gl, path: Path) -> list[bytes]:
    out = []
    for i, b in enumerate(gl.buffers):
        if b.uri is None:
            blob = gl.binary_blob()
            if blob is None:
                raise GltfError(f"{path}: buffer {i} has no uri and the file has no binary chunk; re-export it")
            out.append(bytes(blob))
        elif b.uri.startswith("data:"):
            out.append(base64.b64decode(b.uri.split(",", 1)[1]))
        else:
            f = path.parent / b.uri
            if not f.is_file():
                raise GltfError(f"{path}: buffer file {f} is missing; keep the .bin beside the .gltf "
                                "or export a single .glb")
            out.append(f.read_bytes())
    return out


def accessor_array(gl, buffers, index: int) -> np.ndarray:
    """(count, width) array of accessor ``index`` (normalised integers scaled to [0, 1])."""
    a = gl.accessors[index]
    if a.sparse is not None:
        raise GltfError(f"accessor {index} is sparse, which is not supported; export without sparse accessors")
    dt = np.dtype(_COMPONENT[a.componentType])
    width = _WIDTH[a.type]
    if a.bufferView is None:
        out = np.zeros((a.count, width), dt)
    else:
        v = gl.bufferViews[a.bufferView]
        start = (v.byteOffset or 0) + (a.byteOffset or 0)
        stride = v.byteStride or dt.itemsize * width
        raw = np.frombuffer(buffers[v.buffer], np.uint8, count=stride * (a.count - 1) + dt.itemsize * width,
                            offset=start)
        out = np.lib.stride_tricks.as_strided(raw, (a.count, dt.itemsize * width), (stride, 1))
        out = np.ascontiguousarray(out).view(dt).reshape(a.count, width)
    if a.normalized and dt.kind in "ui":
        return out.astype(np.float64) / np.iinfo(dt).max
    return out


def _world_matrices(gl) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4, 4) rest world transforms of every node and (N,) parent node (-1)."""
    N = len(gl.nodes)
    parent = np.full(N, -1)
    for i, nd in enumerate(gl.nodes):
        for c in nd.children or []:
            parent[c] = i
    M = np.full((N, 4, 4), np.nan)

    def world(i):
        if np.isnan(M[i, 0, 0]):
            M[i] = node_matrix(gl.nodes[i]) if parent[i] < 0 else world(parent[i]) @ node_matrix(gl.nodes[i])
        return M[i]
    for i in range(N):
        world(i)
    return M, parent


def _skinned_node(gl, path):
    nodes = [i for i, nd in enumerate(gl.nodes) if nd.mesh is not None and nd.skin is not None]
    if not nodes:
        raise GltfError(f"{path}: no skinned mesh (a mesh node with a skin): parent the mesh to an armature "
                        "with weights (Blender: Ctrl+P → With Automatic Weights) and export with skinning on")
    if len({(gl.nodes[i].mesh, gl.nodes[i].skin) for i in nodes}) > 1:
        names = ", ".join(str(gl.nodes[i].name) for i in nodes)
        raise GltfError(f"{path}: {len(nodes)} skinned meshes ({names}); join them into one "
                        "(Blender: Ctrl+J) or export only the character's body")
    return gl.nodes[nodes[0]]


def _primitives(gl, buffers, mesh, n_joints, path):
    """Joined (positions, uvs, triangles, dense weights over the skin's joints)."""
    P, UV, T, W, off = [], [], [], [], 0
    for k, prim in enumerate(mesh.primitives):
        if prim.mode not in (None, 4):
            raise GltfError(f"{path}: primitive {k} has mode {prim.mode}; triangulate the mesh before export")
        at = prim.attributes
        if at.POSITION is None:
            raise GltfError(f"{path}: primitive {k} has no POSITION")
        pos = accessor_array(gl, buffers, at.POSITION).astype(np.float64)
        if getattr(at, "TEXCOORD_0", None) is None:
            raise GltfError(f"{path}: primitive {k} has no TEXCOORD_0; unwrap UVs (Blender: U → Smart UV "
                            "Project): the pixel CNN reads displacements from a UV image")
        uv = accessor_array(gl, buffers, at.TEXCOORD_0).astype(np.float64)
        idx = (accessor_array(gl, buffers, prim.indices).ravel() if prim.indices is not None
               else np.arange(len(pos)))
        if len(idx) % 3:
            raise GltfError(f"{path}: primitive {k} has {len(idx)} indices, not a multiple of 3")
        w = np.zeros((len(pos), n_joints))
        s = 0
        while getattr(at, f"JOINTS_{s}", None) is not None:
            wa = getattr(at, f"WEIGHTS_{s}", None)
            if wa is None:
                raise GltfError(f"{path}: primitive {k} has JOINTS_{s} without WEIGHTS_{s}; re-export with weights")
            j = accessor_array(gl, buffers, getattr(at, f"JOINTS_{s}")).astype(np.int64)
            ww = accessor_array(gl, buffers, wa).astype(np.float64)
            if j.max(initial=0) >= n_joints:
                raise GltfError(f"{path}: JOINTS_{s} names joint {int(j.max())} of a {n_joints}-joint skin")
            np.add.at(w, (np.repeat(np.arange(len(pos)), 4), j.ravel()), ww.ravel())
            s += 1
        if s == 0:
            raise GltfError(f"{path}: primitive {k} has no JOINTS_0/WEIGHTS_0: the mesh is not weighted; "
                            "paint or generate weights (Blender: Ctrl+P → With Automatic Weights)")
        P.append(pos), UV.append(uv), W.append(w), T.append(idx.reshape(-1, 3).astype(np.int64) + off)
        off += len(pos)
    return np.concatenate(P), np.concatenate(UV), np.concatenate(T), np.concatenate(W)


def _weld(pos, tri):
    """Merge vertices at bit-identical positions, first occurrence first; drop unused ones.

    Returns (index of each kept vertex's first copy (n,), old vertex -> new (N,)).
    """
    used = np.zeros(len(pos), bool)
    used[tri.ravel()] = True
    key = np.ascontiguousarray(pos.astype(np.float32)).view(np.dtype((np.void, 12))).ravel()
    key = np.where(used, key, np.void(b"\xff" * 12))
    _, first, inv = np.unique(key, return_index=True, return_inverse=True)
    keep = used[first]
    rank = np.full(len(first), -1)
    order = np.argsort(first[keep])
    rank[np.flatnonzero(keep)[order]] = np.arange(int(keep.sum()))
    return first[keep][order], rank[inv.ravel()]


def check_closed_surface(F, n, where: str = "surface") -> None:
    """Every edge in exactly two triangles, wound opposite ways (closed, manifold, oriented).

    F : (k, 3) int64 triangles over n vertices. Raises GltfError naming the fix.
    """
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    if np.any(e[:, 0] == e[:, 1]):
        raise GltfError(f"{where}: degenerate triangles (a repeated vertex); merge by distance and "
                        "dissolve degenerate faces (Blender: M → By Distance, Clean Up → Degenerate Dissolve)")
    und = np.sort(e, axis=1)
    _, count = np.unique(und, axis=0, return_counts=True)
    if np.any(count != 2):
        bad = int(np.sum(count == 1)), int(np.sum(count > 2))
        raise GltfError(f"{where}: not a closed manifold surface ({bad[0]} open edges, {bad[1]} edges in more "
                        "than two triangles); fill the holes and separate touching parts (Blender: Select → "
                        "All by Trait → Non Manifold) — the tet mesher needs a watertight skin")
    _, dcount = np.unique(e, axis=0, return_counts=True)
    if np.any(dcount != 1):
        raise GltfError(f"{where}: triangles are wound inconsistently; recalculate normals "
                        "(Blender: Mesh → Normals → Recalculate Outside)")


def _joint_order(joints, parent_node):
    """Skin joints parents first (the skin's order when it already is), and each one's
    parent joint (position in that order, -1 for roots)."""
    jset = {j: k for k, j in enumerate(joints)}

    def parent_joint(j):
        p = parent_node[j]
        while p >= 0 and p not in jset:
            p = parent_node[p]
        return p
    pj = {j: parent_joint(j) for j in joints}
    order = list(joints)                  # kept when parents already come first
    if any(pj[j] >= 0 and jset[pj[j]] > k for k, j in enumerate(joints)):
        order, stack = [], [j for j in reversed(joints) if pj[j] < 0]
        while stack:                      # depth first, children in the skin's order
            j = stack.pop()
            order.append(j)
            stack += [c for c in reversed(joints) if pj[c] == j]
    pos = {j: k for k, j in enumerate(order)}
    return order, np.array([pos[pj[j]] if pj[j] >= 0 else -1 for j in order], np.int64)


def _rigid(M, names, path):
    """(b, 3, 3) rotations and (b,) uniform scales of (b, 3, 3) joint world matrices."""
    s = np.cbrt(np.linalg.det(M))
    if np.any(s <= 1e-12):
        raise GltfError(f"{path}: joint {names[int(np.argmin(s))]!r} has a zero or mirroring scale; "
                        "apply transforms in the DCC (Blender: Ctrl+A → All Transforms)")
    R = M / s[:, None, None]
    err = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
    if np.any(err > 1e-5):
        raise GltfError(f"{path}: joint {names[int(np.argmax(err))]!r} has a non-uniform scale or shear; "
                        "apply scale on the armature (Blender: Ctrl+A → Scale) before export")
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt, s


def _tails(heads, frames, parents, extras):
    b = len(heads)
    tails = np.empty((b, 3))
    length = np.zeros(b)
    for j in range(b):
        kids = np.flatnonzero(parents == j)
        if len(kids):
            length[j] = np.linalg.norm(heads[kids] - heads[j], axis=1).min()
    for j in range(b):                     # leaves (and joints sitting on their child) take the parent's
        if length[j] <= 1e-6:
            length[j] = length[parents[j]] if parents[j] >= 0 and length[parents[j]] > 1e-6 else 0.1
        t = extras[j].get("fleshforge_tail") if isinstance(extras[j], dict) else None
        tails[j] = np.asarray(t, float) if t is not None else heads[j] + length[j] * frames[j][:, 1]
    return tails


def read_gltf(path) -> Character:
    """The skinned character of a glTF 2.0 file (``.glb`` or ``.gltf``).

    Returns
    -------
    Character: V (n, 3) rest surface (welded at UV seams), F (k, 3) outward
    triangles, W (n, b) weights over the skin's joints (parents first), its
    Skeleton, uv (u, 2) and face_uv (k, 3). Raises GltfError naming the fix
    for a file without a skin or UVs, weights that do not sum to one, or a
    surface that is not closed, manifold and outward.
    """
    import pygltflib as g
    path = Path(path)
    if not path.is_file():
        raise GltfError(f"no glTF file at {path}: check [character] path (absolute, or relative to the "
                        "directory you run from)")
    try:
        gl = g.GLTF2().load(str(path))
    except Exception as e:        # noqa: BLE001 - pygltflib raises many kinds on a corrupt file
        raise GltfError(f"{path} is not a readable glTF 2.0 file ({type(e).__name__}: {e}); "
                        "re-export it as .glb") from None
    buffers = _buffers(gl, path)
    node = _skinned_node(gl, path)
    skin = gl.skins[node.skin]
    joints = list(skin.joints)
    pos, uv, tri, Wg = _primitives(gl, buffers, gl.meshes[node.mesh], len(joints), path)
    s = Wg.sum(axis=1)
    used = np.unique(tri)
    dev = np.abs(s[used] - 1.0)
    if np.any(Wg < 0) or dev.max(initial=0) > WEIGHT_TOL:
        i = int(used[np.argmax(dev)])
        raise GltfError(f"{path}: skinning weights of vertex {i} sum to {s[i]:.4g}, not 1 "
                        f"({int(np.sum(dev > WEIGHT_TOL))} such vertices); normalise them "
                        "(Blender: Weight Paint → Weights → Normalize All, Lock Active off) and re-export")
    Wg = Wg / np.where(s > 0, s, 1.0)[:, None]          # (unused vertices may be unweighted)

    ibm = (accessor_array(gl, buffers, skin.inverseBindMatrices).astype(np.float64).reshape(-1, 4, 4)
           .transpose(0, 2, 1) if skin.inverseBindMatrices is not None else np.tile(np.eye(4), (len(joints), 1, 1)))
    M, parent_node = _world_matrices(gl)
    skin_rest = M[joints] @ ibm                        # (J, 4, 4): bind space -> rest world
    if np.abs(skin_rest - np.eye(4)).max() > 1e-5 * max(1.0, np.abs(pos).max()):
        pos = _skin_rest(Wg, skin_rest, pos)

    first, remap = _weld(pos, tri)
    F = remap[tri]
    V, W = pos[first], Wg[first]
    name = str(gl.meshes[node.mesh].name or path.stem)
    check_closed_surface(F, len(V), f"{path} mesh {name!r}")

    order, parents = _joint_order(joints, parent_node)
    names = [str(gl.nodes[j].name) if gl.nodes[j].name else f"joint_{j}" for j in order]
    col = [joints.index(j) for j in order]
    frames, _ = _rigid(M[order][:, :3, :3], names, path)
    heads = M[order][:, :3, 3]
    extras = [gl.nodes[j].extras or {} for j in order]
    tails = _tails(heads, frames, parents, extras)
    limits = default_limits(names, frames)
    for k, ex in enumerate(extras):
        if isinstance(ex, dict) and "fleshforge_limits_deg" in ex:
            limits[k] = np.radians(np.asarray(ex["fleshforge_limits_deg"], float))
    skel = Skeleton(names=tuple(names), parents=parents, heads=heads, tails=tails, frames=frames, limits=limits)
    ch = Character(name=name, V=V, F=F, W=W[:, col], skeleton=skel, uv=uv * [1.0, -1.0] + [0.0, 1.0],
                   face_uv=tri)
    if ch.volume() <= 0:
        raise GltfError(f"{path}: the surface is wound inward (negative volume); recalculate normals "
                        "outside (Blender: Mesh → Normals → Recalculate Outside)")
    return ch


def _skin_rest(W, S, pos):
    """(N, 3) bind-space positions ``pos`` skinned by the rest skinning matrices S (J, 4, 4)."""
    A = np.einsum("nj,jab->nab", W, S[:, :3, :])
    return np.einsum("nab,nb->na", A[:, :, :3], pos) + A[:, :, 3]
