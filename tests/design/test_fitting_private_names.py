"""No module of ``btfkit.fitting`` uses the underscore names of the
per-texel problem and the tile solvers (``problem``, ``lafortune_fit``,
``batched``, ``clustered``, ``modes``, ``selection``, ``residual``): what
they share is public, named without a leading underscore and documented.

The syntax tree of every module under ``src/btfkit/fitting`` is walked for
``from .m import _x`` and for ``m._x`` where ``m`` names an imported module
(imports inside functions count too).
"""

import ast
from pathlib import Path

import btfkit

SRC = Path(btfkit.__file__).parent
FITTING = SRC / "fitting"
#: modules whose underscore names stay inside them (a package counts with its modules)
SOLVERS = {f"btfkit.fitting.{m}" for m in ("problem", "lafortune_fit", "batched", "clustered", "modes", "selection",
                                           "residual")}


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _module_of(path: Path) -> str:
    parts = list(path.relative_to(SRC.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _absolute(node: ast.ImportFrom, path: Path) -> str:
    if not node.level:
        return node.module or ""
    package = _module_of(path).split(".")
    if path.name != "__init__.py":
        package = package[:-1]
    base = package[: len(package) - node.level + 1]
    return ".".join(base + ([node.module] if node.module else []))


def _owned(module: str) -> bool:
    return any(module == s or module.startswith(s + ".") for s in SOLVERS)


def _violations(path: Path, text: str | None = None):
    """(line, what, module owning the name) of every use of another
    module's underscore name in the module at ``path`` (its text, or ``text``)."""
    tree = ast.parse(path.read_text() if text is None else text, str(path))
    own = _module_of(path)
    aliases = {}  # local name → the module it is bound to
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            target = _absolute(node, path)
            for a in node.names:
                if _private(a.name) and target != own:
                    yield node.lineno, f"from {target} import {a.name}", target
                aliases[a.asname or a.name] = f"{target}.{a.name}"
        elif isinstance(node, ast.Import):
            for a in node.names:
                aliases[a.asname or a.name.split(".")[0]] = a.name if a.asname else a.name.split(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases \
                and _private(node.attr):
            yield node.lineno, f"{node.value.id}.{node.attr}", aliases[node.value.id]


def test_no_fitting_module_uses_the_solvers_private_names():
    found = [f"{p.relative_to(SRC)}:{line}: {what}"
             for p in sorted(FITTING.rglob("*.py")) for line, what, target in _violations(p)
             if _owned(target) and target != _module_of(p)]
    assert not found, "\n".join(found)


def test_no_fitting_module_uses_another_fitting_modules_private_names():
    """The same for every module of the package: the driver's job runner and
    worker cache, the factorization's passes are public where shared."""
    found = [f"{p.relative_to(SRC)}:{line}: {what}"
             for p in sorted(FITTING.rglob("*.py")) for line, what, target in _violations(p)
             if target.startswith("btfkit.fitting") and target != _module_of(p)
             and not _module_of(p).startswith(target + ".") and not target.startswith(_module_of(p) + ".")]
    assert not found, "\n".join(found)


def test_the_walk_finds_both_forms_and_resolves_relative_imports():
    text = "from ..problem import _hidden\nfrom .. import problem as pr\nx = pr._other\ny = pr.public\n"
    got = [(w, t) for _, w, t in _violations(FITTING / "batched" / "m.py", text)]
    assert got == [("from btfkit.fitting.problem import _hidden", "btfkit.fitting.problem"),
                   ("pr._other", "btfkit.fitting.problem")]
    # the old shape: the tile solvers reaching into the per-texel module
    old = "from . import lafortune_fit as lf\nlayout = lf._Layout(1, False)\n"
    assert [t for _, _, t in _violations(FITTING / "modes.py", old)] == ["btfkit.fitting.lafortune_fit"]
