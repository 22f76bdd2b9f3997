"""Fixtures for every test."""

import logging

import pytest

#: loggers the CLI's configure_logging sets a level on
_LIBRARY_LOGGERS = ("distributed", "dask", "tornado", "asyncio", "fsspec", "numcodecs", "zarr", "matplotlib", "PIL")


@pytest.fixture(autouse=True)
def _cli_process_state_restored():
    """The CLI's --quiet and log level are process state
    (``btfkit.progress.set_quiet``, ``cli.main.configure_logging``): a test
    that ran ``main([... "--quiet"])`` in this process must not silence the
    log lines or records the next test reads."""
    from btfkit import progress

    root = logging.getLogger()
    level, handlers = root.level, list(root.handlers)
    levels = {name: logging.getLogger(name).level for name in _LIBRARY_LOGGERS}
    progress.set_quiet(False)
    yield
    progress.set_quiet(False)
    root.setLevel(level)
    for h in list(root.handlers):
        if h not in handlers:
            root.removeHandler(h)
    for h in handlers:
        if h not in root.handlers:
            root.addHandler(h)
    for name, lvl in levels.items():
        logging.getLogger(name).setLevel(lvl)


@pytest.fixture
def cli(capsys):
    """Run the command line in this process: ``cli(*args)`` gives (exit
    code, stdout, stderr) of ``btfkit --quiet ARGS``."""
    from btfkit.cli.main import main

    def run(*args):
        code = main(["--quiet", *args])
        out, err = capsys.readouterr()
        return code, out, err

    return run
