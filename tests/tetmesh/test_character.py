import numpy as np
import pytest

from tetmesh import character
from tetmesh.character import Character, load_anny, read_obj


@pytest.fixture(scope="module", params=character.RIGS)
def body(request):
    return load_anny(request.param)


def test_body_surface_is_the_closed_body_group():
    b = load_anny("game_engine")
    assert b.V.shape == (13380, 3) and b.F.shape == (2 * 13378, 3)
    m = b.surface()
    assert m.is_watertight and m.is_winding_consistent
    assert m.euler_number == 2                            # one closed sphere-like surface
    assert 0.04 < b.volume() < 0.09                       # m³: a ~60 kg adult
    height = np.ptp(b.V[:, 2])
    assert 1.5 < height < 1.9 and np.ptp(b.V[:, 1]) < 0.5   # metres, Z up


def test_body_faces_minus_y():
    b = load_anny("game_engine")
    s = b.skeleton
    foot, ball = s.index("foot_l"), s.index("ball_l")
    assert s.tails[ball, 1] < s.heads[foot, 1] - 0.05     # toes point to −Y (Blender front)
    assert s.heads[s.index("head"), 2] > s.heads[s.index("pelvis"), 2] + 0.4


def test_weights_rows_sum_to_one_and_match_the_rig(body):
    W = body.W
    assert W.shape == (13380, body.n_bones)
    assert np.abs(W.sum(axis=1) - 1.0).max() < 1e-12
    assert W.min() >= 0.0
    assert body.n_bones == {"anny_default": 163, "anny_game_engine": 53, "anny_cmu_mb": 31}[body.name]
    # weights follow the anatomy: the left hand's vertices lie at +x, beyond the elbow
    s = body.skeleton
    hand = {"anny_default": "wrist.L", "anny_game_engine": "hand_l", "anny_cmu_mb": "LeftHand"}[body.name]
    on_hand = W.argmax(axis=1) == s.index(hand)
    assert on_hand.sum() > 20 and body.V[on_hand, 0].min() > 0.3


def _kabsch(P, Q):
    Pc, Qc = P - P.mean(0), Q - Q.mean(0)
    U, _, Vt = np.linalg.svd(Pc.T @ Qc)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    return Vt.T @ D @ U.T


@pytest.mark.parametrize("rig", character.RIGS)
def test_joints_match_default_position_after_axis_mapping(rig):
    """Joints computed from the mesh vs the rig's recorded ``default_position``.

    The recorded values come from MPFB's default body, not the raw base mesh,
    so they differ by a few cm (measured max 6.2 cm, median 3.1 / 5.5 / 3.4 cm
    for default / game_engine / cmu_mb). The OBJ→world map 0.1·Rx(90°) is
    what aligns them: the best rotation between the two sets is < 1° (measured
    0.3-0.6°), while reading the OBJ as Y-up leaves ~0.5-0.9 m errors.
    """
    obj = character._base_obj()
    j = character.rig_joints(rig, obj.v @ character.OBJ_TO_WORLD.T, obj.groups)
    P, Q = np.r_[j.heads, j.tails], np.r_[j.default_heads, j.default_tails]
    err = np.linalg.norm(P - Q, axis=1)
    assert err.max() < 0.07 and np.median(err) < 0.06
    R = _kabsch(P, Q)
    assert np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))) < 1.0
    y_up = character.rig_joints(rig, 0.1 * obj.v, obj.groups)
    err_y = np.linalg.norm(np.r_[y_up.heads, y_up.tails] - Q, axis=1)
    assert np.median(err_y) > 5 * np.median(err)
    # and the skeleton carries the computed joints
    s = load_anny(rig).skeleton
    assert s.names == j.names and np.array_equal(s.heads, j.heads)


def test_every_strategy_is_computed():
    obj = character._base_obj()
    X = obj.v @ character.OBJ_TO_WORLD.T
    cube = np.unique(obj.groups["joint-l-elbow"][0])
    assert len(cube) == 8
    assert np.allclose(character.joint_position(X, obj.groups, {"strategy": "CUBE", "cube_name": "joint-l-elbow"},
                                                "b", "head"), X[cube].mean(0))
    assert np.array_equal(character.joint_position(X, obj.groups, {"strategy": "VERTEX", "vertex_index": 42},
                                                   "b", "head"), X[42])
    assert np.allclose(character.joint_position(X, obj.groups, {"strategy": "MEAN", "vertex_indices": [1, 5]},
                                                "b", "head"), X[[1, 5]].mean(0))
    with pytest.raises(ValueError, match="unsupported strategy"):
        character.joint_position(X, obj.groups, {"strategy": "HEAD_OF"}, "b", "tail")
    with pytest.raises(ValueError, match="not in base.obj"):
        character.joint_position(X, obj.groups, {"strategy": "CUBE", "cube_name": "joint-x"}, "b", "tail")


