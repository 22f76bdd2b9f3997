"""A fitted material as a self-contained WebGL2 page: ``btfkit export web``.

The page draws the material with the desktop viewer's own shaders:
``shaders/mesh.vert`` and ``shaders/mesh.frag`` as :func:`.render.shader_source`
expands them (the model's ``#define`` lines, ``material.glsl``,
``lafortune.glsl``, ``residual.glsl``), translated to GLSL ES 3.00 by
:func:`to_glsl_es` at export time — a mechanical translation, so the page
and the desktop viewer cannot drift:

* ``#version 330 core`` becomes ``#version 300 es`` followed by default
  precision statements (ES fragment shaders have no default float
  precision, and no sampler2DArray / isampler2D one);
* in the fragment shader the desktop ``main`` becomes ``material_main`` and
  its ``out vec4 colour`` a plain global; a new ``main`` calls it and applies
  the display transform of :mod:`.tonemap` (exposure is already in
  ``colour``; then the ACES filmic curve or none, clipping and the sRGB
  encoding), so a screenshot of the page and a ``btfkit render`` PNG agree.

The parameter maps are the arrays the desktop viewer uploads
(:func:`.material.material_maps`): float16 maps stay IEEE binary16, bit for
bit (no storage error beyond the desktop's own float16 upload), float32
direction tables and bases stay float32, the cluster map int32.  Each array
is byte-shuffled (byte k of every element together, which groups the
slowly varying sign/exponent bytes), zlib-compressed and base64-encoded
into ``material.js`` (a ``<script>``: ``file://`` pages cannot ``fetch``);
the page inflates them with the browser's ``DecompressionStream``.
``material.json`` states every map's type, shape and encoding.  With
``single_file`` both go into ``index.html``.

Meshes are built in the page with :mod:`.mesh`'s parameterisation (plane:
u = x + w/2, v = y + h/2; sphere: u = r·φ, v = r·(π − θ), texture
coordinates in metres), the camera is :func:`.render.orbit_camera` and
:func:`.render.world_to_clip`.  The page exposes ``window.btfkit`` (see
``_PAGE``) for scripts and tests.
"""

from __future__ import annotations

import base64
import json
import re
import zlib
from pathlib import Path

import numpy as np

from ..errors import DataError
from .material import _SAMPLERS, Material, load_material, material_maps
from .mesh import SPHERE_FACES
from .render import MAX_LIGHTS, program_options, shader_source
from .tonemap import D_WHITE, KEY, KNEE_MIN, SHOULDER_STOPS, X_D_WHITE, X_WHITE

__all__ = ["ES_VERSION", "to_glsl_es", "web_shaders", "encode_array", "float16_size", "export_web", "export_material"]

ES_VERSION = "#version 300 es"
_PRECISION = ("precision highp float;\nprecision highp int;\nprecision highp sampler2D;\n"
              "precision highp sampler2DArray;\nprecision highp isampler2D;\n")
_DESKTOP_VERSION = "#version 330 core"
_MAIN = re.compile(r"^void main\(\)$", re.MULTILINE)
_OUT_COLOUR = re.compile(r"^out vec4 colour;$", re.MULTILINE)

#: the display transform appended to the fragment shader: shaders/display.glsl
#: (:func:`.tonemap.filmic` and the sRGB encoding of :func:`.render.save_png`,
#: as the desktop window applies them)
_DISPLAY_MAIN = """
// Display transform (display.glsl): colour holds the exposure-scaled linear
// value; web_display 0 keeps it linear (the auto exposure pass), 1 clips
// and sRGB-encodes it, 2 applies the ACES filmic curve first.
uniform int web_display;
uniform float web_knee;   // the logarithmic shoulder (tonemap.shoulder; 0: none)
uniform float web_slope;
out vec4 web_colour;

void main()
{
    material_main();
    web_colour = web_display > 0 ? vec4(display_transform(colour.rgb, web_display - 1, web_knee, web_slope), 1.0)
                                 : vec4(colour.rgb, 1.0);
}
"""


def _display() -> str:
    from importlib import resources

    text = (resources.files(__package__) / "shaders" / "display.glsl").read_text(encoding="utf-8")
    return "\n" + text + _DISPLAY_MAIN


_DISPLAY = _display()


def to_glsl_es(source: str, stage: str) -> str:
    """GLSL 330 core ``source`` (``stage`` "vertex" or "fragment") as GLSL
    ES 3.00: the version line and precision statements; for a fragment
    shader ``main``/``colour`` renamed and the display transform appended
    (module docstring).  Anything else is left as it is."""
    first, _, rest = source.partition("\n")
    if first.strip() != _DESKTOP_VERSION:
        raise DataError(f"{stage} shader: first line {first!r}, expected {_DESKTOP_VERSION!r}")
    if stage == "fragment":
        rest, mains = _MAIN.subn("void material_main()", rest)
        rest, outs = _OUT_COLOUR.subn("vec4 colour;", rest)
        if mains != 1 or outs != 1:
            raise DataError(f"fragment shader: {mains} 'void main()' and {outs} 'out vec4 colour;' lines, "
                            "expected one of each")
        rest += _DISPLAY
    elif stage != "vertex":
        raise DataError(f"shader stage {stage!r}: vertex or fragment")
    return f"{ES_VERSION}\n{_PRECISION}{rest}"


