"""Camera colour from a photographed colour chart (ColorChecker Classic).

Steps, each a plain function over arrays:

1. **Locate** the chart (:func:`locate_chart`): the four ArUco markers
   beside it (:mod:`btfkit.geometry.colour_chart`), found by
   ``cv2.aruco.ArucoDetector``, give the homography chart plane → image
   (``cv2.findHomography`` over their 16 corners; two markers suffice); or
   the user gives the patch area's four outer corners.  A plane seen through
   a pinhole is a homography (Hartley & Zisserman, *Multiple View Geometry*,
   2nd ed., §2.3); lens distortion moves a sample square by well under its
   margin to the patch edge.
2. **Sample** each patch (:func:`sample_patches`) in the linear raw: the
   half-size camera RGB (one 2×2 Bayer block per pixel, DN above black),
   averaged over the pixels whose centres lie in the patch's sample square.
   A patch with any saturated photosite, or whose brightest channel is below
   :data:`DARK_FRACTION` of the range, is refused: its mean is not a
   measurement.
3. **White balance** (:func:`white_balance`) from the six neutral patches:
   per-channel gains n_c = Σ_k c_kc·Y_k / Σ_k Y_k² (the least-squares slope
   through the origin of each channel against the reference luminance Y),
   reported as w = n_G / n (green 1), so that w ⊙ c is equal in every channel
   for a neutral surface.
4. **Fit** white-balanced camera RGB → the working space's linear RGB with
   colour-science's ``matrix_colour_correction`` for every candidate of
   :data:`METHODS`: least squares with Cheung et al. (2004)'s polynomial
   expansions (3 terms: the 3×3 matrix), Finlayson, Mackiewicz & Hurlbert
   (2015)'s root-polynomials, and Vandermonde polynomials.  Each is scored
   by leave-one-out (the white balance and the fit redone without the
   held-out patch, the patch then predicted): the error it will make on a
   colour it has not seen.  Only transforms that commute with exposure,
   T(k·x) = k·T(x) (the 3×3 and the root-polynomials), may be chosen: a BTF
   value spans decades of radiance, a polynomial with a constant or square
   terms would tint it by its level.  The chosen one has the lowest
   held-out mean CIEDE2000.
5. **Report** CIEDE2000 (CIE 142-2001; Sharma, Wu & Dalal 2005;
   ``colour.delta_E``) between corrected and reference colours, both as
   CIE L*a*b* relative to the working space's white, per patch and as mean,
   median and max, for every candidate side by side.

Reference colours: colour-science's ``CCS_COLOURCHECKERS`` (xyY under the
chart data's illuminant, D50), adapted to the working space's white by the
Bradford transform.

The transform handed to processing is w ⊙ x followed by the chosen
correction scaled so that a neutral (1, 1, 1) after the white balance maps
to Y = 1: neutrals keep their value, as with the DNG matrices
(:mod:`btfkit.processing.colour`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import colour
import cv2
import numpy as np

from ..errors import DataError
from ..geometry.charuco import aruco_dictionary
from ..geometry.colour_chart import NEUTRAL_PATCHES, ColourChartLayout

__all__ = [
    "DEFAULT_REFERENCE", "DARK_FRACTION", "METHODS", "Candidate", "ChartSamples", "MethodScore", "ColourFit",
    "patch_names", "reference_colours", "locate_chart", "sample_patches", "white_balance", "delta_e_2000",
    "apply_candidate", "fit_colour", "colour_record", "normalise_samples", "write_colour_figure", "score_matrix",
    "held_out_errors",
]

DEFAULT_REFERENCE = "BabelColor Average"
#: A patch whose brightest channel's mean is below this fraction of the range
#: above black is refused as too dark (quantisation, black-level error).
DARK_FRACTION = 0.005
_MIN_MARKERS = 2


@dataclass(frozen=True)
class Candidate:
    """A colour-correction method of colour-science with its settings."""

    label: str
    method: str
    settings: tuple = ()
    scale_invariant: bool = False

    @property
    def kwargs(self) -> dict:
        return dict(self.settings)


METHODS = (
    Candidate("3×3 (Cheung 2004, 3 terms)", "Cheung 2004", (("terms", 3),), True),
    Candidate("root-polynomial 2 (Finlayson 2015)", "Finlayson 2015", (("degree", 2),), True),
    Candidate("root-polynomial 3 (Finlayson 2015)", "Finlayson 2015", (("degree", 3),), True),
    Candidate("polynomial 2 (Finlayson 2015)", "Finlayson 2015", (("degree", 2), ("root_polynomial_expansion", False))),
    Candidate("Cheung 2004, 7 terms", "Cheung 2004", (("terms", 7),)),
    Candidate("Cheung 2004, 10 terms", "Cheung 2004", (("terms", 10),)),
    Candidate("Vandermonde 1", "Vandermonde", (("degree", 1),)),
    Candidate("Vandermonde 2", "Vandermonde", (("degree", 2),)),
)


def patch_names(reference: str = DEFAULT_REFERENCE) -> list[str]:
    return list(_chart(reference).data)


def _chart(reference: str):
    if reference not in colour.CCS_COLOURCHECKERS:
        raise DataError(f"colour chart reference {reference!r}: colour-science knows "
                        f"{', '.join(sorted(colour.CCS_COLOURCHECKERS))}")
    chart = colour.CCS_COLOURCHECKERS[reference]
    if len(chart.data) != 24:
        raise DataError(f"colour chart reference {reference!r} has {len(chart.data)} patches, not 24")
    return chart


def _space(working_space: str):
    return colour.RGB_COLOURSPACES[working_space]


def reference_colours(reference: str = DEFAULT_REFERENCE, working_space: str = "sRGB") -> np.ndarray:
    """(24, 3) linear working-space RGB of the chart's patches, row-major
    (module docstring)."""
    chart = _chart(reference)
    xyz = colour.xyY_to_XYZ(np.array(list(chart.data.values()), dtype=np.float64))
    return colour.XYZ_to_RGB(xyz, _space(working_space), chart.illuminant, chromatic_adaptation_transform="Bradford")


def delta_e_2000(rgb, reference_rgb, working_space: str = "sRGB") -> np.ndarray:
    """CIEDE2000 between linear working-space colours (..., 3), as L*a*b*
    relative to the space's white."""
    sp = _space(working_space)

    def lab(x):
        xyz = colour.RGB_to_XYZ(np.asarray(x, dtype=np.float64), sp, sp.whitepoint, chromatic_adaptation_transform=None)
        return colour.XYZ_to_Lab(xyz, sp.whitepoint)

    return np.asarray(colour.delta_E(lab(rgb), lab(reference_rgb), method="CIE 2000"), dtype=np.float64)


