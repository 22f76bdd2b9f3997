"""mypy on the foundation packages (``make typecheck``; files and options in pyproject.toml's
``[tool.mypy]``): no error.  Its incremental cache (``.mypy_cache``) makes a rerun take a few seconds;
a fresh clone's first run takes about 20 s on 2 cores."""

from pathlib import Path

from mypy import api  # the test extra has it

ROOT = Path(__file__).resolve().parents[2]


def test_foundation_packages_type_check(monkeypatch):
    monkeypatch.chdir(ROOT)  # the [tool.mypy] section names its files relative to the project
    out, err, status = api.run(["--config-file", str(ROOT / "pyproject.toml")])
    assert status == 0, out + err
    assert out.startswith("Success: no issues found")