def web_shaders(maps: dict) -> tuple[str, str]:
    """(vertex, fragment) GLSL ES 3.00 of the desktop mesh program compiled
    for ``maps`` (as :func:`.render.material_program` would, with its loops
    tested at their start: ``end_tested_loops`` of :func:`.render.viewer_defines`)."""
    options = dict(program_options(maps), end_tested_loops=False)  # SwiftShader's choice (render.viewer_defines)
    return (to_glsl_es(shader_source("mesh.vert", **options), "vertex"),
            to_glsl_es(shader_source("mesh.frag", **options), "fragment"))


_DTYPES = {np.dtype(np.float16): "float16", np.dtype(np.float32): "float32", np.dtype(np.int32): "int32"}
_ARRAYS = ("lobes", "residual_maps", "residual_basis")  # 2D array textures (layers, h, w, 4)


def encode_array(name: str, a: np.ndarray) -> tuple[dict, str]:
    """(description, base64 text) of one map: little-endian elements,
    byte-shuffled, zlib level 9."""
    a = np.ascontiguousarray(a)
    if a.dtype not in _DTYPES:
        raise DataError(f"map {name}: dtype {a.dtype}, expected float16, float32 or int32")
    raw = a.astype(a.dtype.newbyteorder("<"), copy=False).view(np.uint8).reshape(-1, a.dtype.itemsize)
    packed = zlib.compress(np.ascontiguousarray(raw.T).tobytes(), 9)
    layers = name in _ARRAYS
    if layers and a.ndim != 4 or not layers and a.ndim not in (2, 3):
        raise DataError(f"map {name}: shape {a.shape}")
    info = {"name": name, "dtype": _DTYPES[a.dtype], "shape": list(a.shape), "array": layers,
            "encoding": "little-endian, byte-shuffled, zlib, base64",
            "quantisation": {"float16": "IEEE 754 binary16, as uploaded by the desktop viewer",
                             "float32": "IEEE 754 binary32, as uploaded by the desktop viewer",
                             "int32": "exact"}[_DTYPES[a.dtype]],
            "raw_bytes": int(a.nbytes), "stored_bytes": len(packed)}
    return info, base64.b64encode(packed).decode("ascii")


def float16_size(material: Material) -> int:
    """Bytes of the fit's parameters at 2 bytes a value: ρ_d, ρ_s, the lobes
    (C, n) and, with a basis, its coefficients s and tables H (the cluster
    map at 2 bytes a texel)."""
    p = material.params
    n = sum(np.size(x) for x in (p.rho_d, p.rho_s, p.lobe_c, p.lobe_n))
    r = material.residual
    if r is not None:
        n += np.size(r.s) + np.size(r.h) + (0 if r.cluster is None else np.size(r.cluster))
    return 2 * int(n)


def _mesh_radius(material: Material, mesh: str, tiles: float) -> float:
    from .mesh import mesh_by_name

    return mesh_by_name(mesh, material.tile_size_m, tiles).radius