# -- locating and sampling ----------------------------------------------------


def _grey8(rgb) -> np.ndarray:
    g = np.nan_to_num(np.asarray(rgb, dtype=np.float64).mean(axis=-1), nan=0.0)
    hi = np.percentile(g, 99.9)
    return np.clip(g * (255.0 / hi if hi > 0 else 0.0), 0, 255).astype(np.uint8)


def locate_chart(rgb, layout: ColourChartLayout, corners=None, source: str = "image") -> tuple[np.ndarray, str]:
    """(H, how): the homography (3, 3) from chart-frame points (pitch units)
    to pixel coordinates of ``rgb`` (H, W, 3), from the four markers or from
    ``corners`` (4, 2) (the patch area's top-left, top-right, bottom-right,
    bottom-left outer corners, in the same pixel coordinates)."""
    if corners is not None:
        img = np.asarray(corners, dtype=np.float64).reshape(4, 2)
        H = cv2.getPerspectiveTransform(layout.area_corners().astype(np.float32), img.astype(np.float32))
        return H, "the four corners given"
    dp = cv2.aruco.DetectorParameters()
    dp.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(aruco_dictionary(layout.dictionary, key="chart marker dictionary"), dp)
    found, ids, _ = detector.detectMarkers(_grey8(rgb))
    ids = [] if ids is None else [int(i) for i in np.asarray(ids).ravel()]
    want = list(layout.marker_ids)
    chart_pts, img_pts, seen = [], [], []
    for i, c in zip(ids, found):
        if i in want and i not in seen:
            seen.append(i)
            chart_pts.append(layout.marker_corners()[want.index(i)])
            img_pts.append(np.asarray(c, dtype=np.float64).reshape(4, 2))
    if len(seen) < _MIN_MARKERS:
        raise DataError(f"{source}: found {len(seen)} of the chart's 4 markers (ids {', '.join(map(str, want))} of "
                        f"{layout.dictionary}); the chart and its markers must be in frame, or give its corners")
    H, _ = cv2.findHomography(np.concatenate(chart_pts), np.concatenate(img_pts), 0)
    if H is None:
        raise DataError(f"{source}: the chart's markers give no homography (degenerate)")
    return H, f"{len(seen)} markers ({', '.join(map(str, sorted(seen)))})"


