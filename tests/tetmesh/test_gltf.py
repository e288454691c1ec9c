import dataclasses

import numpy as np
import pygltflib
import pytest

from tetmesh.build import scene_key
from tetmesh.character import load_anny
from tetmesh.gltf import GltfError, matrix_quaternion, quaternion_matrix, read_gltf, write_gltf
from tetmesh.procedural import bar, from_scene
from tetmesh.rig import euler_xyz, forward_kinematics, random_poses
from tetmesh.scene import SceneError, load, parse
from tetmesh.skinning import lbs


def skin_of(ch, theta):
    return lbs(ch.V, ch.W, forward_kinematics(ch.skeleton, theta))


def assert_same_skin(a, b, n=6, seed=3):
    theta = random_poses(a.skeleton, n, seed=seed)
    xa, xb = skin_of(a, theta), skin_of(b, theta)
    assert np.abs(xa - a.V[None]).max() > 1e-2          # the poses move the skin
    assert np.abs(xa - xb).max() <= 1e-6


@pytest.mark.parametrize("suffix", [".glb", ".gltf"])
def test_bar_round_trip_keeps_surface_weights_rig_and_uvs(suffix, tmp_path):
    ch = bar()
    got = read_gltf(write_gltf(ch, tmp_path / f"bar{suffix}"))
    assert got.skeleton.names == ch.skeleton.names
    assert np.array_equal(got.F, ch.F) and np.array_equal(got.skeleton.parents, ch.skeleton.parents)
    assert np.abs(got.V - ch.V).max() < 1e-6 and np.abs(got.W - ch.W).max() < 1e-6
    assert np.abs(got.skeleton.frames - ch.skeleton.frames).max() < 1e-12
    assert np.abs(got.skeleton.tails - ch.skeleton.tails).max() < 1e-12
    assert np.allclose(got.skeleton.limits, ch.skeleton.limits)
    assert np.abs(got.uv[got.face_uv] - ch.uv[ch.face_uv]).max() < 1e-6     # seams survive
    assert len(np.unique(ch.face_uv)) > ch.n_vertices                       # (there are seams)
    assert_same_skin(ch, got)


def test_makehuman_body_round_trip_skins_to_the_same_positions(tmp_path):
    ch = load_anny("game_engine")
    got = read_gltf(write_gltf(ch, tmp_path / "body.glb"))
    assert got.V.shape == (13380, 3) and got.skeleton.names == ch.skeleton.names
    assert_same_skin(ch, got, n=4, seed=7)


def test_quaternions_round_trip():
    R = euler_xyz(np.random.default_rng(0).uniform(-3, 3, (50, 3)))
    assert np.abs(quaternion_matrix(matrix_quaternion(R)) - R).max() < 1e-12


def _edit(src, dst, fn):
    """Load ``src`` with pygltflib, let ``fn(gl, blob)`` edit it (blob a bytearray), save ``dst``."""
    gl = pygltflib.GLTF2().load(str(src))
    blob = bytearray(gl.binary_blob())
    fn(gl, blob)
    gl.set_binary_blob(bytes(blob))
    gl.save_binary(str(dst))
    return dst