def export_web(fit_path, out_dir, *, single_file: bool = False, cube_path=None, progress=None) -> dict:
    """Write the page of fit ``fit_path`` into folder ``out_dir``: index.html,
    material.js (the data) and material.json (the sidecar), or index.html
    alone with ``single_file``.  Returns the sidecar with the files' sizes."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise DataError(f"{out}: exists and is not a folder")
    return export_material(load_material(fit_path, cube_path), out, single_file=single_file, progress=progress)


def export_material(material: Material, out_dir, *, single_file: bool = False, progress=None) -> dict:
    """:func:`export_web` of a :class:`Material` already in memory."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise DataError(f"{out}: exists and is not a folder")
    maps = material_maps(material)
    vertex, fragment = web_shaders(maps)
    entries, blobs = [], {}
    names = [k for k, v in maps.items() if isinstance(v, np.ndarray) and v.ndim >= 2]
    for i, name in enumerate(names):
        info, text = encode_array(name, maps[name])
        entries.append(info)
        blobs[name] = text
        if progress is not None:
            progress(i + 1, len(names))
    samplers = [{"uniform": u, "map": m, "filtered": f, "array": m in _ARRAYS, "integer": m == "residual_cluster"}
                for u, (m, f) in _SAMPLERS.items()]
    meta = {
        "format": "btfkit-web 1", "name": material.name, "model": material.model,
        "describe": material.describe(), "pitch_m": float(material.pitch_m),
        "tile_size_m": [float(x) for x in material.tile_size_m], "cos_included": bool(material.cos_included),
        "n_lobes": int(maps["n_lobes"]), "groups": int(maps["groups"]), "clusters": int(maps.get("clusters", 1)),
        "guided": bool(maps.get("guided", False)), "max_lights": MAX_LIGHTS,
        "mesh_radius_per_tile": {m: _mesh_radius(material, m, 1.0) for m in ("plane", "sphere", "cylinder")},
        "maps": entries, "samplers": samplers, "float16_bytes": float16_size(material),
        "defaults": {"view": [30.0, 0.0], "light": [30.0, 180.0], "exposure": "auto", "tonemap": "filmic",
                     "mesh": "plane", "tiles": 1.0, "tiling": 1.0},
    }
    data_js = "window.BTFKIT_MATERIAL = " + json.dumps({**meta, "data": blobs}, separators=(",", ":")) + ";\n"
    out.mkdir(parents=True, exist_ok=True)
    from ..store.atomic import atomic_write_bytes

    if single_file:
        data_tag = "<script>\n" + data_js.replace("</", "<\\/") + "</script>"
    else:
        data_tag = '<script src="material.js"></script>'
    html = (_PAGE.replace("@TITLE@", _html_escape(material.name)).replace("@DATA@", data_tag)
            .replace("@VERTEX@", vertex).replace("@FRAGMENT@", fragment)
            .replace("@PLAIN_FRAGMENT@", to_glsl_es(shader_source("plain.frag", end_tested_loops=False), "fragment"))
            .replace("@KEY@", repr(float(KEY))).replace("@X_WHITE@", repr(float(X_WHITE)))
            .replace("@D_WHITE@", repr(float(D_WHITE))).replace("@KNEE_MIN@", repr(float(KNEE_MIN)))
            .replace("@X_D_WHITE@", repr(float(X_D_WHITE))).replace("@SHOULDER_STOPS@", repr(float(SHOULDER_STOPS)))
            .replace("@SPHERE_FACES@", json.dumps(SPHERE_FACES)))
    files = {"index.html": html.encode("utf-8")}
    if not single_file:
        files["material.js"] = data_js.encode("utf-8")
        files["material.json"] = (json.dumps(meta, indent=1) + "\n").encode("utf-8")
    for name, data in files.items():
        atomic_write_bytes(out / name, data)
    meta["files"] = {name: len(data) for name, data in files.items()}
    meta["data_bytes"] = len(data_js.encode("utf-8"))
    return meta


def _html_escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


