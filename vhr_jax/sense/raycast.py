"""Depth, segmentation and colour renders of rigid geoms and cloth by exact ray casting in JAX.

Shape glossary: H, W image rows and columns, Q = H * W pixels, G geoms, M meshes, T triangles
per mesh, P particles, F cloth faces, K = raster window side.

Why not ``mjx.ray``: it silently misses cylinders and its gradients are NaN where a ray misses a
sphere, capsule or ellipsoid. The kernels here are written for one ray and one geom in the
geom's local frame (MuJoCo geom sizes) and lifted with ``vmap``, grouped by static geom type:
analytic ray vs plane, sphere, capsule, ellipsoid, cylinder and box, and Moeller-Trumbore ray vs
triangle for mesh geoms and for the cloth. They are checked against C MuJoCo's ``mj_ray``.

Rigid geoms: every pixel's ray is tested against every geom (mesh geoms against all their
triangles, in pixel chunks). Cloth: each triangle is tested against the pixel rays inside a
K x K window at its projected bounding box, and the nearest hit per pixel wins (a scatter-min
z-buffer). That is the same ray-triangle test as brute force over all pixels, skipping pixels
outside the triangle's bounding box; a triangle whose box exceeds the window is counted in
``Image.raster_overflow`` (its pixels past the window are missed). With
``CameraConfig.raster_pair_capacity`` R only the (triangle, pixel) pairs inside each clipped box
are tested, packed into R slots (triangle of a slot by a binary search of the running box
areas): the same tests, so the same image, at the cost of the covered pixels.

Gradients: depth is treated as non-differentiable. Every render stops gradients at its inputs
(``stop_gradient``), so ``jax.grad`` through a render is zero and finite, never NaN.

Limitations: the camera must be outside every geom (rays start outside; a ray starting inside a
geom does not see that geom); planes are one-sided as in MuJoCo (seen from their +z side only)
and bounded by their size where it is positive; cloth triangles with a vertex closer than
``min_depth_m`` to the camera plane (or a non-finite vertex) are skipped and counted as overflow.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from vhr_jax import packing
from vhr_jax.safe import EXACT, safe_div, safe_normalize, safe_sqrt
from vhr_jax.sense import camera as camera_lib
from vhr_jax.sense.camera import CameraConfig, CameraPose
from vhr_jax.sense.observation import PointKind
from vhr_jax.sim.colliders import Colliders, GeomType

#: Segment of a pixel with no return or showing a geom that is not part of the object.
BACKGROUND = -1
#: Determinant / direction floor below which a ray counts as parallel [m^2] / [-].
_PARALLEL_TOL = 1e-12
#: Ambient share of the Lambert shading of the colour image (keeps dark sides segmentable).
AMBIENT = 0.35
#: Albedo of each segment in the colour image (RGB, 0..255). Hues far apart (orange object,
#: blue cloth, grey scenery) so that HSV thresholds separate them under any shading.
OBJECT_RGB = (230, 130, 40)
CLOTH_RGB = (40, 90, 230)
SCENERY_RGB = (150, 150, 150)


@struct.dataclass
class Image:
    """A rendered (or sensed) RGB-D frame before colour, one value per pixel.

    Attributes:
      depth: (H, W) camera-frame depth [m]; 0 where there is no return.
      segment: (H, W) int32 ``PointKind.OBJECT``, ``PointKind.CLOTH`` or ``BACKGROUND`` (-1).
      geom: (H, W) int32 index of the geom seen, -1 for cloth or no return.
      shade: (H, W) Lambert shading in [0, 1] (headlight) for the colour image.
      raster_overflow: () int32 cloth triangles not fully rasterised (see module docstring).
      raster_pair_count: () int32 (triangle, pixel) pairs the cloth needed tested; above
        ``CameraConfig.raster_pair_capacity`` the pairs past it were not (0 for rigid renders).
    """

    depth: jax.Array
    segment: jax.Array
    geom: jax.Array
    shade: jax.Array
    raster_overflow: jax.Array
    raster_pair_count: jax.Array = struct.field(default_factory=lambda: jnp.zeros((), jnp.int32))


@struct.dataclass
class MeshTriangles:
    """Triangles of the mesh geoms, in each mesh's geom-local frame, padded to one count.

    Attributes:
      triangles: (M, T, 3, 3) vertex positions [m] (padding rows are zeros).
      mask: (M, T) bool, False for padding rows.
    """

    triangles: jax.Array
    mask: jax.Array


def make_mesh_triangles(meshes) -> MeshTriangles | None:
    """Stacks [(vertices (V, 3) [m], faces (F, 3) int), ...] into ``MeshTriangles`` (host side).

    The list order is the ``mesh_id`` order of the ``Colliders``. Returns None for an empty list.
    """
    if len(meshes) == 0:
        return None
    tris = [np.asarray(v, np.float32)[np.asarray(f, np.int64)] for v, f in meshes]
    count = max(len(t) for t in tris)
    out = np.zeros((len(tris), count, 3, 3), np.float32)
    mask = np.zeros((len(tris), count), bool)
    for i, t in enumerate(tris):
        out[i, : len(t)] = t
        mask[i, : len(t)] = True
    return MeshTriangles(triangles=jnp.asarray(out), mask=jnp.asarray(mask))


def mesh_triangles_from_world(world) -> MeshTriangles | None:
    """Triangles of a ``vhr_jax.sim.world.World``'s colliding meshes, indexed like its mesh_id.

    Uses the compiled model's ``mesh_vert`` / ``mesh_face`` (the frame ``make_colliders`` poses).
    """
    model = world.model
    vert, face = np.asarray(model.mesh_vert), np.asarray(model.mesh_face)
    vert_adr, face_adr = np.asarray(model.mesh_vertadr), np.asarray(model.mesh_faceadr)
    face_end = np.append(face_adr[1:], len(face))
    vert_end = np.append(vert_adr[1:], len(vert))
    by_grid = {}
    for c, grid in enumerate(np.asarray(world.mesh_id)):
        if grid < 0:
            continue
        data = int(np.asarray(model.geom_dataid)[int(world.geom_ids[c])])
        v = vert[vert_adr[data] : vert_end[data]]
        f = face[face_adr[data] : face_end[data]]
        by_grid[int(grid)] = (v, f)
    return make_mesh_triangles([by_grid[i] for i in sorted(by_grid)])


def default_object_geoms(colliders: Colliders) -> np.ndarray:
    """(G,) bool: every geom but planes is part of the observed object (planes are scenery)."""
    return np.asarray(colliders.geom_type) != int(GeomType.PLANE)


# ----------------------------------------------------------------------------------------------
# One ray vs one geom, local frame: (origin (3,), unit direction (3,), size (3,)) -> (t, normal).
# t is the distance along the ray to the first entry into the geom, inf on a miss.


def _entry_quadric(o, d, radius):
    """First t >= 0 with |o + t d| = radius (o, d of any length, any dimension), else inf.

    Solved about the ray's point of closest approach, t_c = -(o . d) / |d|^2, where the
    discriminant r^2 - |o + t_c d|^2 has no cancellation between metre-sized terms (float32 keeps
    hits to ~1e-7 m instead of ~1e-5 m at a metre's range).
    """
    a = jnp.dot(d, d, precision=EXACT)
    t_c = safe_div(-jnp.dot(o, d, precision=EXACT), a)
    closest = o + t_c * d
    disc = radius * radius - jnp.dot(closest, closest, precision=EXACT)
    t = t_c - safe_sqrt(safe_div(disc, a))
    return jnp.where((disc >= 0) & (a > _PARALLEL_TOL) & (t >= 0), t, jnp.inf)


def _first(*candidates):
    """(t, normal) of the nearest candidate [(t, normal), ...]."""
    ts = jnp.stack([t for t, _ in candidates])
    normals = jnp.stack([n for _, n in candidates])
    i = jnp.argmin(ts)
    return ts[i], normals[i]


def ray_plane(o, d, size):
    """Plane z = 0 seen from +z; bounded to |x| <= size[0], |y| <= size[1] where those are > 0."""
    t = safe_div(-o[2], d[2], jnp.inf)
    p = o + jnp.where(jnp.isfinite(t), t, 0.0) * d
    inside = ((size[0] <= 0) | (jnp.abs(p[0]) <= size[0])) & ((size[1] <= 0) | (jnp.abs(p[1]) <= size[1]))
    hit = (d[2] < -_PARALLEL_TOL) & (t >= 0) & inside
    return jnp.where(hit, t, jnp.inf), jnp.array([0.0, 0.0, 1.0], o.dtype)


def _sphere_entry(o, d, radius):
    t = _entry_quadric(o, d, radius)
    p = o + jnp.where(jnp.isfinite(t), t, 0.0) * d
    return t, safe_normalize(p)


def ray_sphere(o, d, size):
    """Sphere of radius size[0]."""
    return _sphere_entry(o, d, size[0])


def _side_entry(o, d, radius, half_length):
    """Entry through the side of the infinite cylinder of radius r about z, with |z| <= h."""
    t = _entry_quadric(o[:2], d[:2], radius)
    p = o + jnp.where(jnp.isfinite(t), t, 0.0) * d
    t = jnp.where(jnp.abs(p[2]) <= half_length, t, jnp.inf)
    return t, safe_normalize(p.at[2].set(0.0))


def ray_capsule(o, d, size):
    """Capsule of radius size[0] about the segment |z| <= size[1]: side and two end spheres."""
    radius, half = size[0], size[1]
    axis = jnp.array([0.0, 0.0, 1.0], o.dtype) * half
    t_top, n_top = _sphere_entry(o - axis, d, radius)
    t_bottom, n_bottom = _sphere_entry(o + axis, d, radius)
    return _first(_side_entry(o, d, radius, half), (t_top, n_top), (t_bottom, n_bottom))


def ray_cylinder(o, d, size):
    """Capped cylinder of radius size[0], |z| <= size[1]: side and both caps."""
    radius, half = size[0], size[1]
    candidates = [_side_entry(o, d, radius, half)]
    for sign in (1.0, -1.0):
        t = safe_div(sign * half - o[2], d[2], jnp.inf)
        p = o + jnp.where(jnp.isfinite(t), t, 0.0) * d
        ok = (jnp.abs(d[2]) > _PARALLEL_TOL) & (t >= 0) & (p[0] * p[0] + p[1] * p[1] <= radius * radius)
        candidates.append((jnp.where(ok, t, jnp.inf), jnp.array([0.0, 0.0, sign], o.dtype)))
    return _first(*candidates)


def ray_ellipsoid(o, d, size):
    """Ellipsoid with semi-axes size[:3]: a unit sphere after scaling each axis."""
    os, ds = o / size, d / size
    t = _entry_quadric(os, ds, 1.0)
    p = o + jnp.where(jnp.isfinite(t), t, 0.0) * d
    return t, safe_normalize(p / (size * size))


def ray_box(o, d, size):
    """Box with half extents size[:3] (slab method)."""
    parallel = jnp.abs(d) <= _PARALLEL_TOL
    inv = safe_div(1.0, jnp.where(parallel, 1.0, d))
    t1, t2 = (-size - o) * inv, (size - o) * inv
    near = jnp.where(parallel, jnp.where(jnp.abs(o) <= size, -jnp.inf, jnp.inf), jnp.minimum(t1, t2))
    far = jnp.where(parallel, jnp.where(jnp.abs(o) <= size, jnp.inf, -jnp.inf), jnp.maximum(t1, t2))
    t_near, t_far = jnp.max(near), jnp.min(far)
    hit = (t_near <= t_far) & (t_near >= 0)
    axis = jnp.argmax(near)
    normal = -jax.nn.one_hot(axis, 3, dtype=o.dtype) * jnp.where(d[axis] > 0, 1.0, -1.0)
    return jnp.where(hit, t_near, jnp.inf), normal


def ray_triangle(o, d, tri):
    """Two-sided Moeller-Trumbore ray vs triangle tri (3, 3) [m]; normal from the winding."""
    v0, v1, v2 = tri[0], tri[1], tri[2]
    e1, e2 = v1 - v0, v2 - v0
    p = jnp.cross(d, e2)
    det = jnp.dot(e1, p, precision=EXACT)
    ok = jnp.abs(det) > _PARALLEL_TOL * _PARALLEL_TOL
    inv = safe_div(1.0, jnp.where(ok, det, 1.0))
    s = o - v0
    a = jnp.dot(s, p, precision=EXACT) * inv
    q = jnp.cross(s, e1)
    b = jnp.dot(d, q, precision=EXACT) * inv
    t = jnp.dot(e2, q, precision=EXACT) * inv
    hit = ok & (a >= 0) & (b >= 0) & (a + b <= 1) & (t >= 0)
    return jnp.where(hit, t, jnp.inf), safe_normalize(jnp.cross(e1, e2))


#: One-ray kernels of the analytic geom types.
RAY_KERNELS = {
    GeomType.PLANE: ray_plane,
    GeomType.SPHERE: ray_sphere,
    GeomType.CAPSULE: ray_capsule,
    GeomType.ELLIPSOID: ray_ellipsoid,
    GeomType.CYLINDER: ray_cylinder,
    GeomType.BOX: ray_box,
}


def _ray_mesh(o, d, triangles, mask):
    """Nearest hit of one ray with one mesh's triangles (T, 3, 3)."""
    t, n = jax.vmap(ray_triangle, in_axes=(None, None, 0))(o, d, triangles)
    t = jnp.where(mask, t, jnp.inf)
    i = jnp.argmin(t)
    return t[i], n[i]


def cast_rays(colliders: Colliders, origin, directions, meshes: MeshTriangles | None = None,
              mesh_pixel_chunk: int = camera_lib.DEFAULT_MESH_PIXEL_CHUNK):
    """Nearest geom hit of many rays from one origin (world frame).

    Args:
      colliders: the geoms (types static, poses and sizes dynamic).
      origin: (3,) ray origin [m].
      directions: (Q, 3) unit directions.
      meshes: triangles of the MESH geoms (indexed by ``colliders.mesh_id``).
      mesh_pixel_chunk: rays per chunk against mesh triangles.

    Returns:
      t: (Q,) distance to the first hit [m], inf on a miss; geom: (Q,) int32 geom index, -1 on a
      miss; normal: (Q, 3) world unit normal at the hit.
    """
    q = directions.shape[0]
    geom_type = np.asarray(colliders.geom_type)
    if len(geom_type) == 0:
        return jnp.full((q,), jnp.inf), jnp.full((q,), -1, jnp.int32), jnp.zeros((q, 3))
    o_local = jnp.einsum("gji,gj->gi", colliders.rot, origin - colliders.pos, precision=EXACT)  # (G, 3)
    d_local = jnp.einsum("gji,qj->qgi", colliders.rot, directions, precision=EXACT)  # (Q, G, 3)
    ts, normals, order = [], [], []
    for type_value in np.unique(geom_type):
        idx = np.flatnonzero(geom_type == type_value)
        if type_value == GeomType.MESH:
            if meshes is None:
                raise ValueError(f"MESH geoms {idx.tolist()} need MeshTriangles to be rendered")
            for g in idx:
                m = int(np.asarray(colliders.mesh_id)[g])
                tri, mask = meshes.triangles[m], meshes.mask[m]
                chunked = _pad_rows(d_local[:, g], mesh_pixel_chunk)
                t, n = jax.lax.map(
                    lambda dd, g=g, tri=tri, mask=mask: jax.vmap(
                        lambda di: _ray_mesh(o_local[g], di, tri, mask)
                    )(dd),
                    chunked,
                )
                ts.append(t.reshape(-1)[:q, None])
                normals.append(n.reshape(-1, 3)[:q, None])
                order.append([g])
        elif int(type_value) in RAY_KERNELS:
            kernel = RAY_KERNELS[GeomType(int(type_value))]
            over_geoms = jax.vmap(kernel, in_axes=(0, 0, 0))
            t, n = jax.vmap(over_geoms, in_axes=(None, 0, None))(
                o_local[idx], d_local[:, idx], colliders.size[idx]
            )
            ts.append(t)
            normals.append(n)
            order.append(idx)
        else:
            raise ValueError(f"unsupported geom type {int(type_value)} for geoms {idx.tolist()}")
    inverse = np.argsort(np.concatenate(order))
    t = jnp.concatenate(ts, axis=1)[:, inverse]
    n_local = jnp.concatenate(normals, axis=1)[:, inverse]
    geom = jnp.argmin(t, axis=1)
    t_min = jnp.take_along_axis(t, geom[:, None], axis=1)[:, 0]
    n_hit = jnp.take_along_axis(n_local, geom[:, None, None], axis=1)[:, 0]
    normal = jnp.einsum("qij,qj->qi", colliders.rot[geom], n_hit, precision=EXACT)
    hit = jnp.isfinite(t_min)
    return t_min, jnp.where(hit, geom, -1).astype(jnp.int32), normal


def _pad_rows(x, chunk):
    """(Q, ...) -> (ceil(Q / chunk), chunk, ...) with zero padding rows."""
    q = x.shape[0]
    chunk = min(chunk, q)
    count = -(-q // chunk)
    pad = count * chunk - q
    x = jnp.concatenate([x, jnp.zeros((pad,) + x.shape[1:], x.dtype)]) if pad else x
    return x.reshape((count, chunk) + x.shape[1:])


def render_geoms(config: CameraConfig, pose: CameraPose, colliders: Colliders,
                 meshes: MeshTriangles | None = None, object_geoms=None) -> Image:
    """Depth and segmentation of the rigid geoms (the object without the cloth).

    Args:
      config: camera settings.
      pose: camera pose.
      colliders: the rigid geoms, world posed.
      meshes: triangles of the MESH geoms, if any.
      object_geoms: (G,) bool, which geoms are the observed object; the others (default: the
        planes) still occlude but are ``BACKGROUND``.

    Returns:
      The ``Image`` (H, W); ``raster_overflow`` is 0.
    """
    pose = jax.lax.stop_gradient(pose)
    colliders = jax.lax.stop_gradient(colliders)
    meshes = jax.lax.stop_gradient(meshes)
    intr = config.intrinsics
    if object_geoms is None:
        object_geoms = default_object_geoms(colliders)
    object_geoms = jnp.asarray(object_geoms, bool)
    directions, depth_per_length = camera_lib.world_rays(intr, pose)
    with jax.named_scope("cast_geoms"):
        t, geom, normal = cast_rays(colliders, pose.position, directions, meshes, config.mesh_pixel_chunk)
    depth = jnp.where(jnp.isfinite(t), t, 0.0) * depth_per_length
    hit = (geom >= 0) & camera_lib.valid_depth(config, depth)
    safe_geom = jnp.where(hit, geom, 0)
    if object_geoms.shape[0] == 0:
        is_object = jnp.zeros_like(hit)
    else:
        is_object = object_geoms[safe_geom]
    segment = jnp.where(hit & is_object, int(PointKind.OBJECT), BACKGROUND)
    shade = AMBIENT + (1.0 - AMBIENT) * jnp.abs(jnp.sum(normal * directions, axis=-1))
    shape = intr.shape
    return Image(
        depth=jnp.where(hit, depth, 0.0).reshape(shape),
        segment=segment.astype(jnp.int32).reshape(shape),
        geom=jnp.where(hit, geom, -1).astype(jnp.int32).reshape(shape),
        shade=jnp.where(hit, shade, 0.0).reshape(shape),
        raster_overflow=jnp.zeros((), jnp.int32),
    )


def render_cloth(config: CameraConfig, pose: CameraPose, x: jax.Array, faces, face_mask=None):
    """Depth of the cloth mesh at particle positions x, by windowed ray-triangle tests.

    Returns (depth, shade, overflow) as ``render_cloth_counted`` without its pair count.
    """
    return render_cloth_counted(config, pose, x, faces, face_mask)[:3]


def render_cloth_counted(config: CameraConfig, pose: CameraPose, x: jax.Array, faces,
                         face_mask=None):
    """Depth of the cloth mesh at particle positions x, by windowed ray-triangle tests.

    Args:
      config: camera settings (``raster_window_px`` K is the window side).
      pose: camera pose.
      x: (P, 3) particle positions [m].
      faces: (F, 3) int triangles (static or dynamic).
      face_mask: optional (F,) bool, False for padding faces.

    Returns:
      depth: (H, W) nearest cloth depth [m], 0 where no cloth; shade: (H, W) Lambert shading;
      overflow: () int32 triangles not fully rasterised; pair_count: () int32 (triangle, pixel)
      pairs inside the clipped boxes (all tested unless above ``raster_pair_capacity``).
    """
    pose = jax.lax.stop_gradient(pose)
    x = jax.lax.stop_gradient(x)
    intr = config.intrinsics
    h, w, k = intr.height, intr.width, config.raster_window_px
    faces = jnp.asarray(faces, jnp.int32)
    f = faces.shape[0]
    face_mask = jnp.ones((f,), bool) if face_mask is None else jnp.asarray(face_mask, bool)
    tri = camera_lib.to_camera(pose, x)[faces]  # (F, 3, 3) camera frame
    z = tri[..., 2]
    in_front = jnp.all(z >= config.min_depth_m, axis=-1) & face_mask
    zs = jnp.where(in_front[:, None], z, 1.0)
    u = intr.fx * tri[..., 0] / zs + intr.cx
    v = intr.fy * tri[..., 1] / zs + intr.cy
    # Pixel centres inside the bounding box, clipped to the image (clip first: no int overflow).
    u_lo = jnp.clip(jnp.ceil(jnp.min(u, -1)), 0, w).astype(jnp.int32)
    u_hi = jnp.clip(jnp.floor(jnp.max(u, -1)), -1, w - 1).astype(jnp.int32)
    v_lo = jnp.clip(jnp.ceil(jnp.min(v, -1)), 0, h).astype(jnp.int32)
    v_hi = jnp.clip(jnp.floor(jnp.max(v, -1)), -1, h - 1).astype(jnp.int32)
    too_big = in_front & ((u_hi - u_lo + 1 > k) | (v_hi - v_lo + 1 > k))
    skipped = face_mask & ~in_front
    if config.raster_pair_capacity is None or f == 0:
        offsets = np.arange(k, dtype=np.int32)
        cu = u_lo[:, None, None] + offsets[None, None, :]  # (F, 1, K)
        cv = v_lo[:, None, None] + offsets[None, :, None]  # (F, K, 1)
        inside = in_front[:, None, None] & (cu <= u_hi[:, None, None]) & (cv <= v_hi[:, None, None])
        cu, cv = jnp.broadcast_to(cu, (f, k, k)), jnp.broadcast_to(cv, (f, k, k))
        face_id = jnp.broadcast_to(jnp.arange(f, dtype=jnp.int32)[:, None, None], (f, k, k))
        pair_count = jnp.sum(inside).astype(jnp.int32)
        # Each face against its own window: vmap over faces keeps the face's vertices unbatched.
        test = jax.vmap(jax.vmap(jax.vmap(ray_triangle, in_axes=(None, 0, None)), in_axes=(None, 0, None)),
                        in_axes=(None, 0, 0))
        tested = tri
    else:
        # Pair slot s belongs to the face whose running box-area interval holds s.
        box_u = jnp.where(in_front, jnp.clip(u_hi - u_lo + 1, 0, k), 0)
        box_v = jnp.where(in_front, jnp.clip(v_hi - v_lo + 1, 0, k), 0)
        end = jnp.cumsum(box_u * box_v)
        pair_count = end[-1]
        slot = jnp.arange(config.raster_pair_capacity, dtype=jnp.int32)
        face_id = jnp.minimum(packing.searchsorted(end, slot, side="right"), f - 1).astype(jnp.int32)
        local = slot - (end[face_id] - box_u[face_id] * box_v[face_id])
        row_len = jnp.maximum(box_u[face_id], 1)
        cu = u_lo[face_id] + local % row_len
        cv = v_lo[face_id] + local // row_len
        inside = slot < pair_count
        test = jax.vmap(ray_triangle, in_axes=(None, 0, 0))
        tested = tri[face_id]  # (R, 3, 3)
    rays = jnp.stack(
        [(cu - intr.cx) / intr.fx, (cv - intr.cy) / intr.fy, jnp.ones(cu.shape)], axis=-1
    ).astype(tri.dtype)
    t, _ = test(jnp.zeros(3, tri.dtype), rays, tested)  # rays have z = 1, so t is depth
    hit = inside & camera_lib.valid_depth(config, t)
    flat = jnp.where(hit, cv * w + cu, h * w).reshape(-1)  # out of range: dropped
    depth = jnp.full((h * w,), jnp.inf, tri.dtype).at[flat].min(
        jnp.where(hit, t, jnp.inf).reshape(-1), mode="drop")
    # The winning triangle of each pixel (lowest index on ties), for its normal.
    wins = hit.reshape(-1) & (t.reshape(-1) == depth.at[flat].get(mode="fill", fill_value=jnp.inf))
    winner = jnp.full((h * w,), f, jnp.int32).at[jnp.where(wins, flat, h * w)].min(
        face_id.reshape(-1), mode="drop")
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    face_normal = safe_normalize(jnp.cross(e1, e2))  # camera frame
    n = face_normal.at[winner].get(mode="fill", fill_value=0.0)
    ray_unit = safe_normalize(jnp.asarray(camera_lib.camera_rays(intr).reshape(-1, 3)))
    shade = AMBIENT + (1.0 - AMBIENT) * jnp.abs(jnp.sum(n * ray_unit, axis=-1))
    found = jnp.isfinite(depth)
    overflow = jnp.sum(too_big | skipped).astype(jnp.int32)
    return (
        jnp.where(found, depth, 0.0).reshape(h, w),
        jnp.where(found, shade, 0.0).reshape(h, w),
        overflow,
        pair_count,
    )


def composite(object_image: Image, cloth_depth, cloth_shade, raster_overflow=0,
              raster_pair_count=0) -> Image:
    """The frame: cloth in front of the rigid render where nearer (occlusion both ways).

    Args:
      object_image: the render of the rigid geoms without the cloth.
      cloth_depth: (H, W) cloth depth [m], 0 where no cloth. cloth_shade: (H, W).
      raster_overflow: () int cloth triangles not fully rasterised.
      raster_pair_count: () int (triangle, pixel) pairs the cloth needed tested.
    """
    rigid = jnp.where(object_image.depth > 0, object_image.depth, jnp.inf)
    cloth = jnp.where(cloth_depth > 0, cloth_depth, jnp.inf)
    cloth_wins = cloth < rigid
    return Image(
        depth=jnp.where(cloth_wins, cloth_depth, object_image.depth),
        segment=jnp.where(cloth_wins, int(PointKind.CLOTH), object_image.segment).astype(jnp.int32),
        geom=jnp.where(cloth_wins, -1, object_image.geom).astype(jnp.int32),
        shade=jnp.where(cloth_wins, cloth_shade, object_image.shade),
        raster_overflow=jnp.asarray(object_image.raster_overflow + raster_overflow, jnp.int32),
        raster_pair_count=jnp.asarray(object_image.raster_pair_count + raster_pair_count, jnp.int32),
    )


def render_frame(config: CameraConfig, pose: CameraPose, object_image: Image, x, faces,
                 face_mask=None) -> Image:
    """The rigid render (computed once per scene) with the cloth at positions x (P, 3) [m]."""
    depth, shade, overflow, pair_count = render_cloth_counted(config, pose, x, faces, face_mask)
    return composite(object_image, depth, shade, overflow, pair_count)


def colour(image: Image) -> jax.Array:
    """(H, W, 3) uint8 RGB: a flat colour per segment times the shading; black on no return."""
    albedo = _albedo(image)
    return jnp.clip(jnp.round(albedo * image.shade[..., None]), 0, 255).astype(jnp.uint8)


def _albedo(image: Image) -> jax.Array:
    seg = image.segment[..., None]
    return jnp.where(
        seg == int(PointKind.OBJECT), jnp.asarray(OBJECT_RGB, jnp.float32),
        jnp.where(seg == int(PointKind.CLOTH), jnp.asarray(CLOTH_RGB, jnp.float32),
                  jnp.where(image.depth[..., None] > 0, jnp.asarray(SCENERY_RGB, jnp.float32), 0.0)),
    )
