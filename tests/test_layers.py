"""The layout's import rules, read from the source (every import, function-local ones too).

- the module import graph has no cycle;
- floors: ``tetmesh``, ``fem`` and ``springs`` import none of the project's other packages;
  ``qnn`` may import ``tetmesh`` only; ``pipelines`` (and ``bench``) sit on top and nothing
  imports them from below;
- no module imports another module's private (underscore) names.
"""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("tetmesh", "fem", "springs", "qnn", "pipelines", "bench")
ALLOWED = {"tetmesh": set(), "fem": set(), "springs": set(), "qnn": {"tetmesh"},
           "pipelines": {"tetmesh", "fem", "springs", "qnn"},
           "bench": {"tetmesh", "fem", "springs", "qnn", "pipelines"}}


def modules() -> dict:
    """{dotted module name: path} of every project module (a package as its ``__init__``)."""
    out = {}
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(p.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = p
    return out


MODULES = modules()


def _target(name: str) -> str | None:
    """The project module an imported dotted name refers to (the longest existing prefix)."""
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        if ".".join(parts[:k]) in MODULES:
            return ".".join(parts[:k])
    return None


def imports(mod: str) -> list:
    """[(imported module, imported names, line)] of one module, relative imports resolved."""
    path = MODULES[mod]
    package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(_target(a.name), (), node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(up + ([base] if base else []))
            # ``from pkg import sub`` runs pkg's __init__ too: an edge to both
            out.append((_target(base), (), node.lineno))
            for a in node.names:
                sub = _target(f"{base}.{a.name}")
                if sub is not None and sub != _target(base):
                    out.append((sub, (), node.lineno))
                else:
                    out.append((_target(base), (a.name,), node.lineno))
    return [(t, names, line) for t, names, line in out if t is not None and t != mod]


GRAPH = {m: imports(m) for m in MODULES}


def test_the_import_graph_has_no_cycle():
    state, stack, cycles = {}, [], []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for t, _, _ in GRAPH[m]:
            if state.get(t) == "open":
                cycles.append(stack[stack.index(t):] + [t])
            elif t not in state:
                visit(t)
        stack.pop()
        state[m] = "done"
    for m in sorted(GRAPH):
        if m not in state:
            visit(m)
    assert not cycles, "import cycles (break them with a shared lower module):\n" + "\n".join(
        " -> ".join(c) for c in cycles)


def test_imports_point_down_the_floors():
    bad = [f"{m}:{line} imports {t}" for m, edges in GRAPH.items() for t, _, line in edges
           if t.split(".")[0] != m.split(".")[0] and t.split(".")[0] not in ALLOWED[m.split(".")[0]]]
    assert not bad, "upward or sideways imports (see DESIGN.md, floors):\n" + "\n".join(bad)


def test_no_module_imports_another_modules_private_names():
    bad = [f"{m}:{line} imports {t}.{n}" for m, edges in GRAPH.items() for t, names, line in edges
           for n in names if n.startswith("_") and not n.startswith("__")]
    assert not bad, "private names imported across modules (make them public where they belong):\n" + \
        "\n".join(bad)


def test_the_graph_is_read():
    """Not trivially empty: known edges are found, function-local imports included."""
    assert len(MODULES) > 100
    assert "tetmesh.skinning" in {t for t, _, _ in GRAPH["pipelines.samples"]}     # function-local
    assert "pipelines.motion" in {t for t, _, _ in GRAPH["pipelines.retarget"]}
