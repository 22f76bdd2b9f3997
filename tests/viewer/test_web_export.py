"""``btfkit export web``: the page in a real browser (headless Debian
Chromium, software WebGL2 through SwiftShader, driven by Playwright).

The page's screenshot is compared with ``btfkit render``'s PNG of the same
fit at the same camera, light, exposure and tone map, and a change of the
light in the page moves the highlight where the CPU model puts it.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from btfkit.reflectance import LafortuneParams
from btfkit.store.fit import FitResult, write_fit

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")

ROWS = COLS = 32
PITCH = 1e-3
SIZE = (320, 240)
VIEW = (40.0, 20.0)
LIGHT = (35.0, 200.0)
ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--force-color-profile=srgb",
        "--disable-gpu-rasterization"]


def smooth_params() -> LafortuneParams:
    """float16-exact maps varying slowly across the sample (two lobes), so
    that texture-filter precision moves a pixel by little."""
    r, c = np.mgrid[:ROWS, :COLS] / (ROWS - 1)
    rho_d = np.stack([0.05 + 0.15 * r, 0.08 + 0.1 * c, 0.1 + 0.05 * r * c], -1)
    rho_s = np.stack([0.6 + 0.2 * c, 0.5 + 0.2 * r, 0.4 + 0.1 * c], -1)
    lc = np.broadcast_to(np.array([[-1.0, -1.0, 1.0], [-0.6, -0.9, 0.9]]), (ROWS, COLS, 2, 3))
    ln = np.stack([60 + 20 * c, 4 + 2 * r], -1)
    return LafortuneParams(rho_d, rho_s, lc, ln).astype(np.float16).astype(np.float64)


@pytest.fixture(scope="module")
def fit(tmp_path_factory):
    path = tmp_path_factory.mktemp("web") / "fit"
    z = np.zeros((ROWS, COLS))
    write_fit(path, FitResult(smooth_params(), z, z.copy(),
                              {"model": "lafortune", "pitch_m": PITCH, "cos_included": True, "n_lobes": 2}))
    return path


@pytest.fixture(scope="module")
def exported(fit, tmp_path_factory):
    out = tmp_path_factory.mktemp("page")
    run = subprocess.run([sys.executable, "-m", "btfkit", "export", "web", str(fit), "--out", str(out)],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    return out


@pytest.fixture(scope="module")
def browser():
    if CHROMIUM is None:
        pytest.skip("Debian chromium is not installed (make system-deps)")
    playwright_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install -e .[test])")
    with playwright_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        yield b
        b.close()


def open_page(browser, url):
    """(page, console errors, requests other than file:// ones)."""
    page = browser.new_page(viewport={"width": 900, "height": 700}, device_scale_factor=1)
    errors, remote = [], []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("request", lambda r: None if r.url.startswith(("file://", "data:", "blob:")) else remote.append(r.url))
    page.goto(url + "?bare")
    page.wait_for_function("window.btfkit && (window.btfkit.ready || window.btfkit.error)", timeout=30000)
    assert page.evaluate("window.btfkit.error || null") is None, errors
    return page, errors, remote


def screenshot(page) -> np.ndarray:
    """The canvas as (H, W, 3) uint8 RGB."""
    png = page.locator("#view").screenshot()
    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]


