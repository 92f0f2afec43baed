"""World geometry for the simulator: structures extruded to vertical walls for open3d ray casting
(the sonar), and their planar union for collision checks."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import shapely
from shapely.geometry import Point
from shapely.ops import unary_union

from vmnav.shared.world import World

WALL_HALF_HEIGHT_M = 5.0  # rays travel in the plane z = 0; walls span z in [-5, 5]


def _ring_walls(ring: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertical quads (two triangles each) along a closed ring of (N, 2) points."""
    n = len(ring)
    lo = np.column_stack([ring, np.full(n, -WALL_HALF_HEIGHT_M)])
    hi = np.column_stack([ring, np.full(n, WALL_HALF_HEIGHT_M)])
    vertices = np.vstack([lo, hi])
    i = np.arange(n)
    j = (i + 1) % n
    triangles = np.vstack([np.column_stack([i, j, n + j]), np.column_stack([i, n + j, n + i])])
    return vertices, triangles


class WorldGeometry:
    def __init__(self, world: World) -> None:
        self.world = world
        self.shapes = world.shapes()
        self.union = unary_union(self.shapes)
        shapely.prepare(self.union)  # spatial index for the collision checks at every step
        verts, tris, offset = [], [], 0
        for shape in self.shapes:
            ring = np.asarray(shape.exterior.coords)[:-1]
            v, t = _ring_walls(ring)
            verts.append(v)
            tris.append(t + offset)
            offset += len(v)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(np.vstack(verts).astype(np.float32)),
            o3d.core.Tensor(np.vstack(tris).astype(np.uint32)),
        )

    def cast(self, origin_xy: np.ndarray, angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance to the first wall along each horizontal ray (inf when none), and the cosine of
        the incidence angle between the ray and the wall's normal."""
        n = len(angles)
        rays = np.zeros((n, 6), np.float32)
        rays[:, 0], rays[:, 1] = origin_xy
        rays[:, 3], rays[:, 4] = np.cos(angles), np.sin(angles)
        hit = self.scene.cast_rays(o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy().astype(np.float64)
        normals = hit["primitive_normals"].numpy()
        cos_inc = np.abs(normals[:, 0] * rays[:, 3] + normals[:, 1] * rays[:, 4])
        return t, cos_inc

    def collides(self, x: float, y: float, radius_m: float) -> bool:
        return bool(shapely.dwithin(self.union, Point(x, y), radius_m))
