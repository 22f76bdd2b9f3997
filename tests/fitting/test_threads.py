"""Results never depend on scheduling: the fitting's per-process caches give
each thread the answer for its own inputs, and fits of two different cubes
sharing one threaded Dask worker are bit-identical to one-process fits."""

import sys
import threading

import numpy as np
import pytest

from btfkit.fitting import FitOptions, fit_cube
from btfkit.fitting.samples import WorkerDirectionGroups, _table_groups, cube_direction_groups
from btfkit.fitting.synthetic import render_cube
from btfkit.geometry import SampleGrid, bonn81
from btfkit.reflectance import LafortuneParams
from btfkit.rig.sim.material import default_material


def _tables(seed, V=9, L=9, t=2):
    rng = np.random.default_rng(seed)

    def dirs(n):
        v = rng.normal(size=(n, t, t, 3))
        v[..., 2] = np.abs(v[..., 2]) + 0.2
        return v / np.linalg.norm(v, axis=-1, keepdims=True)

    return dirs(L), dirs(V)


def test_direction_groups_from_four_threads_with_two_tables_are_always_their_own():
    tables = [_tables(1), _tables(2)]
    want = [_table_groups(wi, wr, 12) for wi, wr in tables]
    assert not np.array_equal(want[0], want[1])
    wrong, calls = [], []
    start = threading.Barrier(4)

    def hammer(k):
        start.wait()
        for i in range(3000):
            j = k % 2
            got = cube_direction_groups(*tables[j], 12)
            if not np.array_equal(got, want[j]):
                wrong.append((k, i))
        calls.append(i + 1)

    threads = [threading.Thread(target=hammer, args=(k,)) for k in range(4)]
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # threads switch as often as they can: every window a race could use is tried
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        sys.setswitchinterval(interval)
    assert sum(calls) == 12000 and wrong == [], f"{len(wrong)} of {sum(calls)} calls returned the other table's groups"
    # what the cache hands out cannot be changed by one caller under another
    assert not cube_direction_groups(*tables[0], 12).flags.writeable


def test_each_worker_holds_its_own_last_tables():
    tables = [_tables(3), _tables(4)]
    want = [_table_groups(wi, wr, 12) for wi, wr in tables]
    a, b = WorkerDirectionGroups(), WorkerDirectionGroups()
    first = a.get(*tables[0], 12)
    np.testing.assert_array_equal(first, want[0])
    np.testing.assert_array_equal(b.get(*tables[1], 12), want[1])  # another worker's entry leaves a's alone
    assert a.get(*tables[0], 12) is first  # the same tables: the held labels, not computed again
    other = a.get(*tables[0], 8)  # another group count is other labels
    assert other is not first and int(other.max()) + 1 != int(first.max()) + 1
    np.testing.assert_array_equal(other, _table_groups(*tables[0], 8))
    a.forget()
    again = a.get(*tables[0], 12)
    assert again is not first
    np.testing.assert_array_equal(again, want[0])


# fast passes on direction groups (fast_directions < D), the cache's users
OPTS = FitOptions(mode="fast", n_lobes=1, residual_rank=0, fast_directions=24, fast_highlight_directions=24)


def _cube(path, seed, step):
    p, _ = default_material(SampleGrid(4, 6, 1e-4), seed=seed)
    dirs = bonn81().vectors[::step]
    params = LafortuneParams(p.rho_d, p.rho_s, p.lobe_c, p.lobe_n)
    return render_cube(path, params, dirs, dirs, noise_rel=0.01, seed=seed, tile=2)


def _same(a, b):
    for x, y in [(a.params.rho_d, b.params.rho_d), (a.params.rho_s, b.params.rho_s),
                 (a.params.lobe_c, b.params.lobe_c), (a.params.lobe_n, b.params.lobe_n), (a.rmse, b.rmse)]:
        np.testing.assert_array_equal(x, y)


@pytest.mark.filterwarnings("ignore::DeprecationWarning", "ignore::ResourceWarning")
def test_two_cubes_fitted_at_once_on_one_threaded_dask_worker_match_one_process_fits(tmp_path):
    distributed = pytest.importorskip("distributed")
    cubes = [_cube(tmp_path / "a.zarr", 0, 7), _cube(tmp_path / "b.zarr", 3, 8)]  # 12 and 11 directions a side
    alone = [fit_cube(c, tmp_path / f"alone{i}", OPTS, workers=1, report=False) for i, c in enumerate(cubes)]
    with distributed.LocalCluster(processes=False, n_workers=1, threads_per_worker=2, dashboard_address=None) as cl, \
            distributed.Client(cl) as client:
        results, errors = [None, None], []

        def run(i):
            try:
                results[i] = fit_cube(cubes[i], tmp_path / f"dask{i}", OPTS, scheduler=client, report=False)
            except BaseException as e:  # noqa: BLE001 - reported below
                errors.append(e)

        threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    assert not errors, errors
    for got, want in zip(results, alone):
        _same(got, want)
