"""Meshes the material is drawn on: plane, sphere, cylinder and OBJ files.

A mesh carries, per vertex, its position and unit normal (metres, world
frame), texture coordinates in *metres* along the surface (so the material
tiles at its physical size: one copy of the map spans cols·pitch ×
rows·pitch) and a tangent frame (t, w): t the unit tangent along +u,
orthogonal to the normal, and w = ±1 so that the bitangent along +v is
w·(n × t).  (t, w·n × t, n) is the sample frame of DESIGN.md at that point:
x along the texture's columns, y along its rows, z along the normal.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ConfigError, DataError

__all__ = ["Mesh", "SPHERE_FACES", "plane_mesh", "sphere_mesh", "cylinder_mesh", "load_obj", "vertex_tangents", "mesh_by_name"]


@dataclass
class Mesh:
    """positions (N, 3), normals (N, 3), uv_m (N, 2) metres, tangents (N, 4)
    (t, w), triangles (M, 3) int counter-clockwise seen from outside."""

    positions: np.ndarray
    normals: np.ndarray
    uv_m: np.ndarray
    tangents: np.ndarray
    triangles: np.ndarray
    name: str = "mesh"

    @property
    def radius(self) -> float:
        """Largest distance of a vertex from the origin (camera framing)."""
        return float(np.max(np.linalg.norm(self.positions, axis=1)))

    def vertex_data(self) -> np.ndarray:
        """(3·M, 12) float32: position, normal, tangent, uv_m per corner."""
        v = np.concatenate([self.positions, self.normals, self.tangents, self.uv_m], axis=1)
        return np.ascontiguousarray(v[self.triangles.ravel()], dtype=np.float32)


def vertex_tangents(positions, normals, uv, triangles) -> np.ndarray:
    """(N, 4) tangent frames from the UV gradients of the triangles.

    Per triangle, with edges e1, e2 and UV differences (Δu, Δv):
    T = (e1 Δv2 − e2 Δv1)/det, B = (e2 Δu1 − e1 Δu2)/det, det = Δu1 Δv2 −
    Δu2 Δv1 (Lengyel, "Computing tangent space basis vectors for an arbitrary
    mesh", 2001).  Sums over a vertex's triangles (larger triangles count
    more), Gram–Schmidt against the normal, w = sign((n × t)·B).  Where the
    UVs give no direction (degenerate triangles, poles) any unit vector
    orthogonal to n is used.
    """
    p, n, uv, f = (np.asarray(a, np.float64) for a in (positions, normals, uv, triangles))
    f = f.astype(np.int64)
    e1, e2 = p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]]
    d1, d2 = uv[f[:, 1]] - uv[f[:, 0]], uv[f[:, 2]] - uv[f[:, 0]]
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    ok = np.abs(det) > 1e-30
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)[:, None]
    # Weighting by |det| (UV area) keeps the sum an area-weighted average.
    area = np.abs(det)[:, None]
    t_face = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) * inv * area
    b_face = (e2 * d1[:, 0:1] - e1 * d2[:, 0:1]) * inv * area
    t = np.zeros_like(p)
    b = np.zeros_like(p)
    for corner in range(3):
        np.add.at(t, f[:, corner], t_face)
        np.add.at(b, f[:, corner], b_face)
    t -= n * np.sum(n * t, axis=1, keepdims=True)
    norm = np.linalg.norm(t, axis=1, keepdims=True)
    bad = norm[:, 0] < 1e-12
    if bad.any():
        helper = np.where(np.abs(n[bad, 0:1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        alt = helper - n[bad] * np.sum(n[bad] * helper, axis=1, keepdims=True)
        t[bad], norm[bad] = alt, np.linalg.norm(alt, axis=1, keepdims=True)
    t /= norm
    w = np.where(np.sum(np.cross(n, t) * b, axis=1) < 0, -1.0, 1.0)
    return np.concatenate([t, w[:, None]], axis=1)


def _grid_triangles(nu: int, nv: int) -> np.ndarray:
    """Two counter-clockwise (in u, v) triangles per cell of an (nv+1)×(nu+1) grid."""
    i, j = np.meshgrid(np.arange(nu), np.arange(nv))
    a = (j * (nu + 1) + i).ravel()
    b, c, d = a + 1, a + nu + 1, a + nu + 2
    return np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)]).astype(np.int64)


def _finish(positions, normals, uv, triangles, name) -> Mesh:
    normals = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    return Mesh(positions, normals, uv, vertex_tangents(positions, normals, uv, triangles), triangles, name)


def plane_mesh(width: float, height: float, segments: int = 1) -> Mesh:
    """The plane z = 0, width along x, height along y, centred on the origin;
    u = x + width/2, v = y + height/2 (so x runs along the map's columns and
    y along its rows, as the sample frame)."""
    if not (width > 0 and height > 0):
        raise ConfigError(f"plane: size {width!r} × {height!r} m, must be positive")
    s = int(segments)
    u, v = np.meshgrid(np.linspace(0, width, s + 1), np.linspace(0, height, s + 1))
    pos = np.stack([u.ravel() - width / 2, v.ravel() - height / 2, np.zeros(u.size)], 1)
    nrm = np.tile([0.0, 0.0, 1.0], (u.size, 1))
    return _finish(pos, nrm, np.stack([u.ravel(), v.ravel()], 1), _grid_triangles(s, s), "plane")


#: the cube sphere's faces: (outward axis, u axis, v axis), u × v = axis so
#: every face's frame is right-handed; the four around the equator follow
#: one another in u (+x, +y, −x, −y), so u runs on across their seams
SPHERE_FACES = (
    ((1, 0, 0), (0, 1, 0), (0, 0, 1)), ((0, 1, 0), (-1, 0, 0), (0, 0, 1)),
    ((-1, 0, 0), (0, -1, 0), (0, 0, 1)), ((0, -1, 0), (1, 0, 0), (0, 0, 1)),
    ((0, 0, 1), (1, 0, 0), (0, 1, 0)), ((0, 0, -1), (1, 0, 0), (0, -1, 0)),
)


def sphere_mesh(radius: float, segments: int = 64) -> Mesh:
    """Sphere about the origin as an equi-angular cube sphere: each of the
    six faces of a cube is projected onto the sphere through the angles
    α, β ∈ [−π/4, π/4] (direction ∝ axis + tan α·u_axis + tan β·v_axis)
    and gets u = r·α, v = r·β (plus the face's place in the layout: the
    four equatorial faces side by side, u continuous around the equator).
    Along each face's centre lines the map is isometric; elsewhere one
    texture metre spans between 2/3 and 2/√3 metres of surface (the
    Jacobian's singular values; at the corners), so the material keeps its
    physical size within that range everywhere — no wedges, no poles.
    ``segments``: cells around the equator (a quarter of them per face
    side); the tangent is the exact ∂p/∂u direction, frames right-handed
    (w = +1)."""
    if not radius > 0:
        raise ConfigError(f"sphere: radius {radius!r} m, must be positive")
    n = max(1, int(segments) // 4)
    ang = np.linspace(-np.pi / 4, np.pi / 4, n + 1)
    alpha, beta = np.meshgrid(ang, ang)
    nrm, uv, tri, tan = [], [], [], []
    for f, (axis, u_axis, v_axis) in enumerate(SPHERE_FACES):
        u_axis = np.asarray(u_axis, float)
        d = (np.asarray(axis, float) + np.tan(alpha.ravel())[:, None] * u_axis
             + np.tan(beta.ravel())[:, None] * np.asarray(v_axis, float))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        nrm.append(d)
        # ∂p/∂α ∝ (I − d dᵀ)·u_axis: the exact tangent along +u
        t = u_axis - d * (d @ u_axis)[:, None]
        tan.append(np.concatenate([t / np.linalg.norm(t, axis=1, keepdims=True), np.ones((len(d), 1))], 1))
        col, row = (f, 1) if f < 4 else (0, 2 if f == 4 else 0)
        uv.append(radius * np.stack([alpha.ravel() + np.pi / 4 + col * np.pi / 2,
                                     beta.ravel() + np.pi / 4 + row * np.pi / 2], 1))
        tri.append(_grid_triangles(n, n) + f * (n + 1) ** 2)
    nrm = np.concatenate(nrm)
    return Mesh(radius * nrm, nrm, np.concatenate(uv), np.concatenate(tan), np.concatenate(tri), "sphere")


def cylinder_mesh(radius: float, height: float, segments: int = 64) -> Mesh:
    """Open tube about the z axis from −height/2 to height/2: u = r·φ, v = z +
    height/2 (t along φ, bitangent along +z, normal outwards)."""
    if not (radius > 0 and height > 0):
        raise ConfigError(f"cylinder: radius {radius!r} m, height {height!r} m, must be positive")
    phi, z = np.meshgrid(np.linspace(0, 2 * np.pi, segments + 1), np.linspace(-height / 2, height / 2, 2))
    nrm = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], -1).reshape(-1, 3)
    pos = radius * nrm + np.stack([np.zeros(z.size), np.zeros(z.size), z.ravel()], 1)
    uv = np.stack([radius * phi.ravel(), z.ravel() + height / 2], 1)
    return _finish(pos, nrm, uv, _grid_triangles(segments, 1), "cylinder")


def _obj_index(token: str, count: int, path, lineno: int, what: str) -> int:
    try:
        i = int(token)
    except ValueError:
        raise DataError(f"{path}:{lineno}: {what} index {token!r} is not an integer") from None
    i = i - 1 if i > 0 else count + i  # OBJ counts from 1; negative counts back
    if not 0 <= i < count:
        raise DataError(f"{path}:{lineno}: {what} index {token} out of range (1..{count})")
    return i


def load_obj(path, *, uv_scale_m: float | None = None) -> Mesh:
    """A Wavefront OBJ mesh: ``v``, ``vt``, ``vn``, ``f`` (polygons as fans;
    other statements ignored).  Faces need texture coordinates; missing
    normals are area-weighted face normals averaged per vertex.

    ``uv_scale_m``: metres per UV unit.  By default it is estimated so that
    UV areas equal surface areas: s = √(Σ A_xyz / Σ A_uv).
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as e:
        raise DataError(f"{path}: cannot read ({e.strerror})") from None
    v, vt, vn, corners = [], [], [], {}
    faces = []
    for lineno, line in enumerate(lines, 1):
        parts = line.split("#", 1)[0].split()
        if not parts:
            continue
        key, args = parts[0], parts[1:]
        try:
            if key == "v":
                v.append([float(x) for x in args[:3]])
            elif key == "vt":
                vt.append([float(x) for x in args[:2]])
            elif key == "vn":
                vn.append([float(x) for x in args[:3]])
        except ValueError:
            raise DataError(f"{path}:{lineno}: bad number in {line.strip()!r}") from None
        if key in ("v", "vn") and len(args) < 3 or key == "vt" and len(args) < 2:
            raise DataError(f"{path}:{lineno}: {key} needs {2 if key == 'vt' else 3} numbers")
        if key == "f":
            if len(args) < 3:
                raise DataError(f"{path}:{lineno}: a face needs at least 3 vertices")
            ids = []
            for token in args:
                fields = token.split("/")
                if len(fields) < 2 or not fields[1]:
                    raise DataError(f"{path}:{lineno}: face vertex {token!r} has no texture coordinate")
                key3 = (_obj_index(fields[0], len(v), path, lineno, "vertex"),
                        _obj_index(fields[1], len(vt), path, lineno, "texture"),
                        _obj_index(fields[2], len(vn), path, lineno, "normal")
                        if len(fields) > 2 and fields[2] else -1)
                ids.append(corners.setdefault(key3, len(corners)))
            faces += [[ids[0], ids[k], ids[k + 1]] for k in range(1, len(ids) - 1)]
    if not faces:
        raise DataError(f"{path}: no faces")
    keys = np.array(list(corners), dtype=np.int64)
    pos = np.asarray(v, np.float64)[keys[:, 0]]
    uv = np.asarray(vt, np.float64)[keys[:, 1]]
    tri = np.asarray(faces, np.int64)
    if not np.isfinite(pos).all() or not np.isfinite(uv).all():
        raise DataError(f"{path}: non-finite vertex or texture coordinate")
    e1, e2 = pos[tri[:, 1]] - pos[tri[:, 0]], pos[tri[:, 2]] - pos[tri[:, 0]]
    face_n = np.cross(e1, e2)  # length = 2·area
    if (keys[:, 2] >= 0).all():
        nrm = np.asarray(vn, np.float64)[keys[:, 2]]
    else:
        # Average over the triangles sharing a *point* (equal coordinates,
        # whatever the index), so seams and poles stay smooth.
        _, point = np.unique(np.asarray(v, np.float64), axis=0, return_inverse=True)
        point = point.ravel()
        per_point = np.zeros((point.max() + 1, 3))
        for corner in range(3):
            np.add.at(per_point, point[keys[tri[:, corner], 0]], face_n)
        nrm = per_point[point[keys[:, 0]]]
    if np.any(np.linalg.norm(nrm, axis=1) == 0):
        raise DataError(f"{path}: a vertex has a zero normal (degenerate faces)")
    if uv_scale_m is None:
        d1, d2 = uv[tri[:, 1]] - uv[tri[:, 0]], uv[tri[:, 2]] - uv[tri[:, 0]]
        area_uv = np.abs(d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]).sum()
        if area_uv == 0:
            raise DataError(f"{path}: all texture coordinates coincide; give uv_scale_m")
        uv_scale_m = float(np.sqrt(np.linalg.norm(face_n, axis=1).sum() / area_uv))
    elif not uv_scale_m > 0:
        raise ConfigError(f"uv_scale_m: {uv_scale_m!r}, must be positive")
    return _finish(pos, nrm, uv * uv_scale_m, tri, path.stem)


def mesh_by_name(spec: str, tile_size_m: tuple[float, float], tiles: float = 1.0) -> Mesh:
    """``plane`` (``tiles`` copies of the map each way), ``sphere`` and
    ``cylinder`` (circumference ``tiles`` map widths), or an OBJ path."""
    w, h = (float(x) * tiles for x in tile_size_m)
    if spec == "plane":
        return plane_mesh(w, h)
    if spec == "sphere":
        return sphere_mesh(w / (2 * np.pi))
    if spec == "cylinder":
        r = w / (2 * np.pi)
        return cylinder_mesh(r, 2 * r)
    if spec.lower().endswith(".obj"):
        return load_obj(spec)
    raise ConfigError(f"--mesh: {spec!r}: expected plane, sphere, cylinder or a .obj file")
