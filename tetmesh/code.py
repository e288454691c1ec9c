"""Content keys of source code: a module's syntax tree without docstrings or comments.

The one owner of "what code decides an output": the model key (``tetmesh.build``) and every
stage, learn and report key (``pipelines.manifest``) digest modules through it, so editing
documentation never invalidates stored results and editing code always does.
"""
from __future__ import annotations

import ast
import hashlib
from pathlib import Path


def code_text(source: str) -> str:
    """The code of a module without comments, docstrings or layout (its AST dump); text that
    does not parse is kept as is."""
    try:
        tree = ast.parse(source)
    except SyntaxError:
        return source
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list) and body and isinstance(body[0], ast.Expr) \
                and isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str):
            node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree)


def source_digest(path: Path) -> str:
    """16 hex digits over one module's code (``code_text``)."""
    return hashlib.sha256(code_text(Path(path).read_text()).encode()).hexdigest()[:16]
