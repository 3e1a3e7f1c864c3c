"""Ray casting with Embree (embreex): primary visibility into a G-buffer, and occlusion rays.

Embree works in float32, so the scene is moved to its bounding-sphere centre and scaled
to unit radius before it is handed over; hit positions are rebuilt in float64 from the
barycentric coordinates Embree returns (hit = (1 − u − v)·p0 + u·p1 + v·p2), so precision
does not depend on where the mesh sits.

Two-sided shading: when the geometric normal faces away from the viewer it is flipped,
and the interpolated shading normal with it. A shading normal that still faces away after
that (interpolation near silhouettes) is bent toward the viewer until n·v = ε, the usual
fix against black speckles on low-poly silhouettes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from probetool import brdf
from probetool.scene import Scene

CHUNK = 1 << 20
MIN_NDOTV = 1e-3


class RayCaster:
    """An Embree scene of a :class:`~probetool.scene.Scene`'s triangles."""

    def __init__(self, scene: Scene) -> None:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.scene = scene
        self.centre, self.radius = scene.bounding_sphere
        local = ((scene.vertices - self.centre) / self.radius).astype(np.float32)
        self._embree = rtcore_scene.EmbreeScene()
        TriangleMesh(scene=self._embree, vertices=local, indices=scene.faces.astype(np.int32))
        p0, p1, p2 = (scene.vertices[scene.faces[:, k]] for k in range(3))
        n = np.cross(p1 - p0, p2 - p0)
        self.face_normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

    def _local(self, origins: np.ndarray, directions: np.ndarray):
        o = ((np.asarray(origins, dtype=np.float64) - self.centre) / self.radius).astype(np.float32)
        d = np.asarray(directions, dtype=np.float32)
        return np.ascontiguousarray(o), np.ascontiguousarray(d)

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Closest hits of rays (N, 3): triangle index (−1 for a miss) and Embree's barycentrics (u, v)."""
        n = len(directions)
        origins = np.broadcast_to(origins, (n, 3))
        tri = np.empty(n, dtype=np.int64)
        bu = np.empty(n, dtype=np.float64)
        bv = np.empty(n, dtype=np.float64)
        for start in range(0, n, CHUNK):
            sl = slice(start, start + CHUNK)
            o, d = self._local(origins[sl], directions[sl])
            result = self._embree.run(o, d, output=1)
            tri[sl] = result["primID"]
            bu[sl] = result["u"]
            bv[sl] = result["v"]
        return tri, bu, bv

    def occluded(self, origins: np.ndarray, directions: np.ndarray, max_distance: float | None = None) -> np.ndarray:
        """Whether each ray (N, 3) hits any triangle (within ``max_distance`` world units when given)."""
        n = len(directions)
        out = np.empty(n, dtype=bool)
        for start in range(0, n, CHUNK):
            sl = slice(start, start + CHUNK)
            o, d = self._local(origins[sl], directions[sl])
            dists = None
            if max_distance is not None:
                dists = np.full(len(d), max_distance / self.radius, dtype=np.float32)
            hit = self._embree.run(o, d, dists=dists, query="OCCLUDED") if dists is not None else \
                self._embree.run(o, d, query="OCCLUDED")
            out[sl] = np.asarray(hit) >= 0
        return out


@dataclass
class GBuffer:
    """Surface attributes of the closest hits, one row per ray that hit (``index`` says which ray).

    ``normal`` is the interpolated shading normal before any normal map, ``geometric_normal``
    the face normal; both face the viewer. ``view`` points from the surface to the camera.
    ``count`` is the number of rays cast (hits and misses).
    """

    count: int
    index: np.ndarray
    triangle: np.ndarray
    material: np.ndarray
    position: np.ndarray
    geometric_normal: np.ndarray
    normal: np.ndarray
    view: np.ndarray
    uv: np.ndarray | None
    tangent: np.ndarray | None
    flipped: np.ndarray

    @property
    def hits(self) -> int:
        return int(self.index.size)

    def mask(self) -> np.ndarray:
        m = np.zeros(self.count, dtype=bool)
        m[self.index] = True
        return m

    def subset(self, rows: np.ndarray) -> "GBuffer":
        pick = lambda a: None if a is None else a[rows]  # noqa: E731
        return GBuffer(count=self.count, index=self.index[rows], triangle=self.triangle[rows],
                       material=self.material[rows], position=self.position[rows],
                       geometric_normal=self.geometric_normal[rows], normal=self.normal[rows],
                       view=self.view[rows], uv=pick(self.uv), tangent=pick(self.tangent),
                       flipped=self.flipped[rows])


def trace_gbuffer(caster: RayCaster, origin: np.ndarray, directions: np.ndarray) -> GBuffer:
    """Cast rays (N, 3) from ``origin`` and fill the G-buffer of their closest hits."""
    scene = caster.scene
    directions = np.asarray(directions).reshape(-1, 3)
    tri, bu, bv = caster.intersect(origin, directions)
    index = np.nonzero(tri >= 0)[0]
    tri = tri[index]
    bu, bv = bu[index], bv[index]
    f = scene.faces[tri]
    w0, w1, w2 = (1.0 - bu - bv)[:, None], bu[:, None], bv[:, None]
    bary = lambda attr: attr[f[:, 0]] * w0 + attr[f[:, 1]] * w1 + attr[f[:, 2]] * w2  # noqa: E731
    position = bary(scene.vertices)
    view = -np.asarray(directions[index], dtype=np.float64)
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    ng = caster.face_normals[tri]
    ns = bary(scene.normals)
    ns /= np.maximum(np.linalg.norm(ns, axis=1, keepdims=True), 1e-300)
    flipped = np.einsum("nc,nc->n", ng, view) < 0.0
    sign = np.where(flipped, -1.0, 1.0)[:, None]
    ng = ng * sign
    ns = bend_toward_viewer(ns * sign, view)
    uv = bary(scene.uv) if scene.uv is not None else None
    tangent = None
    if scene.tangents is not None:
        t = bary(scene.tangents[:, :3])
        t = t - ns * np.einsum("nc,nc->n", ns, t)[:, None]
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-300)
        handed = np.where(scene.tangents[f[:, 0], 3] < 0, -1.0, 1.0) * sign[:, 0]
        tangent = np.concatenate([t, handed[:, None]], axis=1)
    return GBuffer(count=len(directions), index=index, triangle=tri,
                   material=scene.face_material[tri].astype(np.int32), position=position,
                   geometric_normal=ng, normal=ns, view=view, uv=uv, tangent=tangent, flipped=flipped)


