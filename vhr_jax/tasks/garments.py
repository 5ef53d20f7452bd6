"""Cloth meshes (hospital gown, washcloth, towel) and plates (revolved profiles with exact SDF grids).

Everything here runs once on the host (NumPy, trimesh, SciPy) and is cached by the tasks.

Gown: a front panel with an armhole and a tapered sleeve sewn into it, the shape of one half of a
hospital gown seen from the front. Canonical frame: the armhole is a circle of radius
``armhole_radius_m`` centred on the origin in the y-z plane, the sleeve runs along +x from it to
the cuff, the panel lies in the y-z plane around the armhole (+y towards the wearer's midline,
+z up). The robot grasps the top of the armhole, the opening the hand enters, and pulls it from
the fingertip to the shoulder, so the arm passes through the sleeve.

Plates: closed (r, z) profiles revolved about z, base at z = 0. The signed distance of a solid of
revolution is the 2D signed distance of its profile in the (r, z) half plane (the nearest surface
point lies in the same meridian plane), so the grids are sampled exactly, with no mesh query.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np
import trimesh
from scipy.spatial import Delaunay

from vhr_jax.sim.cloth import grid_mesh

@dataclasses.dataclass(frozen=True)
class ClothMaterial:
    """Areal density and continuum moduli of a fabric (see ``vhr_jax.sim.cloth``).

    Attributes:
      density_kg_m2: areal density [kg/m^2].
      stretch_modulus_n_m, shear_modulus_n_m: 2D stretch / shear moduli [N/m].
      bend_modulus_n_m: bending modulus [N m].
    """

    density_kg_m2: float
    stretch_modulus_n_m: float = 1.0e3
    shear_modulus_n_m: float = 1.0e2
    bend_modulus_n_m: float = 1.0e-5

    def __post_init__(self):
        if not 0.01 <= self.density_kg_m2 <= 5.0:
            raise ValueError(f"density_kg_m2 must be in [0.01, 5] kg/m^2, got {self.density_kg_m2}")
        for name in ("stretch_modulus_n_m", "shear_modulus_n_m", "bend_modulus_n_m"):
            if getattr(self, name) < 0:
                raise ValueError(f"ClothMaterial.{name} must be >= 0, got {getattr(self, name)}")

    def kwargs(self) -> dict:
        return dict(density_kg_m2=self.density_kg_m2, stretch_modulus_n_m=self.stretch_modulus_n_m,
                    shear_modulus_n_m=self.shear_modulus_n_m, bend_modulus_n_m=self.bend_modulus_n_m)


#: A light cotton-polyester hospital gown.
GOWN_MATERIAL = ClothMaterial(density_kg_m2=0.15)
#: A terry washcloth: heavier and stiffer in bending.
WASHCLOTH_MATERIAL = ClothMaterial(density_kg_m2=0.5, bend_modulus_n_m=1.0e-4)
#: A cotton towel.
TOWEL_MATERIAL = ClothMaterial(density_kg_m2=0.4, bend_modulus_n_m=5.0e-5)

def host_cache(fn):
    """Caches a host-side builder and runs it eagerly even when first called under a trace.

    The garments, cloth models and grids are constants of a task: built once per config with
    NumPy and eager JAX, never staged into (or leaked out of) a caller's jit.
    """
    cached = functools.lru_cache(maxsize=None)(fn)

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with jax.ensure_compile_time_eval():
            return cached(*args, **kwargs)

    wrapper.cache_clear = cached.cache_clear
    return wrapper


#: Panel grid points closer than this many spacings to the armhole circle are dropped, so the
#: triangles that join the circle to the grid are not slivers [-].
ARMHOLE_CLEARANCE_SPACINGS = 0.5
#: Panel triangles smaller than this many squared spacings, or with an edge longer than this
#: many spacings, are border slivers of the triangulation [-].
MIN_TRIANGLE_AREA_SPACINGS2 = 0.1
MAX_EDGE_SPACINGS = 2.5


@dataclasses.dataclass(frozen=True)
class GownConfig:
    """A hospital gown's front panel and right sleeve [m] (canonical frame: see module doc).

    Attributes:
      spacing_m: target edge length (the resolution; 0.015 gives 4,638 particles).
      armhole_radius_m: radius of the armhole, the opening the hand enters.
      cuff_radius_m: radius of the sleeve's far end.
      sleeve_length_m: armhole to cuff.
      panel_extent_m: (y_min, y_max, z_min, z_max) of the panel around the armhole centre. The
        default is 0.70 m across and 1.06 m from its top edge down, the size of a real gown's
        front (about 0.6-0.7 m wide per side, 1.0-1.1 m long from the shoulder).
      grasp_half_angle_deg: the grasp holds the armhole particles within this angle of its top.
    """

    spacing_m: float = 0.015
    armhole_radius_m: float = 0.10
    cuff_radius_m: float = 0.075
    sleeve_length_m: float = 0.45
    panel_extent_m: tuple[float, float, float, float] = (-0.2, 0.5, -0.9, 0.16)
    grasp_half_angle_deg: float = 40.0

    def __post_init__(self):
        errors = []
        if not 0.005 <= self.spacing_m <= 0.1:
            errors.append(f"spacing_m must be in [0.005, 0.1] m, got {self.spacing_m}")
        if not 0 < self.cuff_radius_m <= self.armhole_radius_m:
            errors.append(f"need 0 < cuff_radius_m <= armhole_radius_m, got {self.cuff_radius_m}, {self.armhole_radius_m}")
        y0, y1, z0, z1 = self.panel_extent_m
        r = self.armhole_radius_m
        if not (y0 < -r and y1 > r and z0 < -r and z1 > r):
            errors.append(f"panel_extent_m {self.panel_extent_m} must enclose the armhole of radius {r} m")
        if not 0 < self.grasp_half_angle_deg < 90:
            errors.append(f"grasp_half_angle_deg must be in (0, 90), got {self.grasp_half_angle_deg}")
        if self.sleeve_length_m <= 0:
            errors.append(f"sleeve_length_m must be > 0 m, got {self.sleeve_length_m}")
        if errors:
            raise ValueError("invalid GownConfig: " + "; ".join(errors))

    @property
    def armhole_count(self) -> int:
        """Vertices around the armhole (and every sleeve ring)."""
        return max(8, int(round(2 * np.pi * self.armhole_radius_m / self.spacing_m)))


def gown_mesh(config: GownConfig) -> tuple[trimesh.Trimesh, np.ndarray, np.ndarray]:
    """The gown in its canonical frame.

    Returns:
      mesh: the triangle mesh [m] (armhole vertices first, shared by panel and sleeve).
      grasp: (A,) indices of the grasped armhole vertices.
      grasp_point: (3,) the top of the armhole [m], where the gripper holds it.
    """
    s = config.spacing_m
    r = config.armhole_radius_m
    n = config.armhole_count
    theta = 2 * np.pi * np.arange(n) / n
    ring_2d = np.stack([r * np.cos(theta), r * np.sin(theta)], axis=1)  # (y, z)

    y0, y1, z0, z1 = config.panel_extent_m
    ys = np.linspace(y0, y1, max(2, int(round((y1 - y0) / s)) + 1))
    zs = np.linspace(z0, z1, max(2, int(round((z1 - z0) / s)) + 1))
    gy, gz = np.meshgrid(ys, zs, indexing="xy")
    grid = np.stack([gy.ravel(), gz.ravel()], axis=1)
    grid = grid[np.linalg.norm(grid, axis=1) > r + ARMHOLE_CLEARANCE_SPACINGS * s]
    panel_2d = np.concatenate([ring_2d, grid])
    tri = Delaunay(panel_2d, qhull_options="QJ").simplices
    centroid = panel_2d[tri].mean(axis=1)
    tri = tri[np.linalg.norm(centroid, axis=1) > r]  # the armhole is open
    # Joggled Delaunay adds slivers along the straight panel border: drop them.
    corners = panel_2d[tri]
    edge = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=-1)
    e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    cross = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    tri = tri[(0.5 * np.abs(cross) > MIN_TRIANGLE_AREA_SPACINGS2 * s * s)
              & (edge.max(axis=1) < MAX_EDGE_SPACINGS * s)]
    used = np.zeros(len(panel_2d), bool)
    used[tri.ravel()] = True
    used[:n] = True
    remap = np.cumsum(used) - 1
    panel_2d = panel_2d[used]
    tri = remap[tri]
    panel = np.stack([np.zeros(len(panel_2d)), panel_2d[:, 0], panel_2d[:, 1]], axis=1)

    rings = max(2, int(np.ceil(config.sleeve_length_m / s)))
    sleeve = []
    for j in range(1, rings + 1):
        frac = j / rings
        radius = r + frac * (config.cuff_radius_m - r)
        x = frac * config.sleeve_length_m
        sleeve.append(np.stack([np.full(n, x), radius * np.cos(theta), radius * np.sin(theta)], axis=1))
    offset = len(panel)
    vertices = np.concatenate([panel] + sleeve)

    def ring_index(j, k):
        k = k % n
        return k if j == 0 else offset + (j - 1) * n + k

    faces = [tri]
    quads = []
    for j in range(rings):
        for k in range(n):
            a, b = ring_index(j, k), ring_index(j, k + 1)
            c, d = ring_index(j + 1, k), ring_index(j + 1, k + 1)
            quads += [(a, b, d), (a, d, c)] if (j + k) % 2 == 0 else [(a, b, c), (b, d, c)]
    faces.append(np.asarray(quads))
    mesh = trimesh.Trimesh(vertices, np.concatenate(faces), process=False)

    top = np.pi / 2
    angle = np.abs((theta - top + np.pi) % (2 * np.pi) - np.pi)
    grasp = np.flatnonzero(angle <= np.deg2rad(config.grasp_half_angle_deg) + 1e-9)
    return mesh, grasp, np.array([0.0, 0.0, r])


def square_cloth(width_m: float, spacing_m: float, *, height_m: float | None = None) -> trimesh.Trimesh:
    """A flat rectangular cloth in the z = 0 plane centred on the origin (washcloth, towel)."""
    height_m = width_m if height_m is None else height_m
    nx = max(2, int(round(width_m / spacing_m)) + 1)
    ny = max(2, int(round(height_m / spacing_m)) + 1)
    return grid_mesh(width_m, height_m, nx, ny)


# ------------------------------------------------------------------------------------------
# Plates.


@dataclasses.dataclass(frozen=True)
class PlateProfile:
    """A plate as a revolved profile [m].

    Attributes:
      name: for messages and pictures.
      top: ((r, z), ...) control points of the upper surface from the centre (r = 0) to the
        outer edge, r increasing.
      thickness_m: vertical distance from the upper surface down to the underside.
      foot_radius_m: inside this radius the underside is flat at z = 0 (the foot ring).
    """

    name: str
    top: tuple[tuple[float, float], ...]
    thickness_m: float
    foot_radius_m: float

    @property
    def radius_m(self) -> float:
        return self.top[-1][0]


#: Our three plates (stand-ins for the paper's three ShapeNet plates).
PLATES = (
    PlateProfile("dinner plate", ((0.0, 0.009), (0.085, 0.009), (0.11, 0.018), (0.125, 0.022),
                                  (0.135, 0.023)), 0.009, 0.06),
    PlateProfile("soup plate", ((0.0, 0.009), (0.045, 0.010), (0.07, 0.028), (0.085, 0.040),
                                (0.113, 0.045), (0.116, 0.045)), 0.010, 0.045),
    PlateProfile("side plate", ((0.0, 0.008), (0.055, 0.008), (0.072, 0.016), (0.079, 0.024),
                                (0.085, 0.026)), 0.008, 0.04),
)
#: Samples of each profile curve (dense enough that the polygon is smooth at grid resolution).
PROFILE_SAMPLES = 48
#: Plate grid nodes per axis; the spacing (about 5 mm at 0.3 m) must stay below the thickness.
PLATE_GRID_RESOLUTION = 64
#: Grid margin around the plate's bounding box [m] at scale 1.
PLATE_GRID_MARGIN_M = 0.03


def plate_top_curve(plate: PlateProfile, samples: int = PROFILE_SAMPLES) -> tuple[np.ndarray, np.ndarray]:
    """(r, z) of the upper surface at `samples` radii from 0 to the edge [m] (smoothed corners)."""
    ctrl = np.asarray(plate.top)
    r = np.linspace(0.0, plate.radius_m, samples)
    z = np.interp(r, ctrl[:, 0], ctrl[:, 1])
    # A three-tap smoothing rounds the polyline's corners without moving its ends.
    for _ in range(4):
        z[1:-1] = 0.25 * z[:-2] + 0.5 * z[1:-1] + 0.25 * z[2:]
    return r, z


def plate_polygon(plate: PlateProfile) -> np.ndarray:
    """(N, 2) closed (r, z) outline, counterclockwise, from the axis under the plate round to
    the axis on top (the open axis segment joins them)."""
    r, z_top = plate_top_curve(plate)
    z_under = np.where(r < plate.foot_radius_m, 0.0, np.maximum(z_top - plate.thickness_m, 0.0))
    under = np.stack([r, z_under], axis=1)
    top = np.stack([r, z_top], axis=1)[::-1]
    return np.concatenate([under, top])


def plate_mesh(plate: PlateProfile, sections: int = 64) -> trimesh.Trimesh:
    """Watertight triangle mesh of the plate, base on z = 0 [m]."""
    mesh = trimesh.creation.revolve(plate_polygon(plate), sections=sections)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _polygon_sdf_2d(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Signed distance (negative inside) from (N, 2) points to a closed polygon (M, 2).

    One pass per edge, vectorised over the points: nearest distance and crossing parity.
    """
    px, py = points[:, 0], points[:, 1]
    best = np.full(len(points), np.inf)
    inside = np.zeros(len(points), bool)
    for (ax, ay), (bx, by) in zip(polygon, np.roll(polygon, -1, axis=0)):
        ex, ey = bx - ax, by - ay
        t = np.clip(((px - ax) * ex + (py - ay) * ey) / max(ex * ex + ey * ey, 1e-30), 0.0, 1.0)
        dx, dy = px - (ax + t * ex), py - (ay + t * ey)
        np.minimum(best, dx * dx + dy * dy, out=best)
        if (ay > py).any() or (by > py).any():
            straddles = (ay > py) != (by > py)
            x_at = ax + (py - ay) * ex / (ey if ey != 0 else 1e-30)
            inside ^= straddles & (px < x_at)
    return np.where(inside, -1.0, 1.0) * np.sqrt(best)


