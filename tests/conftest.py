"""Fixtures for every test."""

import pytest


@pytest.fixture(autouse=True)
def _progress_lines_on():
    """The CLI's --quiet is process state (``btfkit.progress.set_quiet``): a
    test that ran ``main([... "--quiet"])`` in this process must not silence
    the log lines the next test reads."""
    from btfkit import progress

    progress.set_quiet(False)
    yield
    progress.set_quiet(False)