@pytest.mark.parametrize("groups,clusters,guided", [(0, 1, False), (2, 1, False), (1, 3, False), (2, 1, True)])
def test_exported_shader_is_the_desktop_shader_translated(groups, clusters, guided):
    from btfkit.viewer.render import shader_source
    from btfkit.viewer.web import ES_VERSION, _DISPLAY, _PRECISION, web_shaders

    vertex, fragment = web_shaders({"groups": np.asarray(groups), "clusters": np.asarray(clusters),
                                    "guided": np.asarray(guided), "n_lobes": np.asarray(2),
                                    "lobe_blend": np.ones((2, 2), np.float16)})
    # the page's loops test at their start (render.viewer_defines): one
    # #define apart from the desktop program, the source otherwise the same
    options = dict(groups=groups, clustered=clusters > 1, guided=guided, lobes=2, blend=True, end_tested_loops=False)
    desktop_v, desktop_f = shader_source("mesh.vert", **options), shader_source("mesh.frag", **options)
    default_f = shader_source("mesh.frag", **{**options, "end_tested_loops": True})
    assert default_f.count("#define VIEWER_END_TESTED_LOOPS 1") == 1
    assert default_f.replace("#define VIEWER_END_TESTED_LOOPS 1", "#define VIEWER_END_TESTED_LOOPS 0") == desktop_f
    head = f"{ES_VERSION}\n{_PRECISION}"
    assert vertex == head + desktop_v.partition("\n")[2]
    # undo the fragment shader's two renames and the appended display transform
    assert fragment.startswith(head) and fragment.endswith(_DISPLAY)
    body = fragment[len(head):-len(_DISPLAY)]
    assert body.replace("void material_main()", "void main()").replace("\nvec4 colour;", "\nout vec4 colour;") \
        == desktop_f.partition("\n")[2]
    assert "laf_brdf" in body and "LAF_EXPONENT_MAX" in body and "basis_weights" in body  # the model code came along


def test_page_from_a_static_server(exported, browser):
    """Served over HTTP the page loads the same way and asks its own
    origin only."""
    import functools
    import http.server
    import threading

    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(exported))
    handler.log_message = lambda *a, **k: None
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        origin = f"http://127.0.0.1:{server.server_address[1]}/"
        page, errors, remote = open_page(browser, origin + "index.html")
        assert errors == [] and remote and all(url.startswith(origin) for url in remote)
        page.close()
    finally:
        server.shutdown()
        server.server_close()


def test_data_within_size_bound_and_sidecar_states_quantisation(fit, exported):
    import json

    from btfkit.viewer.material import load_material
    from btfkit.viewer.web import float16_size

    meta = json.loads((exported / "material.json").read_text())
    f16 = float16_size(load_material(fit))
    assert meta["float16_bytes"] == f16 == 2 * ROWS * COLS * (3 + 3 + 2 * 4)
    assert (exported / "material.js").stat().st_size <= 1.2 * f16
    assert {m["name"] for m in meta["maps"]} == {"rho_d", "rho_s", "lobes", "lobe_blend"}
    assert all(m["dtype"] == "float16" and "binary16" in m["quantisation"] for m in meta["maps"])