_PAGE = r"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<link rel="icon" href="data:,">
<title>@TITLE@ — btfkit</title>
<style>
 html, body { margin: 0; background: #202020; color: #ddd; font: 13px sans-serif; }
 #view { display: block; touch-action: none; }
 #panel { position: absolute; top: 8px; right: 8px; width: 250px; background: rgba(48,48,48,0.85); padding: 8px; border-radius: 4px; }
 #panel label { display: block; margin: 3px 0; }
 #panel input[type=range] { width: 140px; vertical-align: middle; }
 #status { position: absolute; left: 8px; bottom: 8px; }
 body.bare #panel, body.bare #status { display: none; }
</style>
</head>
<body>
<canvas id="view" width="800" height="600"></canvas>
<div id="panel">
 <label>mesh <select id="mesh"><option>plane</option><option>sphere</option><option>cylinder</option></select></label>
 <label>tiles <input id="tiles" type="number" min="1" max="16" step="1" value="1"></label>
 <label>exposure <input id="exposure" type="range" min="-8" max="8" step="0.1" value="0"> <span id="ev"></span></label>
 <label><input id="auto" type="checkbox" checked> auto exposure</label>
 <label>tone map <select id="tonemap"><option>filmic</option><option>none</option></select></label>
 <div>light <span id="light_count"></span> <button id="light_next">next</button> <button id="light_add">add</button> <button id="light_remove">remove</button></div>
 <label>light θ <input id="light_theta" type="range" min="0" max="89" step="1"></label>
 <label>light φ <input id="light_phi" type="range" min="-180" max="180" step="1"></label>
 <div>drag: orbit · shift-drag: light</div>
</div>
<div id="status"></div>
@DATA@
<script id="vertex-shader" type="x-shader/x-vertex">
@VERTEX@
</script>
<script id="fragment-shader" type="x-shader/x-fragment">
@FRAGMENT@
</script>
<script id="plain-fragment-shader" type="x-shader/x-fragment">
@PLAIN_FRAGMENT@
</script>
<script>
"use strict";
(function () {
const M = window.BTFKIT_MATERIAL;
// btfkit.viewer.tonemap's constants
const KEY = @KEY@, X_WHITE = @X_WHITE@, D_WHITE = @D_WHITE@, KNEE_MIN = @KNEE_MIN@, X_D_WHITE = @X_D_WHITE@,
  SHOULDER_STOPS = @SHOULDER_STOPS@;
const canvas = document.getElementById("view");
const statusLine = document.getElementById("status");
const deg = Math.PI / 180;
const state = {
  view: M.defaults.view.slice(), lights: [M.defaults.light.slice()], selected: 0, exposure: 1.0, auto: true,
  tonemap: M.defaults.tonemap, mesh: M.defaults.mesh, tiles: M.defaults.tiles, tiling: M.defaults.tiling,
  fov: 30.0,
};
let gl = null, prog = null, meshes = {}, ready = null, spareUnit = 0, rhoDUnit = 0;
const programs = {};

function fail(message) {
  statusLine.textContent = "error: " + message;
  console.error("btfkit: " + message);
  throw new Error(message);
}

async function inflate(text, itemsize) {
  const bin = atob(text);
  const packed = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; ++i) packed[i] = bin.charCodeAt(i);
  const stream = new Blob([packed]).stream().pipeThrough(new DecompressionStream("deflate"));
  const shuffled = new Uint8Array(await new Response(stream).arrayBuffer());
  const n = shuffled.length / itemsize, out = new Uint8Array(shuffled.length);
  for (let k = 0; k < itemsize; ++k) {
    const base = k * n;
    for (let i = 0; i < n; ++i) out[i * itemsize + k] = shuffled[base + i];
  }
  return out.buffer;
}

function compile(type, id) {
  const s = gl.createShader(type);
  gl.shaderSource(s, document.getElementById(id).textContent.trim());
  gl.compileShader(s);
  if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) fail(id + ": " + gl.getShaderInfoLog(s));
  return s;
}

function formats(dtype, channels) {
  if (dtype === "float16") return [[0, gl.R16F, gl.RG16F, gl.RGB16F, gl.RGBA16F][channels], [0, gl.RED, gl.RG, gl.RGB, gl.RGBA][channels], gl.HALF_FLOAT];
  if (dtype === "float32") return [[0, gl.R32F, gl.RG32F, gl.RGB32F, gl.RGBA32F][channels], [0, gl.RED, gl.RG, gl.RGB, gl.RGBA][channels], gl.FLOAT];
  return [[0, gl.R32I, gl.RG32I, gl.RGB32I, gl.RGBA32I][channels], [0, gl.RED_INTEGER, gl.RG_INTEGER, gl.RGB_INTEGER, gl.RGBA_INTEGER][channels], gl.INT];
}

function texture(info, buffer, filtered) {
  const view = info.dtype === "float16" ? new Uint16Array(buffer) : info.dtype === "float32" ? new Float32Array(buffer) : new Int32Array(buffer);
  const s = info.shape, tex = gl.createTexture();
  gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
  let target;
  if (info.array) {
    target = gl.TEXTURE_2D_ARRAY;
    const [internal, format, type] = formats(info.dtype, s[3]);
    gl.bindTexture(target, tex);
    gl.texImage3D(target, 0, internal, s[2], s[1], s[0], 0, format, type, view);
  } else {
    target = gl.TEXTURE_2D;
    const [internal, format, type] = formats(info.dtype, s.length === 2 ? 1 : s[2]);
    gl.bindTexture(target, tex);
    gl.texImage2D(target, 0, internal, s[1], s[0], 0, format, type, view);
  }
  const filter = filtered ? gl.LINEAR : gl.NEAREST, wrap = filtered ? gl.REPEAT : gl.CLAMP_TO_EDGE;
  gl.texParameteri(target, gl.TEXTURE_MIN_FILTER, filter);
  gl.texParameteri(target, gl.TEXTURE_MAG_FILTER, filter);
  gl.texParameteri(target, gl.TEXTURE_WRAP_S, wrap);
  gl.texParameteri(target, gl.TEXTURE_WRAP_T, wrap);
  return [target, tex];
}

function placeholder(sampler) {
  // GL forbids two sampler types on one unit: unused samplers get 1 x 1 textures
  if (sampler.integer) return texture({dtype: "int32", shape: [1, 1], array: false}, new Int32Array(1).buffer, false);
  if (sampler.array) return texture({dtype: "float32", shape: [1, 1, 1, 4], array: true}, new Float32Array(4).buffer, false);
  return texture({dtype: "float32", shape: [1, 1, 4], array: false}, new Float32Array(4).buffer, false);
}

// mesh.py: plane_mesh, sphere_mesh and cylinder_mesh, vertex data as Mesh.vertex_data
// (position, normal, tangent (t, w), uv in metres), triangles counter-clockwise.
function grid(nu, nv, vertex) {
  const v = [];
  for (let j = 0; j <= nv; ++j) for (let i = 0; i <= nu; ++i) v.push(vertex(i, j));
  const out = [];
  const put = (k) => out.push(...v[k]);
  for (let j = 0; j < nv; ++j) for (let i = 0; i < nu; ++i) {
    const a = j * (nu + 1) + i, b = a + 1, c = a + nu + 1, d = a + nu + 2;
    put(a); put(b); put(d); put(a); put(d); put(c);
  }
  return new Float32Array(out);
}

function planeMesh(w, h) {
  return {radius: Math.hypot(w, h) / 2, data: grid(1, 1, (i, j) => {
    const u = i * w, v = j * h;
    return [u - w / 2, v - h / 2, 0, 0, 0, 1, 1, 0, 0, 1, u, v];
  })};
}

// mesh.py's equi-angular cube sphere (SPHERE_FACES, u = r alpha, v = r beta
// plus the face's place in the layout), n cells a face side
const FACES = @SPHERE_FACES@;
function sphereMesh(r, n) {
  const out = [];
  FACES.forEach(([axis, ua, va], f) => {
    const col = f < 4 ? f : 0, row = f < 4 ? 1 : (f === 4 ? 2 : 0);
    const face = grid(n, n, (i, j) => {
      const a = -Math.PI / 4 + Math.PI / 2 * i / n, b = -Math.PI / 4 + Math.PI / 2 * j / n;
      const d = unit([0, 1, 2].map((k) => axis[k] + Math.tan(a) * ua[k] + Math.tan(b) * va[k]));
      // the tangent along +u: d/da of the direction, orthogonal to it (mesh.vertex_tangents
      // averages the cells' chords; the same direction to the cell angle)
      const t = unit(ua.map((c, k) => c - d[k] * dot(ua, d)));
      return [r * d[0], r * d[1], r * d[2], d[0], d[1], d[2], t[0], t[1], t[2], 1,
              r * (a + Math.PI / 4 + col * Math.PI / 2), r * (b + Math.PI / 4 + row * Math.PI / 2)];
    });
    for (const x of face) out.push(x);
  });
  return {radius: r, data: new Float32Array(out)};
}

// mesh.py's cylinder_mesh: an open tube about z, u = r phi, v = z + h / 2
function cylinderMesh(r, h, segments) {
  return {radius: Math.hypot(r, h / 2), data: grid(segments, 1, (i, j) => {
    const phi = 2 * Math.PI * i / segments, z = -h / 2 + h * j;
    const n = [Math.cos(phi), Math.sin(phi), 0];
    return [r * n[0], r * n[1], z, n[0], n[1], 0, -n[1], n[0], 0, 1, r * phi, z + h / 2];
  })};
}

function buildMesh() {
  const key = state.mesh + ":" + state.tiles;
  if (!meshes[key]) {
    const w = M.tile_size_m[0] * state.tiles, h = M.tile_size_m[1] * state.tiles;
    const r = w / (2 * Math.PI);  // mesh_by_name: circumference = tiles map widths
    const mesh = state.mesh === "sphere" ? sphereMesh(r, 16) : state.mesh === "cylinder" ? cylinderMesh(r, 2 * r, 64)
      : planeMesh(w, h);
    const vao = gl.createVertexArray(), vbo = gl.createBuffer();
    gl.bindVertexArray(vao);
    gl.bindBuffer(gl.ARRAY_BUFFER, vbo);
    gl.bufferData(gl.ARRAY_BUFFER, mesh.data, gl.STATIC_DRAW);
    let offset = 0;
    for (const [name, size] of [["position", 3], ["normal", 3], ["tangent", 4], ["uv_m", 2]]) {
      const loc = gl.getAttribLocation(prog, name);
      if (loc >= 0) {
        gl.enableVertexAttribArray(loc);
        gl.vertexAttribPointer(loc, size, gl.FLOAT, false, 48, offset);
      }
      offset += 4 * size;
    }
    gl.bindVertexArray(null);
    meshes[key] = {vao: vao, count: mesh.data.length / 12, radius: mesh.radius};
  }
  return meshes[key];
}

function sph(theta, phi) {
  return [Math.sin(theta) * Math.cos(phi), Math.sin(theta) * Math.sin(phi), Math.cos(theta)];
}
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const unit = (a) => { const n = Math.hypot(a[0], a[1], a[2]); return [a[0] / n, a[1] / n, a[2] / n]; };

// render.orbit_camera + geometry.look_at + render.world_to_clip: column-major 4 x 4
function camera(radius, W, H) {
  const vt = state.view[0] * deg, vp = state.view[1] * deg;
  const halfV = state.fov * deg / 2, halfH = Math.atan(Math.tan(halfV) * W / H);
  const dist = radius / Math.sin(Math.min(halfV, halfH));
  const view = sph(vt, vp), eye = view.map((c) => dist * c);
  let up = [-Math.cos(vt) * Math.cos(vp), -Math.cos(vt) * Math.sin(vp), Math.sin(vt)];
  const z = unit(eye.map((c) => -c));
  if (Math.abs(dot(up, z)) > 0.999) up = [0, 1, 0];
  const x = unit(cross(z, up)), y = cross(z, x);
  const R = [x, y, z], t = R.map((row) => -dot(row, eye));
  const f = (H / 2) / Math.tan(halfV), cx = (W - 1) / 2, cy = (H - 1) / 2;
  const near = 0.5 * Math.max(dist - radius, 1e-3 * dist), far = 2 * (dist + radius);
  const P = [[2 * f / W, 0, 2 * (cx + 0.5) / W - 1, 0], [0, -2 * f / H, 1 - 2 * (cy + 0.5) / H, 0],
             [0, 0, (far + near) / (far - near), -2 * far * near / (far - near)], [0, 0, 1, 0]];
  const E = [[...R[0], t[0]], [...R[1], t[1]], [...R[2], t[2]], [0, 0, 0, 1]];
  const out = new Float32Array(16);
  for (let r = 0; r < 4; ++r) for (let c = 0; c < 4; ++c) {
    let s = 0;
    for (let k = 0; k < 4; ++k) s += P[r][k] * E[k][c];
    out[c * 4 + r] = s;
  }
  return {matrix: out, eye: eye};
}

const UNIFORMS = ["world_to_clip", "model", "eye", "light_position", "light_power", "n_lights", "ambient",
                  "tile_size_m", "tiling", "exposure", "web_display", "web_knee", "web_slope"];

function draw(display, exposure, bend, program) {
  const mesh = buildMesh();
  const W = canvas.width, H = canvas.height;
  const cam = camera(mesh.radius, W, H);
  const uniforms = (program || programs.material).uniforms;
  gl.useProgram((program || programs.material).program);
  gl.uniformMatrix4fv(uniforms.world_to_clip, false, cam.matrix);
  gl.uniformMatrix4fv(uniforms.model, false, new Float32Array([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]));
  gl.uniform3f(uniforms.eye, cam.eye[0], cam.eye[1], cam.eye[2]);
  // distant lights of unit irradiance, as btfkit render's --light
  const pos = new Float32Array(4 * M.max_lights), power = new Float32Array(3 * M.max_lights);
  state.lights.forEach((light, i) => {
    const l = sph(light[0] * deg, light[1] * deg);
    pos.set([l[0], l[1], l[2], 0], 4 * i);
    power.set([1, 1, 1], 3 * i);
  });
  gl.uniform4fv(uniforms.light_position, pos);
  gl.uniform3fv(uniforms.light_power, power);
  gl.uniform1i(uniforms.n_lights, state.lights.length);
  gl.uniform3f(uniforms.ambient, 0, 0, 0);
  gl.uniform2f(uniforms.tile_size_m, M.tile_size_m[0], M.tile_size_m[1]);
  gl.uniform1f(uniforms.tiling, state.tiling);
  gl.uniform1f(uniforms.exposure, exposure);
  gl.uniform1i(uniforms.web_display, display);
  gl.uniform1f(uniforms.web_knee, bend[0]);
  gl.uniform1f(uniforms.web_slope, bend[1]);
  gl.viewport(0, 0, W, H);
  gl.enable(gl.DEPTH_TEST);
  gl.enable(gl.CULL_FACE);
  gl.frontFace(gl.CCW);
  gl.disable(gl.BLEND);
  gl.clearColor(0, 0, 0, 1);
  gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
  gl.bindVertexArray(mesh.vao);
  gl.drawArrays(gl.TRIANGLES, 0, mesh.count);
  gl.bindVertexArray(null);
}

// tonemap.shoulder: [knee, slope per unit ln x] of the logarithmic shoulder for the brightest
// exposed value, [0, 0] when the filmic curve holds it
const filmicCurve = (x) => { x = Math.max(x, 0); return Math.min(1, (x * (2.51 * x + 0.03)) / (x * (2.43 * x + 0.59) + 0.14)); };
const srgb = (y) => { y = Math.min(1, Math.max(0, y)); return y <= 0.0031308 ? 12.92 * y : 1.055 * Math.pow(y, 1 / 2.4) - 0.055; };
function shoulder(white) {
  if (!(isFinite(white) && white > X_D_WHITE)) return [0, 0];
  const k = X_D_WHITE * Math.pow(KNEE_MIN / X_D_WHITE, Math.min(1, Math.log2(white / X_D_WHITE) / SHOULDER_STOPS));
  return [k, (D_WHITE - srgb(filmicCurve(k))) / Math.log(white / k)];
}

// tonemap.auto_exposure and tonemap.brightest from a linear float32 frame: [the exposure that
// maps the lit pixels' log-average luminance to the key, their brightest channel]
function meter() {
  const W = canvas.width, H = canvas.height;
  const fbo = gl.createFramebuffer(), colour = gl.createTexture(), depth = gl.createRenderbuffer();
  gl.activeTexture(gl.TEXTURE0 + spareUnit);  // not a unit the material's samplers use
  gl.bindTexture(gl.TEXTURE_2D, colour);
  gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA32F, W, H, 0, gl.RGBA, gl.FLOAT, null);
  gl.bindRenderbuffer(gl.RENDERBUFFER, depth);
  gl.renderbufferStorage(gl.RENDERBUFFER, gl.DEPTH_COMPONENT24, W, H);
  gl.bindFramebuffer(gl.FRAMEBUFFER, fbo);
  gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, colour, 0);
  gl.framebufferRenderbuffer(gl.FRAMEBUFFER, gl.DEPTH_ATTACHMENT, gl.RENDERBUFFER, depth);
  const pixels = new Float32Array(4 * W * H);
  draw(0, 1.0, [0, 0]);
  gl.readPixels(0, 0, W, H, gl.RGBA, gl.FLOAT, pixels);
  gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  gl.deleteFramebuffer(fbo); gl.deleteTexture(colour); gl.deleteRenderbuffer(depth);
  let sum = 0, n = 0, brightest = 0;
  for (let i = 0; i < W * H; ++i) {
    const r = pixels[4 * i], g = pixels[4 * i + 1], b = pixels[4 * i + 2];
    const y = 0.2126 * r + 0.7152 * g + 0.0722 * b;
    if (y > 0 && isFinite(y)) { sum += Math.log(y); n += 1; brightest = Math.max(brightest, r, g, b); }
  }
  return [n ? KEY / Math.exp(sum / n) : 1.0, brightest];
}

