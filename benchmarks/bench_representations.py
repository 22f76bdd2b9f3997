"""Representations judged on materials not drawn from the fitted model.

For the simulator's Lafortune material and two foreign families
(microfacet GGX/Smith/Schlick; a height field with self-shadowing and
masking): every representation family (lobes; factorized per RGB channel
and after luma/chroma decorrelation; local bases per texel cluster;
hybrids of a lobe and a basis) × size, scored against the noise-free truth
on fitted and held-out directions, floats per texel with the shared bases
counted per texel, texels/s and peak memory; per budget the choice next to
a plain ``numpy.linalg.svd`` baseline computed in the same run; a Pareto
plot per material.  See :mod:`btfkit.fitting.bench_representations`;
``btfkit bench fit`` runs the same.

    python benchmarks/bench_representations.py [--smoke | --full] [--workers W]
                                               [--plot DIR] [--json] [--cache DIR]
"""

from __future__ import annotations

import argparse
import sys

from btfkit.fitting.bench_representations import MATERIALS, format_tables, pareto_plots, run_bench, to_json


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    size = ap.add_mutually_exclusive_group()
    size.add_argument("--smoke", action="store_true", help="tiny cubes (CI, seconds)")
    size.add_argument("--full", action="store_true",
                      help="64x64 texels x 81x81 directions per material, and a 256x256 factorization")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--noise", type=float, default=0.003, help="noise relative to the clean cube's rms")
    ap.add_argument("--tolerance", type=float, default=0.01)
    ap.add_argument("--materials", default=None, help=f"comma-separated subset of {', '.join(MATERIALS)}")
    ap.add_argument("--no-dask", action="store_true", help="skip the Dask identity runs")
    ap.add_argument("--plot", default=None, help="write one Pareto plot per material into this folder")
    ap.add_argument("--json", action="store_true", help="print the results as JSON too")
    ap.add_argument("--cache", default=None, help="keep the rendered cubes in this folder and reuse them")
    a = ap.parse_args(argv)
    size_name = "smoke" if a.smoke else "full" if a.full else "default"
    result = run_bench(size_name, workers=a.workers, noise=a.noise, tolerance=a.tolerance, cache_dir=a.cache,
                       materials=a.materials.split(",") if a.materials else None, dask=not a.no_dask,
                       progress=lambda m: print(f"... {m}", file=sys.stderr, flush=True))
    print(format_tables(result))
    if a.json:
        print(to_json(result))
    if a.plot:
        for p in pareto_plots(result, a.plot):
            print(f"plot: {p}", file=sys.stderr)


if __name__ == "__main__":
    main()
