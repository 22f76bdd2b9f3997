"""Fit results: per-texel Lafortune parameter maps.

A fit is a folder::

    FIT/
      params.zarr   zarr 3 group: rho_d (R, C, 3), rho_s (R, C, 3),
                    lobe_c (R, C, K, 3), lobe_n (R, C, K), rmse (R, C),
                    rel_rmse (R, C); attrs: format, version, model, n_lobes,
                    cos_included, pitch_m, working_space, mode, source, summary
      params.exr    the same maps as a multi-part OpenEXR (float): parts
                    "diffuse" (R,G,B), "specular" (R,G,B), "lobe<j>"
                    (Cx,Cy,Cz,n), "error" (rmse, rel_rmse)

The zarr group is the source of truth; the EXR is for other tools.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr

from ..errors import FormatError
from ..reflectance import LafortuneParams
from .atomic import atomic_directory
from .exr import write_exr_parts

__all__ = ["FIT_FORMAT", "FitResult", "write_fit", "read_fit"]

FIT_FORMAT = "btfkit-fit"
FIT_VERSION = 1


@dataclass
class FitResult:
    params: LafortuneParams  # texel shape (rows, cols)
    rmse: np.ndarray
    rel_rmse: np.ndarray
    attrs: dict

    @property
    def pitch_m(self) -> float:
        return float(self.attrs["pitch_m"])

    @property
    def cos_included(self) -> bool:
        return bool(self.attrs["cos_included"])


def write_fit(path, result: FitResult) -> None:
    """Write ``FIT/params.zarr`` and ``FIT/params.exr`` atomically."""
    path = Path(path)
    p = result.params
    R, C = p.rho_d.shape[:2]
    K = p.n_lobes
    attrs = {"format": FIT_FORMAT, "version": FIT_VERSION, "model": "lafortune", "n_lobes": K, **result.attrs}
    path.mkdir(parents=True, exist_ok=True)
    with atomic_directory(path / "params.zarr") as tmp:
        g = zarr.open_group(store=str(tmp), mode="w", zarr_format=3)
        g.attrs.update(attrs)
        for name, arr in (
            ("rho_d", p.rho_d),
            ("rho_s", p.rho_s),
            ("lobe_c", np.asarray(p.lobe_c).reshape(R, C, K, 3)),
            ("lobe_n", np.asarray(p.lobe_n).reshape(R, C, K)),
            ("rmse", result.rmse),
            ("rel_rmse", result.rel_rmse),
        ):
            arr = np.asarray(arr, dtype=np.float32)
            a = g.create_array(name, shape=arr.shape, chunks=arr.shape if arr.size else None, dtype="float32")
            if arr.size:
                a[...] = arr
    parts = {
        "diffuse": {"R": p.rho_d[..., 0], "G": p.rho_d[..., 1], "B": p.rho_d[..., 2]},
        "specular": {"R": p.rho_s[..., 0], "G": p.rho_s[..., 1], "B": p.rho_s[..., 2]},
    }
    for j in range(K):
        parts[f"lobe{j}"] = {
            "Cx": p.lobe_c[..., j, 0],
            "Cy": p.lobe_c[..., j, 1],
            "Cz": p.lobe_c[..., j, 2],
            "n": p.lobe_n[..., j],
        }
    parts["error"] = {"rmse": result.rmse, "rel_rmse": result.rel_rmse}
    write_exr_parts(
        path / "params.exr",
        parts,
        precision="float",
        attributes={"btfkit_model": "lafortune", "btfkit_n_lobes": K, "btfkit_pitch_m": float(result.attrs.get("pitch_m", 0.0))},
    )


def read_fit(path) -> FitResult:
    path = Path(path)
    zpath = path / "params.zarr"
    if not zpath.exists():
        raise FormatError(f"{path}: not a fit (no params.zarr inside)")
    try:
        g = zarr.open_group(store=str(zpath), mode="r")
        attrs = dict(g.attrs)
        if attrs.get("format") != FIT_FORMAT:
            raise FormatError(f"{zpath}: attrs.format is {attrs.get('format')!r}, expected {FIT_FORMAT!r}")
        arrs = {k: np.asarray(g[k][...], dtype=np.float64) for k in ("rho_d", "rho_s", "lobe_c", "lobe_n", "rmse", "rel_rmse")}
    except FormatError:
        raise
    except KeyError as e:
        raise FormatError(f"{zpath}: missing array {e}") from None
    except Exception as e:
        raise FormatError(f"{zpath}: unreadable ({e})") from None
    params = LafortuneParams(arrs["rho_d"], arrs["rho_s"], arrs["lobe_c"], arrs["lobe_n"])
    return FitResult(params, arrs["rmse"], arrs["rel_rmse"], attrs)
