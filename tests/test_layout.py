"""The package's layout, read from its source (docs/architecture.md): core/ in folders by the paper's sections,
each importing only what lies below it; no module over 600 lines and no function over 80; no private name used
outside its module; the stages thin (read, call, write) and only the assess stage judging.
"""

from __future__ import annotations

import ast
from pathlib import Path

from conftest import REPO

PACKAGE = REPO / "pipeline"
CORE_FOLDERS = ("camera", "measure", "block", "shell", "epochs")
# what each folder of core/ may import besides itself and core's common modules (convergence, covariance, compiled)
CORE_BELOW = {"camera": set(), "measure": {"camera"}, "block": {"camera"}, "shell": {"camera"}, "epochs": {"camera", "shell"}}
MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 80


def _modules():
    return sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


def _name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imported(path: Path) -> set[str]:
    """The absolute names of the package modules (or their attributes) ``path`` imports."""
    package = _name(path) if path.name == "__init__.py" else _name(path).rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            out |= {f"{base}.{alias.name}" for alias in node.names}
        elif isinstance(node, ast.Import):
            out |= {alias.name for alias in node.names}
    return {name for name in out if name.startswith("pipeline.")}


def test_core_is_in_folders_each_importing_only_what_lies_below():
    core = PACKAGE / "core"
    loose = sorted(p.name for p in core.glob("*.py") if p.name != "__init__.py")
    assert loose == ["compiled.py", "convergence.py", "covariance.py"], loose  # the common modules, nothing else
    for folder in CORE_FOLDERS:
        assert ast.get_docstring(ast.parse((core / folder / "__init__.py").read_text())), folder
    for path in core.rglob("*.py"):
        assert not any(name.startswith(("pipeline.io", "pipeline.render", "pipeline.stages", "pipeline.assess"))
                       for name in _imported(path)), path  # no I/O, no upward import
        parts = path.relative_to(core).parts
        if len(parts) < 2:
            continue
        used = {name.split(".")[2] for name in _imported(path) if name.startswith("pipeline.core.")}
        used &= set(CORE_FOLDERS)
        assert used <= CORE_BELOW[parts[0]] | {parts[0]}, (path, used)


def test_no_module_over_600_lines_nor_function_over_80():
    for path in _modules():
        text = path.read_text()
        assert text.count("\n") <= MAX_MODULE_LINES, (path, text.count("\n"))
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                assert length <= MAX_FUNCTION_LINES, (path, node.name, length)


def test_no_private_name_is_used_outside_its_module():
    for path in _modules():
        tree = ast.parse(path.read_text())
        aliases = _module_aliases(tree)
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                private = [a.name for a in node.names if a.name.startswith("_") and not a.name.startswith("__")]
                assert not private, (path, private)
            elif (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                  and node.attr.startswith("_") and not node.attr.startswith("__")):
                raise AssertionError(f"{path}: {node.value.id}.{node.attr}")


def _module_aliases(tree: ast.Module) -> set[str]:
    """The names under which a module imports the package's modules (``from ..core.shell import zones as sz``)."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.level or (node.module or "").startswith("pipeline")):
            out |= {a.asname or a.name for a in node.names}
        elif isinstance(node, ast.Import):
            out |= {(a.asname or a.name).split(".")[0] for a in node.names if a.name.startswith("pipeline")}
    return out


def test_only_the_assess_stage_judges():
    """The verdicts are made once (pipeline/assess/): the render and report stages, the document and the fleet
    index import none of its judging modules and print what findings.json holds."""
    for path in [*(PACKAGE / "render").glob("*.py"), PACKAGE / "stages" / "render.py", PACKAGE / "stages" / "report.py",
                 PACKAGE / "fleet.py"]:
        assert not any(name.startswith("pipeline.assess") for name in _imported(path)), path