def matches_render(page, fit, tmp_path, mesh: str = "plane", view=VIEW, lights=(LIGHT,), tiles: int = 1) -> None:
    """The page's screenshot of ``fit`` on ``mesh`` (``tiles`` map tiles) at
    ``view`` under ``lights``, the render's auto exposure and the filmic
    curve against ``btfkit render``'s PNG."""
    from btfkit.viewer.material import load_material
    from btfkit.viewer.mesh import mesh_by_name
    from btfkit.viewer.render import save_png
    from btfkit.viewer.scene import Light, render_mesh
    from btfkit.viewer.tonemap import auto_exposure, display_encode
    from btfkit.viewer.tonemap import brightest as brightest_channel

    page.evaluate(f"btfkit.setSize({SIZE[0]}, {SIZE[1]}); btfkit.setView({view[0]}, {view[1]}); "
                  f"btfkit.setLights({[list(l) for l in lights]}); btfkit.setTonemap('filmic'); "
                  f"btfkit.setMesh('{mesh}', {tiles})")
    material = load_material(fit)
    linear = render_mesh(material, mesh_by_name(mesh, material.tile_size_m, float(tiles)),
                         [Light.distant(*np.deg2rad(light)) for light in lights], view_theta=np.deg2rad(view[0]),
                         view_phi=np.deg2rad(view[1]), size=SIZE)
    exposure = auto_exposure(linear)
    page.evaluate("btfkit.setExposure('auto')")
    # the page's auto exposure is the same rule on its own float frame
    assert page.evaluate("btfkit.state().exposure") == pytest.approx(exposure, rel=1e-3)
    page.evaluate(f"btfkit.setExposure({exposure!r})")
    shot = screenshot(page).astype(np.int32)
    save_png(tmp_path / "render.png", linear, exposure=exposure, tonemap="filmic")
    ref = cv2.imread(str(tmp_path / "render.png"))[..., ::-1].astype(np.int32)
    assert shot.shape == ref.shape

    # Pixels inside the sample in both images, 2 px from its outline
    # (rasterisation of an edge pixel is the implementation's choice).
    inside = cv2.erode(((shot.sum(-1) > 0) & (ref.sum(-1) > 0)).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    inside &= ~uv_seams(mesh_by_name(mesh, material.tile_size_m, float(tiles)), view, SIZE)
    assert inside.mean() > 0.2  # the sample covers a quarter (plane) to a half (sphere) of the frame
    # Bound: each image is within half a code of its exact value (1 code
    # between them); the parameters are the same float16 bits in both; the
    # two rasterisers' bilinear weights (8-bit sub-texel precision) move a
    # filtered value by ≤ 2^-8 of the step between neighbouring texels
    # (measured with the CPU evaluation at the centre's directions,
    # neighbours across the map's wrap included, as REPEAT filters), and
    # float32 arithmetic (exp2/log2 of n·log2 b, the basis lookups) adds
    # ≤ 1e-4 relative: ε = 2^-8·step + 1e-4.  A relative ε moves a code by
    # 255·|d display_encode(x) / d ln x|·ε.
    from btfkit.fitting.evaluate import evaluate
    from btfkit.geometry import spherical_to_vector

    step = 0.0
    for light in lights:
        v = evaluate(fit, spherical_to_vector(*np.deg2rad(view))[None], spherical_to_vector(*np.deg2rad(light))[None])[0, 0]
        step = max([step] + [float(np.max(np.abs(v - np.roll(v, 1, axis))
                                          / np.maximum(np.maximum(np.abs(v), np.abs(np.roll(v, 1, axis))), 1e-6)))
                             for axis in (0, 1)])
    eps = 2.0**-8 * step + 1e-4
    x = np.clip(linear * exposure, 1e-6, None)
    h = 1e-3
    white = exposure * brightest_channel(linear)  # the shoulder's, as both apply it
    slope = np.abs(display_encode(x * np.exp(h), "filmic", white) - display_encode(x * np.exp(-h), "filmic", white)) / (2 * h)
    bound = 1 + 255 * slope * eps
    diff = np.abs(shot - ref)
    excess = diff[inside] - bound[inside]
    assert excess.max() <= 0, f"{int((excess > 0).sum())} pixels past the bound, max diff {diff[inside].max()}"


def uv_seams(mesh, view, size) -> np.ndarray:
    """(H, W) bool: 2 px about the cube sphere's polar faces' borders, where
    the texture coordinates jump (which side a seam pixel takes is the
    rasteriser's choice, like the outline's)."""
    from btfkit.viewer.render import orbit_camera

    out = np.zeros((size[1], size[0]), np.uint8)
    if mesh.name != "sphere":
        return out > 0
    cam = orbit_camera(mesh.radius, view_theta=np.deg2rad(view[0]), view_phi=np.deg2rad(view[1]), size=size)
    per_face = len(mesh.positions) // 6
    n = int(round(np.sqrt(per_face))) - 1
    grid = np.arange(per_face).reshape(n + 1, n + 1)
    for face in (4, 5):
        for border in (grid[0], grid[-1], grid[:, 0], grid[:, -1]):
            at = face * per_face + border
            pts = cam.project(mesh.positions[at])
            cv2.polylines(out, [np.round(pts).astype(np.int32)], False, 1, thickness=5)
    return out > 0


def test_page_loads_offline_and_matches_render(fit, exported, browser, tmp_path):
    page, errors, remote = open_page(browser, (exported / "index.html").as_uri())
    assert page.evaluate("!!document.getElementById('view').getContext('webgl2')")
    matches_render(page, fit, tmp_path)
    assert errors == [] and remote == []
    page.close()


@pytest.mark.parametrize("model", ["residual", "factorized", "local", "hybrid", "guided"])
def test_every_representation_matches_render(model, browser, tmp_path):
    """The basis term (lobes + residual, one basis, clusters, lobes + basis,
    lobe-guided) as the desktop viewer draws it: the same tables, the same
    shader code."""
    from btfkit.viewer.web import export_web

    from .test_representations import make_term, write

    spec = {"residual": ((5, 1, (2, 1)), {"n_lobes": 2, "seed": 5}), "factorized": ((1, 1, (4, 3)), {}),
            "local": ((2, 3, (3, 2)), {}), "hybrid": ((3, 2, (2, 2)), {"n_lobes": 1, "seed": 3}),
            "guided": ((4, 1, (3, 2)), {"n_lobes": 1, "seed": 4})}
    term_args, kwargs = spec[model]
    fit = write(tmp_path / model, "lafortune" if model == "residual" else model, make_term(*term_args), **kwargs)
    export_web(fit, tmp_path / "page")
    page, errors, remote = open_page(browser, (tmp_path / "page" / "index.html").as_uri())
    matches_render(page, fit, tmp_path)
    assert errors == [] and remote == []
    page.close()


@pytest.mark.parametrize("mesh,tiles", [("plane", 2), ("cylinder", 1), ("sphere", 2)])
def test_several_lights_and_meshes_match_render(mesh, tiles, fit, exported, browser, tmp_path):
    """Three lights (the page sums them as the desktop does) on each mesh
    the page builds, tiled as btfkit render's --tiles."""
    page, errors, remote = open_page(browser, (exported / "index.html").as_uri())
    lights = ((35.0, 200.0), (60.0, 20.0), (15.0, 100.0))
    matches_render(page, fit, tmp_path, mesh=mesh, view=(60.0, 200.0) if mesh != "plane" else VIEW,
                   lights=lights, tiles=tiles)
    assert page.evaluate("btfkit.state().lights.length") == 3
    assert errors == [] and remote == []
    page.close()


def cpu_image(params: LafortuneParams, light, view, size) -> np.ndarray:
    """Per pixel of the page's camera: the CPU model's radiance (nearest
    texel) of the plane, 0 off the sample."""
    from btfkit.geometry import spherical_to_vector
    from btfkit.reflectance import btf_value
    from btfkit.viewer.render import orbit_camera

    w, h = COLS * PITCH, ROWS * PITCH
    cam = orbit_camera(0.5 * np.hypot(w, h), view_theta=np.deg2rad(view[0]), view_phi=np.deg2rad(view[1]), size=size)
    v, u = np.mgrid[:size[1], :size[0]].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(cam.K).T @ cam.R  # world directions
    eye = cam.centre
    s = -eye[2] / rays[..., 2]
    p = eye + s[..., None] * rays
    col, row = np.floor((p[..., 0] + w / 2) / PITCH).astype(int), np.floor((p[..., 1] + h / 2) / PITCH).astype(int)
    on = (col >= 0) & (col < COLS) & (row >= 0) & (row < ROWS)
    col, row = np.clip(col, 0, COLS - 1), np.clip(row, 0, ROWS - 1)
    wr = eye - p
    wr /= np.linalg.norm(wr, axis=-1, keepdims=True)
    wi = np.broadcast_to(spherical_to_vector(*np.deg2rad(light)), wr.shape)
    texel = LafortuneParams(params.rho_d[row, col], params.rho_s[row, col], params.lobe_c[row, col],
                            params.lobe_n[row, col])
    return np.where(on[..., None], btf_value(texel, wi, wr, True), 0.0)


def brightest(rgb) -> np.ndarray:
    lum = cv2.blur(np.asarray(rgb, np.float64) @ [0.2126, 0.7152, 0.0722], (7, 7))
    return np.array(np.unravel_index(np.argmax(lum), lum.shape))


def test_light_change_moves_the_highlight_where_the_cpu_says(exported, browser):
    page, errors, _ = open_page(browser, (exported / "index.html").as_uri())
    page.evaluate(f"btfkit.setSize({SIZE[0]}, {SIZE[1]}); btfkit.setView({VIEW[0]}, {VIEW[1]}); "
                  "btfkit.setTonemap('none')")
    params = smooth_params()
    spots = []
    # the mirror direction of the first light is the view at the image
    # centre; the second moves the highlight sideways
    for light in ((VIEW[0], VIEW[1] + 180.0), (VIEW[0], VIEW[1] + 192.0)):
        cpu = cpu_image(params, light, VIEW, SIZE)
        # linear display, the CPU's maximum at 0.8: no clipped plateau
        page.evaluate(f"btfkit.setLight({light[0]}, {light[1]}); btfkit.setExposure({0.8 / cpu.max()!r})")
        shot = screenshot(page)
        assert shot.max() < 255
        seen, predicted = brightest(shot), brightest(cpu)
        # the 7 px box-filtered maximum, within 3 px (nearest texel on the CPU)
        assert np.abs(seen - predicted).max() <= 3, (light, seen, predicted)
        spots.append(seen)
    assert np.abs(spots[1] - spots[0]).max() > 15  # it moved, as predicted
    assert errors == []
    page.close()


def test_single_file_page_renders_alone(fit, browser, tmp_path):
    from btfkit.viewer.web import export_web

    meta = export_web(fit, tmp_path / "one", single_file=True)
    assert sorted(p.name for p in (tmp_path / "one").iterdir()) == ["index.html"]
    assert meta["files"]["index.html"] > meta["data_bytes"]
    page, errors, remote = open_page(browser, (tmp_path / "one" / "index.html").as_uri())
    # the page's sphere (built in JavaScript) is mesh.py's: same UVs, frames
    # (seen from φ = 200°, the UV seam at φ = 0 faces away)
    matches_render(page, fit, tmp_path, mesh="sphere", view=(60.0, 200.0))
    assert errors == [] and remote == []
    page.close()


def test_cli_json_reports_the_files_written(fit, tmp_path):
    run = subprocess.run([sys.executable, "-m", "btfkit", "export", "web", str(fit), "--out", str(tmp_path / "p"),
                          "--json"], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    report = json.loads(run.stdout)
    assert report["files"] == {p.name: p.stat().st_size for p in (tmp_path / "p").iterdir()}
    assert report["bytes"] == sum(report["files"].values())
    assert report["data_bytes"] == (tmp_path / "p" / "material.js").stat().st_size


def test_cli_refuses_bad_use_and_leaves_files_alone(fit, tmp_path):
    occupied = tmp_path / "taken"
    occupied.write_text("keep")
    cases = [(["web", str(fit), "--out", str(occupied)], "not a folder"),
             (["web", str(tmp_path / "nofit"), "--out", str(tmp_path / "a")], "not a fit"),
             (["web", str(fit), "--out", str(tmp_path / "b"), "--views", "1"], "--views"),
             (["ubo2014", str(fit), "--out", str(tmp_path / "c.btf"), "--single-file"], "--single-file"),
             ([str(fit), "--out", str(tmp_path / "c.btf"), "--single-file"], "--single-file")]  # earlier spelling
    for args, message in cases:
        run = subprocess.run([sys.executable, "-m", "btfkit", "export", *args], capture_output=True, text=True,
                             timeout=120)
        assert run.returncode != 0 and "Traceback" not in run.stderr, run.stderr
        lines = [line for line in run.stderr.splitlines() if line.startswith("btfkit: error:")]
        assert len(lines) == 1 and message in lines[0], run.stderr
    assert occupied.read_text() == "keep"
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