function render() {
  const [exposure, brightest] = meter();
  if (state.auto) state.exposure = exposure;
  state.shoulder = shoulder(state.exposure * brightest);
  draw(state.tonemap === "filmic" ? 2 : 1, state.exposure, state.shoulder);
  gl.finish();
  syncPanel();
  statusLine.textContent = M.name + ": " + M.describe + " · view " + state.view.map((a) => a.toFixed(0)).join(",") +
    " · lights " + state.lights.map((l, i) => (i === state.selected ? "*" : "") + l.map((a) => a.toFixed(0)).join(",")).join(" ") +
    " · exposure " + state.exposure.toPrecision(3);
}

let pending = false;
function request() {
  if (!pending) { pending = true; requestAnimationFrame(() => { pending = false; render(); }); }
}

function syncPanel() {
  document.getElementById("mesh").value = state.mesh;
  document.getElementById("tiles").value = state.tiles;
  document.getElementById("tonemap").value = state.tonemap;
  document.getElementById("auto").checked = state.auto;
  document.getElementById("exposure").value = Math.log2(state.exposure);
  document.getElementById("ev").textContent = state.exposure.toPrecision(3);
  const light = state.lights[state.selected];
  document.getElementById("light_theta").value = light[0];
  document.getElementById("light_phi").value = light[1];
  document.getElementById("light_count").textContent = (state.selected + 1) + " / " + state.lights.length;
}

