"""Tests of vhr_jax.sim.colliders against independent NumPy / trimesh references."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize
import trimesh
from scipy.spatial.transform import Rotation

from vhr_jax.sim import colliders as C
from vhr_jax.sim import validation
from vhr_jax.sim.colliders import GeomType

# Sizes of the test primitives (MuJoCo convention) [m].
SIZES = {
    GeomType.PLANE: (1.0, 1.0, 0.1),
    GeomType.SPHERE: (0.1, 0.0, 0.0),
    GeomType.CAPSULE: (0.05, 0.1, 0.0),
    GeomType.ELLIPSOID: (0.12, 0.07, 0.04),
    GeomType.CYLINDER: (0.06, 0.09, 0.0),
    GeomType.BOX: (0.1, 0.06, 0.03),
}
PRIMITIVES = list(SIZES)
#: Random points are drawn in this multiple of each primitive's bounding box (in and outside).
SAMPLE_BOX_SCALE = 1.6
#: Half extent of the box around the origin sampled for the (infinite) plane [m].
PLANE_SAMPLE_HALF_EXTENT = 0.1
POINT_COUNT = 300
#: Float64 tolerances against the closed-form references [m] / [-].
CLOSED_FORM_ATOL = 1e-10
#: Against the optimisation-based ellipsoid reference (converged to ~1e-12 m in practice).
ELLIPSOID_PHI_ATOL = 1e-9
ELLIPSOID_NORMAL_ATOL = 1e-6
#: Unit normals against the bisection reference (``validation.ellipsoid_closest_reference``) [-].
ELLIPSOID_BISECTION_NORMAL_ATOL = 1e-9
#: Float32 ellipsoid against float64 [m] (~1e-5 of the 0.1 m scale).
FLOAT32_ATOL = 1e-6
#: Dense surface samples of the ellipsoid reference (its local refinement starts).
REFERENCE_SAMPLES = 20000
#: Unit-sphere distance beyond which a second start counts as another basin.
SECOND_START_SEPARATION = 0.5
#: Levenberg-Marquardt tolerances of the ellipsoid reference (relative, near float64 epsilon).
REFERENCE_TOL = 1e-15
#: Coordinates below this are "on a symmetry plane", where the closest point may be mirrored.
ON_PLANE = 1e-6
#: Offsets from the smallest axis' plane: tiny (near-degenerate root) in float64, and within
#: float32 noise of the plane in float32 [m].
NEAR_PLANE_OFFSET = 1e-9
FLOAT32_NEAR_PLANE_OFFSET = 1e-7
#: Spread of random world points and of random geom positions around the origin [m].
WORLD_POINT_SCALE = 0.15
POSE_SCALE = 0.1
#: Float32 central differences of size / position derivatives: the step [m], the tolerance
#: (rounding ~2e-5 plus O(step^2) curvature terms) and, to skip kinks inside the step, the
#: largest gap between the mean of the analytic derivative at both ends and its centre value;
#: at least ``FD_SMOOTH_FRACTION`` of the entries must be compared.
FD_STEP = 1e-3
FD_ATOL = 1e-3
FD_SMOOTH = 1e-3
FD_SMOOTH_FRACTION = 0.8
#: Float64 central differences of the normal's Jacobian (curvature) [m], [1/m].
NORMAL_FD_STEP = 1e-6
NORMAL_FD_ATOL = 1e-4
NORMAL_FD_SMOOTH = 1e-2


def _bounding_half_extent(geom_type, size):
    size = np.asarray(size)
    if geom_type == GeomType.PLANE:
        return np.full(3, PLANE_SAMPLE_HALF_EXTENT)
    if geom_type == GeomType.SPHERE:
        return np.full(3, size[0])
    if geom_type == GeomType.CAPSULE:
        return np.array([size[0], size[0], size[0] + size[1]])
    if geom_type == GeomType.CYLINDER:
        return np.array([size[0], size[0], size[1]])
    return size


def _sample_points(rng, geom_type, size, count=POINT_COUNT):
    half = _bounding_half_extent(geom_type, size)
    return rng.uniform(-SAMPLE_BOX_SCALE, SAMPLE_BOX_SCALE, (count, 3)) * half


# ---------------------------------------------------------------------------------------------
# Independent NumPy references (closest point over surface pieces where possible).


def _ref_plane(x, size):
    return x[:, 2].copy(), np.tile([0.0, 0.0, 1.0], (len(x), 1))


def _ref_sphere(x, size):
    d = np.linalg.norm(x, axis=1)
    return d - size[0], x / d[:, None]


def _ref_capsule(x, size):
    r, h = size[0], size[1]
    c = np.zeros_like(x)
    c[:, 2] = np.clip(x[:, 2], -h, h)
    d = np.linalg.norm(x - c, axis=1)
    return d - r, (x - c) / d[:, None]


def _closest_over_pieces(x, candidates, inside):
    """Signed distance / normal from closest points on each surface piece (P, N, 3)."""
    dist = np.linalg.norm(x[None] - candidates, axis=2)
    best = np.argmin(dist, axis=0)
    c = candidates[best, np.arange(len(x))]
    phi = np.where(inside, -1.0, 1.0) * dist[best, np.arange(len(x))]
    return phi, (x - c) / phi[:, None]


def _ref_box(x, size):
    h = np.asarray(size)
    candidates = []
    for axis in range(3):
        for side in (-1.0, 1.0):
            c = np.clip(x, -h, h)
            c[:, axis] = side * h[axis]
            candidates.append(c)
    inside = np.all(np.abs(x) < h, axis=1)
    return _closest_over_pieces(x, np.stack(candidates), inside)


def _ref_cylinder(x, size):
    r, h = size[0], size[1]
    rho = np.linalg.norm(x[:, :2], axis=1)
    radial = x[:, :2] / rho[:, None]
    side = np.concatenate([r * radial, np.clip(x[:, 2:], -h, h)], axis=1)
    disk = x[:, :2] * np.minimum(1.0, r / rho)[:, None]
    top = np.concatenate([disk, np.full((len(x), 1), h)], axis=1)
    bottom = np.concatenate([disk, np.full((len(x), 1), -h)], axis=1)
    inside = (rho < r) & (np.abs(x[:, 2]) < h)
    return _closest_over_pieces(x, np.stack([side, top, bottom]), inside)


def _fibonacci_sphere(count):
    i = np.arange(count) + 0.5
    z = 1.0 - 2.0 * i / count
    ring = np.sqrt(1.0 - z * z)
    turn = np.pi * (1.0 + np.sqrt(5.0)) * i
    return np.stack([ring * np.cos(turn), ring * np.sin(turn), z], axis=1)


def _ref_ellipsoid(x, size):
    """Dense surface sampling, then Levenberg-Marquardt on y = a * v / |v| from two basins."""
    a = np.asarray(size)
    dirs = _fibonacci_sphere(REFERENCE_SAMPLES)
    surface = dirs * a
    phi = np.empty(len(x))
    normal = np.empty((len(x), 3))
    for j, p in enumerate(x):
        dist_sq = np.sum((surface - p) ** 2, axis=1)
        first = np.argmin(dist_sq)
        far = np.linalg.norm(dirs - dirs[first], axis=1) > SECOND_START_SEPARATION
        starts = [first, np.argmin(np.where(far, dist_sq, np.inf))]

        def residual(v, p=p):
            return p - a * v / np.linalg.norm(v)

        def jacobian(v):
            length = np.linalg.norm(v)
            u = v / length
            return -a[:, None] * (np.eye(3) - np.outer(u, u)) / length

        best = np.inf
        for start in starts:
            v = scipy.optimize.least_squares(
                residual, dirs[start], jac=jacobian, method="lm",
                xtol=REFERENCE_TOL, ftol=REFERENCE_TOL, gtol=REFERENCE_TOL,
            ).x
            y = a * v / np.linalg.norm(v)
            if np.linalg.norm(p - y) < best:
                best, closest = np.linalg.norm(p - y), y
        phi[j] = -best if np.sum(p**2 / a**2) < 1 else best
        gradient = closest / a**2
        normal[j] = gradient / np.linalg.norm(gradient)
    return phi, normal


REFERENCES = {
    GeomType.PLANE: _ref_plane,
    GeomType.SPHERE: _ref_sphere,
    GeomType.CAPSULE: _ref_capsule,
    GeomType.ELLIPSOID: _ref_ellipsoid,
    GeomType.CYLINDER: _ref_cylinder,
    GeomType.BOX: _ref_box,
}


def _batched(kernel, arg_count, normal_jacobian):
    """Jitted (phi, normal, d phi / dx[, d normal / dx]) of a local kernel, vmapped over points."""
    value_and_grad = jax.value_and_grad(kernel, has_aux=True)

    def run(point, *args):
        (phi, normal), grad = value_and_grad(point, *args)
        if not normal_jacobian:
            return phi, normal, grad
        return phi, normal, grad, jax.jacfwd(lambda p: kernel(p, *args)[1])(point)

    return jax.jit(jax.vmap(run, (0,) + (None,) * arg_count))


# Shared jitted programs: every test with the same shapes reuses one compilation.
_KERNEL_PROGRAMS = {t: _batched(k, 1, True) for t, k in C.PRIMITIVE_KERNELS.items()}
_MESH_PROGRAM = _batched(C.mesh_sdf, 3, False)
_SCENE_PROGRAM = jax.jit(
    jax.vmap(lambda c, x: (C.signed_distance(c, x), C.closest_geom(c, x)), (None, 0))
)


def _kernel_on_points(geom_type, x, size):
    out = _KERNEL_PROGRAMS[geom_type](jnp.asarray(x), jnp.asarray(size))
    return tuple(np.asarray(a) for a in out)


def _mesh_on_points(x, origin, spacing, values):
    args = (jnp.asarray(x), jnp.asarray(origin), jnp.asarray(spacing), jnp.asarray(values))
    out = _MESH_PROGRAM(*args)
    return tuple(np.asarray(a) for a in out)


def _colliders(geom_types, pos, rot, size, mesh_id=None, meshes=None):
    geom_types = np.asarray(geom_types, dtype=int)
    if mesh_id is None:
        mesh_id = np.full(len(geom_types), -1)
    return C.Colliders(
        geom_type=geom_types,
        mesh_id=np.asarray(mesh_id),
        pos=jnp.asarray(pos),
        rot=jnp.asarray(rot),
        size=jnp.asarray(size),
        friction=jnp.ones(len(geom_types), dtype=jnp.asarray(pos).dtype),
        meshes=meshes,
    )


# ---------------------------------------------------------------------------------------------
# Primitives.


@pytest.mark.parametrize("geom_type", PRIMITIVES, ids=lambda t: t.name)
def test_primitive_matches_numpy_reference(geom_type):
    rng = np.random.default_rng(int(geom_type))
    size = np.asarray(SIZES[geom_type])
    x = _sample_points(rng, geom_type, size)
    if geom_type == GeomType.ELLIPSOID:
        # Symmetry planes, axes, the centre and near-plane points: Eberly's degenerate cases.
        x[:20, 2] = 0.0
        x[20:30, 1:] = 0.0
        x[30:35, [0, 2]] = 0.0
        x[35:40, :2] = 0.0
        x[40] = 0.0
        x[41:50, 2] = NEAR_PLANE_OFFSET
    with jax.enable_x64(True):
        phi, normal, grad, normal_jac = _kernel_on_points(geom_type, x, size)
        # d normal / dx by central differences, skipping points with a kink inside the step.
        shifted = [
            [_kernel_on_points(geom_type, x + sign * NORMAL_FD_STEP * np.eye(3)[axis], size)
             for sign in (1.0, -1.0)]
            for axis in range(3)
        ]
    fd_jac = np.stack([(p[1] - m[1]) / (2 * NORMAL_FD_STEP) for p, m in shifted], axis=-1)
    endpoint_mean = np.stack([0.5 * (p[3] + m[3])[..., a] for a, (p, m) in enumerate(shifted)], -1)
    smooth = np.all(np.abs(endpoint_mean - normal_jac) < NORMAL_FD_SMOOTH, axis=(1, 2))
    assert smooth.mean() >= FD_SMOOTH_FRACTION
    np.testing.assert_allclose(normal_jac[smooth], fd_jac[smooth], rtol=0, atol=NORMAL_FD_ATOL)
    phi_ref, normal_ref = REFERENCES[geom_type](x, size)
    assert np.any(phi_ref < 0) and np.any(phi_ref > 0)
    np.testing.assert_allclose(np.linalg.norm(normal, axis=1), 1.0, atol=CLOSED_FORM_ATOL)
    np.testing.assert_allclose(grad, normal, rtol=0, atol=CLOSED_FORM_ATOL)
    if geom_type == GeomType.ELLIPSOID:
        phi_atol, normal_atol = ELLIPSOID_PHI_ATOL, ELLIPSOID_NORMAL_ATOL
        # On a symmetry plane the two mirrored closest points are equally valid.
        mirrored = np.abs(x) < ON_PLANE
        normal, normal_ref = (np.where(mirrored, np.abs(n), n) for n in (normal, normal_ref))
    else:
        phi_atol = normal_atol = CLOSED_FORM_ATOL
    np.testing.assert_allclose(phi, phi_ref, rtol=0, atol=phi_atol)
    np.testing.assert_allclose(normal, normal_ref, rtol=0, atol=normal_atol)


def _ref_ellipsoid_normal(x, size):
    """Unit normals at the bisection reference's closest points (the gradient y / a^2 there)."""
    closest, _ = validation.ellipsoid_closest_reference(x, size)
    gradient = closest / np.asarray(size, np.float64) ** 2
    return gradient / np.linalg.norm(gradient, axis=1, keepdims=True)


