"""Meshes, tangent frames, the mesh renderer, the CLI and the window."""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from btfkit.cli.viewer import parse_angles, parse_size, register
from btfkit.errors import DataError
from btfkit.reflectance import LafortuneParams
from btfkit.viewer.material import Material
from btfkit.viewer.mesh import (SPHERE_FACES, cylinder_mesh, load_obj, mesh_by_name, plane_mesh, sphere_mesh,
                               vertex_tangents)
from btfkit.viewer.render import render_plane
from btfkit.viewer.scene import Light, orbit_camera, render_mesh

from .test_render import gamma


def _material(rows=8, cols=12, pitch=1e-3, seed=0, lobe=True):
    rng = np.random.default_rng(seed)
    k = 1 if lobe else 0
    p = LafortuneParams(rng.uniform(0, 1, (rows, cols, 3)), rng.uniform(0, 1, (rows, cols, 3)),
                        np.tile([-1.0, -1.0, 1.0], (rows, cols, k, 1)), np.full((rows, cols, k), 20.0))
    return Material(p.astype(np.float16).astype(np.float64), pitch)


def test_analytic_meshes_have_the_analytic_tangent_frames():
    s = sphere_mesh(0.02, 48)
    # the cube sphere's t is along ∂p/∂α of each face: the u axis projected
    # onto the tangent plane; the chords of the cells agree with it to the
    # cell angle (π/24 at 12 cells a face side)
    chords = vertex_tangents(s.positions, s.normals, s.uv_m, s.triangles)
    assert np.all(np.sum(chords[:, :3] * s.tangents[:, :3], axis=1) > np.cos(np.pi / 24))
    n_face = len(s.positions) // 6
    for f, (_, u_axis, _) in enumerate(SPHERE_FACES):
        at = slice(f * n_face, (f + 1) * n_face)
        nrm = s.normals[at]
        e_u = np.asarray(u_axis, float) - nrm * (nrm @ np.asarray(u_axis, float))[:, None]
        e_u /= np.linalg.norm(e_u, axis=1, keepdims=True)
        np.testing.assert_allclose(s.tangents[at, :3], e_u, atol=1e-12)
    assert np.all(s.tangents[:, 3] == 1.0)
    np.testing.assert_allclose(np.sum(s.tangents[:, :3] * s.normals, axis=1), 0, atol=1e-12)
    c = cylinder_mesh(0.01, 0.02, 32)
    e_phi = np.stack([-c.normals[:, 1], c.normals[:, 0], np.zeros(len(c.normals))], 1)
    assert np.all(np.sum(c.tangents[:, :3] * e_phi, axis=1) > np.cos(np.pi / 32))
    p = plane_mesh(0.02, 0.01)
    np.testing.assert_allclose(p.tangents, np.tile([1.0, 0, 0, 1], (len(p.positions), 1)), atol=1e-12)


def _edge_scales(mesh):
    """Per triangle edge: (surface chord / texture length, the angle its
    ends subtend at the origin)."""
    f = mesh.triangles
    ends = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    p, uv = mesh.positions[ends], mesh.uv_m[ends]
    chord = np.linalg.norm(p[:, 1] - p[:, 0], axis=1)
    unit = p / np.linalg.norm(p, axis=-1, keepdims=True)
    angle = np.arccos(np.clip(np.sum(unit[:, 0] * unit[:, 1], axis=1), -1, 1))
    return chord / np.linalg.norm(uv[:, 1] - uv[:, 0], axis=1), angle


def test_sphere_and_cylinder_keep_the_physical_scale():
    """A texture metre stays a surface metre: along a straight texture
    segment of length ℓ the surface path has length between σ_min·ℓ and
    σ_max·ℓ (σ the map's Jacobian's singular values: 1 and 1 on the
    cylinder, [2/3, 2/√3] on the equi-angular cube sphere), and the chord
    of a path subtending angle γ is at least sinc(γ/2) of it.  The UV
    sphere fails this (its φ scale falls to 0 at the poles: wedges)."""
    ratio, angle = _edge_scales(cylinder_mesh(0.01, 0.02, 64))
    assert np.all(ratio <= 1 + 1e-9) and np.all(ratio >= np.cos(np.pi / 64) - 1e-9)
    ratio, angle = _edge_scales(sphere_mesh(0.01, 64))
    shrink = np.sinc(angle / 2 / np.pi)  # np.sinc(x) = sin(πx)/(πx)
    assert np.all(ratio >= 2 / 3 * shrink - 1e-9) and np.all(ratio <= 2 / np.sqrt(3) + 1e-9)
    assert np.median(ratio) == pytest.approx(1.0, abs=0.15)
    # --tiles: the sphere's equator and the cylinder's circumference are
    # ``tiles`` map widths: u spans tiles · width around them
    for name in ("sphere", "cylinder"):
        m = mesh_by_name(name, (0.024, 0.012), tiles=3)
        equator = np.abs(m.positions[:, 2]) < 1e-12 if name == "sphere" else m.positions[:, 2] < 0
        assert np.ptp(m.uv_m[equator, 0]) == pytest.approx(3 * 0.024, rel=1e-9)


