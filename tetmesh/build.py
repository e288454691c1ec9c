"""Scene → simulation-ready model: surface, region cut, tets, weights, pins.

``scene_model(scene, out)`` is what every later stage calls. It builds the
model once, stores it in ``OUT/<scene>/model.npz`` keyed by a content hash of
the tables it depends on (character, region, mesh, pins, contact) and this
module's version, and loads it on later calls while the key still matches.
Nothing half-done is left behind: outputs are written to temporary names and
renamed into place only when complete.
"""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tetmesh.code import source_digest
from tetmesh.io import atomic_savez, atomic_write_text
from tetmesh.mesh import TetMesh
from tetmesh.scene import Scene, SceneError, load

BUILD_VERSION = "1"
_KEY_TABLES = ("character", "region", "mesh", "pins", "contact")


@dataclass(frozen=True, eq=False)
class SceneModel:
    """Everything a solve needs about the geometry of one scene.

    Attributes
    ----------
    mesh : TetMesh, first ``mesh.n_surface`` nodes are the region surface.
    W : (n_nodes, b) float64 skinning weights of every node (rig bone order).
    kinematic : (n_nodes,) bool, nodes that follow skinning as Dirichlet
        conditions (bone-pinned in ``dirichlet`` mode, and cap nodes).
    spring_nodes : (p,) int64 nodes pinned by penalty springs (``spring`` mode).
    surface_source : (n_surface,) int64 index into ``character.V``, -1 for cap.
    cap : (n_surface,) bool, surface nodes on a cap (cut where the region meets
        the rest of the body).
    contact_faces : tuple of (faces_a, faces_b) index arrays into ``mesh.F``.
    key : content hash of the inputs.
    """
    scene: Scene
    character: object
    mesh: TetMesh
    W: np.ndarray
    kinematic: np.ndarray
    spring_nodes: np.ndarray
    pinned_bone: np.ndarray
    surface_source: np.ndarray
    cap: np.ndarray
    contact_faces: tuple
    key: str

    @property
    def skeleton(self):
        return self.character.skeleton

    def transforms(self, theta: np.ndarray) -> np.ndarray:
        """(P, b, 4, 4) bone skinning transforms for poses ``theta (P, b, 3)``."""
        from tetmesh.rig import forward_kinematics
        return forward_kinematics(self.skeleton, _poses(theta, len(self.skeleton.names)))

    def skin(self, theta: np.ndarray) -> np.ndarray:
        """(P, n_nodes, 3) linear-blend-skinned positions of every node."""
        from tetmesh.skinning import lbs
        return lbs(self.mesh.X, self.W, self.transforms(theta))

    def skin_transforms(self, theta: np.ndarray) -> np.ndarray:
        """(P, n_nodes, 3, 4) blended per-node affine transforms."""
        from tetmesh.skinning import lbs_transforms
        return lbs_transforms(self.W, self.transforms(theta))


def _poses(theta, b):
    theta = np.asarray(theta, dtype=np.float64)
    if theta.ndim == 2:
        theta = theta[None]
    if theta.ndim != 3 or theta.shape[1:] != (b, 3):
        raise ValueError(f"theta must be (P, {b}, 3) Euler angles per bone, got {theta.shape}")
    if not np.all(np.isfinite(theta)):
        bad = np.argwhere(~np.isfinite(theta))[0]
        raise ValueError(f"theta has a non-finite angle at pose {bad[0]}, bone {bad[1]}: fix the pose source")
    return theta


_CODE = ("build", "character", "procedural", "rig", "surface", "tetgen", "mesh", "weights", "bones")


def code_version() -> str:
    """Hash of the code (``tetmesh.code``) of the modules a model is built by: editing a
    comment or docstring keeps stored models valid, changing the cut or the mesher does not."""
    here = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for name in _CODE:
        h.update(source_digest(here / f"{name}.py").encode())
    return h.hexdigest()[:16]


def scene_key(scene: Scene) -> str:
    """Content key of a scene's model: scene tables it depends on + code."""
    h = hashlib.sha256()
    h.update(BUILD_VERSION.encode())
    h.update(code_version().encode())
    h.update(scene.digest(*_KEY_TABLES).encode())
    if scene.character.source == "gltf":      # the file's content and its reader, not only its name
        from tetmesh.character import file_digest
        h.update(file_digest(scene.character.path).encode())
        h.update(source_digest(Path(__file__).resolve().parent / "gltf.py").encode())
    return h.hexdigest()[:16]


def _resolve(scene) -> Scene:
    return scene if isinstance(scene, Scene) else load(scene)


