"""Export a BTF cube as one OpenEXR image per (view, light) direction.

Each file holds the texel grid of one direction pair: channels ``R``, ``G``,
``B`` (half or float, linear, the cube's working space) and ``mask`` (UINT,
the cube's mask bits: 0 valid, 1 saturated, 2 shadowed, 4 unseen, 8
invalid).  Image row r is cube row r.  The header carries the direction
pair (``btfkit_view_theta_deg`` … in degrees, and the unit vectors), the
cube's value convention (``btfkit_cos_included``, ``btfkit_units``) and the
standard ``chromaticities`` of the working space (taken from
colour-science).  File names carry the angles in the Bonn style::

    00084_tl015_pl000_tv015_pv120.exr      index = light · V + view

with whole degrees as three digits and other angles with one decimal
(``tl023.5``).
"""

from __future__ import annotations

import re
from pathlib import Path, PurePosixPath

import numpy as np
import OpenEXR

from ..errors import DataError
from ..geometry import vector_to_spherical
from .atomic import atomic_path
from .cube import MASK_REASONS, BtfCube, open_cube

__all__ = ["bonn_angle", "direction_file_name", "parse_direction_name", "cube_nominal_directions", "export_exr"]

_HALF_MAX = float(np.finfo(np.float16).max)
_ANGLE = r"(\d{1,3}(?:\.\d+)?)"
_DIRECTION_NAME = re.compile(
    rf"(?:^|[ _])tl{_ANGLE}[ _]+pl{_ANGLE}[ _]+tv{_ANGLE}[ _]+pv{_ANGLE}\.[A-Za-z0-9]+$", re.IGNORECASE
)
_DTYPES = {"half": np.float16, "float": np.float32}


def bonn_angle(deg: float) -> str:
    """An angle as Bonn file names write it, to 0.1°.

    Parameters
    ----------
    deg : float
        Degrees.

    Returns
    -------
    str
        Three digits for a whole degree, else with one decimal.

    Examples
    --------
    >>> bonn_angle(15), bonn_angle(23.5)
    ('015', '023.5')
    """
    d = round(float(deg), 1)
    if d == int(d):
        return f"{int(d):03d}"
    return f"{d:05.1f}"


def _azimuth(deg: float) -> float:
    """φ in [0, 360), with values that round to 360 written as 0."""
    d = float(deg) % 360.0
    return 0.0 if abs(d - 360.0) < 0.05 else d


def direction_file_name(index: int, light_deg, view_deg, suffix: str = ".exr", prefix: str = "", sep: str = "_") -> str:
    """The Bonn-style file name of one (light, view) direction pair.

    Parameters
    ----------
    index : int
        The image index (light · V + view).
    light_deg, view_deg : (float, float)
        (θ, φ) in degrees; φ is written in [0, 360).
    suffix, prefix, sep : str
        The extension, a leading text and the field separator.

    Returns
    -------
    str
        ``{prefix}{index:05d}_tl…_pl…_tv…_pv…{suffix}``.

    Examples
    --------
    >>> direction_file_name(84, (15, 0), (15, 120))
    '00084_tl015_pl000_tv015_pv120.exr'
    """
    (tl, pl), (tv, pv) = light_deg, view_deg
    parts = [f"{index:05d}", "tl" + bonn_angle(tl), "pl" + bonn_angle(_azimuth(pl)),
             "tv" + bonn_angle(tv), "pv" + bonn_angle(_azimuth(pv))]
    return prefix + sep.join(parts) + suffix


def parse_direction_name(name: str) -> tuple[float, float, float, float] | None:
    """The directions in the last four fields of a Bonn-style file name (any suffix; separators space or underscore).

    Parameters
    ----------
    name : str
        A file name or path.

    Returns
    -------
    (float, float, float, float) or None
        (θ_l, φ_l, θ_v, φ_v) in degrees; None for a name without them.

    Examples
    --------
    >>> parse_direction_name("tex/00084_tl015_pl000_tv015_pv120.exr")
    (15.0, 0.0, 15.0, 120.0)
    >>> parse_direction_name("notes.txt") is None
    True
    """
    m = _DIRECTION_NAME.search(PurePosixPath(name.replace("\\", "/")).name)
    if m is None:
        return None
    tl, pl, tv, pv = (float(x) for x in m.groups())
    return tl, pl, tv, pv


