"""Speed vs accuracy of the fitting modes on one cube with known ground truth.

The cube is the simulator's material rendered straight into a cube (no
cameras) with seeded noise.  For each mode and its main knobs: texels per
second, the relative RMSE against the noise-free truth and the PSNR, each
also as a ratio to the accurate mode in the same run.  Baselines side by
side: a per-texel ``scipy.optimize.least_squares(method="lm")`` fit (on a
texel subset, reported per texel, on the same workers) and a truncated PCA
storing the same number of floats per texel.  See
:mod:`btfkit.fitting.bench`; ``btfkit bench fit`` runs the same.

    python benchmarks/bench_fit.py [--smoke | --full] [--rows R --step S] [--workers W]
                                   [--plot FILE] [--json] [--cache DIR]
"""

from __future__ import annotations

import argparse
import sys

from btfkit.fitting.bench import format_table, pareto_plot, run_bench, to_json


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    size = ap.add_mutually_exclusive_group()
    size.add_argument("--smoke", action="store_true", help="a tiny cube (CI, seconds)")
    size.add_argument("--full", action="store_true", help="256x256 texels x 81x81 directions (many minutes)")
    ap.add_argument("--rows", type=int, default=None, help="texel rows = columns (overrides the size)")
    ap.add_argument("--step", type=int, default=None, help="use every step-th Bonn direction")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--noise", type=float, default=0.01)
    ap.add_argument("--plot", default=None, help="write the Pareto plot (PNG) here")
    ap.add_argument("--json", action="store_true", help="print the rows as JSON too")
    ap.add_argument("--cache", default=None, help="keep the rendered cubes in this folder and reuse them")
    a = ap.parse_args(argv)
    size_name = "smoke" if a.smoke else "full" if a.full else "default"
    result = run_bench(size_name, workers=a.workers, noise=a.noise, rows=a.rows, step=a.step, cache_dir=a.cache,
                       progress=lambda m: print(f"... {m}", file=sys.stderr, flush=True))
    print(format_table(result))
    if a.json:
        print(to_json(result))
    if a.plot:
        pareto_plot(result, a.plot)


if __name__ == "__main__":
    main()
