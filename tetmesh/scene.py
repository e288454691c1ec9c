"""Scenes: a declarative TOML file saying what to simulate, and no more.

A scene names the character, the body region, the mesh resolution, the
material, which bones pin flesh, where skin may touch skin, and where poses
and motions come from. Every table maps onto a frozen dataclass below; an
unknown key or a bad value is a ``SceneError`` that names the key.

>>> s = load("bar")
>>> s.character.source, s.material.model
('procedural', 'invertible_neohookean')
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path

SCENE_DIR = Path(__file__).resolve().parent.parent / "scenes"


class SceneError(ValueError):
    """A scene file that cannot be used; the message names the key and the fix."""


#: tables a ``[[regions]]`` entry may override, merged key by key over the scene's own table
REGION_TABLES = ("mesh", "material", "pins", "contact", "poses")
#: a region's name: its outputs go to ``OUT/<scene>/<region>/``
_REGION_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]*\Z")


@dataclass(frozen=True)
class CharacterSpec:
    """Where the surface, rig and skinning weights come from.

    ``source = "procedural"`` builds ``shape`` ("bar": a two-bone cylinder,
    "blob": a soft mass on one moving bone) from ``length``/``radius``;
    ``source = "anny"`` reads the MakeHuman body with the named ``rig``;
    ``source = "gltf"`` reads the skinned character of the glTF 2.0 file at ``path``.
    """
    source: str = "procedural"
    path: str = ""
    shape: str = "bar"
    rig: str = "game_engine"
    length: float = 0.4
    radius: float = 0.05
    resolution: int = 24

    def _validate(self):
        yield self.source in ("procedural", "anny", "gltf"), "source must be 'procedural', 'anny' or 'gltf'"
        yield self.source != "gltf" or bool(self.path), "source 'gltf' needs path = '<file>.glb' (or .gltf)"
        yield self.shape in ("bar", "blob"), "shape must be 'bar' or 'blob'"
        yield self.rig in ("default", "game_engine", "cmu_mb"), "rig must be one of default, game_engine, cmu_mb"
        yield self.length > 0, "length must be > 0"
        yield self.radius > 0, "radius must be > 0"
        yield self.resolution >= 6, "resolution must be >= 6"


@dataclass(frozen=True)
class RegionSpec:
    """The part of the surface to simulate: vertices whose summed skinning
    weight on ``bones`` is at least ``threshold``. Empty ``bones`` = everything."""
    bones: tuple[str, ...] = ()
    threshold: float = 0.5

    def _validate(self):
        yield 0.0 < self.threshold <= 1.0, "threshold must be in (0, 1]"


@dataclass(frozen=True)
class MeshSpec:
    """TetGen controls: ``max_volume`` (-a, m^3; 0 = none), ``radius_edge``
    and ``min_dihedral`` (-q), and the self-intersection check (-d)."""
    max_volume: float = 0.0
    radius_edge: float = 1.5
    min_dihedral: float = 10.0
    check_intersections: bool = True
    target_edge: float = 0.0

    def _validate(self):
        yield self.max_volume >= 0, "max_volume must be >= 0 (0 disables the bound)"
        yield self.radius_edge >= 1.0, "radius_edge must be >= 1.0 (tetgen -q needs it)"
        yield 0 <= self.min_dihedral < 30, "min_dihedral must be in [0, 30) degrees"
        yield self.target_edge >= 0, "target_edge must be >= 0"


@dataclass(frozen=True)
class MaterialSpec:
    """Hyperelastic flesh: Young's modulus (Pa), Poisson ratio, density (kg/m^3)
    and, for the invertible model, the compression threshold J_t."""
    model: str = "invertible_neohookean"
    youngs: float = 3.0e4
    poisson: float = 0.45
    density: float = 1000.0
    compression_threshold: float = 0.2

    def _validate(self):
        yield self.model in ("invertible_neohookean", "neohookean"), \
            "model must be 'invertible_neohookean' or 'neohookean'"
        yield self.youngs > 0, "youngs must be > 0 (Pa)"
        yield -1.0 < self.poisson < 0.5, "poisson must be in (-1, 0.5)"
        yield self.density > 0, "density must be > 0 (kg/m^3)"
        yield 0.0 < self.compression_threshold < 1.0, "compression_threshold must be in (0, 1)"

    @property
    def mu(self) -> float:
        return self.youngs / (2.0 * (1.0 + self.poisson))

    @property
    def lam(self) -> float:
        return self.youngs * self.poisson / ((1.0 + self.poisson) * (1.0 - 2.0 * self.poisson))


@dataclass(frozen=True)
class PinSpec:
    """Bone proxies: capsules along ``bones`` (empty = every bone of the region)
    of radius ``radius_scale`` x the local flesh thickness; interior nodes inside
    follow their skinned positions as Dirichlet nodes or via penalty springs.

    ``core_depth`` (m, 0 = off): interior nodes deeper than this below the flesh surface (the
    region's surface without its caps) follow too: the skeleton's volume (ribcage, pelvis,
    long bones) that capsules around bone segments do not fill, so that a thick region is
    flesh over a skeleton rather than one soft mass held at its caps."""
    mode: str = "dirichlet"
    bones: tuple[str, ...] = ()
    radius_scale: float = 0.5
    stiffness: float = 1.0e6
    core_depth: float = 0.0

    def _validate(self):
        yield self.mode in ("dirichlet", "spring"), "mode must be 'dirichlet' or 'spring'"
        yield 0.0 < self.radius_scale < 1.0, "radius_scale must be in (0, 1)"
        yield self.stiffness > 0, "stiffness must be > 0"
        yield math.isfinite(self.core_depth) and self.core_depth >= 0, \
            "core_depth must be >= 0 (m below the flesh surface; 0 turns the rigid core off)"


@dataclass(frozen=True)
class ContactSpec:
    """Self-contact between pairs of surface parts, each part named by bones
    (e.g. ``pairs = [[["upperarm_l"], ["spine_02", "spine_03"]]]``); with ``whole_surface``
    every vertex–triangle and edge–edge pair of the region surface that comes within the
    barrier distance (the named pairs then only name the parts the pose filter checks)."""
    pairs: tuple[tuple[tuple[str, ...], tuple[str, ...]], ...] = ()
    dhat: float = 0.0
    stiffness: float = 0.0
    whole_surface: bool = False

    def _validate(self):
        yield self.dhat >= 0, "dhat must be >= 0 (0 = 1 % of the mean edge length)"
        yield self.stiffness >= 0, "stiffness must be >= 0 (0 = from the material)"

    @property
    def enabled(self) -> bool:
        return len(self.pairs) > 0 or self.whole_surface


@dataclass(frozen=True)
class PoseSpec:
    """Quasistatic training poses: ``random`` poses sampled within joint limits
    (seeded) over ``joints``, plus frames of the named ``motions``.

    ``max_skin_penetration`` (metres, 0 = keep all) rejects random poses whose
    skinned surface puts one contact part deeper than this inside the other:
    joint limits are per joint, so uniform sampling also draws arms driven
    centimetres through the torso — poses no body takes and no contact solve
    can separate. Rejected draws are replaced by later draws of the same seed.

    ``compare_every`` (0 = never): about one pose in this many (chosen by its content key) is
    also solved from the skin, and ``stats/multi_equilibrium`` says whether that reached a
    different equilibrium than the kept one (the cost: one cold solve per compared pose).

    ``select``: which poses are solved. "spread" (the default) solves every pose above, in
    waves from rest outward; "active" solves as many, but past the first waves each wave takes
    the candidates where an ensemble of QNNs trained on the poses solved so far disagrees most
    (``qnn.active``). Its candidates are ``candidates`` times ``random`` seeded draws (the
    first ``random`` are the spread run's) and the motions' frames. ``bench/qnn_data.py``
    charts the two against the cost of their ground truth."""
    random: int = 64
    seed: int = 0
    joints: tuple[str, ...] = ()
    amplitude: float = 1.0
    motions: tuple[str, ...] = ()
    max_skin_penetration: float = 0.0
    compare_every: int = 0
    select: str = "spread"
    candidates: int = 3

    def _validate(self):
        yield self.random >= 0, "random must be >= 0"
        yield self.select in ("active", "spread"), \
            f"select must be 'active' (where the QNN ensemble disagrees) or 'spread' (every pose), got {self.select!r}"
        yield self.candidates >= 1, "candidates must be >= 1 (random draws considered per random pose solved)"
        yield self.compare_every >= 0, "compare_every must be >= 0 (0 = never)"
        yield 0.0 < self.amplitude <= 1.0, "amplitude must be in (0, 1] (fraction of the joint range)"
        yield (math.isfinite(self.max_skin_penetration) and self.max_skin_penetration >= 0,
               "max_skin_penetration must be a finite depth in metres >= 0 (0 = keep every pose)")


@dataclass(frozen=True)
class DynamicsSpec:
    """Backward-Euler sequences: frame rate, sub-steps, the motion to fit the
    springs on and the unseen one to evaluate on, and how many seconds of each.
    ``max_frame_step`` (metres) bounds how far a kinematic node may move in one frame:
    a motion that jumps further is refused before any solve (resample it at a higher fps).
    ``integrator``: 'backward_euler' or 'bdf2' (second order at the same cost a step;
    ``fem.dynamics.DynamicsSettings``)."""
    fps: float = 30.0
    substeps: int = 1
    train_motion: str = ""
    test_motion: str = ""
    seconds: float = 2.0
    gravity: float = 0.0
    max_frame_step: float = 0.1
    integrator: str = "backward_euler"

    def _validate(self):
        yield math.isfinite(self.fps) and self.fps > 0, "fps must be a finite number > 0"
        yield (math.isfinite(self.max_frame_step) and self.max_frame_step > 0,
               "max_frame_step must be a finite distance in metres > 0")
        yield self.substeps >= 1, "substeps must be >= 1"
        yield self.seconds > 0, "seconds must be > 0"
        yield math.isfinite(self.gravity), "gravity must be finite"
        yield self.integrator in ("backward_euler", "bdf2"), \
            f"integrator must be 'backward_euler' or 'bdf2', got {self.integrator!r}"


@dataclass(frozen=True)
class QNNSpec:
    """Which QNN decoders the scene trains ('pca': PCA + MLP, 'cnn': the UV displacement-map
    CNN); the better on validation is kept. A small scene may train PCA + MLP alone."""
    kinds: tuple[str, ...] = ("pca", "cnn")

    def _validate(self):
        yield (len(self.kinds) > 0 and set(self.kinds) <= {"pca", "cnn"} and len(set(self.kinds)) == len(self.kinds),
               "kinds must list 'pca' and/or 'cnn', each once")


@dataclass(frozen=True)
class ComposeSpec:
    """How the regions of a multi-region scene are composed onto the whole character surface:
    a region's weight rises from 0 at its caps to 1 at ``width`` metres from them (along the
    surface); a vertex's displacement is the weighted mean of the regions holding it, so where
    two regions overlap the one farther from its own caps (less bound by them) counts more."""
    width: float = 0.15

    def _validate(self):
        yield self.width > 0, "width must be > 0 (metres along the surface from a region's caps)"


@dataclass(frozen=True)
class Scene:
    name: str
    description: str = ""
    character: CharacterSpec = field(default_factory=CharacterSpec)
    region: RegionSpec = field(default_factory=RegionSpec)
    mesh: MeshSpec = field(default_factory=MeshSpec)
    material: MaterialSpec = field(default_factory=MaterialSpec)
    pins: PinSpec = field(default_factory=PinSpec)
    contact: ContactSpec = field(default_factory=ContactSpec)
    poses: PoseSpec = field(default_factory=PoseSpec)
    dynamics: DynamicsSpec = field(default_factory=DynamicsSpec)
    qnn: QNNSpec = field(default_factory=QNNSpec)
    compose: ComposeSpec = field(default_factory=ComposeSpec)
    #: a multi-region scene's regions, each a whole single-region scene named ``<scene>/<region>``
    regions: tuple["Scene", ...] = ()
    # the file it was read from ("" when built in memory): where its outputs belong, not a setting
    path: str = field(default="", compare=False, repr=False)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        for x in (d, *d["regions"]):       # where a file lies is not a setting
            x.pop("path")
        return d

    def digest(self, *parts: str) -> str:
        """Content hash of the named tables (all when none): cache keys."""
        d = self.to_dict()
        if parts:
            d = {k: d[k] for k in parts}
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]

    def bones_named(self) -> set[str]:
        """Every bone name the scene (and each of its regions) mentions (checked against the rig)."""
        names = set(self.region.bones) | set(self.pins.bones) | set(self.poses.joints)
        for a, b in self.contact.pairs:
            names |= set(a) | set(b)
        for r in self.regions:
            names |= r.bones_named()
        return names

    @property
    def region_name(self) -> str:
        """A region scene's own name (after ``<scene>/``); the scene's name otherwise."""
        return self.name.rpartition("/")[2]


def _tuplify(v):
    if isinstance(v, list):
        return tuple(_tuplify(x) for x in v)
    return v


def _coerce(cls, table: dict, where: str, scene: str):
    if not isinstance(table, dict):
        raise SceneError(f"scene '{scene}': [{where}] must be a table, got {type(table).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise SceneError(f"scene '{scene}': unknown key {where}.{unknown[0]} "
                         f"(known keys of [{where}]: {', '.join(sorted(fields))})")
    kw = {}
    for k, v in table.items():
        t = hints[k]
        key = f"{where}.{k}" if where else k
        if t is float:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise SceneError(f"scene '{scene}': {key} must be a number, got {v!r}")
            v = float(v)
            if not math.isfinite(v):    # TOML allows inf and nan; no setting means them
                raise SceneError(f"scene '{scene}': {key} must be a finite number, got {v!r}")
        elif t is int:
            if isinstance(v, bool) or not isinstance(v, int):
                raise SceneError(f"scene '{scene}': {key} must be an integer, got {v!r}")
        elif t is bool:
            if not isinstance(v, bool):
                raise SceneError(f"scene '{scene}': {key} must be true or false, got {v!r}")
        elif t is str:
            if not isinstance(v, str):
                raise SceneError(f"scene '{scene}': {key} must be a string, got {v!r}")
        else:  # tuples of strings (possibly nested)
            if not isinstance(v, list):
                raise SceneError(f"scene '{scene}': {key} must be a list, got {v!r}")
            v = _tuplify(v)
        kw[k] = v
    obj = cls(**kw)
    if hasattr(obj, "_validate"):
        for ok, msg in obj._validate():
            if not ok:
                raise SceneError(f"scene '{scene}': [{where}] {msg}")
    return obj


def parse(data: dict, name: str = "<memory>") -> Scene:
    """Build a validated ``Scene`` from a parsed TOML dict."""
    tables = {f.name: f.type for f in dataclasses.fields(Scene) if f.name != "path"}
    hints = typing.get_type_hints(Scene)
    unknown = sorted(set(data) - set(tables))
    if unknown:
        raise SceneError(f"scene '{name}': unknown top-level key '{unknown[0]}' "
                         f"(known: {', '.join(sorted(tables))})")
    kw = {"name": data.get("name", name)}
    if not isinstance(kw["name"], str) or not kw["name"]:
        raise SceneError(f"scene '{name}': name must be a non-empty string")
    if "description" in data:
        kw["description"] = str(data["description"])
    for k, v in data.items():
        if k in ("name", "description", "regions"):
            continue
        kw[k] = _coerce(hints[k], v, k, kw["name"])
    if kw.get("contact") and kw["contact"].pairs:
        _check_pairs(kw["contact"].pairs, kw["name"], "contact.pairs")
        bones = kw["region"].bones if "region" in kw else ()
        if bones:
            _pairs_inside(kw["contact"].pairs, set(bones), kw["name"], "contact.pairs", "[region] bones")
    if "regions" in data:
        kw["regions"] = _regions(data, kw["name"])
    return Scene(**kw)


def _check_pairs(pairs, scene: str, key: str) -> None:
    for p in pairs:
        if len(p) != 2 or not all(isinstance(g, tuple) and g for g in p):
            raise SceneError(f"scene '{scene}': {key} entries must be [[bones...], [bones...]], got {p!r}")


def _pairs_inside(pairs, bones: set, scene: str, key: str, where: str) -> None:
    """Both parts of every contact pair must be flesh of the region that simulates them."""
    for a, b in pairs:
        out = sorted((set(a) | set(b)) - bones)
        if out:
            raise SceneError(f"scene '{scene}': {key} pair {[list(a), list(b)]} has parts outside the region "
                             f"({', '.join(out)} not in {where}): add them to the region's bones, or move "
                             "the pair to the region that holds both parts")


def _regions(data: dict, name: str) -> tuple[Scene, ...]:
    """The ``[[regions]]`` of a multi-region scene, each parsed as a whole single-region scene:
    the scene's tables, with the entry's ``bones``/``threshold`` as its ``[region]`` and its
    ``mesh``/``pins``/``contact``/``poses`` tables merged over the scene's. A scene-level contact
    pair goes to every region holding both its parts; a pair no region holds is an error."""
    entries = data["regions"]
    if not isinstance(entries, list) or not entries or not all(isinstance(e, dict) for e in entries):
        raise SceneError(f"scene '{name}': regions must be an array of tables ([[regions]] with name, bones, ...)")
    if "region" in data:
        raise SceneError(f"scene '{name}': give either [region] (one region) or [[regions]] (several), not both")
    base = {k: v for k, v in data.items() if k not in ("name", "description", "regions", "region", "contact")}
    shared = data.get("contact", {}) if isinstance(data.get("contact", {}), dict) else {}
    shared_pairs = _tuplify(shared.get("pairs", []))
    out, seen, held = [], set(), [False] * len(shared_pairs)
    allowed = {"name", "bones", "threshold", *REGION_TABLES}
    for i, e in enumerate(entries):
        rname = e.get("name")
        where = f"regions[{i}]" + (f" ('{rname}')" if isinstance(rname, str) else "")
        if not isinstance(rname, str) or not _REGION_NAME.match(rname):
            raise SceneError(f"scene '{name}': {where}.name must be a name of letters, digits, '_' or '-', "
                             f"got {rname!r}")
        if rname in seen:
            raise SceneError(f"scene '{name}': two regions are named '{rname}': give each its own name")
        seen.add(rname)
        unknown = sorted(set(e) - allowed)
        if unknown:
            raise SceneError(f"scene '{name}': unknown key {where}.{unknown[0]} (known: {', '.join(sorted(allowed))})")
        if not isinstance(e.get("bones"), list) or not e["bones"]:
            raise SceneError(f"scene '{name}': {where}.bones must be a non-empty list of the region's bones")
        region = {"bones": e["bones"]} | ({"threshold": e["threshold"]} if "threshold" in e else {})
        rdata = dict(base, name=f"{name}/{rname}", region=region)
        for t in REGION_TABLES:
            if t in e and not isinstance(e[t], dict):
                raise SceneError(f"scene '{name}': {where}.{t} must be a table")
            merged = dict(base.get(t, {}) if isinstance(base.get(t, {}), dict) else {}) | e.get(t, {})
            if t == "contact":
                own = _tuplify(merged.get("pairs", []))
                _check_pairs(own, name, f"{where}.contact.pairs")
                _pairs_inside(own, set(e["bones"]), name, f"{where}.contact.pairs", f"{where}.bones")
                mine = [j for j, p in enumerate(shared_pairs) if len(p) == 2 and set(p[0]) | set(p[1]) <= set(e["bones"])]
                for j in mine:
                    held[j] = True
                merged = dict(shared, **{k: v for k, v in merged.items() if k != "pairs"})
                merged["pairs"] = [list(map(list, p)) for p in own + tuple(shared_pairs[j] for j in mine)]
            if merged:
                rdata[t] = merged
        out.append(parse(rdata, f"{name}/{rname}"))
    _check_pairs(shared_pairs, name, "contact.pairs")
    for j, ok in enumerate(held):
        if not ok:
            a, b = shared_pairs[j]
            raise SceneError(f"scene '{name}': contact.pairs pair {[list(a), list(b)]} has parts no single region "
                             "holds: add both parts' bones to one region, or drop the pair")
    return tuple(out)


def path_of(name_or_path: str | Path) -> Path:
    """The scene file of a shipped scene's name or of a path (a directory is returned as is,
    for ``load`` to refuse, unless a shipped scene has its name)."""
    p = Path(name_or_path)
    shipped = SCENE_DIR / f"{name_or_path}.toml"
    if p.suffix == ".toml" or p.is_file() or (p.is_dir() and not shipped.exists()):
        return p
    return shipped


def load(name_or_path: "str | Path | Scene") -> Scene:
    """Load ``scenes/<name>.toml`` (or a path to a TOML file); a ``Scene`` is returned as is."""
    if isinstance(name_or_path, Scene):
        return name_or_path
    p = path_of(name_or_path)
    known = ", ".join(sorted(q.stem for q in SCENE_DIR.glob("*.toml")))
    if p.is_dir():
        raise SceneError(f"--scene {p} is a directory: pass a scene name ({known}) or a .toml file")
    if not p.exists():
        raise SceneError(f"no scene file {p} (shipped scenes: {known})")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"scene file {p} is not valid TOML: {e}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SceneError(f"scene file {p} cannot be read ({e}); pass a readable .toml file") from None
    scene = parse(data, p.stem)
    src = str(p.resolve())
    return dataclasses.replace(scene, path=src,
                               regions=tuple(dataclasses.replace(r, path=src) for r in scene.regions))


def available() -> list[str]:
    return sorted(q.stem for q in SCENE_DIR.glob("*.toml"))