def cube_nominal_directions(cube: BtfCube) -> tuple[np.ndarray, np.ndarray]:
    """Nominal (θ, φ) in degrees of every view and light of a cube.

    Parameters
    ----------
    cube : BtfCube

    Returns
    -------
    views : ndarray, shape (V, 2)
    lights : ndarray, shape (L, 2)
        The cube's ``*_theta_phi_deg`` attributes, else the directions at the
        texel nearest the sample centre.
    """
    out = []
    for key, dirs in (("view_theta_phi_deg", cube.view_dirs), ("light_theta_phi_deg", cube.light_dirs)):
        nominal = cube.attrs.get(key)
        if nominal is not None and np.shape(nominal) == (dirs.shape[0], 2):
            out.append(np.asarray(nominal, dtype=np.float64))
            continue
        centre = dirs[:, dirs.shape[1] // 2, dirs.shape[2] // 2, :]
        th, ph = vector_to_spherical(centre)
        out.append(np.rad2deg(np.stack([th, ph], -1)))
    return out[0], out[1]


def _chromaticities(working_space: str):
    import colour

    try:
        cs = colour.RGB_COLOURSPACES[working_space]
    except KeyError:
        return None
    (rx, ry), (gx, gy), (bx, by) = np.asarray(cs.primaries, dtype=float)
    wx, wy = np.asarray(cs.whitepoint, dtype=float)
    return tuple(float(x) for x in (rx, ry, gx, gy, bx, by, wx, wy))


def _selection(sel, n: int, what: str) -> list[int]:
    if sel is None:
        return list(range(n))
    idx = [int(i) for i in sel]
    bad = [i for i in idx if not 0 <= i < n]
    if bad:
        raise DataError(f"{what} index {bad[0]} is out of range (the cube has {n} {what}s)")
    return idx


def _common_header(cube: BtfCube) -> dict:
    """The header every exported file shares: compression, the value convention, mask bits, chromaticities."""
    working_space = str(cube.attrs.get("working_space", "sRGB"))
    common = {
        "compression": OpenEXR.ZIP_COMPRESSION,
        "type": OpenEXR.scanlineimage,
        "btfkit_cos_included": int(bool(cube.attrs.get("cos_included"))),
        "btfkit_units": str(cube.attrs.get("units", "sr^-1")),
        "btfkit_working_space": working_space,
        "btfkit_mask_bits": ", ".join(f"{k} {v}" for k, v in MASK_REASONS.items()),
        "btfkit_source": str(cube.path),
    }
    chroma = _chromaticities(working_space)
    if chroma is not None:
        common["chromaticities"] = chroma
    return common


def _direction_header(v: int, l: int, view_deg, light_deg, vvec, lvec) -> dict:
    """The direction pair of one file: indices, nominal angles in degrees and unit vectors."""
    return {
        "btfkit_view_index": int(v),
        "btfkit_light_index": int(l),
        "btfkit_view_theta_deg": float(view_deg[v, 0]),
        "btfkit_view_phi_deg": float(view_deg[v, 1]),
        "btfkit_light_theta_deg": float(light_deg[l, 0]),
        "btfkit_light_phi_deg": float(light_deg[l, 1]),
        "btfkit_view_dir": tuple(float(x) for x in vvec[v]),
        "btfkit_light_dir": tuple(float(x) for x in lvec[l]),
    }


def _write_direction(path: Path, header: dict, img: np.ndarray, mask: np.ndarray, names: list, dtype) -> None:
    """One direction pair's image: its colour channels as ``dtype`` and the mask as UINT, atomically."""
    channels = {n: np.ascontiguousarray(img[..., k], dtype=dtype) for k, n in enumerate(names)}
    channels["mask"] = np.ascontiguousarray(mask, dtype=np.uint32)
    with atomic_path(path) as tmp:
        with OpenEXR.File(header, channels) as f:
            f.write(str(tmp))


def export_exr(
    cube,
    out_dir,
    *,
    views=None,
    lights=None,
    precision: str = "half",
    memory_bytes: int = 512 << 20,
    progress=None,
) -> list[Path]:
    """Write one EXR per selected (view, light) pair into ``out_dir``.

    Since a cube chunk holds every direction of a texel tile, the cube is
    read in blocks of views holding at most ``memory_bytes`` (each block
    reads the whole cube once).

    Parameters
    ----------
    cube : BtfCube or path
        The cube to export.
    out_dir : path
        The folder the files go to (made if missing).
    views, lights : sequence of int, optional
        Index lists (default: all).
    precision : {"half", "float"}
        The channels' type.  Values that half cannot hold (|x| > 65504)
        raise a :class:`DataError` rather than turning into inf.
    memory_bytes : int
        The most a block of views may hold in memory.
    progress : callable, optional
        ``progress(done, total)`` after each file.

    Returns
    -------
    list of Path
        The files written, view-major.
    """
    if precision not in _DTYPES:
        raise DataError(f"precision must be 'half' or 'float', not {precision!r}")
    if not isinstance(cube, BtfCube):
        cube = open_cube(cube)
    V, L, R, C, CH = cube.shape
    vsel = _selection(views, V, "view")
    lsel = _selection(lights, L, "light")
    view_deg, light_deg = cube_nominal_directions(cube)
    vvec = cube.view_dirs[:, R // 2, C // 2, :]
    lvec = cube.light_dirs[:, R // 2, C // 2, :]
    names = list(cube.attrs.get("channels") or ["R", "G", "B"][:CH])
    common = _common_header(cube)
    dtype = _DTYPES[precision]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    per_view = max(1, len(lsel)) * R * C * (CH * 4 + 1)
    block = max(1, int(memory_bytes) // per_view)
    written: list[Path] = []
    total = len(vsel) * len(lsel)
    for b0 in range(0, len(vsel), block):
        vb = vsel[b0:b0 + block]
        values = np.asarray(cube.data.get_orthogonal_selection((vb, lsel, slice(None), slice(None), slice(None))))
        masks = np.asarray(cube.mask.get_orthogonal_selection((vb, lsel, slice(None), slice(None))))
        for i, v in enumerate(vb):
            for j, l in enumerate(lsel):
                img = values[i, j]
                if dtype is np.float16 and np.any(np.abs(img[np.isfinite(img)]) > _HALF_MAX):
                    raise DataError(
                        f"{cube.path}: view {v}, light {l} has values beyond the half range (±{_HALF_MAX:g}); "
                        "export with precision 'float'"
                    )
                header = {**common, **_direction_header(v, l, view_deg, light_deg, vvec, lvec)}
                path = out_dir / direction_file_name(l * V + v, light_deg[l], view_deg[v])
                _write_direction(path, header, img, masks[i, j], names, dtype)
                written.append(path)
                if progress:
                    progress(len(written), total)
    return written
