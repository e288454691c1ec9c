"""Code content keys: documentation edits keep them, code edits change them, and the model key
covers every tetmesh module the model builder reaches."""
import ast
from pathlib import Path

from tetmesh import build
from tetmesh.code import code_text, source_digest

TETMESH = Path(build.__file__).resolve().parent
# reached by tetmesh.build but not deciding what model.npz holds (each for the stated reason)
NOT_KEYED = {"io": "atomic writes", "code": "the digest itself", "scene": "keyed by the scene's tables",
             "gltf": "keyed in scene_key with the file's bytes", "quality": "the quality report",
             "render": "pictures", "vtu": "the VTU export", "skinning": "used when posing, not stored"}


def test_docstrings_and_comments_do_not_change_the_code_text_and_code_does(tmp_path):
    a = 'def f(x):\n    """Doc."""\n    return x + 1  # one\n'
    b = 'def f(x):\n    """Other words."""\n    # a comment\n    return x + 1\n'
    c = 'def f(x):\n    """Doc."""\n    return x + 2\n'
    assert code_text(a) == code_text(b) != code_text(c)
    p = tmp_path / "m.py"
    p.write_text(a)
    d = source_digest(p)
    p.write_text(b)
    assert source_digest(p) == d
    p.write_text(c)
    assert source_digest(p) != d


def _tetmesh_imports(name: str, seen: set) -> set:
    if name in seen or not (TETMESH / f"{name}.py").exists():
        return seen
    seen.add(name)
    for node in ast.walk(ast.parse((TETMESH / f"{name}.py").read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "tetmesh":
            parts = node.module.split(".")
            for sub in ([parts[1]] if len(parts) > 1 else [a.name for a in node.names]):
                _tetmesh_imports(sub, seen)
    return seen


def test_the_model_key_covers_every_module_the_builder_reaches():
    reached = _tetmesh_imports("build", set())
    assert {"tetgen", "mesh", "weights", "surface"} <= reached
    missing = reached - set(build._CODE) - set(NOT_KEYED)
    assert not missing, f"tetmesh.build reaches {sorted(missing)} but its code is not in the model key"
