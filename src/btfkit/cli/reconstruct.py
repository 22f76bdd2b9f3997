"""``btfkit reconstruct``: the BTF a fit represents, written as a cube."""

from __future__ import annotations

import json

from .. import progress as _progress
from .overwrite import add_force, staged_folder

__all__ = ["register"]


def register(sub) -> None:
    r = sub.add_parser("reconstruct", help="write the BTF a fit represents as a cube",
                       description="btfkit reconstruct FIT --out CUBE [--directions fit|bonn81|CUBE] [--tile N]")
    r.add_argument("fit", help="fit folder")
    r.add_argument("--out", required=True, help="cube folder (zarr) to write")
    r.add_argument("--directions", default="fit", metavar="fit|bonn81|CUBE",
                   help="the fit's own table directions (default), the Bonn 81 × 81 sampling, "
                        "or the directions of another cube")
    r.add_argument("--tile", type=int, default=32, help="texel tile of a cube chunk (default 32)")
    r.add_argument("--json", action="store_true", help="print {out, shape, model} as JSON")
    add_force(r, "a cube at --out")
    r.set_defaults(run=_cmd_reconstruct)


def _cmd_reconstruct(a) -> int:
    from ..fitting.evaluate import reconstruct

    with _progress.progress("reconstruct (tile stripes)", None) as up:
        with staged_folder(a.out, a.force, whole=True) as tmp:
            reconstruct(a.fit, tmp, a.directions, tile=a.tile, progress=up, source=f"reconstruct:{a.fit}")
    from ..store.cube import open_cube

    cube = open_cube(a.out)
    model = cube.attrs["representation"]
    if a.json:
        print(json.dumps({"out": str(a.out), "shape": list(cube.shape), "model": model}))
    else:
        V, L, R, C, _ = cube.shape
        print(f"cube {a.out}: {V} views × {L} lights × {R}×{C} texels, the {model} fit {a.fit} reconstructed")
    return 0