@pytest.mark.parametrize("size", [(0.3, 0.05, 0.003), (0.2, 0.2, 0.01), (0.01, 0.4, 0.01)],
                         ids=["ratio-100", "oblate-20", "prolate-40"])
def test_eccentric_ellipsoid_matches_reference(size):
    """The fixed Newton count holds where it converges slowest: eccentric, near the thin plane.

    Distances against the optimisation reference; normals against a bisection of the Lagrange
    condition (the optimisation's normals are only good to ~1e-6 this close to a thin plane).
    """
    rng = np.random.default_rng(11)
    size = np.asarray(size)
    x = _sample_points(rng, GeomType.ELLIPSOID, size)
    thin = int(np.argmin(size))
    x[:100, thin] = np.copysign(10.0 ** rng.uniform(-9, -3, 100), rng.normal(size=100)) * size[thin]
    on_surface = rng.normal(size=(50, 3))
    on_surface /= np.linalg.norm(on_surface, axis=1, keepdims=True)
    x[100:150] = size * on_surface * (1.0 + 10.0 ** rng.uniform(-6, -1, (50, 1)) * rng.choice([-1, 1], (50, 1)))
    assert np.all(x[:, np.isclose(size, size[thin])] != 0)
    with jax.enable_x64(True):
        phi, normal, _, _ = _kernel_on_points(GeomType.ELLIPSOID, x, size)
    phi_ref, _ = _ref_ellipsoid(x, size)
    np.testing.assert_allclose(phi, phi_ref, rtol=0, atol=ELLIPSOID_PHI_ATOL)
    np.testing.assert_allclose(normal, _ref_ellipsoid_normal(x, size), rtol=0, atol=ELLIPSOID_BISECTION_NORMAL_ATOL)