function controls() {
  const on = (id, ev, f) => document.getElementById(id).addEventListener(ev, (e) => { f(e.target); request(); });
  on("mesh", "change", (t) => { state.mesh = t.value; });
  on("tiles", "change", (t) => { state.tiles = Math.max(1, Number(t.value) || 1); });
  on("tonemap", "change", (t) => { state.tonemap = t.value; });
  on("auto", "change", (t) => { state.auto = t.checked; });
  on("exposure", "input", (t) => { state.auto = false; state.exposure = Math.pow(2, Number(t.value)); });
  on("light_theta", "input", (t) => { state.lights[state.selected][0] = Number(t.value); });
  on("light_phi", "input", (t) => { state.lights[state.selected][1] = Number(t.value); });
  on("light_next", "click", () => { state.selected = (state.selected + 1) % state.lights.length; });
  on("light_add", "click", () => {
    if (state.lights.length < M.max_lights) { state.lights.push([45, 0]); state.selected = state.lights.length - 1; }
  });
  on("light_remove", "click", () => {
    if (state.lights.length > 1) { state.lights.splice(state.selected, 1); state.selected = 0; }
  });
  let drag = null;
  canvas.addEventListener("pointerdown", (e) => { drag = [e.clientX, e.clientY, e.shiftKey]; canvas.setPointerCapture(e.pointerId); });
  canvas.addEventListener("pointerup", () => { drag = null; });
  canvas.addEventListener("pointermove", (e) => {
    if (!drag) return;
    const dx = e.clientX - drag[0], dy = e.clientY - drag[1];
    drag[0] = e.clientX; drag[1] = e.clientY;
    const target = drag[2] || e.shiftKey ? state.lights[state.selected] : state.view;
    target[1] = ((target[1] - 0.5 * dx + 540) % 360) - 180;
    target[0] = Math.min(state.mesh !== "plane" && target === state.view ? 179 : 89, Math.max(0, target[0] + 0.5 * dy));
    request();
  });
  canvas.addEventListener("wheel", (e) => { e.preventDefault(); state.auto = false; state.exposure *= Math.pow(2, -e.deltaY / 500); request(); }, {passive: false});
}

