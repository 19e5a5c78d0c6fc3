"""Every third-party package tapkit imports unconditionally is declared in pyproject.toml.

An import that is only a transitive dependency (tqdm came with Lightning) works until the
package that brought it drops it; the install then breaks for a reason nobody changed.
Imports guarded by ``except ImportError`` are optional (Pillow, TensorBoard) and exempt.
"""

from __future__ import annotations

import ast
import importlib.metadata as metadata
import re
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

#: Optional imports the ImportError-guard rule cannot see, each with why it is optional.
OPTIONAL = {
    # viz.overlay's text drawing imports Pillow only after _font() found it importable.
    "PIL": "tapkit/viz/overlay.py",
}


def _guarded(node: ast.Try) -> bool:
    """Whether a ``try`` catches ImportError (or its subclass ModuleNotFoundError)."""
    for handler in node.handlers:
        caught = handler.type
        names = caught.elts if isinstance(caught, ast.Tuple) else [caught]
        if any(isinstance(n, ast.Name) and n.id in ("ImportError", "ModuleNotFoundError")
               for n in names):
            return True
    return False


def _required_imports(tree: ast.AST, guarded: bool = False) -> set[str]:
    """Top-level names of the modules a tree imports outside ImportError guards."""
    found: set[str] = set()
    for child in ast.iter_child_nodes(tree):
        if isinstance(child, ast.Import) and not guarded:
            found |= {alias.name.split(".")[0] for alias in child.names}
        elif (isinstance(child, ast.ImportFrom) and not guarded and child.level == 0
              and child.module):
            found.add(child.module.split(".")[0])
        elif isinstance(child, ast.Try):
            for part in child.body:
                found |= _required_imports(ast.Module([part], []), guarded or _guarded(child))
            for part in [*child.handlers, *child.orelse, *child.finalbody]:
                found |= _required_imports(part, guarded)
        else:
            found |= _required_imports(child, guarded)
    return found


def _declared() -> set[str]:
    tomllib = pytest.importorskip("tomllib", reason="tomllib is in the stdlib from Python 3.11")
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    names = {re.split(r"[<>=!~;\[ ]", dep, maxsplit=1)[0] for dep in project["dependencies"]}
    return {name.lower().replace("_", "-") for name in names}


def test_guard_detection():
    tree = ast.parse(
        "import a\n"
        "def f():\n    from b.c import d\n"
        "try:\n    import e\nexcept ImportError:\n    import g\n"
        "try:\n    import h\nexcept (ValueError, ModuleNotFoundError):\n    pass\n"
        "try:\n    import k\nexcept ValueError:\n    pass\n"
    )
    assert _required_imports(tree) == {"a", "b", "g", "k"}


def test_every_unconditional_import_is_a_declared_dependency():
    imported: dict[str, set[str]] = {}
    for path in sorted((REPO / "tapkit").rglob("*.py")):
        for name in _required_imports(ast.parse(path.read_text(), str(path))):
            imported.setdefault(name, set()).add(str(path.relative_to(REPO)))
    third_party = set(imported) - set(sys.stdlib_module_names) - {"tapkit", *OPTIONAL}
    distributions = metadata.packages_distributions()
    declared = _declared()
    missing = {}
    for module in sorted(third_party):
        dists = {d.lower().replace("_", "-") for d in distributions.get(module, [module])}
        if not dists & declared:
            missing[module] = sorted(imported[module])
    assert not missing, (
        f"imported by tapkit but not in pyproject.toml's [project] dependencies: {missing}"
    )