def test_ellipsoid_float32_matches_float64():
    rng = np.random.default_rng(7)
    size = np.asarray(SIZES[GeomType.ELLIPSOID])
    x = _sample_points(rng, GeomType.ELLIPSOID, size)
    x[:30, 2] = 0.0
    x[30:60, 2] = FLOAT32_NEAR_PLANE_OFFSET
    x[60:70, 1:] = 0.0
    phi32, normal32, grad32, _ = _kernel_on_points(
        GeomType.ELLIPSOID, x.astype(np.float32), size.astype(np.float32)
    )
    assert phi32.dtype == np.float32
    with jax.enable_x64(True):
        phi64 = _kernel_on_points(GeomType.ELLIPSOID, x, size)[0]
    np.testing.assert_allclose(phi32, phi64, rtol=0, atol=FLOAT32_ATOL)
    assert np.all(np.isfinite(normal32)) and np.all(np.isfinite(grad32))
    np.testing.assert_allclose(np.linalg.norm(normal32, axis=1), 1.0, atol=FLOAT32_ATOL)


# ---------------------------------------------------------------------------------------------
# Meshes.


def _bowl_mesh():
    """Thick spherical-cap bowl: a closed (r, z) profile from the axis out and back, revolved."""
    radius, thickness, opening, samples = 0.1, 0.03, 0.4 * np.pi, 12
    angle = np.linspace(0.0, opening, samples)
    outer = np.stack([radius * np.sin(angle), radius * (1 - np.cos(angle))], axis=1)
    inner = np.stack(
        [(radius - thickness) * np.sin(angle), radius * (1 - np.cos(angle)) + thickness], axis=1
    )
    return trimesh.creation.revolve(np.concatenate([outer, inner[::-1]]), sections=48)


