"""The code each stage runs, from the package's imports, and the settings it reads (``python -m pipeline
code-deps``, for Make).

A stage's outputs are stale when any module it imports changed, however deep the import. The Makefile
does not list modules by hand (a list kept by hand missed ``core/block/kernels.py``, and the fit then stayed up
to date when its kernels changed): it includes a fragment this module writes, one variable per stage,

    CODE_fit := pipeline/__main__.py pipeline/stages/fit.py pipeline/core/shell/hyperboloid.py ...

the closure of the package-internal imports (``import pipeline.x``, ``from .x import y``, ``from ..core
import a, b``; inside functions too, where a stage imports lazily) of the stage's module and of the command
line's own body (which imports the stage by name, and its other commands' modules in their functions), read
from the source with :mod:`ast` (no module is imported). ``tests/test_make.py`` holds it to the modules a stage
really loads.

Beside it, ``SETTINGS_<stage> := design tolerance fit``: the tables of project.toml the stage declares (its
module's ``SETTINGS``, read from the source too), which :func:`pipeline.io.settings.load_settings` lets it read
and no other; the Makefile makes the stage depend on exactly those ``settings/<table>.json`` files.
"""

from __future__ import annotations

import ast
import functools
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent
ROOT = PACKAGE.parent


def _module_file(name: str) -> Path | None:
    """The file of module ``pipeline.a.b`` (a package's ``__init__.py``), or None outside the package."""
    parts = name.split(".")
    if parts[0] != PACKAGE.name:
        return None
    path = ROOT.joinpath(*parts)
    if (path / "__init__.py").is_file():
        return path / "__init__.py"
    return path.with_suffix(".py") if path.with_suffix(".py").is_file() else None


def _statements(body: list) -> list:
    """Every statement of ``body`` and, in turn, of the blocks inside it (functions, classes, if, try, with,
    loops, match): where an import can stand, without the expressions ast.walk would visit too."""
    out, todo = [], list(body)
    while todo:
        node = todo.pop()
        out.append(node)
        for field in ("body", "orelse", "finalbody", "handlers", "cases"):
            todo += [child for child in getattr(node, field, ()) if isinstance(child, ast.AST)]
    return out


@functools.lru_cache(maxsize=None)
def _imports(path: Path, top_level_only: bool = False) -> frozenset[str]:
    """The package-internal modules ``path`` imports (absolute names; ``from .x import y`` also names ``.x.y``,
    which is a module when y is one); with ``top_level_only``, those of the module's own body only.  Each file is
    parsed once per process (every stage's closure reads the shared modules again)."""
    package = ".".join(path.relative_to(ROOT).parent.parts)  # the module's package (a package's own, for __init__)
    out = set()
    tree = ast.parse(path.read_text(), str(path))
    for node in (tree.body if top_level_only else _statements(tree.body)):
        if isinstance(node, ast.Import):
            out |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            out.add(base)
            out |= {f"{base}.{alias.name}" for alias in node.names}
    return frozenset(out)


def closure(*modules: str, shallow: tuple = ()) -> list[Path]:
    """Every package file the ``modules`` import, directly or not, with the packages' ``__init__.py`` on the way;
    sorted.  Of the ``shallow`` modules only the imports of their own body count (the command line imports a
    stage, or the simulator, in the function that runs it)."""
    seen: set[Path] = set()
    todo = list(modules)
    shallow_files = {_module_file(name) for name in shallow}
    while todo:
        name = todo.pop()
        parts = name.split(".")
        for k in range(1, len(parts) + 1):  # importing a.b.c runs a/__init__.py and a/b/__init__.py first
            path = _module_file(".".join(parts[:k]))
            if path is not None and path not in seen:
                seen.add(path)
                todo += sorted(_imports(path, top_level_only=path in shallow_files))
    return sorted(seen)


def stage_code(stages: dict) -> dict[str, list[Path]]:
    """Per stage of ``stages`` (name -> module), the files it runs: the command line's and its own closure."""
    main = f"{PACKAGE.name}.__main__"
    return {name: closure(main, module, shallow=(main,)) for name, module in stages.items()}


def declared_settings(module: str) -> tuple[str, ...]:
    """The tables of project.toml the stage module ``module`` declares it reads: its ``SETTINGS``, a tuple of
    names (a ValueError where the module has none, or not as a literal)."""
    tree = ast.parse(_module_file(module).read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "SETTINGS" for t in node.targets):
            return tuple(ast.literal_eval(node.value))
    raise ValueError(f"{module} declares no SETTINGS (the tables of project.toml it reads)")


def make_fragment(stages: dict) -> str:
    """The Make fragment: ``CODE_<stage> := <files>`` (absolute paths) and ``SETTINGS_<stage> := <tables>``, one
    line each per stage."""
    lines = ["# written by python -m pipeline code-deps: the code each stage runs and the settings it reads "
             "(pipeline/codedeps.py)"]
    for name, files in stage_code(stages).items():
        lines.append(f"CODE_{name} := " + " ".join(str(f) for f in files))
        lines.append(f"SETTINGS_{name} := " + " ".join(declared_settings(stages[name])))
    return "\n".join(lines) + "\n"