def _view(gl, blob, accessor, dtype):
    a = gl.accessors[accessor]
    v = gl.bufferViews[a.bufferView]
    return np.frombuffer(blob, dtype, count=v.byteLength // np.dtype(dtype).itemsize, offset=v.byteOffset)


def _set(gl, blob, accessor, values):
    v = gl.bufferViews[gl.accessors[accessor].bufferView]
    data = np.ascontiguousarray(values).tobytes()
    blob[v.byteOffset:v.byteOffset + len(data)] = data


@pytest.fixture
def bar_glb(tmp_path):
    return write_gltf(bar(), tmp_path / "bar.glb")


def test_nodes_off_the_bind_pose_give_the_posed_rest_surface_and_guessed_tails(bar_glb, tmp_path):
    ch = bar()
    theta = np.zeros((1, 2, 3))
    theta[0, 1] = [0.0, 0.0, 0.6]

    def pose(gl, blob):
        nd = gl.nodes[1]                      # L = L_rest · Rxyz(θ) (module docstring)
        R = quaternion_matrix(nd.rotation) @ euler_xyz(theta[0, 1])
        nd.rotation = matrix_quaternion(R).tolist()
        for n in gl.nodes:
            n.extras = {}
    got = read_gltf(_edit(bar_glb, tmp_path / "posed.glb", pose))
    assert np.abs(got.V - skin_of(ch, theta)[0]).max() < 1e-6
    assert np.abs(got.V - ch.V).max() > 1e-2
    y = got.skeleton.frames[:, :, 1]
    d = got.skeleton.tails - got.skeleton.heads
    assert np.allclose(np.cross(d, y), 0.0, atol=1e-12) and np.all(np.einsum("ij,ij->i", d, y) > 0)


def test_weights_not_summing_to_one_are_refused(bar_glb, tmp_path):
    def halve(gl, blob):
        acc = gl.meshes[0].primitives[0].attributes.WEIGHTS_0
        _set(gl, blob, acc, 0.5 * _view(gl, blob, acc, np.float32))
    with pytest.raises(GltfError, match="sum to 0.5.*Normalize All"):
        read_gltf(_edit(bar_glb, tmp_path / "w.glb", halve))


def test_a_file_without_a_skin_is_refused(bar_glb, tmp_path):
    def unskin(gl, blob):
        gl.nodes[-1].skin = None
    with pytest.raises(GltfError, match="no skinned mesh.*armature"):
        read_gltf(_edit(bar_glb, tmp_path / "s.glb", unskin))


def test_an_open_surface_is_refused(bar_glb, tmp_path):
    def hole(gl, blob):
        gl.accessors[gl.meshes[0].primitives[0].indices].count -= 3
    with pytest.raises(GltfError, match="not a closed manifold.*fill the holes"):
        read_gltf(_edit(bar_glb, tmp_path / "h.glb", hole))


def test_an_inward_surface_is_refused(bar_glb, tmp_path):
    def flip(gl, blob):
        acc = gl.meshes[0].primitives[0].indices
        _set(gl, blob, acc, _view(gl, blob, acc, np.uint32).reshape(-1, 3)[:, ::-1])
    with pytest.raises(GltfError, match="wound inward.*Recalculate Outside"):
        read_gltf(_edit(bar_glb, tmp_path / "f.glb", flip))


def test_a_mesh_without_uvs_is_refused(bar_glb, tmp_path):
    def no_uv(gl, blob):
        gl.meshes[0].primitives[0].attributes.TEXCOORD_0 = None
    with pytest.raises(GltfError, match="no TEXCOORD_0; unwrap UVs"):
        read_gltf(_edit(bar_glb, tmp_path / "u.glb", no_uv))


def test_a_sheared_armature_is_refused(bar_glb, tmp_path):
    def squash(gl, blob):
        gl.nodes[0].scale = [1.0, 1.0, 0.5]
    with pytest.raises(GltfError, match="non-uniform scale.*Ctrl\\+A"):
        read_gltf(_edit(bar_glb, tmp_path / "sc.glb", squash))


def test_a_missing_file_names_the_scene_key(tmp_path):
    with pytest.raises(GltfError, match=r"\[character\] path"):
        read_gltf(tmp_path / "nope.glb")


def test_scene_source_gltf_loads_the_file_and_keys_on_its_content(bar_glb, tmp_path):
    with pytest.raises(SceneError, match="needs path"):
        parse({"character": {"source": "gltf"}}, "g")
    base = load("bar")
    scene = dataclasses.replace(base, character=dataclasses.replace(base.character, source="gltf",
                                                                    path=str(bar_glb)))
    ch = from_scene(scene.character)
    assert ch.skeleton.names == bar().skeleton.names and ch.n_vertices == bar().n_vertices
    k1 = scene_key(scene)
    write_gltf(dataclasses.replace(bar(), V=bar().V * 1.01), bar_glb)
    assert scene_key(scene) != k1


def test_motion_onto_an_imported_body_matches_the_original_and_a_foreign_rig_names_missing_bones(tmp_path):
    from pipelines.bvh import read_bvh
    from pipelines.poses import MOTION_DIR
    from pipelines.retarget import RetargetError, retarget_bvh
    clip = read_bvh(MOTION_DIR / "cmu_13_30_jumping_jacks.bvh")      # bundled with the code
    ch = load_anny("game_engine")
    got = read_gltf(write_gltf(ch, tmp_path / "body.glb"))
    a = retarget_bvh(clip, ch.skeleton, seconds=0.3).theta
    b = retarget_bvh(clip, got.skeleton, seconds=0.3).theta
    assert np.abs(a).max() > 0.1 and np.abs(a - b).max() < 1e-6
    with pytest.raises(RetargetError, match="rig lacks: .*fix the mapping"):
        retarget_bvh(clip, read_gltf(write_gltf(bar(), tmp_path / "bar.glb")).skeleton, seconds=0.3)


def test_a_gltf_scene_builds_a_tet_model_that_skins_like_its_character(tmp_path):
    from tetmesh.build import scene_model
    base = load("bar")
    ch = bar(length=base.character.length, radius=base.character.radius, resolution=base.character.resolution)
    scene = dataclasses.replace(base, name="bar_gltf", character=dataclasses.replace(
        base.character, source="gltf", path=str(write_gltf(ch, tmp_path / "bar.glb"))))
    m = scene_model(scene, tmp_path / "out", verbose=False)
    n = m.mesh.n_surface
    assert m.mesh.n_tets > 100 and n == ch.n_vertices          # the whole bar is the region: no caps
    assert np.abs(m.mesh.X[:n] - ch.V).max() < 1e-6
    theta = random_poses(m.skeleton, 2, seed=5)
    x = np.einsum("pnij,nj->pni", m.skin_transforms(theta)[:, :n, :, :3], m.mesh.X[:n]) \
        + m.skin_transforms(theta)[:, :n, :, 3]
    assert np.abs(x - skin_of(ch, theta)).max() < 1e-5
