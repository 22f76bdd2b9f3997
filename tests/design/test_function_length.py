"""Function length over ``src/btfkit``, measured on the syntax tree (``end_lineno − lineno + 1`` of
every function and method, nested ones included, decorators not counted).

The orchestration functions that once did several things in one body — and, in the modules of
:data:`WHOLE`, every function of the module — stay under :data:`LIMIT` lines.  The longest functions of the whole package
are printed (``pytest -s``) so the rest can be followed as they are split.
"""

import ast
from pathlib import Path

import btfkit

SRC = Path(btfkit.__file__).parent
LIMIT = 80

#: module → the functions that were split into named steps or small classes (they must still exist)
SPLIT = {
    "calibration/extrinsics.py": ["calibrate_dome"],
    "rig/session.py": ["run_session"],
    "pipeline.py": ["run_demo", "evaluate_against_truth"],
    "viewer/app.py": ["run_viewer"],
    "processing/hdr.py": ["merge_brackets"],
    "fitting/report.py": ["write_report", "parameter_maps_figure"],
}
#: modules in which every function is under the limit
WHOLE = {"calibration/extrinsics.py", "rig/session.py", "pipeline.py", "viewer/app.py", "processing/hdr.py"}


def function_lengths(path: Path) -> dict[str, int]:
    """Qualified name (``Class.method``, ``outer.<locals>.inner``) → lines, for every function."""
    out: dict[str, int] = {}

    def visit(node, prefix):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                name = prefix + child.name
                out[name] = child.end_lineno - child.lineno + 1
                visit(child, name + ".<locals>.")
            elif isinstance(child, ast.ClassDef):
                visit(child, prefix + child.name + ".")
            else:
                visit(child, prefix)

    visit(ast.parse(path.read_text(), str(path)), "")
    return out


def test_split_functions_and_their_modules_are_short():
    too_long = []
    for module, names in SPLIT.items():
        lengths = function_lengths(SRC / module)
        missing = [n for n in names if n not in lengths]
        assert not missing, f"{module}: no function {', '.join(missing)}"
        checked = lengths if module in WHOLE else {n: lengths[n] for n in names}
        too_long += [f"{module}:{name} {n} lines" for name, n in checked.items() if n >= LIMIT]
    assert not too_long, f"functions of {LIMIT} lines or more: " + "; ".join(too_long)


def test_the_measure_counts_what_it_should(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("def f():\n    def g():\n        return 1\n    return g\n\n\nclass C:\n    @staticmethod\n"
                   "    def h(x):\n        return (x +\n                1)\n")
    assert function_lengths(src) == {"f": 4, "f.<locals>.g": 2, "C.h": 3}


def test_print_the_longest_functions():
    rows = sorted(((n, f"{p.relative_to(SRC).as_posix()}:{name}")
                   for p in SRC.rglob("*.py") for name, n in function_lengths(p).items()), reverse=True)
    assert rows and all(n > 0 for n, _ in rows)
    print(f"\nlongest functions in src/btfkit (limit {LIMIT}):")
    for n, where in rows[:15]:
        print(f"  {n:4d}  {where}{'  (over)' if n >= LIMIT else ''}")