#: name -> (mesh factory, grid resolution).
MESHES = {
    "bowl": (_bowl_mesh, 24),
    "icosphere": (lambda: trimesh.creation.icosphere(subdivisions=2, radius=0.05), 16),
    "box": (lambda: trimesh.creation.box(extents=(0.1, 0.06, 0.04)), 16),
}
#: Trilinear interpolation of a 1-Lipschitz function errs by at most the trilinear-weighted mean
#: distance to the cell's corners, <= sqrt(3)/2 (at the cell centre), in units of the spacing.
MESH_TOLERANCE_IN_SPACINGS = np.sqrt(3.0) / 2.0
#: Sub-surface test points lie up to this deep below the surface [grid spacings].
SUBSURFACE_DEPTH_IN_SPACINGS = 1.5
#: Radii of the outside-grid test points, in grid half-sides: > sqrt(3) clears the corners.
OUTSIDE_RADII = (1.8, 3.0)
#: Gradients shorter than this are a flat (medial) region whose normal is the +z fallback.
FLAT_GRADIENT = 1e-6


@pytest.fixture(scope="module")
def mesh_grids():
    """name -> (mesh, (origin, spacing, values))."""
    out = {}
    for name, (factory, resolution) in MESHES.items():
        mesh = factory()
        assert mesh.is_watertight
        out[name] = mesh, C.build_mesh_grid(mesh, resolution=resolution, name=name)
    return out


