"""Ray-cast renderer of the synthetic world: RGB, depth, instance and material maps per camera view.

Conventions (KITTI rectified frame, x right, y down, z forward):

* A camera is given by its 3x4 projection ``P = K [R | t]``. Its centre ``C`` solves ``P @ [C, 1] = 0``
  and the ray through pixel ``(u, v)`` has direction ``(P[:, :3])^-1 @ [u, v, 1]``. Pixel ``(u, v)``
  with integer ``u`` (column) and ``v`` (row) has its centre at image coordinates ``(u, v)`` (the
  OpenCV/KITTI convention: projecting a point with ``P`` gives its position in these coordinates).
* ``depth`` is the z coordinate of the hit point in the rect frame (0 where the ray hits nothing).

Shading is linear RGB in [0, 1]: Lambert sun (with one shadow ray) plus a hemispherical sky/ground
ambient, Blinn-Phong specular with each camera's own view vector, and for reflective materials one
mirror bounce shaded diffuse-only, blended with a Schlick Fresnel weight whose normal-incidence value
is ``Material.reflectivity``. The result is gamma-encoded to 8 bits, then the sensor model applies
the view's exposure (a gain on the 8-bit signal) and Gaussian noise.

Two ray casters share one interface: ``RayCaster`` (Embree, fast) and ``ReferenceRayCaster``
(brute-force numpy Moller-Trumbore, for tiny scenes); a test holds them equal.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import embreex.mesh_construction as _mc
import embreex.rtcore_scene as _rtcs
import numpy as np

from synthetic import textures
from synthetic.materials import MATERIALS, OBJECT_COLOURED
from synthetic.scene import Scene

SECONDARY_OFFSET = 1e-3
"""Metres a secondary ray starts off the surface (along the normal): Embree works in float32."""


@dataclass(frozen=True)
class Hits:
    """Result of casting N rays.

    ``t`` is the distance along the unit ray direction (inf on a miss), ``face`` the index of the hit
    triangle (-1 on a miss), ``point`` the hit point (nan on a miss), ``normal`` the unit geometric
    normal of the hit face turned to face the ray origin (zeros on a miss).
    """

    t: np.ndarray  # (N,) float64
    face: np.ndarray  # (N,) int64
    point: np.ndarray  # (N, 3) float64
    normal: np.ndarray  # (N, 3) float64

    @property
    def mask(self) -> np.ndarray:
        """Boolean (N,): the ray hit a surface."""
        return self.face >= 0

    def take(self, idx: np.ndarray) -> Hits:
        """The rays selected by an index or boolean array."""
        return Hits(t=self.t[idx], face=self.face[idx], point=self.point[idx], normal=self.normal[idx])


def _face_geometry(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Triangles (F, 3, 3) and unit face normals (F, 3), float64 (zero normal for degenerate faces)."""
    tris = np.asarray(scene.vertices, dtype=np.float64)[np.asarray(scene.faces, dtype=np.int64)]
    tris = tris.reshape(-1, 3, 3)
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    length = np.linalg.norm(n, axis=1)
    n = n / np.where(length > 0, length, 1.0)[:, None]
    return tris, n