def check_bones(scene: Scene, skeleton) -> None:
    """Every bone the scene names must exist in the rig (error names them)."""
    missing = sorted(scene.bones_named() - set(skeleton.names))
    if missing:
        import difflib
        hints = {m: difflib.get_close_matches(m, skeleton.names, n=3) for m in missing}
        raise SceneError(
            f"scene '{scene.name}' names bones the '{scene.character.rig}' rig lacks: "
            + "; ".join(f"{m} (close: {', '.join(h) or 'none'})" for m, h in hints.items()))


def _region_surface(scene: Scene, character):
    from tetmesh.surface import region_surface
    return region_surface(character, scene.region.bones, scene.region.threshold)


def _tetrahedralize(scene: Scene, surf) -> TetMesh:
    from tetmesh.tetgen import TetgenSettings, tetrahedralize
    m = scene.mesh
    return tetrahedralize(surf.V, surf.F, TetgenSettings(
        max_volume=m.max_volume, radius_edge=m.radius_edge, min_dihedral=m.min_dihedral,
        check_intersections=m.check_intersections))


def _character(scene: Scene):
    from tetmesh.procedural import from_scene
    character = from_scene(scene.character)
    check_bones(scene, character.skeleton)
    return character


def mesh_stage(scene, out: Path = Path("out"), verbose: bool = True):
    """Region surface → TetGen → ``OUT/<scene>/mesh.npz`` + ``quality.json``.

    Returns ``(character, surface, mesh, quality)``.
    """
    from tetmesh.quality import format_quality, quality
    scene = _resolve(scene)
    d = Path(out) / scene.name
    d.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    character = _character(scene)
    surf = _region_surface(scene, character)
    mesh = _tetrahedralize(scene, surf)
    q = quality(mesh)
    q["tetgen_s"] = time.perf_counter() - t0
    atomic_savez(d / "mesh.npz", compressed=True, X=mesh.X, T=mesh.T, F=mesh.F, n_surface=mesh.n_surface)
    atomic_write_text(d / "quality.json", json.dumps(q, indent=2))
    if verbose:
        print(f"[mesh] {scene.name}: {mesh.n_tets} tets, {mesh.n_nodes} nodes "
              f"({mesh.n_surface} on the surface) -> {d / 'mesh.npz'}")
        print(format_quality(q))
    return character, surf, mesh, q


def _contact_faces(scene: Scene, mesh: TetMesh, W: np.ndarray, cap: np.ndarray, names) -> tuple:
    """Face index sets for each contact pair: faces whose vertices are, on
    average, weighted at least 0.5 on the group's bones (cap faces excluded)."""
    idx = {n: i for i, n in enumerate(names)}
    Wf = W[mesh.F].mean(axis=1)               # (k, b) per-face weights
    on_cap = cap[mesh.F].any(axis=1)
    pairs = []
    for ga, gb in scene.contact.pairs:
        sel = []
        for g in (ga, gb):
            f = np.flatnonzero((Wf[:, [idx[b] for b in g]].sum(axis=1) >= 0.5) & ~on_cap)
            if len(f) == 0:
                raise SceneError(f"scene '{scene.name}': contact group {list(g)} names no surface "
                                 f"faces of the region; widen [region] bones or fix [contact] pairs")
            sel.append(f.astype(np.int64))
        pairs.append(tuple(sel))
    return tuple(pairs)


def _pins(scene: Scene, character, surf, mesh: TetMesh, W: np.ndarray):
    """Pinned interior nodes and their bones: inside a bone capsule, or (``[pins] core_depth``)
    deeper than the core depth below the flesh, pinned to the bone weighting it most."""
    from tetmesh.bones import capsules, core_nodes, pinned_nodes
    names = character.skeleton.names
    bones = scene.pins.bones or scene.region.bones
    if not bones:  # every bone that carries surface weight
        bones = tuple(n for n, w in zip(names, surf.W.max(axis=0)) if w > 0.5)
    caps = capsules(character.skeleton, surf.V, surf.F, bones, scene.pins.radius_scale)
    nodes, bone = pinned_nodes(mesh, caps)
    if scene.pins.core_depth <= 0:
        return nodes, bone
    cap = np.asarray(surf.cap, bool)
    deep = core_nodes(mesh, mesh.F[~cap[mesh.F].all(axis=1)], scene.pins.core_depth)
    bone_of = np.full(mesh.n_nodes, -1, np.int64)
    bone_of[deep] = W[deep].argmax(axis=1)
    bone_of[nodes] = bone                      # a capsule's bone wins over the weights'
    nodes = np.flatnonzero(bone_of >= 0)
    return nodes, bone_of[nodes]


