"""The examples in the docstrings of the foundation packages (geometry, store, config) and of the
command line run and give what they show."""

import doctest
import importlib
import pkgutil

import pytest


PACKAGES = ("geometry", "store", "config")


def modules() -> list[str]:
    out = []
    for pkg in PACKAGES:
        p = importlib.import_module(f"btfkit.{pkg}")
        out += [p.__name__] + [f"{p.__name__}.{m.name}" for m in pkgutil.iter_modules(p.__path__)]
    return out + ["btfkit.cli.main"]


@pytest.mark.parametrize("name", modules())
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE, verbose=False)
    assert result.failed == 0, f"{name}: {result.failed} of {result.attempted} examples failed (pytest -s shows them)"


def test_the_foundation_packages_have_examples():
    finder = doctest.DocTestFinder()
    counted = {pkg: 0 for pkg in PACKAGES}
    for name in modules():
        pkg = name.split(".")[1]
        if pkg in counted:
            counted[pkg] += sum(len(t.examples) for t in finder.find(importlib.import_module(name)))
    assert all(n > 0 for n in counted.values()), counted