def _prepare_rays(origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit directions (N, 3) and origins as (N, 3) or (1, 3) (one shared origin, never broadcast)."""
    dirs = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    norm = np.sqrt(np.einsum("ij,ij->i", dirs, dirs))[:, None]
    if np.any(norm == 0):
        raise ValueError("ray directions must be non-zero")
    dirs = dirs / norm
    origins = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    if len(origins) not in (1, len(dirs)):
        raise ValueError(f"{len(origins)} origins for {len(dirs)} rays")
    return origins, dirs


def _rows(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    return a if len(a) == 1 else np.take(a, idx, axis=0)


class BaseRayCaster:
    """Shared float64 post-processing: exact plane re-intersection and normal orientation."""

    def __init__(self, scene: Scene) -> None:
        self._tris, self.face_normals = _face_geometry(scene)
        self._v0 = np.ascontiguousarray(self._tris[:, 0])
        self.n_faces = len(self._tris)

    def _raw(self, origins: np.ndarray, dirs: np.ndarray, t_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    @functools.cached_property
    def barycentric_terms(self) -> tuple[np.ndarray, ...]:
        """Per face: the edges e0, e1 from the first corner, their Gram terms d00, d01, d11, the
        determinant (1 where degenerate) and whether it is usable. A face is hit by thousands of
        rays, so shading computes these once per face instead of once per hit."""
        e0, e1 = self._tris[:, 1] - self._tris[:, 0], self._tris[:, 2] - self._tris[:, 0]
        d00, d01, d11 = (np.einsum("ij,ij->i", a, b) for a, b in ((e0, e0), (e0, e1), (e1, e1)))
        denom = d00 * d11 - d01 * d01
        ok = np.abs(denom) > 1e-300
        return e0, e1, d00, d01, d11, np.where(ok, denom, 1.0), ok

    def cast(self, origins: np.ndarray, dirs: np.ndarray, t_max: float | np.ndarray | None = None) -> Hits:
        """Closest hit of each ray; ``origins`` is (N, 3) or (3,), ``dirs`` (N, 3) (normalised here)."""
        n = len(np.asarray(dirs).reshape(-1, 3))
        idx, h = self.cast_compact(origins, dirs, t_max)
        face = np.full(n, -1, dtype=np.int64)
        t = np.full(n, np.inf)
        point = np.full((n, 3), np.nan)
        normal = np.zeros((n, 3))
        face[idx], t[idx], point[idx], normal[idx] = h.face, h.t, h.point, h.normal
        return Hits(t=t, face=face, point=point, normal=normal)

    def cast_compact(
        self, origins: np.ndarray, dirs: np.ndarray, t_max: float | np.ndarray | None = None
    ) -> tuple[np.ndarray, Hits]:
        """Like ``cast`` but returns only the rays that hit: (indices of those rays, their Hits).

        Saves the full-size arrays when the caller only shades hits (the renderer, the LiDAR).
        """
        origins, dirs = _prepare_rays(origins, dirs)
        n = len(dirs)
        if n == 0 or self.n_faces == 0:
            z = np.zeros(0, dtype=np.int64)
            return z, Hits(t=np.zeros(0), face=z.copy(), point=np.zeros((0, 3)), normal=np.zeros((0, 3)))
        tmax = np.full(n, np.inf) if t_max is None else np.broadcast_to(np.asarray(t_max, float), (n,))
        raw_t, raw_face = self._raw(origins, dirs, tmax)
        idx = np.flatnonzero(raw_face >= 0)
        fi = raw_face[idx].astype(np.int64)
        fn = np.take(self.face_normals, fi, axis=0)  # np.take: much faster than a[idx] for rows
        d = np.take(dirs, idx, axis=0)
        o = _rows(origins, idx)
        # Re-intersect the hit triangle's plane in float64: Embree's float32 t is ~1e-5 m off at
        # 100 m, which would break sub-millimetre depth and reprojection checks.
        denom = np.einsum("ij,ij->i", fn, d)
        num = np.einsum("ij,ij->i", fn, np.take(self._v0, fi, axis=0) - o)
        ok = np.abs(denom) > 1e-12
        th = np.where(ok, num / np.where(ok, denom, 1.0), raw_t[idx])
        keep = th <= tmax[idx]
        if not np.all(keep):
            idx, fi, fn, d, th, denom = idx[keep], fi[keep], fn[keep], d[keep], th[keep], denom[keep]
            o = _rows(o, keep)
        point = o + th[:, None] * d
        normal = fn * np.where(denom > 0, -1.0, 1.0)[:, None]
        return idx, Hits(t=th, face=fi, point=point, normal=normal)

    def occluded(
        self, origins: np.ndarray, dirs: np.ndarray, t_max: float | np.ndarray | None = None
    ) -> np.ndarray:
        """Boolean (N,): something lies along the ray before ``t_max`` (shadow rays)."""
        return self.cast(origins, dirs, t_max).mask


def _embree_run(embree: _rtcs.EmbreeScene, origins: np.ndarray, dirs: np.ndarray, dists: np.ndarray, **query):
    """One Embree query: origins (N, 3) or (1, 3), unit dirs (N, 3) and maximum distances (N,), all
    handed over as contiguous float32 (Embree's precision)."""
    return embree.run(
        np.ascontiguousarray(np.broadcast_to(origins, dirs.shape), dtype=np.float32),
        np.ascontiguousarray(dirs, dtype=np.float32),
        dists=np.ascontiguousarray(dists, dtype=np.float32),
        **query,
    )


class RayCaster(BaseRayCaster):
    """Embree ray caster built once per Scene (about 7M rays/s on one core)."""

    def __init__(self, scene: Scene, indexed: bool = False) -> None:
        super().__init__(scene)
        self._embree = _rtcs.EmbreeScene()
        self._mesh = None
        if self.n_faces:
            # Keep a reference to the geometry so it lives as long as the Embree scene. ``indexed``
            # hands Embree shared vertices, which builds about twice as fast; the triangle soup
            # stays the default so the synthetic world's renders stay as they were.
            if indexed:
                self._mesh = _mc.TriangleMesh(self._embree, np.asarray(scene.vertices, np.float32),
                                              np.asarray(scene.faces, np.int32))
            else:
                self._mesh = _mc.TriangleMesh(self._embree, self._tris.astype(np.float32))

    def _raw(self, origins: np.ndarray, dirs: np.ndarray, t_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        res = _embree_run(self._embree, origins, dirs, np.minimum(t_max, 1e37), output=1)
        # On a miss Embree leaves tfar at the requested maximum, so primID is the only miss flag.
        face = res["primID"]
        return res["tfar"].astype(np.float64), face

    def occluded(
        self, origins: np.ndarray, dirs: np.ndarray, t_max: float | np.ndarray | None = None
    ) -> np.ndarray:
        origins, dirs = _prepare_rays(origins, dirs)
        n = len(dirs)
        if n == 0 or self.n_faces == 0:
            return np.zeros(n, dtype=bool)
        tmax = np.full(n, 1e37) if t_max is None else np.minimum(np.asarray(t_max, float), 1e37)
        res = _embree_run(self._embree, origins, dirs, np.broadcast_to(tmax, (n,)), query="OCCLUDED")
        return np.asarray(res) >= 0


def rays_meet(triangles: np.ndarray, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Boolean (N,): each ray meets one of ``triangles`` (F, 3, 3). The same float32 geometry, rays
    and Embree query as ``RayCaster(scene).cast(origins, dirs).mask``, without building a Scene or
    computing normals and hit points: for silhouettes of one object, where only coverage counts."""
    origins, dirs = _prepare_rays(origins, dirs)
    tris = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
    if len(dirs) == 0 or len(tris) == 0:
        return np.zeros(len(dirs), dtype=bool)
    scene = _rtcs.EmbreeScene()
    mesh = _mc.TriangleMesh(scene, tris.astype(np.float32))  # the scene holds no reference to it
    res = _embree_run(scene, origins, dirs, np.full(len(dirs), 1e37), output=1)
    del mesh  # only now
    return np.asarray(res["primID"]) >= 0


class ReferenceRayCaster(BaseRayCaster):
    """Brute-force numpy Moller-Trumbore over all faces: slow, obviously correct, for tiny scenes."""

    def __init__(self, scene: Scene, chunk: int = 4096) -> None:
        super().__init__(scene)
        self._chunk = chunk

    def _raw(self, origins: np.ndarray, dirs: np.ndarray, t_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v0 = self._tris[:, 0]
        e1, e2 = self._tris[:, 1] - v0, self._tris[:, 2] - v0
        t_out = np.full(len(dirs), np.inf)
        f_out = np.full(len(dirs), -1, dtype=np.int64)
        for s in range(0, len(dirs), self._chunk):
            o = (origins if len(origins) == 1 else origins[s : s + self._chunk])[:, None, :]
            d = dirs[s : s + self._chunk, None, :]
            pvec = np.cross(d, e2[None])
            det = np.sum(e1[None] * pvec, axis=2)
            good = np.abs(det) > 1e-14
            inv = np.where(good, 1.0 / np.where(good, det, 1.0), 0.0)
            tvec = o - v0[None]
            u = np.sum(tvec * pvec, axis=2) * inv
            qvec = np.cross(tvec, e1[None])
            v = np.sum(d * qvec, axis=2) * inv
            t = np.sum(e2[None] * qvec, axis=2) * inv
            ok = good & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0) & (t <= t_max[s : s + self._chunk, None])
            t = np.where(ok, t, np.inf)
            best = np.argmin(t, axis=1)
            tb = t[np.arange(len(t)), best]
            t_out[s : s + self._chunk] = tb
            f_out[s : s + self._chunk] = np.where(np.isfinite(tb), best, -1)
        return t_out, f_out


# --------------------------------------------------------------------------------------------------
# Cameras


def camera_center(P: np.ndarray) -> np.ndarray:
    """Centre C of a finite projective camera: the solution of P @ [C, 1] = 0."""
    P = np.asarray(P, dtype=np.float64)
    return np.linalg.solve(P[:, :3], -P[:, 3])


def camera_rays(P: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Centre (3,) and unit directions (height*width, 3), row-major, through every pixel centre."""
    P = np.asarray(P, dtype=np.float64)
    m_inv = np.linalg.inv(P[:, :3])
    u = np.arange(width, dtype=np.float64)
    v = np.arange(height, dtype=np.float64)
    # dir(u, v) = M^-1 [u, v, 1], built by broadcasting instead of a (3, H*W) solve.
    dirs = u[None, :, None] * m_inv[:, 0] + v[:, None, None] * m_inv[:, 1] + m_inv[:, 2]
    dirs = dirs.reshape(-1, 3)
    # P and -P are the same camera; sign(det M) makes the rays point in front of it.
    dirs *= np.sign(np.linalg.det(P[:, :3])) / np.sqrt(np.einsum("ij,ij->i", dirs, dirs))[:, None]
    return camera_center(P), dirs


# --------------------------------------------------------------------------------------------------
# Shading


@dataclass(frozen=True)
class Lighting:
    """Illumination and tone curve shared by all views of a frame (linear RGB)."""

    # Sun + ambient keep white lane paint (albedo 0.85) just below clipping; car highlights still clip.
    sun_color: tuple[float, float, float] = (0.85, 0.83, 0.77)
    sky_ambient: tuple[float, float, float] = (0.26, 0.28, 0.32)
    ground_ambient: tuple[float, float, float] = (0.1, 0.1, 0.09)
    sky_horizon: tuple[float, float, float] = (0.72, 0.8, 0.9)
    sky_zenith: tuple[float, float, float] = (0.3, 0.48, 0.8)
    below_horizon: tuple[float, float, float] = (0.22, 0.22, 0.22)  # what a reflected ray sees below
    gamma: float = 2.2
    shadows: bool = True


@dataclass
class ViewRender:
    """One rendered camera view; all maps are (height, width)."""

    view_name: str
    image: np.ndarray  # (H, W, 3) uint8 RGB
    depth: np.ndarray  # (H, W) float32, rect-frame z of the hit, 0 for sky
    object_id: np.ndarray  # (H, W) int32, 0 background or sky, k = car k
    material: np.ndarray  # (H, W) int16, -1 sky
    exposure: float = 1.0


_KD = np.array([m.diffuse for m in MATERIALS])
_KS = np.array([m.specular for m in MATERIALS])
_SHININESS = np.array([m.shininess for m in MATERIALS])
_REFLECT = np.array([m.reflectivity for m in MATERIALS])
_BASE = np.array([m.base_color for m in MATERIALS], dtype=np.float64)
_TEXTURE_NAMES = sorted({m.texture for m in MATERIALS if m.texture is not None})
_MAT_TEXTURE = np.array([(_TEXTURE_NAMES.index(m.texture) if m.texture else -1) for m in MATERIALS])


def sky_color(dirs: np.ndarray, lighting: Lighting) -> np.ndarray:
    """Vertical gradient from the horizon to the zenith; a flat grey below the horizon."""
    up = -dirs[:, 1]  # y points down
    s = np.sqrt(np.clip(up, 0.0, 1.0))[:, None]
    col = (1.0 - s) * np.asarray(lighting.sky_horizon) + s * np.asarray(lighting.sky_zenith)
    return np.where((up < 0)[:, None], np.asarray(lighting.below_horizon), col)


def texture_footprint(points: np.ndarray, face_normals: np.ndarray, focal: float) -> np.ndarray:
    """Metres per pixel at each point, seen from the rect-frame origin (between the stereo cameras).

    Depending only on the point and the face, it is the same for both views, so anti-aliasing never
    makes the textures differ between them. The slant factor is sqrt(cos), halfway to the
    anisotropic footprint, so a grazing road keeps its texture across the epipolar lines.
    """
    dist = np.linalg.norm(points, axis=1)
    cos = np.abs(np.einsum("ij,ij->i", face_normals, points)) / np.maximum(dist, 1e-9)
    return dist / (focal * np.sqrt(np.maximum(cos, 0.01)))


def surface_albedo(
    scene: Scene,
    material: np.ndarray,
    object_id: np.ndarray,
    points: np.ndarray,
    face_normals: np.ndarray,
    *,
    footprint: np.ndarray | None,
    texture_seed: int,
) -> np.ndarray:
    """Albedo (N, 3): base colour (the object's own colour for paint and cloth) times the material's texture."""
    albedo = _BASE[material].copy()
    paint = np.isin(material, OBJECT_COLOURED) & (object_id > 0) & (object_id < len(scene.car_colors))
    albedo[paint] = np.asarray(scene.car_colors, dtype=np.float64)[object_id[paint]]
    tex = _MAT_TEXTURE[material]
    for k, name in enumerate(_TEXTURE_NAMES):
        sel = np.flatnonzero(tex == k)
        if sel.size:
            fp = None if footprint is None else footprint[sel]
            albedo[sel] *= textures.evaluate(
                name,
                np.take(points, sel, axis=0),
                np.take(face_normals, sel, axis=0),
                footprint=fp,
                seed=texture_seed,
                ground_y=scene.ground_y,
            )
    return albedo


def shading_normals(scene: Scene, caster: BaseRayCaster, hits: Hits) -> np.ndarray:
    """Unit shading normals of hits: the scene's corner normals interpolated at the hit point
    (barycentric, float64), turned to the side of the geometric normal; the geometric normal
    itself where the scene has no corner normals."""
    if scene.corner_normals is None or len(hits.face) == 0:
        return hits.normal
    face = hits.face
    e0_f, e1_f, d00_f, d01_f, d11_f, denom_f, ok_f = caster.barycentric_terms
    e0, e1 = np.take(e0_f, face, axis=0), np.take(e1_f, face, axis=0)
    d00, d01, d11 = np.take(d00_f, face), np.take(d01_f, face), np.take(d11_f, face)
    denom, ok = np.take(denom_f, face), np.take(ok_f, face)
    ep = hits.point - np.take(caster._v0, face, axis=0)
    d20, d21 = np.einsum("ij,ij->i", ep, e0), np.einsum("ij,ij->i", ep, e1)
    b1 = np.where(ok, (d11 * d20 - d01 * d21) / denom, 1.0 / 3.0)
    b2 = np.where(ok, (d00 * d21 - d01 * d20) / denom, 1.0 / 3.0)
    b1, b2 = np.clip(b1, 0.0, 1.0), np.clip(b2, 0.0, 1.0)
    b0 = np.clip(1.0 - b1 - b2, 0.0, 1.0)
    corners = np.take(scene.corner_normals, face, axis=0)  # (N, 3, 3)
    ns = b0[:, None] * corners[:, 0] + b1[:, None] * corners[:, 1] + b2[:, None] * corners[:, 2]
    length = np.linalg.norm(ns, axis=1, keepdims=True)
    ns = np.where(length > 1e-9, ns / np.maximum(length, 1e-300), hits.normal)
    flip = np.einsum("ij,ij->i", ns, hits.normal) < 0
    ns[flip] *= -1.0
    return ns


def _shade(
    scene: Scene,
    caster: BaseRayCaster,
    hits: Hits,
    dirs: np.ndarray,
    lighting: Lighting,
    *,
    focal: float,
    texture_seed: int,
    glossy: bool,
) -> np.ndarray:
    """Linear RGB of hit rays (all of ``hits`` must be hits). ``glossy`` adds specular + reflection."""
    face = hits.face
    mat = scene.face_material[face].astype(np.int64)
    obj = scene.face_object[face].astype(np.int64)
    p, n_geo = hits.point, hits.normal
    n = shading_normals(scene, caster, hits)
    raw_n = np.take(caster.face_normals, face, axis=0)
    albedo = surface_albedo(
        scene, mat, obj, p, raw_n, footprint=texture_footprint(p, raw_n, focal), texture_seed=texture_seed
    )
    sun = scene.sun_direction
    ndl = n @ sun
    lit = ndl > 0
    vis = lit.astype(np.float64)
    if lighting.shadows:
        idx = np.flatnonzero(lit)
        if idx.size:
            start = np.take(p, idx, axis=0) + SECONDARY_OFFSET * np.take(n_geo, idx, axis=0)
            blocked = caster.occluded(start, np.broadcast_to(sun, (idx.size, 3)))
            vis[idx[blocked]] = 0.0
    sun_rgb = np.asarray(lighting.sun_color)
    up = 0.5 * (1.0 - n[:, 1])  # 1 facing the sky, 0 facing the ground
    sky, grd = np.asarray(lighting.sky_ambient), np.asarray(lighting.ground_ambient)
    ambient = up[:, None] * sky + (1.0 - up)[:, None] * grd
    irradiance = (np.maximum(ndl, 0.0) * vis)[:, None] * sun_rgb + ambient
    diffuse = albedo * _KD[mat][:, None] * irradiance
    if not glossy:
        return diffuse

    view = -dirs
    half = sun[None, :] + view
    half /= np.maximum(np.linalg.norm(half, axis=1, keepdims=True), 1e-12)
    ndh = np.clip(np.einsum("ij,ij->i", n, half), 0.0, 1.0)
    spec = (_KS[mat] * np.power(ndh, _SHININESS[mat]) * vis)[:, None] * sun_rgb
    color = diffuse + spec

    r0 = _REFLECT[mat]
    idx = np.flatnonzero(r0 > 0)
    if idx.size:
        d = np.take(dirs, idx, axis=0)
        nn = np.take(n, idx, axis=0)
        ng = np.take(n_geo, idx, axis=0)
        cos_v = np.clip(-np.einsum("ij,ij->i", d, nn), 0.0, 1.0)
        fresnel = r0[idx] + (1.0 - r0[idx]) * (1.0 - cos_v) ** 5
        refl = d + 2.0 * cos_v[:, None] * nn
        # A smooth normal can tilt the mirror ray below the actual facet: reflect off the facet there.
        under = np.einsum("ij,ij->i", refl, ng) <= 1e-6
        if under.any():
            cos_g = -np.einsum("ij,ij->i", d[under], ng[under])
            refl[under] = d[under] + 2.0 * cos_g[:, None] * ng[under]
        ridx, rh = caster.cast_compact(np.take(p, idx, axis=0) + SECONDARY_OFFSET * ng, refl)
        refl_col = sky_color(refl, lighting)
        if ridx.size:
            refl_dirs = np.take(refl, ridx, axis=0)
            refl_col[ridx] = _shade(
                scene, caster, rh, refl_dirs, lighting, focal=focal, texture_seed=texture_seed, glossy=False
            )
        # The highlight stays on top; the Fresnel weight trades diffuse for the mirror image.
        color[idx] = (1.0 - fresnel)[:, None] * diffuse[idx] + spec[idx] + fresnel[:, None] * refl_col
    return color


def render_view(
    scene: Scene,
    caster: BaseRayCaster,
    P: np.ndarray,
    width: int,
    height: int,
    *,
    rng: np.random.Generator,
    exposure: float = 1.0,
    noise_sigma: float = 2.0,
    view_name: str,
    texture_seed: int = 0,
    lighting: Lighting = Lighting(),
) -> ViewRender:
    """Render one camera of projection ``P`` (rect frame); one ray per pixel centre.

    ``exposure`` is a gain on the 8-bit signal and ``noise_sigma`` the Gaussian sensor noise in 8-bit
    units, drawn from ``rng`` (so the render is deterministic given the generator state). Use the same
    ``texture_seed`` and ``lighting`` for all views of one frame.
    """
    P = np.asarray(P, dtype=np.float64)
    if P.shape != (3, 4):
        raise ValueError(f"P must be 3x4, got {P.shape}")
    if width < 1 or height < 1:
        raise ValueError("width and height must be positive")
    # sqrt(fu * fv) of P = K [R | t], invariant to the scale of P: sets the texture footprint.
    focal = float(np.sqrt(abs(np.linalg.det(P[:, :3]))) / np.linalg.norm(P[2, :3]) ** 1.5)
    origin, dirs = camera_rays(P, width, height)
    idx, hits = caster.cast_compact(origin, dirs)
    hit = np.zeros(height * width, dtype=bool)
    hit[idx] = True

    color = np.empty((height * width, 3))
    miss = np.flatnonzero(~hit)
    color[miss] = sky_color(dirs[miss], lighting)
    if idx.size:
        hit_dirs = np.take(dirs, idx, axis=0)
        color[idx] = _shade(
            scene, caster, hits, hit_dirs, lighting, focal=focal, texture_seed=texture_seed, glossy=True
        )

    encoded = 255.0 * np.power(np.clip(color, 0.0, 1.0), 1.0 / lighting.gamma)
    signal = exposure * encoded.reshape(height, width, 3)
    if noise_sigma > 0:
        signal = signal + noise_sigma * rng.standard_normal((height, width, 3))
    image = np.clip(np.rint(signal), 0, 255).astype(np.uint8)

    depth = np.zeros(height * width, dtype=np.float32)
    depth[idx] = hits.point[:, 2]
    object_id = np.zeros(height * width, dtype=np.int32)
    object_id[idx] = scene.face_object[hits.face]
    material = np.full(height * width, -1, dtype=np.int16)
    material[idx] = scene.face_material[hits.face]
    return ViewRender(
        view_name=view_name,
        image=image,
        depth=depth.reshape(height, width),
        object_id=object_id.reshape(height, width),
        material=material.reshape(height, width),
        exposure=exposure,
    )