async function start() {
  gl = canvas.getContext("webgl2", {antialias: false, preserveDrawingBuffer: true, premultipliedAlpha: false, alpha: false});
  if (!gl) fail("WebGL2 is not available");
  gl.getExtension("EXT_color_buffer_float");
  prog = gl.createProgram();
  gl.attachShader(prog, compile(gl.VERTEX_SHADER, "vertex-shader"));
  gl.attachShader(prog, compile(gl.FRAGMENT_SHADER, "fragment-shader"));
  gl.linkProgram(prog);
  if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) fail("link: " + gl.getProgramInfoLog(prog));
  gl.useProgram(prog);
  programs.material = {program: prog, uniforms: {}};
  for (const name of UNIFORMS) programs.material.uniforms[name] = gl.getUniformLocation(prog, name);
  const info = {};
  for (const m of M.maps) info[m.name] = m;
  let unit = 0;
  for (const s of M.samplers) {
    const loc = gl.getUniformLocation(prog, s.uniform);
    if (loc === null) continue;
    const m = info[s.map];
    const buffer = m ? await inflate(M.data[m.name], m.dtype === "float16" ? 2 : 4) : null;
    gl.activeTexture(gl.TEXTURE0 + unit);  // texture() binds on the active unit
    if (m) texture(m, buffer, s.filtered); else placeholder(s);
    gl.uniform1i(loc, unit);
    if (s.uniform === "rho_d_map") rhoDUnit = unit;
    unit += 1;
  }
  spareUnit = unit;
  const ints = {n_lobes: M.n_lobes, residual_groups: M.groups, residual_layers: 3 * M.groups,
                residual_clusters: M.clusters, cos_included: M.cos_included ? 1 : 0, material_linear: 1, material_repeat: 1};
  for (const [name, value] of Object.entries(ints)) gl.uniform1i(gl.getUniformLocation(prog, name), value);
  const err = gl.getError();
  if (err !== gl.NO_ERROR) fail("GL error " + err + " while uploading the material");
  controls();
  render();
}

