"""Function length over ``src/btfkit``, measured on the syntax tree (``end_lineno − lineno + 1`` of
every function and method, nested ones included, decorators not counted): every one stays under
:data:`LIMIT` lines, with no exceptions.  A function that grows past it is split into named steps or
a small class.  The longest functions are printed (``pytest -s``).
"""

import ast
from pathlib import Path

import btfkit

SRC = Path(btfkit.__file__).parent
LIMIT = 80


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


def all_lengths() -> dict[str, int]:
    """``module:qualified name`` → lines, for every function of the package."""
    return {f"{p.relative_to(SRC).as_posix()}:{name}": n
            for p in sorted(SRC.rglob("*.py")) for name, n in function_lengths(p).items()}


def test_every_function_is_short():
    too_long = sorted(f"{where} {n} lines" for where, n in all_lengths().items() if n >= LIMIT)
    assert not too_long, f"functions of {LIMIT} lines or more: " + "; ".join(too_long)


def test_the_measure_counts_what_it_should(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("def f():\n    def g():\n        return 1\n    return g\n\n\nclass C:\n    @staticmethod\n"
                   "    def h(x):\n        return (x +\n                1)\n")
    assert function_lengths(src) == {"f": 4, "f.<locals>.g": 2, "C.h": 3}


def test_print_the_longest_functions():
    rows = sorted(((n, where) for where, n in all_lengths().items()), reverse=True)
    assert rows and all(n > 0 for n, _ in rows)
    print(f"\nlongest functions in src/btfkit (limit {LIMIT}):")
    for n, where in rows[:15]:
        print(f"  {n:4d}  {where}{'  (over)' if n >= LIMIT else ''}")