def build(scene, out: Path = Path("out"), verbose: bool = True) -> SceneModel:
    """Build the scene model from scratch and store it (see module doc)."""
    from tetmesh.weights import propagate_weights
    scene = _resolve(scene)
    d = Path(out) / scene.name
    character, surf, mesh, q = mesh_stage(scene, out, verbose)
    W, ws = propagate_weights(mesh, surf.W)
    if verbose:
        print(f"[weights] {W.shape[1]} bones in {ws.seconds:.2f} s ({ws.solver}); "
              f"min weight {ws.min_weight_raw:.3g} before clamping, {ws.min_weight:.3g} after; "
              f"max |sum-1| = {ws.max_sum_err:.2e}")
    pinned, pbone = _pins(scene, character, surf, mesh, W)
    n = mesh.n_nodes
    cap = np.zeros(mesh.n_surface, bool)
    cap[:] = surf.cap
    kinematic = np.zeros(n, bool)
    kinematic[: mesh.n_surface] = cap
    spring_nodes = np.zeros(0, np.int64)
    if scene.pins.mode == "dirichlet":
        kinematic[pinned] = True
    else:
        spring_nodes = np.asarray(pinned, np.int64)
    pinned_bone = np.full(n, -1, np.int64)
    pinned_bone[pinned] = pbone
    contact = _contact_faces(scene, mesh, W, np.r_[cap, np.zeros(n - mesh.n_surface, bool)],
                             character.skeleton.names)
    if verbose:
        core = f", {scene.pins.core_depth:g} m core included" if scene.pins.core_depth > 0 else ""
        print(f"[pins] {len(pinned)} interior nodes on bones ({scene.pins.mode}{core}), "
              f"{int(cap.sum())} cap nodes kinematic; {len(contact)} contact pair(s)")
    key = scene_key(scene)
    arrays = dict(X=mesh.X, T=mesh.T, F=mesh.F, n_surface=mesh.n_surface, W=W, kinematic=kinematic,
                  spring_nodes=spring_nodes, pinned_bone=pinned_bone,
                  surface_source=np.asarray(surf.source, np.int64), cap=cap, key=key,
                  n_contact=len(contact))
    for i, (a, b) in enumerate(contact):
        arrays[f"contact_{i}_a"], arrays[f"contact_{i}_b"] = a, b
    model = SceneModel(scene, character, mesh, W, kinematic, spring_nodes, pinned_bone,
                       np.asarray(surf.source, np.int64), cap, contact, key)
    _write_views(model, d, verbose)
    atomic_savez(d / "model.npz", compressed=True, **arrays)   # last: its presence means "complete"
    return model


def _write_views(model: SceneModel, d: Path, verbose: bool) -> None:
    from tetmesh.vtu import write_vtu
    names = model.skeleton.names
    fields = {"dominant_bone": model.W.argmax(axis=1).astype(np.int32),
              "kinematic": model.kinematic.astype(np.int8),
              "pinned_bone": model.pinned_bone.astype(np.int32)}
    top = np.argsort(-model.W.max(axis=0))[:8]
    for j in top:
        fields[f"w_{names[j]}"] = model.W[:, j]
    write_vtu(d / "mesh.vtu", model.mesh, fields)
    try:
        from tetmesh.render import model_picture
        png = model_picture(model, d / "model.png")
        if verbose:
            print(f"[views] {d / 'mesh.vtu'} (ParaView), {png}")
    except ImportError:
        pass


def load_model(scene, out: Path = Path("out")) -> SceneModel | None:
    """The stored model if it exists and its key matches the scene, else None."""
    scene = _resolve(scene)
    p = Path(out) / scene.name / "model.npz"
    if not p.exists():
        return None
    try:
        with np.load(p) as z:
            if str(z["key"]) != scene_key(scene):
                return None
            a = {k: z[k] for k in z.files}
    except Exception:  # a corrupt cache is rebuilt, never trusted
        return None
    mesh = TetMesh(a["X"], a["T"], a["F"], int(a["n_surface"]))
    contact = tuple((a[f"contact_{i}_a"], a[f"contact_{i}_b"]) for i in range(int(a["n_contact"])))
    return SceneModel(scene, _character(scene), mesh, a["W"], a["kinematic"], a["spring_nodes"],
                      a["pinned_bone"], a["surface_source"], a["cap"], contact, str(a["key"]))


def scene_model(scene, out: Path = Path("out"), verbose: bool = True) -> SceneModel:
    """Load the up-to-date model of ``scene`` or build it (see module doc)."""
    scene = _resolve(scene)
    m = load_model(scene, out)
    if m is not None:
        if verbose:
            print(f"[model] {scene.name}: up to date ({m.mesh.n_tets} tets, key {m.key}), reused")
        return m
    return build(scene, out, verbose)