def test_obj_round_trip_and_physical_uv_scale(tmp_path):
    s = sphere_mesh(0.02, 16)
    path = tmp_path / "ball.obj"
    scale = 0.05  # metres per UV unit in the file
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in s.positions]
    lines += [f"vt {u / scale!r} {v / scale!r}" for u, v in s.uv_m]
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in s.triangles]
    path.write_text("# a sphere\n" + "\n".join(lines) + "\n")
    m = load_obj(path, uv_scale_m=scale)
    np.testing.assert_allclose(m.uv_m[m.triangles], s.uv_m[s.triangles], atol=1e-12)
    # Normals averaged from faces point outwards on a convex mesh.
    assert np.all(np.sum(m.normals * m.positions, axis=1) > 0)
    # Estimated scale: UV area = surface area.  The cube sphere's map is
    # not equal-area, so that is √(A_xyz / A_uv) times the true metres.
    f = s.triangles
    area_xyz = np.linalg.norm(np.cross(s.positions[f[:, 1]] - s.positions[f[:, 0]],
                                       s.positions[f[:, 2]] - s.positions[f[:, 0]]), axis=1).sum() / 2
    d1, d2 = s.uv_m[f[:, 1]] - s.uv_m[f[:, 0]], s.uv_m[f[:, 2]] - s.uv_m[f[:, 0]]
    area_uv = np.abs(d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]).sum() / 2
    est = load_obj(path)
    np.testing.assert_allclose(est.uv_m[est.triangles], s.uv_m[s.triangles] * np.sqrt(area_xyz / area_uv),
                               rtol=1e-9, atol=1e-15)
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(DataError, match=r"bad.obj:4: .*no texture coordinate"):
        load_obj(bad)
    bad.write_text("v 0 0 0\nvt 0 0\nf 1/1 2/1 1/1\n")
    with pytest.raises(DataError, match=r"bad.obj:3: vertex index 2 out of range"):
        load_obj(bad)


def test_plane_mesh_matches_render_plane(gl_ctx):
    m = _material()
    rows, cols = m.shape
    kw = dict(view_theta=np.deg2rad(35), view_phi=np.deg2rad(200), size=(64, 48), linear_filter=False, ctx=gl_ctx)
    light = (np.deg2rad(30), 0.3)
    a = render_mesh(m, plane_mesh(cols * m.pitch_m, rows * m.pitch_m), [Light.distant(*light)], **kw)
    b = render_plane(m.params, m.pitch_m, light_theta=light[0], light_phi=light[1], **kw)
    same = (a > 0) == (b > 0)
    assert same.mean() > 0.995  # edge pixels may rasterise differently
    both = (a > 0) & (b > 0)
    # Same model and directions; the surface point is interpolated over
    # other triangles, so ω_r differs in rounding only (n = 20 amplifies it).
    np.testing.assert_allclose(a[both], b[both], rtol=1e-4, atol=1e-6)


def test_lights_add_and_ambient_is_pi_rho_d(gl_ctx):
    m = _material(lobe=False)
    mesh = sphere_mesh(0.01)
    kw = dict(view_theta=1.0, view_phi=0.5, size=(40, 40), ctx=gl_ctx)
    l1, l2 = Light.distant(0.3, 0.2, 2.0), Light.at((0.0, 0.05, 0.05), 0.004)
    a = render_mesh(m, mesh, [l1], **kw)
    b = render_mesh(m, mesh, [l2], **kw)
    ab = render_mesh(m, mesh, [l1, l2], **kw)
    np.testing.assert_allclose(ab, a + b, rtol=gamma(4), atol=1e-7)
    amb = render_mesh(m, mesh, [], ambient=0.25, **kw)
    ambient_only = amb[amb.sum(-1) > 0]
    lo, hi = np.pi * 0.25 * m.params.rho_d.min(), np.pi * 0.25 * m.params.rho_d.max()
    assert ambient_only.size and ambient_only.min() >= lo * (1 - 1e-6) and ambient_only.max() <= hi * (1 + 1e-6)


