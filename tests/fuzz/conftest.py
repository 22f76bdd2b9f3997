"""The fuzz harness: every case of every reader runs through :func:`run_case`,
which classifies the outcome and enforces the contract for bytes from outside:

* a ``btfkit`` error with a one-line message (a *clean error*), or a result
  (*valid*) — any other exception is a *traceback* and fails the test;
* an answer within ``CASE_TIMEOUT_S`` (a SIGALRM timer per case): a *hang*
  fails the test;
* a peak resident set that grows by less than ``RSS_GROWTH_BOUND_MB`` during
  the case (``resource.getrusage``'s ``ru_maxrss``).

The counts per reader are printed as a table at the end of the run (and
written as JSON to ``$BTFKIT_FUZZ_COUNTS`` when it is set).
"""

from __future__ import annotations

import json
import os
import resource
import signal
import struct
from dataclasses import asdict, dataclass

import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

from btfkit.errors import BtfkitError

CASE_TIMEOUT_S = 20.0  # generous on a loaded 2-core machine; a parser loop that never ends still trips it
RSS_GROWTH_BOUND_MB = 256  # far below what the declared sizes the mutations write would take


def fuzz_settings(max_examples: int):
    """Bounded, reproducible runs: a fixed number of examples from a derandomised
    generator, no deadline (the machine is shared), no example database."""
    return settings(max_examples=max_examples, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                           HealthCheck.data_too_large, HealthCheck.filter_too_much])


@dataclass
class ReaderCounts:
    tried: int = 0
    clean_errors: int = 0
    valid: int = 0
    tracebacks: int = 0
    hangs: int = 0
    max_rss_growth_mb: float = 0.0
    max_rss_mb: float = 0.0


COUNTS: dict[str, ReaderCounts] = {}


class _Hang(BaseException):
    """Raised by the per-case alarm (a BaseException: readers' ``except Exception`` must not swallow it)."""


def _max_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_case(reader: str, fn, *args, **kwargs):
    """Run one case of ``reader``; return the result, or the clean error raised."""
    c = COUNTS.setdefault(reader, ReaderCounts())
    c.tried += 1
    before = _max_rss_mb()

    def alarm(signum, frame):
        raise _Hang()

    previous = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, CASE_TIMEOUT_S)
    try:
        try:
            result = fn(*args, **kwargs)
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
    except _Hang:
        c.hangs += 1
        raise AssertionError(f"{reader}: no answer within {CASE_TIMEOUT_S:g} s") from None
    except BtfkitError as exc:
        msg = str(exc)
        if not msg or "\n" in msg:
            c.tracebacks += 1
            raise AssertionError(f"{reader}: {type(exc).__name__} without a one-line message: {msg!r}") from None
        c.clean_errors += 1
        result = exc
    except BaseException:
        c.tracebacks += 1
        raise
    else:
        c.valid += 1
    finally:
        signal.signal(signal.SIGALRM, previous)
        after = _max_rss_mb()
        c.max_rss_mb = max(c.max_rss_mb, after)
        c.max_rss_growth_mb = max(c.max_rss_growth_mb, after - before)
    assert after - before < RSS_GROWTH_BOUND_MB, f"{reader}: peak RSS grew by {after - before:.0f} MB in one case"
    return result


# ------------------------------------------------------------------ strategies

_INTERESTING_U32 = [0, 1, 2, 3, 7, 8, 0x7F, 0x80, 0xFF, 0x100, 0xFFFF, 0x10000, 0x7FFFFFFF, 0x80000000,
                    0xFFFFFFFE, 0xFFFFFFFF]


@st.composite
def mutated(draw, seed: bytes, max_ops: int = 6, focus: int | None = None):
    """``seed`` with 1 … ``max_ops`` edits: bit flips, bytes set to edge values,
    32-bit fields set to edge values (sizes, counts, offsets), inserted and
    deleted runs, truncation.  ``focus``: most edits within the first
    ``focus`` bytes (where headers are)."""
    data = bytearray(seed)
    for _ in range(draw(st.integers(1, max_ops))):
        if not data:
            data = bytearray(draw(st.binary(min_size=1, max_size=32)))
            continue
        span = min(len(data), focus) if focus and draw(st.integers(0, 3)) else len(data)
        i = draw(st.integers(0, span - 1))
        op = draw(st.sampled_from(["flip", "byte", "u32", "u32", "insert", "delete", "truncate"]))
        if op == "flip":
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "byte":
            data[i] = draw(st.sampled_from([0x00, 0x01, 0x7F, 0x80, 0xFE, 0xFF]))
        elif op == "u32":
            value = draw(st.sampled_from(_INTERESTING_U32 + [len(seed), len(seed) + 1, len(seed) * 4096]))
            order = draw(st.sampled_from(["<", ">"]))
            data[i:i + 4] = struct.pack(order + "I", value & 0xFFFFFFFF)
        elif op == "insert":
            data[i:i] = draw(st.binary(min_size=1, max_size=64))
        elif op == "delete":
            del data[i:i + draw(st.integers(1, 64))]
        else:
            del data[i:]
    return bytes(data)


JSON_LEAVES = (st.none() | st.booleans() | st.integers(-(2**70), 2**70)
               | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=12))
JSON_VALUES = st.recursive(JSON_LEAVES, lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=6), c, max_size=4),
                           max_leaves=8)


def _paths(obj, prefix=()):
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _paths(v, prefix + (i,))


@st.composite
def json_mutated(draw, seed_obj, max_ops: int = 3):
    """JSON text of ``seed_obj`` with 1 … ``max_ops`` values replaced by
    arbitrary JSON (NaN and ±Infinity included) or deleted — or, one time in
    five, the text itself mutated byte-wise."""
    obj = json.loads(json.dumps(seed_obj))
    if draw(st.integers(0, 4)) == 0:
        return draw(mutated(json.dumps(obj).encode(), max_ops=max_ops))
    for _ in range(draw(st.integers(1, max_ops))):
        paths = list(_paths(obj))
        path = draw(st.sampled_from(paths))
        if not path:
            obj = draw(JSON_VALUES)
            continue
        parent = obj
        for k in path[:-1]:
            parent = parent[k]
        if draw(st.integers(0, 5)) == 0 and isinstance(parent, dict):
            del parent[path[-1]]
        else:
            parent[path[-1]] = draw(JSON_VALUES)
    return json.dumps(obj).encode()


# ------------------------------------------------------------------ the table


def pytest_terminal_summary(terminalreporter):
    if not COUNTS:
        return
    tr = terminalreporter
    tr.section("fuzz: cases per reader")
    tr.write_line(f"{'reader':<26}{'tried':>7}{'clean':>7}{'valid':>7}{'traceb.':>8}{'hangs':>6}{'RSS +MB':>9}{'RSS MB':>8}")
    for name, c in sorted(COUNTS.items()):
        tr.write_line(f"{name:<26}{c.tried:>7}{c.clean_errors:>7}{c.valid:>7}{c.tracebacks:>8}{c.hangs:>6}"
                      f"{c.max_rss_growth_mb:>9.1f}{c.max_rss_mb:>8.0f}")
    out = os.environ.get("BTFKIT_FUZZ_COUNTS")
    if out:
        with open(out, "w") as f:
            json.dump({k: asdict(v) for k, v in COUNTS.items()}, f, indent=1)


@pytest.fixture(scope="session")
def fuzz_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")