// The benchmark's baseline (shaders/plain.frag: the diffuse map under the same lights, a
// Lambert term) on the same context, mesh and attribute locations.
function plainProgram() {
  if (!programs.plain) {
    const p = gl.createProgram();
    for (const name of ["position", "normal", "tangent", "uv_m"]) {
      const loc = gl.getAttribLocation(prog, name);
      if (loc >= 0) gl.bindAttribLocation(p, loc, name);
    }
    gl.attachShader(p, compile(gl.VERTEX_SHADER, "vertex-shader"));
    gl.attachShader(p, compile(gl.FRAGMENT_SHADER, "plain-fragment-shader"));
    gl.linkProgram(p);
    if (!gl.getProgramParameter(p, gl.LINK_STATUS)) fail("plain link: " + gl.getProgramInfoLog(p));
    gl.useProgram(p);
    gl.uniform1i(gl.getUniformLocation(p, "rho_d_map"), rhoDUnit);
    programs.plain = {program: p, uniforms: {}};
    for (const name of UNIFORMS) programs.plain.uniforms[name] = gl.getUniformLocation(p, name);
  }
  return programs.plain;
}

// Milliseconds per frame of the material's program and of the plain one, each drawn
// `frames` times at the current state (the GPU's time: gl.finish and a pixel read after each run).
function frameTimes(frames) {
  const out = {}, pixel = new Uint8Array(4);
  for (const [name, program] of [["material", programs.material], ["plain", plainProgram()]]) {
    draw(2, state.exposure, [0, 0], program);
    gl.finish();
    gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, pixel);
    const t0 = performance.now();
    for (let i = 0; i < frames; ++i) draw(2, state.exposure, [0, 0], program);
    gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, pixel);
    out[name] = (performance.now() - t0) / frames;
  }
  render();
  return out;
}

window.btfkit = {
  frameTimes: frameTimes,
  material: M.name,
  setLight(theta, phi) { state.lights = [[theta, phi]]; state.selected = 0; render(); },
  setLights(list) {
    if (!list.length || list.length > M.max_lights) throw new Error("setLights: 1.." + M.max_lights + " lights");
    state.lights = list.map((l) => [Number(l[0]), Number(l[1])]); state.selected = 0; render();
  },
  setView(theta, phi) { state.view = [theta, phi]; render(); },
  setExposure(x) { if (x === "auto") state.auto = true; else { state.auto = false; state.exposure = Number(x); } render(); return state.exposure; },
  setTonemap(name) { state.tonemap = name; render(); },
  setMesh(name, tiles) { state.mesh = name; if (tiles !== undefined) state.tiles = tiles; render(); },
  setSize(w, h) { canvas.width = w; canvas.height = h; render(); },
  state() { return JSON.parse(JSON.stringify(state)); },
  render: render,
};
// the address may preset the state: ?mesh=sphere&tiles=2&view=40,20&light=30,180;60,0&exposure=0.5&tonemap=none&bare
const query = new URLSearchParams(location.search);
if (query.has("bare")) document.body.classList.add("bare");
const pair = (text) => text.split(",").map(Number).slice(0, 2);
if (query.has("mesh")) state.mesh = ["sphere", "cylinder"].includes(query.get("mesh")) ? query.get("mesh") : "plane";
if (query.has("tiles")) state.tiles = Math.max(1, Number(query.get("tiles")) || 1);
if (query.has("view")) state.view = pair(query.get("view"));
if (query.has("light")) state.lights = query.get("light").split(";").slice(0, M.max_lights).map(pair);
if (query.has("tonemap")) state.tonemap = query.get("tonemap") === "none" ? "none" : "filmic";
if (query.has("exposure") && Number(query.get("exposure")) > 0) { state.auto = false; state.exposure = Number(query.get("exposure")); }
ready = start().then(() => { window.btfkit.ready = true; }, (e) => { window.btfkit.error = String(e); console.error(String(e)); });
})();
</script>
</body>
</html>
"""