def test_diffuse_sphere_follows_lambert(gl_ctx):
    """Constant ρ_d: each pixel is ρ_d·E·max(0, n·l) with n the sphere's normal
    where the pixel's ray meets it; flat facets with interpolated normals
    tilt n by ≤ the facet angle (π/2 / 37 cells a face side, times the
    cube sphere's largest scale 2/√3: < π/64), so |Δ(n·l)| ≤ sin(π/64)."""
    rows = cols = 4
    p = LafortuneParams(np.full((rows, cols, 3), 0.5), np.zeros((rows, cols, 3)), np.zeros((rows, cols, 0, 3)),
                        np.zeros((rows, cols, 0)))
    m = Material(p, 1e-3)
    mesh = sphere_mesh(0.01, 4 * 37)
    view = (1.1, 0.4)
    light = Light.distant(0.6, 2.0, 1.5)
    img = render_mesh(m, mesh, [light], view_theta=view[0], view_phi=view[1], size=(48, 48), ctx=gl_ctx)
    cam = orbit_camera(mesh.radius, view_theta=view[0], view_phi=view[1], size=(48, 48))
    v, u = np.mgrid[:48, :48]
    rays = cam.pixel_rays(np.stack([u.ravel(), v.ravel()], 1).astype(float))
    o = cam.centre
    bq = rays @ o
    disc = bq**2 - (o @ o - 0.01**2)
    hit = disc > (0.01 * 0.05) ** 2 * 40  # well inside the silhouette
    tpar = -bq - np.sqrt(np.where(disc > 0, disc, 0))
    n = (o + tpar[:, None] * rays) / 0.01
    expected = 0.5 * 1.5 * np.maximum(n @ np.asarray(light.vector), 0.0)
    got = img[..., 0].ravel()
    assert hit.sum() > 800
    assert np.all(np.abs(got[hit] - expected[hit]) <= 0.75 * np.sin(np.pi / 64) + 1e-6)
    assert np.all(got[disc < 0] == 0)