@dataclass
class ChartSamples:
    """Patch means of one image: rgb (24, 3) DN above black per second,
    sd (24, 3) standard deviation of the mean, pixels (24,) how many
    half-size pixels each mean has, squares (24, 4, 2) the sample squares in
    pixels, source the image's name."""

    rgb: np.ndarray
    sd: np.ndarray
    pixels: np.ndarray
    squares: np.ndarray
    source: str
    located: str = ""


def _square_mask(shape, quad) -> np.ndarray:
    mask = np.zeros(shape, dtype=np.uint8)
    # pixel centres at integers: fillPoly's fixed-point vertices, 4 fractional bits
    cv2.fillPoly(mask, [np.rint(np.asarray(quad) * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool)


def sample_patches(rgb, saturated, white_dn, exposure_s: float, H, layout: ColourChartLayout,
                   names=None, source: str = "image") -> ChartSamples:
    """Mean linear camera RGB of each patch (module docstring, step 2).

    ``rgb`` (h, w, 3) DN above black, ``saturated`` (h, w) bool, ``white_dn``
    (3,) the range above black, ``H`` from :func:`locate_chart`.  A patch out
    of frame, saturated or dark raises :class:`DataError` naming it."""
    if not (np.isfinite(exposure_s) and exposure_s > 0):
        raise DataError(f"{source}: no exposure time in the file")
    rgb = np.asarray(rgb, dtype=np.float64)
    h, w = rgb.shape[:2]
    names = names or patch_names()
    squares = cv2.perspectiveTransform(layout.patch_squares().reshape(-1, 1, 2), H).reshape(24, 4, 2)
    means, sds, counts = np.zeros((24, 3)), np.zeros((24, 3)), np.zeros(24, dtype=np.int64)
    white = np.asarray(white_dn, dtype=np.float64).reshape(3)
    for k, quad in enumerate(squares):
        what = f"{source}: patch {k + 1} ({names[k]})"
        if quad.min() < 0 or quad[:, 0].max() > w - 1 or quad[:, 1].max() > h - 1:
            raise DataError(f"{what} lies outside the frame: the chart is partly out of frame")
        m = _square_mask((h, w), quad)
        n = int(m.sum())
        if n < 4:
            raise DataError(f"{what} covers {n} pixels: the chart is too small in the image")
        if saturated[m].any():
            raise DataError(f"{what} is saturated ({int(saturated[m].sum())} of {n} pixels at the white level): "
                            "lower the exposure")
        v = rgb[m]
        means[k] = v.mean(axis=0)
        sds[k] = v.std(axis=0, ddof=1) / np.sqrt(n)
        counts[k] = n
        frac = float(np.max(means[k] / white))
        if frac < DARK_FRACTION:
            raise DataError(f"{what} is too dark (brightest channel at {100 * frac:.2f} % of the range, need "
                            f"≥ {100 * DARK_FRACTION:g} %): raise the exposure")
    return ChartSamples(means / exposure_s, sds / exposure_s, counts, squares, source)


# -- the fit -------------------------------------------------------------------


def white_balance(camera_rgb, reference_rgb, keep=None) -> np.ndarray:
    """Gains w (3,), green 1, from the neutral patches (module docstring,
    step 3); ``keep`` (24,) bool: the patches that may be used."""
    neutral = [k for k in NEUTRAL_PATCHES if keep is None or keep[k]]
    c = np.asarray(camera_rgb, dtype=np.float64)[neutral]
    y = np.asarray(reference_rgb, dtype=np.float64)[neutral].mean(axis=1)
    n = c.T @ y / (y @ y)
    if not np.all(n > 0):
        raise DataError(f"the neutral patches give a channel with no signal (gains {n.tolist()})")
    return n[1] / n


def apply_candidate(rgb, candidate: Candidate, ccm) -> np.ndarray:
    """The correction ``ccm`` of ``candidate`` applied to rgb (..., 3)."""
    return colour.characterisation.apply_matrix_colour_correction(rgb, ccm, method=candidate.method, **candidate.kwargs)


def _fit(camera_rgb, reference_rgb, candidate: Candidate, keep) -> tuple[np.ndarray, np.ndarray]:
    """White balance and correction from the patches ``keep`` (24,) bool."""
    wb = white_balance(camera_rgb, reference_rgb, keep)
    ccm = colour.characterisation.matrix_colour_correction(
        camera_rgb[keep] * wb, reference_rgb[keep], method=candidate.method, **candidate.kwargs)
    return wb, np.asarray(ccm, dtype=np.float64)


@dataclass
class MethodScore:
    """One candidate: its fit on all patches (ΔE per patch) and held out (leave-one-out)."""

    candidate: Candidate
    fit: np.ndarray
    held_out: np.ndarray
    white_balance: np.ndarray
    ccm: np.ndarray

    def summary(self) -> dict:
        def s(e):
            return {"mean": float(e.mean()), "median": float(np.median(e)), "max": float(e.max())}

        return {"label": self.candidate.label, "method": self.candidate.method, "settings": self.candidate.kwargs,
                "scale_invariant": self.candidate.scale_invariant, "fit": s(self.fit), "held_out": s(self.held_out)}


@dataclass
class ColourFit:
    """Every candidate's score, the chosen one, and what processing applies."""

    scores: list[MethodScore]
    chosen: MethodScore
    reference: str
    working_space: str
    camera_rgb: np.ndarray
    reference_rgb: np.ndarray
    ccm: np.ndarray  # the chosen correction scaled so that (1, 1, 1) → Y = 1
    chart_scale: float
    notes: dict = field(default_factory=dict)

    def corrected(self) -> np.ndarray:
        """The chart's patches through the chosen fit (24, 3)."""
        return apply_candidate(self.camera_rgb * self.chosen.white_balance, self.chosen.candidate, self.chosen.ccm)


def _score(camera_rgb, reference_rgb, candidate, working_space) -> MethodScore:
    n = len(camera_rgb)
    every = np.ones(n, dtype=bool)
    wb, ccm = _fit(camera_rgb, reference_rgb, candidate, every)
    fit = delta_e_2000(apply_candidate(camera_rgb * wb, candidate, ccm), reference_rgb, working_space)
    held = np.zeros(n)
    for k in range(n):
        keep = every.copy()
        keep[k] = False
        wk, ck = _fit(camera_rgb, reference_rgb, candidate, keep)
        held[k] = delta_e_2000(apply_candidate(camera_rgb[k] * wk, candidate, ck), reference_rgb[k], working_space)
    return MethodScore(candidate, fit, held, wb, np.asarray(ccm, dtype=np.float64))


def held_out_errors(camera_rgb, keep, candidate: Candidate, *, reference: str = DEFAULT_REFERENCE,
                    working_space: str = "sRGB") -> np.ndarray:
    """CIEDE2000 of the patches not in ``keep`` (24,) bool, predicted by the
    white balance and ``candidate``'s correction fitted on those in it (a
    chart with fewer patches); at least one neutral patch must be kept."""
    cam = np.asarray(camera_rgb, dtype=np.float64).reshape(24, 3)
    keep = np.asarray(keep, dtype=bool).reshape(24)
    if not any(keep[k] for k in NEUTRAL_PATCHES) or keep.all():
        raise DataError("held-out patches: keep at least one neutral patch and leave at least one patch out")
    ref = reference_colours(reference, working_space)
    wb, ccm = _fit(cam, ref, candidate, keep)
    return delta_e_2000(apply_candidate(cam[~keep] * wb, candidate, ccm), ref[~keep], working_space)


def fit_colour(camera_rgb, *, reference: str = DEFAULT_REFERENCE, working_space: str = "sRGB",
               method: str = "auto") -> ColourFit:
    """Score every candidate of :data:`METHODS` on the chart's camera RGB
    (24, 3) and choose (module docstring, step 4); ``method``: "auto" or
    the label of a candidate to use whatever the scores."""
    cam = np.asarray(camera_rgb, dtype=np.float64).reshape(24, 3)
    if not np.all(np.isfinite(cam)) or np.any(cam <= 0):
        raise DataError("chart samples must be finite and above black in every channel")
    ref = reference_colours(reference, working_space)
    scores = [_score(cam, ref, c, working_space) for c in METHODS]
    if method == "auto":
        chosen = min((s for s in scores if s.candidate.scale_invariant), key=lambda s: s.held_out.mean())
    else:
        match = [s for s in scores if s.candidate.label == method]
        if not match or not match[0].candidate.scale_invariant:
            allowed = [c.label for c in METHODS if c.scale_invariant]
            raise DataError(f"colour method {method!r}: choose auto or one of {', '.join(allowed)}")
        chosen = match[0]
    white = apply_candidate(np.ones(3), chosen.candidate, chosen.ccm)
    sp = _space(working_space)
    y = float(colour.RGB_to_XYZ(white, sp, sp.whitepoint, chromatic_adaptation_transform=None)[1])
    if not y > 0:
        raise DataError("the chosen colour transform maps white to black")
    return ColourFit(scores, chosen, reference, working_space, cam, ref, chosen.ccm / y, y)


def colour_record(result: ColourFit, **notes) -> dict:
    """The calibration file's record of one camera's colour (docs/calibration.md)."""
    c = result.chosen
    return {
        "working_space": result.working_space,
        "reference": result.reference,
        "method": c.candidate.method,
        "settings": c.candidate.kwargs,
        "label": c.candidate.label,
        "white_balance": c.white_balance.tolist(),
        "ccm": np.asarray(result.ccm, dtype=float).tolist(),
        "chart_scale": result.chart_scale,
        "delta_e_2000": {**c.summary()["held_out"], "fit": c.summary()["fit"],
                         "per_patch_held_out": c.held_out.tolist(), "per_patch_fit": c.fit.tolist()},
        "methods": [s.summary() for s in result.scores],
        **notes,
    }


def normalise_samples(samples: ChartSamples, camera, radiometric, light_position=None, light_intensity=None) -> np.ndarray:
    """The chart's camera RGB (24, 3) on processing's scale: DN/s divided per
    channel by the camera's ``radiometric`` (DN/s per unit radiance) and,
    with a light, by its ``light_intensity`` (3,) and the irradiance
    cos θ_i / d² at each patch, times π: a Lambertian patch then reads its
    reflectance in each channel.  The patch centres are the rays of
    ``camera`` (:class:`~btfkit.geometry.PinholeCamera`, the calibration's)
    through the sample squares' centres met with the holder plane z = 0 —
    where the chart lies."""
    rgb = samples.rgb / np.asarray(radiometric, dtype=np.float64).reshape(1, 3)
    if light_position is None:
        return rgb
    centre_half = samples.squares.mean(axis=1)
    centre_full = 2.0 * centre_half + 0.5  # half-size pixel (i, j) is centred at full (2j + ½, 2i + ½)
    pts, ok = camera.intersect_plane_z0(centre_full)
    if not np.all(ok):
        raise DataError(f"{samples.source}: the calibration's camera does not see the holder plane at the chart")
    v = np.asarray(light_position, dtype=np.float64).reshape(1, 3) - pts
    d = np.linalg.norm(v, axis=1)
    e = np.maximum(v[:, 2], 0.0) / d / d**2
    if not np.all(e > 0):
        raise DataError(f"{samples.source}: the light is below the chart's plane")
    return np.pi * rgb / (np.asarray(light_intensity, dtype=np.float64).reshape(1, 3) * e[:, None])


def _display(rgb, working_space: str) -> np.ndarray:
    """Linear working-space RGB → 8-bit-ready sRGB (encoded, clipped to [0, 1])."""
    srgb = colour.RGB_to_RGB(np.asarray(rgb, dtype=np.float64), _space(working_space), colour.RGB_COLOURSPACES["sRGB"],
                             chromatic_adaptation_transform="Bradford", apply_cctf_encoding=True)
    return np.clip(srgb, 0.0, 1.0)


def write_colour_figure(path, result: ColourFit, title: str = "") -> str:
    """A PNG: the chart's swatches (each patch's reference above, its
    colour through the chosen fit below, the held-out CIEDE2000 beside) and
    every candidate's held-out mean, median and max CIEDE2000."""
    from matplotlib.figure import Figure

    from ..store.atomic import atomic_write_bytes

    ref = _display(result.reference_rgb, result.working_space)
    got = _display(result.corrected(), result.working_space)
    img = np.zeros((4 * 12, 6 * 10, 3))
    for k in range(24):
        r, c = divmod(k, 6)
        img[r * 12 + 1:r * 12 + 5, c * 10 + 1:c * 10 + 9] = ref[k]
        img[r * 12 + 5:r * 12 + 9, c * 10 + 1:c * 10 + 9] = got[k]
    fig = Figure(figsize=(11, 4.2))
    ax = fig.add_axes((0.02, 0.08, 0.5, 0.8))
    ax.imshow(img, interpolation="nearest")
    for k, e in enumerate(result.chosen.held_out):
        r, c = divmod(k, 6)
        ax.text(c * 10 + 4.5, r * 12 + 10.2, f"ΔE₀₀ {e:.2f}", ha="center", va="center", fontsize=7, color="white")
    ax.set_axis_off()
    ax.set_title(f"{title}reference (top) / corrected (bottom): {result.chosen.candidate.label}", fontsize=9)
    bx = fig.add_axes((0.6, 0.32, 0.38, 0.56))
    labels = [s.candidate.label for s in result.scores]
    x = np.arange(len(labels))
    for i, (what, f) in enumerate((("median", np.median), ("mean", np.mean), ("max", np.max))):
        bx.bar(x + (i - 1) * 0.27, [f(s.held_out) for s in result.scores], 0.27, label=f"held-out {what}")
    bx.set_xticks(x, [("* " if s is result.chosen else "") + lab for s, lab in zip(result.scores, labels)],
                  rotation=40, ha="right", fontsize=7)
    bx.set_ylabel("CIEDE2000")
    bx.legend(fontsize=7)
    bx.set_title("every method, leave-one-out (* chosen)", fontsize=9)
    import io

    buf = io.BytesIO()
    fig.savefig(buf, dpi=110, format="png")
    atomic_write_bytes(path, buf.getvalue())
    return str(path)


def score_matrix(camera_rgb, matrix, *, reference: str = DEFAULT_REFERENCE, working_space: str = "sRGB") -> np.ndarray:
    """CIEDE2000 per patch (24,) of a given 3×3 camera → working-space
    ``matrix`` (e.g. the raw file's own, :mod:`btfkit.processing.colour`)
    on the chart, after the one exposure factor that puts its neutral
    patches' luminance on the reference's (least squares): the baseline a
    chart fit is compared with."""
    ref = reference_colours(reference, working_space)
    out = np.asarray(camera_rgb, dtype=np.float64) @ np.asarray(matrix, dtype=np.float64).T
    n = list(NEUTRAL_PATCHES)
    y_out, y_ref = out[n].mean(axis=1), ref[n].mean(axis=1)
    return delta_e_2000(out * (y_out @ y_ref) / (y_out @ y_out), ref, working_space)