@pytest.mark.parametrize("name", list(MESHES))
def test_mesh_grid_matches_trimesh(name, mesh_grids):
    mesh, (origin, spacing, values) = mesh_grids[name]
    resolution = values.shape[0]
    rng = np.random.default_rng(3)
    uniform = origin + rng.uniform(0.0, (resolution - 1) * spacing, (POINT_COUNT // 2, 3))
    # Half the points just under the surface, so that thin walls get deep interior points too.
    surface, face = trimesh.sample.sample_surface(mesh, POINT_COUNT // 2, seed=3)
    depth = rng.uniform(0.0, SUBSURFACE_DEPTH_IN_SPACINGS * spacing, (len(face), 1))
    x = np.concatenate([uniform, surface - depth * mesh.face_normals[face]])
    with jax.enable_x64(True):
        phi, normal, grad = _mesh_on_points(x, origin, spacing, values)
    phi_ref = -trimesh.proximity.signed_distance(mesh, x)
    assert np.max(np.abs(phi - phi_ref)) <= MESH_TOLERANCE_IN_SPACINGS * spacing
    far = np.abs(phi_ref) > spacing
    assert np.any(far & (phi_ref < 0)) and np.any(far & (phi_ref > 0))
    np.testing.assert_array_equal(np.sign(phi[far]), np.sign(phi_ref[far]))
    np.testing.assert_allclose(np.linalg.norm(normal, axis=1), 1.0, atol=CLOSED_FORM_ATOL)
    grad_norm = np.linalg.norm(grad, axis=1, keepdims=True)
    sloped = grad_norm[:, 0] > FLAT_GRADIENT
    np.testing.assert_allclose((grad / grad_norm)[sloped], normal[sloped], atol=CLOSED_FORM_ATOL)


def test_mesh_outside_grid_is_upper_bound_pointing_away(mesh_grids):
    mesh, (origin, spacing, values) = mesh_grids["bowl"]
    half = 0.5 * (values.shape[0] - 1) * spacing
    centre = origin + half
    rng = np.random.default_rng(4)
    direction = rng.normal(size=(POINT_COUNT, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    x = centre + direction * half * rng.uniform(*OUTSIDE_RADII, (POINT_COUNT, 1))
    with jax.enable_x64(True):
        phi, normal, grad = _mesh_on_points(x, origin, spacing, values)
    phi_ref = -trimesh.proximity.signed_distance(mesh, x)
    assert np.all(phi >= phi_ref - MESH_TOLERANCE_IN_SPACINGS * spacing)
    assert np.all(np.sum(normal * (x - centre), axis=1) > 0)
    assert np.all(np.isfinite(grad))


def test_build_mesh_grid_rejects_open_and_empty_meshes():
    open_mesh = trimesh.creation.icosphere(subdivisions=1)
    open_mesh.update_faces(np.arange(len(open_mesh.faces)) > 0)
    assert not open_mesh.is_watertight
    with pytest.raises(ValueError, match=r"'leaky' is not watertight: signed distance needs a"):
        C.build_mesh_grid(open_mesh, resolution=4, name="leaky")
    with pytest.raises(ValueError, match="has no faces"):
        C.build_mesh_grid(trimesh.Trimesh(), resolution=4, name="empty")


def test_make_mesh_grids_stacks_and_checks_resolution(mesh_grids):
    grids = [mesh_grids["icosphere"][1], mesh_grids["box"][1]]
    stacked = C.make_mesh_grids(grids)
    assert stacked.origin.shape == (2, 3)
    assert stacked.spacing.shape == (2,)
    assert stacked.values.shape == (2, 16, 16, 16)
    assert C.make_mesh_grids([]) is None
    with pytest.raises(ValueError, match="share one resolution"):
        C.make_mesh_grids([mesh_grids["bowl"][1], mesh_grids["box"][1]])


# ---------------------------------------------------------------------------------------------
# World frame, dispatch, transformations. One mixed scene holds every type (the sphere twice,
# out of type order) so that a few compiled programs cover all of them.

MIXED_TYPES = [
    GeomType.BOX, GeomType.SPHERE, GeomType.MESH, GeomType.PLANE, GeomType.ELLIPSOID,
    GeomType.SPHERE, GeomType.CYLINDER, GeomType.CAPSULE,
]
SECOND_SPHERE_SIZE = (0.07, 0.0, 0.0)


def _mixed_scene(mesh_grids, rng=None, dtype=np.float64):
    """Every type at once; random poses if rng is given, else all geoms at the origin."""
    size = np.array([SIZES.get(t, (0.0, 0.0, 0.0)) for t in MIXED_TYPES])
    size[5] = SECOND_SPHERE_SIZE
    count = len(MIXED_TYPES)
    if rng is None:
        rot, pos = np.tile(np.eye(3), (count, 1, 1)), np.zeros((count, 3))
    else:
        rot = Rotation.random(count, random_state=rng).as_matrix()
        pos = rng.normal(size=(count, 3)) * POSE_SCALE
    mesh_id = np.where(np.array(MIXED_TYPES) == GeomType.MESH, 0, -1)
    origin, spacing, values = mesh_grids["icosphere"][1]
    meshes = C.MeshGrids(
        origin=jnp.asarray(origin[None], dtype),
        spacing=jnp.asarray([spacing], dtype),
        values=jnp.asarray(values[None], dtype),
    )
    return _colliders(
        MIXED_TYPES, pos.astype(dtype), rot.astype(dtype), size.astype(dtype), mesh_id, meshes
    )


def test_world_transform_matches_local_reference(mesh_grids):
    rng = np.random.default_rng(11)
    per_geom = POINT_COUNT // len(PRIMITIVES)
    with jax.enable_x64(True):
        colliders = _mixed_scene(mesh_grids, rng)
        pos, rot = np.asarray(colliders.pos), np.asarray(colliders.rot)
        local, world = {}, []
        for geom_type in PRIMITIVES:
            g = MIXED_TYPES.index(geom_type)
            local[g] = _sample_points(rng, geom_type, SIZES[geom_type], count=per_geom)
            world.append(pos[g] + local[g] @ rot[g].T)  # x = pos + R x_local
        (phi, normal), _ = _SCENE_PROGRAM(colliders, jnp.asarray(np.concatenate(world)))
    for block, (g, x_local) in enumerate(local.items()):
        rows = slice(block * per_geom, (block + 1) * per_geom)
        phi_ref, normal_ref = REFERENCES[MIXED_TYPES[g]](x_local, SIZES[MIXED_TYPES[g]])
        np.testing.assert_allclose(phi[rows, g], phi_ref, rtol=0, atol=ELLIPSOID_PHI_ATOL)
        np.testing.assert_allclose(
            normal[rows, g], normal_ref @ rot[g].T, rtol=0, atol=ELLIPSOID_NORMAL_ATOL
        )


def test_all_types_at_once_match_per_type_kernels(mesh_grids):
    rng = np.random.default_rng(12)
    with jax.enable_x64(True):
        colliders = _mixed_scene(mesh_grids, rng)
        x = rng.normal(size=(POINT_COUNT, 3)) * WORLD_POINT_SCALE
        (phi, normal), _ = _SCENE_PROGRAM(colliders, jnp.asarray(x))
        pos, rot, size = (np.asarray(a) for a in (colliders.pos, colliders.rot, colliders.size))
        origin, spacing, values = mesh_grids["icosphere"][1]
        for g, geom_type in enumerate(MIXED_TYPES):
            x_local = (x - pos[g]) @ rot[g]  # rot^T (x - pos), row-wise
            if geom_type == GeomType.MESH:
                phi_ref, normal_ref, _ = _mesh_on_points(x_local, origin, spacing, values)
            else:
                phi_ref, normal_ref = _kernel_on_points(geom_type, x_local, size[g])[:2]
            np.testing.assert_allclose(phi[:, g], phi_ref, rtol=0, atol=CLOSED_FORM_ATOL)
            np.testing.assert_allclose(
                normal[:, g], normal_ref @ rot[g].T, rtol=0, atol=CLOSED_FORM_ATOL
            )
    assert phi.shape == (POINT_COUNT, len(MIXED_TYPES))


def test_jit_matches_eager_and_closest_geom(mesh_grids):
    rng = np.random.default_rng(13)
    with jax.enable_x64(True):
        colliders = _mixed_scene(mesh_grids, rng)
        x = jnp.asarray(rng.normal(size=(POINT_COUNT, 3)) * WORLD_POINT_SCALE)
        (phi, normal), (phi_min, normal_min, index) = _SCENE_PROGRAM(colliders, x)
        eager_phi, eager_normal = C.signed_distance(colliders, x[0])  # op by op (slow): 1 point
    np.testing.assert_allclose(eager_phi, phi[0], rtol=0, atol=CLOSED_FORM_ATOL)
    np.testing.assert_allclose(eager_normal, normal[0], rtol=0, atol=CLOSED_FORM_ATOL)
    rows = np.arange(POINT_COUNT)
    expected = np.argmin(np.asarray(phi), axis=1)
    np.testing.assert_array_equal(index, expected)
    np.testing.assert_array_equal(phi_min, np.asarray(phi)[rows, expected])
    np.testing.assert_array_equal(normal_min, np.asarray(normal)[rows, expected])


SCENE_COUNT = 16
#: Range of the per-scene random size scaling (domain randomisation) [-].
SIZE_SCALE_RANGE = (0.7, 1.3)


def test_vmap_over_scenes_matches_loop(mesh_grids):
    rng = np.random.default_rng(14)
    with jax.enable_x64(True):
        scenes = []
        for _ in range(SCENE_COUNT):
            scene = _mixed_scene(mesh_grids, rng)
            scenes.append(scene.replace(size=scene.size * rng.uniform(*SIZE_SCALE_RANGE, (8, 3))))
        batch = jax.tree.map(lambda *leaves: jnp.stack(leaves), *scenes)
        x = jnp.asarray(rng.normal(size=(POINT_COUNT, 3)) * WORLD_POINT_SCALE)
        (phi, normal), _ = jax.jit(jax.vmap(_SCENE_PROGRAM, (0, None)))(batch, x)
        loop = [_SCENE_PROGRAM(scene, x)[0] for scene in scenes]
    assert phi.shape == (SCENE_COUNT, POINT_COUNT, len(MIXED_TYPES))
    for b, (phi_b, normal_b) in enumerate(loop):
        np.testing.assert_allclose(phi[b], phi_b, rtol=0, atol=CLOSED_FORM_ATOL)
        np.testing.assert_allclose(normal[b], normal_b, rtol=0, atol=CLOSED_FORM_ATOL)


# ---------------------------------------------------------------------------------------------
# Derivatives.


def _derivatives_one_point(colliders, point):
    """phi (G,), normal (G,3), d phi_g/dx (G,3), d phi_g/dpos_g (G,3), d phi_g/dsize_g (G,3),
    d normal_g/dx (G,3,3) and d normal_g/dpos_g (G,3,3), by one reverse-mode Jacobian."""

    def query(x, pos, size):
        return C.signed_distance(colliders.replace(pos=pos, size=size), x)

    phi, normal = query(point, colliders.pos, colliders.size)
    (phi_x, phi_pos, phi_size), (normal_x, normal_pos, _) = jax.jacrev(query, argnums=(0, 1, 2))(
        point, colliders.pos, colliders.size
    )
    geoms = jnp.arange(colliders.geom_count)
    # Geoms do not interact: keep each geom's derivative w.r.t. its own pos / size.
    return (
        phi, normal, phi_x, phi_pos[geoms, geoms], phi_size[geoms, geoms], normal_x,
        normal_pos[geoms, :, geoms],
    )


_DERIVATIVE_PROGRAM = jax.jit(jax.vmap(_derivatives_one_point, (None, 0)))

#: Local special points per type, where distances have kinks or the normal is ambiguous.
SPECIAL_POINTS = {
    GeomType.PLANE: [(0.0, 0.0, 0.0)],
    GeomType.SPHERE: [(0.0, 0.0, 0.0), (0.1, 0.0, 0.0)],
    GeomType.CAPSULE: [(0.0, 0.0, 0.0), (0.0, 0.0, 0.1), (0.0, 0.0, 0.15), (0.0, 0.0, 0.3)],
    GeomType.ELLIPSOID: [
        (0.0, 0.0, 0.0), (0.06, 0.0, 0.0), (0.0, 0.035, 0.0), (0.0, 0.0, 0.02),
        (0.12, 0.0, 0.0), (0.0, 0.0, 0.04), (0.3, 0.0, 0.0), (0.0, 0.0, 0.1), (0.05, 0.03, 0.0),
    ],
    GeomType.CYLINDER: [  # axis inside/on cap/outside, rim, side, inside
        (0.0, 0.0, 0.0), (0.0, 0.0, 0.05), (0.0, 0.0, 0.09), (0.0, 0.0, 0.2), (0.06, 0.0, 0.09),
        (0.1, 0.0, 0.2), (0.06, 0.0, 0.0), (0.03, 0.0, 0.06),
    ],
    GeomType.BOX: [  # centre, corner, edge, face centre, outside corner, medial planes
        (0.0, 0.0, 0.0), (0.1, 0.06, 0.03), (0.1, 0.06, 0.0), (0.1, 0.0, 0.0), (0.2, 0.12, 0.06),
        (0.05, 0.05, 0.0), (0.07, 0.03, 0.0),
    ],
}
#: Mesh special points: grid node (0,0,0), an interior node, and outside the grid [grid units].
MESH_SPECIAL_NODES = ((0.0, 0.0, 0.0), (3.0, 3.0, 3.0), (-5.0, -5.0, -5.0))
#: The derivative tests share one point count, hence one compiled program per dtype.
DERIVATIVE_POINTS = sum(len(p) for p in SPECIAL_POINTS.values()) + len(MESH_SPECIAL_NODES)


def test_size_and_pos_gradients_match_finite_differences(mesh_grids):
    # Float32, the solver's precision, sharing its compiled program with the special points.
    rng = np.random.default_rng(15)
    colliders = _mixed_scene(mesh_grids, rng, np.float32)
    x = jnp.asarray(rng.normal(size=(DERIVATIVE_POINTS, 3)) * WORLD_POINT_SCALE, jnp.float32)
    _, normal, d_x, d_pos, d_size, _, _ = _DERIVATIVE_PROGRAM(colliders, x)
    derivative = {"pos": np.asarray(d_pos), "size": np.asarray(d_size)}
    compared = total = 0
    for field in ("pos", "size"):
        base = getattr(colliders, field)
        for g in range(colliders.geom_count):
            for axis in range(3):
                step = jnp.zeros_like(base).at[g, axis].set(FD_STEP)
                plus = _DERIVATIVE_PROGRAM(colliders.replace(**{field: base + step}), x)
                minus = _DERIVATIVE_PROGRAM(colliders.replace(**{field: base - step}), x)
                fd = np.asarray(plus[0] - minus[0])[:, g] / (2 * FD_STEP)
                slot = 3 if field == "pos" else 4
                # A kink inside the step shows as an endpoint mean away from the centre value.
                endpoint_mean = 0.5 * np.asarray(plus[slot] + minus[slot])[:, g, axis]
                smooth = np.abs(endpoint_mean - derivative[field][:, g, axis]) < FD_SMOOTH
                np.testing.assert_allclose(
                    derivative[field][smooth, g, axis], fd[smooth], rtol=0, atol=FD_ATOL
                )
                compared += smooth.sum()
                total += smooth.size
    assert compared >= FD_SMOOTH_FRACTION * total
    np.testing.assert_allclose(d_pos, -d_x, rtol=0, atol=FLOAT32_ATOL)
    primitive = np.array(MIXED_TYPES) != GeomType.MESH
    np.testing.assert_allclose(d_x[:, primitive], normal[:, primitive], rtol=0, atol=FLOAT32_ATOL)


def test_gradients_finite_at_special_points(mesh_grids):
    origin, spacing, _ = mesh_grids["icosphere"][1]
    # Every geom sits at the origin, so each type's special points are local points.
    points = [p for pts in SPECIAL_POINTS.values() for p in pts]
    points += [tuple(origin + np.asarray(node) * spacing) for node in MESH_SPECIAL_NODES]
    # Float32: where the solver runs and where a 0/0 would first show up.
    colliders = _mixed_scene(mesh_grids, dtype=np.float32)
    phi, normal, d_x, d_pos, d_size, normal_x, normal_pos = _DERIVATIVE_PROGRAM(
        colliders, jnp.asarray(points, jnp.float32)
    )
    for derivative in (phi, normal, d_x, d_pos, d_size, normal_x, normal_pos):
        assert np.all(np.isfinite(np.asarray(derivative)))
    np.testing.assert_allclose(np.linalg.norm(normal, axis=-1), 1.0, atol=FLOAT32_ATOL)
    primitive = np.array(MIXED_TYPES) != GeomType.MESH
    np.testing.assert_allclose(
        np.asarray(d_x)[:, primitive], np.asarray(normal)[:, primitive], atol=FLOAT32_ATOL
    )


def test_geom_type_numbering_matches_mujoco():
    mujoco = pytest.importorskip("mujoco")
    for geom_type in GeomType:
        assert geom_type == int(getattr(mujoco.mjtGeom, f"mjGEOM_{geom_type.name}"))