def test_parsers():
    assert parse_angles("30,180") == (30.0, 180.0)
    assert parse_size("64×48") == (64, 48) and parse_size("64x48") == (64, 48)
    for bad in ("30", "a,b"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_angles(bad)
    with pytest.raises(argparse.ArgumentTypeError):
        parse_size("0x5")


def _parser():
    p = argparse.ArgumentParser()
    register(p.add_subparsers(dest="command"))
    return p


def test_view_command_builds_typed_parameters(monkeypatch):
    """`btfkit view` turns its options into ViewerParams (degrees as given, exposure 'auto' by default);
    the window itself is tested under xvfb below."""
    from btfkit.viewer import app

    seen = []
    monkeypatch.setattr(app, "run_viewer", lambda params: seen.append(params) or 0)
    a = _parser().parse_args(["view", "FIT", "--material", "M2", "--light", "10,20", "--light", "30,40",
                              "--view", "5,6", "--size", "200x100", "--exposure", "auto", "--frames", "3"])
    assert a.run(a) == 0
    (p,) = seen
    assert p == app.ViewerParams(fit="FIT", materials=("M2",), size=(200, 100), view_deg=(5.0, 6.0),
                                 lights_deg=((10.0, 20.0), (30.0, 40.0)), exposure="auto", frames=3)
    a = _parser().parse_args(["view", "FIT", "--exposure", "2", "--tonemap", "none"])
    a.run(a)
    assert seen[-1].exposure == 2.0 and seen[-1].lights_deg == ((30.0, 180.0),) and seen[-1].tonemap == "none"


def test_render_command_writes_png_exr_and_sequences(fitted, tmp_path):
    from btfkit.store.exr import read_exr_rgb

    _, fit = fitted
    for name, mesh in (("a.png", "sphere"), ("b.exr", "plane")):
        a = _parser().parse_args(["render", str(fit), "--mesh", mesh, "--size", "32x24", "--light", "20,0",
                                  "--light", "50,90", "-o", str(tmp_path / name)])
        assert a.run(a) == 0
    png = cv2.imread(str(tmp_path / "a.png"))
    assert png.shape == (24, 32, 3) and png.max() > 0
    exr = read_exr_rgb(tmp_path / "b.exr")
    assert exr.shape == (24, 32, 3) and np.isfinite(exr).all() and exr.max() > 0
    a = _parser().parse_args(["render", str(fit), "--mesh", "cylinder", "--size", "16x16", "--sequence",
                              "light-sweep", "--frames", "3", "--video", "-o", str(tmp_path / "seq")])
    assert a.run(a) == 0
    frames = sorted(p.name for p in (tmp_path / "seq").glob("frame_*.png"))
    assert frames == ["frame_0000.png", "frame_0001.png", "frame_0002.png"]
    assert (tmp_path / "seq" / "video.mp4").exists() == (shutil.which("ffmpeg") is not None)


@pytest.mark.skipif(shutil.which("xvfb-run") is None, reason="Xvfb is not installed")
def test_interactive_viewer_under_xvfb(fitted, tmp_path):
    """Open the window, draw frames, screenshot: the left half shows the
    sample, the right half the measured cube image (its sRGB codes within
    the range of the cube's values, since bilinear magnification does not
    leave it)."""
    cube, fit = fitted
    shot = tmp_path / "shot.png"
    env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
    cmd = ["xvfb-run", "-a", "-s", "-screen 0 320x240x24", sys.executable, "-m", "btfkit", "view", str(fit),
           "--cube", str(cube.path), "--size", "160x80", "--view", "0,0", "--light", "0,0", "--frames", "3",
           "--exposure", "1", "--tonemap", "none", "--screenshot", str(shot)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "FPS" in out.stdout
    img = cv2.imread(str(shot))[..., ::-1]
    assert img.shape == (80, 160, 3)
    left, right = img[:, :80], img[:, 80:]
    assert left[30:50, 30:50].min() > 0  # the sample fills the middle of the render
    from btfkit.viewer.app import nearest_measured
    from btfkit.viewer.material import cube_directions

    lights, views = cube_directions(cube)
    values = np.asarray(cube.data[nearest_measured(views, [0, 0, 1]), nearest_measured(lights, [0, 0, 1])])
    v = np.clip(values, 0, 1)
    codes = np.rint(255 * np.where(v <= 0.0031308, 12.92 * v, 1.055 * v ** (1 / 2.4) - 0.055))
    assert right.min() >= codes.min() - 1 and right.max() <= codes.max() + 1
    assert right.std() > 0


@pytest.mark.skipif(shutil.which("xvfb-run") is None, reason="Xvfb is not installed")
@pytest.mark.parametrize("exposure,tonemap", [("auto", "filmic"), ("0.5", "none")])
def test_view_draws_what_render_draws(fitted, tmp_path, exposure, tonemap):
    """The window's framebuffer (GLX under Xvfb) and btfkit render's PNG
    (EGL) of the same fit (lobes and residual), mesh, camera and lights
    agree within one 8-bit code: the same mesh renderer draws both, the
    same display transform encodes them (the GPU's float-to-8-bit rounding
    against the CPU's rint: one code at most)."""
    _, fit = fitted
    shot, png = tmp_path / "view.png", tmp_path / "render.png"
    common = [str(fit), "--mesh", "sphere", "--view", "50,30", "--light", "40,200", "--light", "60,20",
              "--tiles", "2", "--exposure", exposure, "--tonemap", tonemap]
    env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
    view = ["xvfb-run", "-a", "-s", "-screen 0 320x240x24", sys.executable, "-m", "btfkit", "view", *common,
            "--size", "160x120", "--frames", "3", "--screenshot", str(shot)]
    out = subprocess.run(view, capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    a = _parser().parse_args(["render", *common, "--size", "160x120", "-o", str(png)])
    assert a.run(a) == 0
    seen, rendered = (cv2.imread(str(p)).astype(np.int32) for p in (shot, png))
    assert seen.shape == rendered.shape == (120, 160, 3)
    assert (rendered.sum(-1) > 0).mean() > 0.3  # the sphere fills the frame's middle
    assert np.abs(seen - rendered).max() <= 1