def test_uvs_cover_every_corner_with_seams():
    b = load_anny("game_engine")
    assert b.face_uv.shape == b.F.shape
    assert b.uv.min() >= 0.0 and b.uv.max() <= 1.0
    assert len(b.uv) > b.n_vertices                      # seams: several uv per vertex
    # a vertex maps to one uv away from seams: most vertices have exactly one
    pairs = np.unique(np.c_[b.F.ravel(), b.face_uv.ravel()], axis=0)
    per_vertex = np.bincount(pairs[:, 0], minlength=b.n_vertices)
    assert per_vertex.min() >= 1 and np.mean(per_vertex == 1) > 0.85


def test_load_parses_and_is_cached():
    """The OBJ parses with its counts (its speed: bench/fast_paths.py) and loads are cached."""
    obj = read_obj(character.anny_data_dir() / "3dobjs" / "base.obj")
    assert obj.v.shape == (19158, 3) and obj.vt.shape == (21334, 2)
    assert obj.groups["body"][0].shape == (13378, 4)
    a = load_anny("cmu_mb")
    assert load_anny("cmu_mb") is a and load_anny(rig="cmu_mb") is a
    with pytest.raises(ValueError):
        a.V[0, 0] = 1.0                                  # shared cached arrays are read-only


def test_unknown_rig_names_the_choices():
    with pytest.raises(ValueError, match="game_engine"):
        load_anny("mixamo_typo")


def test_missing_asset_says_how_to_install(monkeypatch, tmp_path):
    monkeypatch.setenv("FLESHFORGE_ANNY_DATA", str(tmp_path))
    with pytest.raises(FileNotFoundError, match=r"pip install --no-deps anny==0\.6\.2"):
        character.anny_data_dir()
    monkeypatch.delenv("FLESHFORGE_ANNY_DATA")
    monkeypatch.setattr(character.importlib.util, "find_spec", lambda name: None)
    with pytest.raises(FileNotFoundError, match=r"pip install --no-deps anny==0\.6\.2"):
        character.anny_data_dir()


def test_read_obj_groups_and_formats(tmp_path):
    p = tmp_path / "cube.obj"
    v = "\n".join(f"v {x} {y} {z}" for x in (0, 1) for y in (0, 1) for z in (0, 1))
    p.write_text(v + "\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\ng sides\nf 1/1 2/2 4/3 3/4\nf 5/1 7/2 8/3 6/4\n"
                 "g tri\nf 1 2 3\n")
    obj = read_obj(p)
    assert obj.v.shape == (8, 3) and obj.vt.shape == (4, 2)
    assert obj.groups["sides"][0].tolist() == [[0, 1, 3, 2], [4, 6, 7, 5]]
    assert obj.groups["sides"][1].tolist() == [[0, 1, 2, 3]] * 2
    assert obj.groups["tri"][0].tolist() == [[0, 1, 2]] and (obj.groups["tri"][1] == -1).all()
    p.write_text(v + "\ng mixed\nf 1 2 3\nf 1 2 4 3\n")
    with pytest.raises(ValueError, match="mixes polygon sizes"):
        read_obj(p)


def test_quad_split_keeps_winding_and_takes_the_short_diagonal():
    V = np.array([[0, 0, 0], [2, 0, 0], [2.2, 1, 0], [0, 1, 0]], float)   # 0-2 longer than 1-3
    q = np.array([[0, 1, 2, 3]])
    tris = character.split_quads(q, character.quad_split(V, q))
    assert tris.tolist() == [[0, 1, 3], [1, 2, 3]]
    n = np.cross(V[tris[:, 1]] - V[tris[:, 0]], V[tris[:, 2]] - V[tris[:, 0]])
    assert np.all(n[:, 2] > 0)                                       # same side as the quad


def test_character_validates_weights():
    b = load_anny("game_engine")
    W = np.array(b.W)
    W[0] *= 2.0
    with pytest.raises(ValueError, match="rows summing to 1"):
        Character(name="x", V=b.V, F=b.F, W=W, skeleton=b.skeleton, uv=b.uv, face_uv=b.face_uv)
    with pytest.raises(ValueError, match=r"Character.W must be \(n, b\)"):
        Character(name="x", V=b.V, F=b.F, W=b.W[:, :3], skeleton=b.skeleton, uv=b.uv, face_uv=b.face_uv)