def bend_toward_viewer(normal: np.ndarray, view: np.ndarray, min_cos: float = MIN_NDOTV) -> np.ndarray:
    """Shading normals with n·v < ε moved in the plane of (n, v) until n·v = ε (unit length kept)."""
    ndv = np.einsum("nc,nc->n", normal, view)[:, None]
    bad = ndv < min_cos
    if not bad.any():
        return normal
    tangential = normal - ndv * view
    tl = np.linalg.norm(tangential, axis=1, keepdims=True)
    tangential = np.where(tl > 1e-12, tangential / np.maximum(tl, 1e-300), 0.0)
    fixed = min_cos * view + np.sqrt(1.0 - min_cos * min_cos) * tangential
    fixed = np.where(tl > 1e-12, fixed, view)
    return np.where(bad, fixed, normal)


def _rotated_points(points: np.ndarray, count: int, seed: int) -> np.ndarray:
    """Cranley–Patterson rotations of a 2-D point set, one random shift per row: (count, K, 2)."""
    shifts = np.random.default_rng(seed).random((count, 1, 2))
    return np.mod(points[None] + shifts, 1.0)


def ambient_occlusion(caster: RayCaster, gbuffer: GBuffer, samples: int = 16, max_distance: float | None = None,
                      seed: int = 1, points: np.ndarray | None = None) -> np.ndarray:
    """Ray-traced ambient occlusion: the cosine-weighted fraction of the hemisphere around the
    shading normal that sees no geometry, ∫ V(l) (n·l)/π dl, estimated with ``samples``
    cosine-distributed rays per hit (a rotated 2-D point set, :func:`probetool.brdf.cosine_directions`)
    traced as :class:`ShadowRays`. (hits,) in [0, 1].
    """
    ao = np.ones(gbuffer.hits)
    rows = np.arange(gbuffer.hits)
    if rows.size == 0 or samples <= 0:
        return ao
    if points is None:
        points = brdf.hammersley(samples)
    shadows = ShadowRays.from_gbuffer(caster, gbuffer)
    step = max(1, CHUNK // samples)
    for start in range(0, rows.size, step):
        r = rows[start:start + step]
        dirs, _ = brdf.cosine_directions(_rotated_points(points, len(r), seed + start), gbuffer.normal[r][:, None, :])
        occluded = shadows.subset(r).visibility(dirs, max_distance=max_distance) == 0.0
        ao[r] = 1.0 - occluded.mean(axis=1)
    return ao


def directional_visibility(caster: RayCaster, gbuffer: GBuffer, directions: np.ndarray,
                           max_distance: float | None = None) -> np.ndarray:
    """Visibility (hits, K) of directions (hits, K, 3) from each hit point (1 = the environment is seen)."""
    return ShadowRays.from_gbuffer(caster, gbuffer).visibility(directions, max_distance=max_distance).astype(np.float64)


@dataclass
class ShadowRays:
    """Shadow-ray queries from a set of surface points toward distant directions (the environment).

    Each ray starts at the point moved ``1e-4`` bounding-sphere radii along the geometric normal
    (which faces the viewer); a direction at or below the geometric surface (d·n_g ≤ 0) would start
    inside the mesh and counts as occluded, as a path tracer's ray would hit the surface itself.
    """

    caster: RayCaster
    position: np.ndarray
    geometric_normal: np.ndarray

    @classmethod
    def from_gbuffer(cls, caster: RayCaster, gbuffer: GBuffer) -> "ShadowRays":
        return cls(caster, gbuffer.position, gbuffer.geometric_normal)

    def __len__(self) -> int:
        return len(self.position)

    def subset(self, rows) -> "ShadowRays":
        return ShadowRays(self.caster, self.position[rows], self.geometric_normal[rows])

    def visibility(self, directions: np.ndarray, mask: np.ndarray | None = None,
                   max_distance: float | None = None) -> np.ndarray:
        """(P, K) float32 visibility (1: the environment is seen) of directions (P, K, 3) from the P
        points; with ``mask`` (P, K) only those rays are traced (the others return 0). All rays of a
        call go to Embree in chunks of :data:`CHUNK`."""
        p, k = directions.shape[:2]
        vis = np.zeros((p, k), dtype=np.float32)
        if p == 0 or k == 0:
            return vis
        ng = np.asarray(self.geometric_normal, dtype=np.float64)
        above = np.einsum("nkc,nc->nk", directions, ng) > 0.0
        if mask is not None:
            above &= mask
        rows, cols = np.nonzero(above)
        if rows.size == 0:
            return vis
        origin = self.position + (1e-4 * self.caster.radius) * ng
        occ = self.caster.occluded(origin[rows], directions[rows, cols], max_distance)
        vis[rows[~occ], cols[~occ]] = 1.0
        return vis
