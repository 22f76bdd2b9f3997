"""The import layering of DESIGN.md, enforced over every module of
``src/btfkit`` by walking its syntax tree (imports inside functions count
too).  There is no list of exceptions.

* The foundation (``config``, ``geometry``, ``reflectance``, ``store``)
  imports nothing else of btfkit but the shared modules (``errors``,
  ``progress``, ``workers``), which import only the foundation.
* A stage imports the foundation and stages upstream of it, never one
  downstream: rig → calibration → processing → fitting → viewer.
* The simulator (``rig.sim``) is hardware: only ``cli`` and the pipeline
  modules that ``cli`` calls (``pipeline``, ``run``, ``run_report``) reach into it — and the
  simulator itself.
"""

import ast
from pathlib import Path

import btfkit

SRC = Path(btfkit.__file__).parent
FOUNDATION = {"config", "geometry", "reflectance", "store"}
#: modules every layer may use: errors, progress lines, worker-process lifetimes
SHARED = {"errors", "progress", "workers"}
STAGES = ["rig", "calibration", "processing", "fitting", "viewer"]
TOP = {"cli", "pipeline", "run", "run_report", "__main__", "__init__"}


def _modules():
    for path in sorted(SRC.rglob("*.py")):
        parts = path.relative_to(SRC).with_suffix("").parts
        yield path, parts


def _imports(path: Path, parts: tuple):
    """(line, dotted target inside btfkit) of every import of a btfkit module."""
    tree = ast.parse(path.read_text(), str(path))
    package = list(parts[:-1]) if parts[-1] != "__init__" else list(parts[:-1])
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name == "btfkit" or a.name.startswith("btfkit."):
                    yield node.lineno, a.name.split(".")[1:]
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0:
                if node.module and (node.module == "btfkit" or node.module.startswith("btfkit.")):
                    base = node.module.split(".")[1:]
                else:
                    continue
            else:
                up = node.level - 1
                base = (package[:len(package) - up] if up else package) + (node.module.split(".") if node.module else [])
            if base:
                yield node.lineno, base
            else:  # from btfkit import x / from . import x at the top: each name is a module or package
                for a in node.names:
                    yield node.lineno, [a.name]


def _allowed(src: tuple, target: list) -> bool:
    """May module ``src`` (its parts under btfkit) import btfkit.``target``?"""
    me, it = src[0], target[0]
    if target[:2] == ["rig", "sim"]:  # the simulator is hardware
        return src[:2] == ("rig", "sim") or me in TOP
    if it in SHARED:
        return True
    if me in TOP:
        return True
    if me in SHARED or me in FOUNDATION:
        return it in FOUNDATION
    if me in STAGES:
        return it in FOUNDATION or (it in STAGES and STAGES.index(it) <= STAGES.index(me))
    return False


def test_layering():
    bad = []
    for path, parts in _modules():
        for line, target in _imports(path, parts):
            if not _allowed(parts, target):
                bad.append(f"{path.relative_to(SRC.parent)}:{line}: {'.'.join(parts)} imports btfkit.{'.'.join(target)}")
    assert not bad, "imports against the layering of DESIGN.md:\n" + "\n".join(bad)


def test_the_rules_refuse_what_design_forbids():
    """The checker itself: each rule refuses an import it should, and the walk
    finds imports inside functions."""
    assert not _allowed(("calibration", "workflow"), ["rig", "sim", "board"])
    assert not _allowed(("rig", "connect"), ["rig", "sim", "devices"])
    assert not _allowed(("store", "fit"), ["fitting", "driver"])
    assert not _allowed(("processing", "build"), ["fitting", "samples"])
    assert not _allowed(("geometry", "frames"), ["rig", "camera_link"])
    assert _allowed(("fitting", "driver"), ["processing", "rectify"])
    assert _allowed(("cli", "main"), ["rig", "sim", "dome"])
    assert _allowed(("rig", "sim", "dome"), ["rig", "sim", "optics"])
    probe = SRC / "calibration" / "workflow.py"
    found = list(_imports(probe, ("calibration", "workflow")))
    assert found and all(t for _, t in found)
    tree = ast.parse("def f():\n    from ..rig.sim.board import render_board\n")
    assert any(isinstance(n, ast.ImportFrom) and n.level == 2 for n in ast.walk(tree))