def plate_sdf(plate: PlateProfile, x: np.ndarray) -> np.ndarray:
    """Exact signed distance [m] (negative inside) of (N, 3) points to the plate at scale 1."""
    half = plate_polygon(plate)
    # Mirror about the axis so the open axis segment is interior: a closed symmetric outline.
    mirror = half[::-1] * np.array([-1.0, 1.0])
    outline = np.concatenate([half[1:-1], mirror[1:-1]])
    rz = np.stack([np.linalg.norm(x[:, :2], axis=1), x[:, 2]], axis=1)
    return _polygon_sdf_2d(rz, outline)


@host_cache
def plate_grids(resolution: int = PLATE_GRID_RESOLUTION) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Signed-distance grids of ``PLATES`` at scale 1, in ``build_mesh_grid``'s layout.

    One cubic grid per plate, all with the side of the largest plate so they share a spacing.

    Returns:
      origin (M, 3) [m], spacing (M,) [m], values (M, R, R, R) [m].
    """
    largest = max(p.radius_m for p in PLATES)
    side = 2 * (largest + PLATE_GRID_MARGIN_M)
    spacing = side / (resolution - 1)
    ticks = np.arange(resolution) * spacing - 0.5 * side
    # The grid is symmetric about the axis: query each distinct radius once per height.
    radius = np.round(np.hypot(*np.meshgrid(ticks, ticks, indexing="ij")), 12)
    unique_r, inverse = np.unique(radius, return_inverse=True)
    origins, values = [], []
    for plate in PLATES:
        height = max(z for _, z in plate.top)
        origin = np.array([-0.5 * side, -0.5 * side, 0.5 * height - 0.5 * side])
        heights = np.arange(resolution) * spacing + origin[2]
        rr, zz = np.meshgrid(unique_r, heights, indexing="ij")
        query = np.stack([rr.ravel(), np.zeros(rr.size), zz.ravel()], axis=1)
        by_r = plate_sdf(plate, query).reshape(len(unique_r), resolution)
        values.append(by_r[inverse.reshape(resolution, resolution)])
        origins.append(origin)
    return (np.asarray(origins, np.float32), np.full(len(PLATES), spacing, np.float32),
            np.asarray(values, np.float32))


def plate_top_curves(samples: int = PROFILE_SAMPLES) -> tuple[np.ndarray, np.ndarray]:
    """(M, S) radii and (M, S) heights of every plate's upper surface at scale 1 [m]."""
    curves = [plate_top_curve(p, samples) for p in PLATES]
    return (np.asarray([c[0] for c in curves], np.float32), np.asarray([c[1] for c in curves], np.float32))
