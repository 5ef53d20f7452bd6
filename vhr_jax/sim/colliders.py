"""Signed distance and outward normal of a particle against each rigid geom (MuJoCo geom types).

Shape glossary: G geoms, M mesh grids, R grid resolution per axis.

Conventions (the usual SDF sign, opposite to ``trimesh.proximity.signed_distance``):
``phi < 0`` inside a geom, ``phi > 0`` outside; ``normal`` is the unit outward normal of the
surface at the closest surface point, so that ``x - phi * normal`` lies on the surface.
Geom sizes follow MuJoCo's ``geom_size`` convention (half extents, radius, half length).
Every kernel works on one point in the geom's local frame and is lifted with ``vmap``; a static
per-type index dispatches, as in MJX.

Derivatives: for the analytic primitives ``d phi / d x == normal`` exactly (a ``custom_jvp``
supplies the normal and a closed-form ``d phi / d size``), so gradients are finite even where
the distance is not differentiable (a sphere's centre, a box's medial planes, a cylinder's axis).
For MESH geoms ``phi`` is an ordinary trilinear interpolant and ``jax.grad(phi)`` is its gradient,
of norm close to but not exactly 1; ``normal`` is that gradient normalised.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import trimesh
from flax import struct

from vhr_jax.safe import EXACT, safe_div, safe_norm, safe_normalize, safe_sqrt


class GeomType(enum.IntEnum):
    """Geom types, numbered as ``mujoco.mjtGeom``."""

    PLANE = 0
    SPHERE = 2
    CAPSULE = 3
    ELLIPSOID = 4
    CYLINDER = 5
    BOX = 6
    MESH = 7


class StaticIntArray(np.ndarray):
    """Read-only int NumPy array hashed and compared by value, usable as pytree metadata.

    JAX hashes a pytree's static fields for jit's cache and compares them in multi-tree
    operations (``jax.tree.map`` over several scenes); a plain ndarray's ``==`` is elementwise
    and it is unhashable, which breaks both. Equality with anything other than another
    ``StaticIntArray`` stays elementwise, as for any ndarray.
    """

    def __new__(cls, values) -> StaticIntArray:
        array = np.array(values, dtype=np.int64).view(cls)
        array.setflags(write=False)
        return array

    def __hash__(self) -> int:  # type: ignore[override]
        return hash((self.shape, self.tobytes()))

    def __eq__(self, other):  # type: ignore[override]
        if isinstance(other, StaticIntArray):
            mine, theirs = self.view(np.ndarray), other.view(np.ndarray)
            return self.shape == other.shape and bool(np.array_equal(mine, theirs))
        return self.view(np.ndarray) == other

    def __ne__(self, other):  # type: ignore[override]
        if isinstance(other, StaticIntArray):
            return not self == other
        return self.view(np.ndarray) != other


@struct.dataclass
class MeshGrids:
    """Signed-distance grids of triangle meshes, sampled trilinearly (built once on the host).

    Attributes:
      origin: (M, 3) local-frame position of grid node (0, 0, 0) [m].
      spacing: (M,) node spacing [m].
      values: (M, R, R, R) signed distance at the nodes [m], negative inside.
    """

    origin: jax.Array
    spacing: jax.Array
    values: jax.Array


@struct.dataclass
class Colliders:
    """The rigid geoms a cloth collides with, in world coordinates.

    Static (hashed, changing them recompiles): ``geom_type`` and ``mesh_id``.
    Dynamic (batched / randomised / differentiated under vmap and grad): everything else.

    Attributes:
      geom_type: (G,) static NumPy int array of ``GeomType`` values (stored as a
        ``StaticIntArray``).
      mesh_id: (G,) static NumPy int array, index into ``meshes`` for MESH geoms, -1 otherwise
        (stored as a ``StaticIntArray``).
      pos: (G, 3) world position of each geom frame [m].
      rot: (G, 3, 3) world rotation; columns are the geom's local axes.
      size: (G, 3) MuJoCo geom size [m].
      friction: (G,) Coulomb friction coefficient (MuJoCo's sliding friction) [-].
      meshes: grids of the MESH geoms (M may be 0).
    """

    geom_type: np.ndarray = struct.field(pytree_node=False)
    mesh_id: np.ndarray = struct.field(pytree_node=False)
    pos: jax.Array
    rot: jax.Array
    size: jax.Array
    friction: jax.Array
    meshes: MeshGrids | None = None

    def __post_init__(self):
        # Static fields become value-hashable so that equal scenes share jit's cache.
        for name in ("geom_type", "mesh_id"):
            value = getattr(self, name)
            if not isinstance(value, StaticIntArray):
                object.__setattr__(self, name, StaticIntArray(value))

    @property
    def geom_count(self) -> int:
        return len(self.geom_type)


# ----------------------------------------------------------------------------------------------
# Constants.

#: Local axis indices.
_X, _Z = 0, 2

#: Newton steps on h(sigma) = 1 / |w(sigma)| = 1 from Eberly's lower bound. h is exactly linear
#: for a sphere and close to linear for any ellipsoid, so the iterates climb to the root in 2
#: steps for most points; points near the thin axis' plane, or near two planes, take the
#: longest. `experiments/ellipsoid_steps.py` (the kernel in float64 against a 200-halving
#: bisection, 20,000 points per eccentricity): with 16 steps the largest distance error is
#: 7e-15 m up to semi-axis ratio 100 and 6e-12 m at 500; 14 steps leave 2e-9 m (ratio 100) and
#: 4e-7 m (500), 12 steps 3e-6 m already at ratio 3. The bisection this replaced took 32 + 4
#: evaluations of the secular function.
ELLIPSOID_NEWTON_STEPS = 16


def _newton_unroll() -> int | bool:
    """How far the ellipsoid's Newton loop unrolls: fully on a GPU, where the unrolled steps fuse
    into the surrounding kernel (a loop would launch kernels every step); not at all on a CPU,
    where XLA, fusing the sixteen unrolled steps into one loop, evaluated earlier steps again for
    each use: 648 points took 1.95 ms unrolled and 0.086 ms as a loop (2-core CPU, bathing body)."""
    return 1 if jax.default_backend() == "cpu" else True


#: Default mesh grid nodes per axis.
DEFAULT_GRID_RESOLUTION = 32
#: Smallest usable grid: trilinear interpolation needs two nodes per axis.
MIN_GRID_RESOLUTION = 2
#: Default margin around a mesh's bounding box, as a fraction of its largest extent; it keeps
#: the band where cloth touches the mesh inside the accurately sampled region.
DEFAULT_MARGIN_FRACTION = 0.1


def _unit(axis: int, like: jax.Array) -> jax.Array:
    """Unit vector along ``axis`` with the dtype of ``like``."""
    return jnp.zeros(3, like.dtype).at[axis].set(1.0)


def _sign(v: jax.Array) -> jax.Array:
    """Sign that maps 0 to +1 (picks one side of a symmetry plane deterministically)."""
    return jnp.where(v >= 0, 1.0, -1.0).astype(v.dtype)


# ----------------------------------------------------------------------------------------------
# Analytic primitives. Each ``_raw_*`` returns (phi, normal, d phi / d size) in the local frame;
# ``_primitive`` turns it into a (phi, normal) kernel whose phi has d phi / dx = normal.

RawKernel = Callable[[jax.Array, jax.Array], tuple[jax.Array, jax.Array, jax.Array]]
Kernel = Callable[[jax.Array, jax.Array], tuple[jax.Array, jax.Array]]


def _primitive(raw: RawKernel) -> Kernel:
    """Wraps a raw kernel: phi's tangent is ``normal . dx + dphi_dsize . dsize`` (closed form).

    The normal's own tangent comes from autodiff through ``raw`` (safe ops keep it finite), so
    second derivatives of phi (the normal's Jacobian) are available too.
    """

    @jax.custom_jvp
    def kernel(x, size):
        phi, normal, _ = raw(x, size)
        return phi, normal

    @kernel.defjvp
    def _kernel_jvp(primals, tangents):
        x, size = primals
        dx, dsize = tangents
        (phi, normal, dphi_dsize), (_, dnormal, _) = jax.jvp(raw, (x, size), (dx, dsize))
        dphi = jnp.dot(normal, dx, precision=EXACT) + jnp.dot(dphi_dsize, dsize, precision=EXACT)
        return (phi, normal), (dphi, dnormal)

    kernel.__name__ = raw.__name__.removeprefix("_raw_") + "_sdf"
    kernel.__doc__ = raw.__doc__
    return kernel


def _raw_plane(x, size):
    """Infinite plane through the origin, local z is the outward normal; size is unused.

    Args:
      x: (3,) local position [m]. size: (3,) MuJoCo size (rendering only for planes) [m].

    Returns:
      phi: () signed distance [m]; normal: (3,) local unit normal.
    """
    return x[_Z], _unit(_Z, x), jnp.zeros_like(size)


def _raw_sphere(x, size):
    """Sphere of radius size[0] centred at the origin.

    Args:
      x: (3,) local position [m]. size: (3,) MuJoCo size, [radius, -, -] [m].

    Returns:
      phi: () signed distance [m]; normal: (3,) local unit normal (+z at the centre).
    """
    radius = size[0]
    phi = safe_norm(x) - radius
    normal = safe_normalize(x, fallback=_unit(_Z, x))
    dphi_dsize = jnp.zeros_like(size).at[0].set(-1.0)
    return phi, normal, dphi_dsize


def _raw_capsule(x, size):
    """Capsule: radius size[0] around the segment z in [-size[1], size[1]].

    Args:
      x: (3,) local position [m]. size: (3,) MuJoCo size, [radius, half length, -] [m].

    Returns:
      phi: () signed distance [m]; normal: (3,) local unit normal (+x on the axis).
    """
    radius, half_length = size[0], size[1]
    axis_point = _unit(_Z, x) * jnp.clip(x[_Z], -half_length, half_length)
    offset = x - axis_point
    phi = safe_norm(offset) - radius
    normal = safe_normalize(offset, fallback=_unit(_X, x))
    # Growing the half length moves the end caps outward along +-z: d phi = -|n_z| dh.
    dphi_dsize = jnp.stack([-jnp.ones_like(phi), -normal[_Z] * _sign(x[_Z]), jnp.zeros_like(phi)])
    return phi, normal, dphi_dsize


def _raw_cylinder(x, size):
    """Capped cylinder: radius size[0], z in [-size[1], size[1]] (exact SDF in and out).

    Args:
      x: (3,) local position [m]. size: (3,) MuJoCo size, [radius, half height, -] [m].

    Returns:
      phi: () signed distance [m]; normal: (3,) local unit normal (+x on the axis when the
      side is nearest).
    """
    radius, half_height = size[0], size[1]
    planar = x.at[_Z].set(0.0)
    rho = safe_norm(planar)
    radial = safe_normalize(planar, fallback=_unit(_X, x))
    axial = _unit(_Z, x) * _sign(x[_Z])
    d_side = rho - radius
    d_cap = jnp.abs(x[_Z]) - half_height
    outside = jnp.maximum(d_side, d_cap) > 0
    # Outside: distance to the solid in the (rho, |z|) half plane, nearest of side, cap or rim.
    q_side, q_cap = jnp.maximum(d_side, 0.0), jnp.maximum(d_cap, 0.0)
    phi_out = safe_norm(jnp.stack([q_side, q_cap]))
    normal_out = safe_normalize(q_side * radial + q_cap * axial)
    # Inside: the nearer of side and cap.
    side_nearer = d_side > d_cap
    phi_in = jnp.where(side_nearer, d_side, d_cap)
    normal_in = jnp.where(side_nearer, radial, axial)
    phi = jnp.where(outside, phi_out, phi_in)
    normal = jnp.where(outside, normal_out, normal_in)
    # The side moves along the radial direction with the radius, the caps along +-z with h.
    dphi_dsize = jnp.stack(
        [-jnp.dot(normal, radial, precision=EXACT), -jnp.dot(normal, axial, precision=EXACT), jnp.zeros_like(phi)]
    )
    return phi, normal, dphi_dsize


def _raw_box(x, size):
    """Box with half extents size[:3] (exact SDF inside and outside).

    Args:
      x: (3,) local position [m]. size: (3,) MuJoCo size, half extents [m].

    Returns:
      phi: () signed distance [m]; normal: (3,) local unit normal (nearest face inside).
    """
    sign = _sign(x)
    excess = x * sign - size  # |x| - h, written so that its derivative is sign(x) even at 0
    outside = jnp.max(excess) > 0
    positive = jnp.maximum(excess, 0.0)
    phi_out = safe_norm(positive)
    normal_out = safe_normalize(sign * positive)
    nearest_face = jnp.argmax(excess)
    phi_in = excess[nearest_face]
    normal_in = jax.nn.one_hot(nearest_face, 3, dtype=x.dtype) * sign
    phi = jnp.where(outside, phi_out, phi_in)
    normal = jnp.where(outside, normal_out, normal_in)
    # Face i moves outward along sign_i e_i with h_i: d phi / d h_i = -n_i sign_i.
    dphi_dsize = -normal * sign
    return phi, normal, dphi_dsize


# --- Ellipsoid: exact distance by Eberly's secular equation -----------------------------------
#
# With semi-axes a, a_min = min(a), r_i = (a_i / a_min)^2 and scaled point n_i = x_i / a_i, the
# closest surface point is y_i = a_i w_i with w_i = r_i n_i / (sigma + r_i - 1), where sigma >= 0
# is the root of F(sigma) = sum_i w_i^2 - 1 (decreasing and convex for sigma > 0). We keep the
# signs of x in n (F only sees n^2), so no abs() breaks derivatives on the symmetry planes.
# Degenerate case: x on the plane(s) of the smallest axis with F(0) < 0 has no root; then
# sigma = 0 and the smallest-axis component comes from the constraint |w| = 1.


def _sum3(v):
    """v[..., 0] + v[..., 1] + v[..., 2]: elementwise, so that XLA fuses it with its neighbours
    (a reduction over a 3-axis ends a GPU fusion, and under vmap a 3-vector dot becomes a GEMM)."""
    return v[..., 0] + v[..., 1] + v[..., 2]


def _dot3(a, b):
    """Dot product over the last axis of size 3, in full float32 (no TF32 on a GPU)."""
    return _sum3(a * b)


def _rotate(rot, v, transpose=False):
    """rot @ v (or rot^T @ v) per geom: rot (G, 3, 3), v (G, 3) -> (G, 3), elementwise."""
    if transpose:
        return _sum3(jnp.swapaxes(rot, -1, -2) * v[..., None, :])
    return _sum3(rot * v[..., None, :])


def _ellipsoid_secular(sigma, n, rm1):
    """F(sigma), F'(sigma) and w for scaled point n and ratios minus one rm1 = r - 1 (>= 0)."""
    den = sigma + rm1
    w = safe_div((1.0 + rm1) * n, den)  # 0/0 only on the smallest axis at sigma = 0: term is 0
    w_sq = w * w
    # F stays a reduction: written out (and contracted to FMAs by XLA's CPU backend) it lost up to
    # 0.3 mm in float32 near the smallest axis' plane (test_ellipsoid_float32_matches_float64).
    return jnp.sum(w_sq) - 1.0, -2.0 * _sum3(safe_div(w_sq, den)), w


def _ellipsoid_degenerate(n, rm1):
    """True where x lies on the smallest axis' plane(s) inside the region with no root."""
    smallest = rm1 <= 0
    on_plane = jnp.all(jnp.where(smallest, n == 0, True))
    f_zero, _, _ = _ellipsoid_secular(jnp.zeros_like(n[0]), n, rm1)
    return on_plane & (f_zero < 0)


@jax.custom_jvp
def _ellipsoid_root(n, rm1):
    """Root sigma >= 0 of the secular equation (0 in the degenerate case); fixed iterations.

    Args:
      n: (3,) point scaled by the semi-axes [-]. rm1: (3,) r - 1 >= 0, 0 on the smallest axis.

    Returns:
      () sigma [-].
    """
    smallest = rm1 <= 0
    scaled = (1.0 + rm1) * n  # r_i n_i
    # Bracket (Eberly): F(hi) <= 0 because every term is at most (r_i n_i / |r n|)^2. F >= 0 at
    # both lower bounds: where the smallest-axis terms alone sum to 1 (Eberly's), and where any
    # single term equals 1 (tighter when another axis is nearly as small).
    lo = jnp.maximum(
        safe_norm(jnp.where(smallest, n, 0.0)), jnp.max(jnp.abs(scaled) - rm1)
    )
    hi = safe_norm(scaled)

    # The step on the three components as separate scalars, the operations and their order those
    # of ``_ellipsoid_secular`` (same bits): with 3-vectors, XLA made every unrolled step two GPU
    # kernels, the step and the den != 0 mask of safe_div over the vector (32 kernels a substep).
    s_c = [scaled[..., i] for i in range(3)]
    r_c = [rm1[..., i] for i in range(3)]

    def newton(_, sigma):
        # Newton on h = g^-1/2 = 1 with g = |w|^2 = F + 1: sigma - (h - 1) / h' =
        # sigma + 2 g (1 - sqrt(g)) / F'. Clipped to the bracket (F' = 0 only where w = 0). g is
        # written out (fuses on a GPU; as accurate here as the reduction F keeps, measured).
        den = [sigma + r for r in r_c]
        w = [safe_div(s_i, d) for s_i, d in zip(s_c, den)]
        w_sq = [w_i * w_i for w_i in w]
        fprime = -2.0 * (safe_div(w_sq[0], den[0]) + safe_div(w_sq[1], den[1]) + safe_div(w_sq[2], den[2]))
        g = w_sq[0] + w_sq[1] + w_sq[2]
        return jnp.clip(sigma + safe_div(2.0 * g * (1.0 - jnp.sqrt(g)), fprime), lo, hi)

    sigma = jax.lax.fori_loop(0, ELLIPSOID_NEWTON_STEPS, newton, lo, unroll=_newton_unroll())
    return jnp.where(_ellipsoid_degenerate(n, rm1), 0.0, sigma)


@_ellipsoid_root.defjvp
def _ellipsoid_root_jvp(primals, tangents):
    # Implicit function theorem on F(sigma; n, rm1) = 0 instead of differentiating iterations.
    n, rm1 = primals
    dn, drm1 = tangents
    sigma = _ellipsoid_root(n, rm1)
    _, fprime, _ = _ellipsoid_secular(sigma, n, rm1)
    _, df = jax.jvp(lambda n_, rm1_: _ellipsoid_secular(sigma, n_, rm1_)[0], (n, rm1), (dn, drm1))
    dsigma = jnp.where(_ellipsoid_degenerate(n, rm1), 0.0, -safe_div(df, fprime))
    return sigma, dsigma


def _raw_ellipsoid(x, size):
    """Ellipsoid with semi-axes size[:3]: exact Euclidean distance (Eberly's method).

    Args:
      x: (3,) local position [m]. size: (3,) MuJoCo size, semi-axes [m].

    Returns:
      phi: () signed distance [m]; normal: (3,) local unit normal at the closest point.
    """
    semi_axes = size
    smallest = jnp.min(semi_axes)
    rm1 = (semi_axes**2 - smallest**2) / smallest**2
    n = x / semi_axes
    sigma = _ellipsoid_root(n, rm1)
    _, _, w = _ellipsoid_secular(sigma, n, rm1)
    # Degenerate case: the smallest-axis component of the unit-sphere point from |w| = 1.
    first_smallest = jax.nn.one_hot(jnp.argmin(semi_axes), 3, dtype=x.dtype)
    w_constrained = w + first_smallest * safe_sqrt(1.0 - jnp.sum(w * w))
    u = jnp.where(_ellipsoid_degenerate(n, rm1), w_constrained, w)
    closest = semi_axes * u
    normal = safe_normalize(u / semi_axes, fallback=_unit(_Z, x))
    # x - closest is parallel to the normal (Lagrange condition), so this is the signed distance.
    phi = _dot3(x - closest, normal)
    # Shape derivative: the surface point a * u moves by u_i per unit a_i; phi drops by its
    # normal component.
    dphi_dsize = -normal * u
    return phi, normal, dphi_dsize


plane_sdf = _primitive(_raw_plane)
sphere_sdf = _primitive(_raw_sphere)
capsule_sdf = _primitive(_raw_capsule)
cylinder_sdf = _primitive(_raw_cylinder)
box_sdf = _primitive(_raw_box)
ellipsoid_sdf = _primitive(_raw_ellipsoid)

#: Local-frame kernels ``(x (3,), size (3,)) -> (phi (), normal (3,))`` of the analytic types.
PRIMITIVE_KERNELS: dict[GeomType, Kernel] = {
    GeomType.PLANE: plane_sdf,
    GeomType.SPHERE: sphere_sdf,
    GeomType.CAPSULE: capsule_sdf,
    GeomType.ELLIPSOID: ellipsoid_sdf,
    GeomType.CYLINDER: cylinder_sdf,
    GeomType.BOX: box_sdf,
}


# ----------------------------------------------------------------------------------------------
# Meshes.


def mesh_sdf(
    x: jax.Array, origin: jax.Array, spacing: jax.Array, values: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Trilinearly interpolated grid SDF of a mesh, extended outside the grid box.

    Outside the grid box phi = (distance to the box) + (value at the clamped point), an upper
    bound of the true distance that is continuous across the box and grows away from it.

    Args:
      x: (3,) local position [m].
      origin: (3,) position of grid node (0, 0, 0) [m].
      spacing: () node spacing [m].
      values: (R, R, R) signed distance at the nodes [m].

    Returns:
      phi: () signed distance [m]; normal: (3,) local unit normal, the normalised gradient of
      phi (+z where that gradient vanishes).
    """
    resolution = values.shape[-1]
    last_node = resolution - 1
    grid_coord = (x - origin) / spacing
    clamped = jnp.clip(grid_coord, 0.0, last_node)
    outside_offset = (grid_coord - clamped) * spacing  # x minus its projection on the box [m]
    cell = jnp.clip(jnp.floor(clamped), 0, last_node - 1).astype(jnp.int32)
    frac = clamped - cell
    corners = jax.lax.dynamic_slice(values, cell, (2, 2, 2))
    weights = jnp.stack([1.0 - frac, frac], axis=-1)  # (3, 2): per axis, lower / upper node
    dweights = jnp.array([-1.0, 1.0], x.dtype)
    wx, wy, wz = weights
    value = jnp.einsum("abc,a,b,c->", corners, wx, wy, wz, precision=EXACT)
    dvalue_dcoord = jnp.stack(
        [
            jnp.einsum("abc,a,b,c->", corners, dweights, wy, wz, precision=EXACT),
            jnp.einsum("abc,a,b,c->", corners, wx, dweights, wz, precision=EXACT),
            jnp.einsum("abc,a,b,c->", corners, wx, wy, dweights, precision=EXACT),
        ]
    )
    inside_axis = (grid_coord >= 0) & (grid_coord <= last_node)
    phi = safe_norm(outside_offset) + value
    # The same gradient autodiff gives: clamped axes carry only the box-distance term.
    gradient = safe_normalize(outside_offset) + jnp.where(inside_axis, dvalue_dcoord / spacing, 0.0)
    normal = safe_normalize(gradient, fallback=_unit(_Z, x))
    return phi, normal


def build_mesh_grid(
    mesh: trimesh.Trimesh,
    resolution: int = DEFAULT_GRID_RESOLUTION,
    margin: float | None = None,
    name: str | None = None,
) -> tuple[np.ndarray, float, np.ndarray]:
    """Samples a mesh's signed distance on a cubic grid (host side, NumPy).

    Args:
      mesh: closed (watertight) triangle mesh, vertices in the geom's local frame [m].
      resolution: R, nodes per axis (>= 2).
      margin: gap between the mesh's bounding box and the grid [m]; default
        ``DEFAULT_MARGIN_FRACTION`` of the mesh's largest extent.
      name: used in error messages (default: the mesh's metadata name or file name).

    Returns:
      origin: (3,) position of node (0, 0, 0) [m]; spacing: node spacing [m];
      values: (R, R, R) signed distance at the nodes [m], negative inside.

    Raises:
      ValueError: if the mesh has no faces or is not watertight, or resolution < 2.
    """
    if name is None:
        name = mesh.metadata.get("name") or mesh.metadata.get("file_name") or "<unnamed>"
    if resolution < MIN_GRID_RESOLUTION:
        raise ValueError(f"mesh {name!r}: grid resolution must be >= {MIN_GRID_RESOLUTION}")
    if len(mesh.faces) == 0:
        raise ValueError(f"mesh {name!r} has no faces; a mesh collider needs a closed surface")
    if not mesh.is_watertight:
        raise ValueError(
            f"mesh {name!r} is not watertight: signed distance needs a closed mesh to tell "
            "inside from outside (repair it, e.g. trimesh.repair.fill_holes, or use its convex "
            "hull)"
        )
    lower, upper = np.asarray(mesh.bounds, dtype=np.float64)
    extent = float(np.max(upper - lower))
    if margin is None:
        margin = DEFAULT_MARGIN_FRACTION * extent
    side = extent + 2.0 * margin
    spacing = side / (resolution - 1)
    origin = 0.5 * (lower + upper) - 0.5 * side
    ticks = np.arange(resolution, dtype=np.float64) * spacing
    nodes = np.stack(np.meshgrid(ticks, ticks, ticks, indexing="ij"), axis=-1).reshape(-1, 3)
    # trimesh is positive inside; our convention is negative inside.
    values = -trimesh.proximity.signed_distance(mesh, nodes + origin)
    return origin, float(spacing), values.reshape(resolution, resolution, resolution)


def make_mesh_grids(
    grids: Sequence[tuple[np.ndarray, float, np.ndarray]],
) -> MeshGrids | None:
    """Stacks ``build_mesh_grid`` outputs of equal resolution into one ``MeshGrids``.

    Args:
      grids: M tuples (origin (3,), spacing, values (R, R, R)).

    Returns:
      The stacked grids (origin (M, 3), spacing (M,), values (M, R, R, R)), or None if M == 0.

    Raises:
      ValueError: if the grids' resolutions differ or a grid is not cubic.
    """
    if len(grids) == 0:
        return None
    shapes = {np.shape(values) for _, _, values in grids}
    if len(shapes) != 1:
        raise ValueError(f"mesh grids must share one resolution to stack; got shapes {shapes}")
    (shape,) = shapes
    if len(shape) != 3 or len(set(shape)) != 1:
        raise ValueError(f"mesh grid values must be cubic (R, R, R); got {shape}")
    return MeshGrids(
        origin=jnp.asarray(np.stack([np.asarray(o) for o, _, _ in grids])),
        spacing=jnp.asarray(np.array([s for _, s, _ in grids])),
        values=jnp.asarray(np.stack([np.asarray(v) for _, _, v in grids])),
    )


# ----------------------------------------------------------------------------------------------
# World-frame queries.


def signed_distance(colliders: Colliders, x: jax.Array, geoms=None) -> tuple[jax.Array, jax.Array]:
    """Signed distance and outward unit normal of one point against every geom (or `geoms`).

    Args:
      colliders: the rigid world.
      x: (3,) world position [m].
      geoms: optional static sequence of geom indices (NumPy ints) to test, in that order
        (None: all G).

    Returns:
      phi: (G,) signed distance [m]; normal: (G, 3) world-frame unit normal (G: len(geoms)).

    Raises:
      ValueError: on an unsupported geom type, or a MESH geom without a grid.
    """
    geom_type = np.asarray(colliders.geom_type)
    mesh_ids = np.asarray(colliders.mesh_id)
    x = jnp.asarray(x)
    rot, pos, size = colliders.rot, colliders.pos, colliders.size
    if geoms is not None:
        geoms = np.asarray(geoms, np.int64).reshape(-1)
        geom_type, mesh_ids = geom_type[geoms], mesh_ids[geoms]
        rot, pos, size = rot[geoms], pos[geoms], size[geoms]
    if len(geom_type) == 0:
        return jnp.zeros((0,), x.dtype), jnp.zeros((0, 3), x.dtype)
    # x_local = rot^T (x - pos), per geom.
    x_local = _rotate(rot, x - pos, transpose=True)
    phis, normals, order = [], [], []
    for type_value in np.unique(geom_type):
        idx = np.flatnonzero(geom_type == type_value)
        if type_value == GeomType.MESH:
            mesh_id = mesh_ids[idx]
            if colliders.meshes is None or np.any(mesh_id < 0):
                raise ValueError(f"MESH geoms {idx.tolist()} need mesh_id >= 0 and meshes")
            grids = colliders.meshes
            phi, normal = jax.vmap(mesh_sdf)(
                x_local[idx], grids.origin[mesh_id], grids.spacing[mesh_id], grids.values[mesh_id]
            )
        elif int(type_value) in PRIMITIVE_KERNELS:
            kernel = PRIMITIVE_KERNELS[GeomType(int(type_value))]
            phi, normal = jax.vmap(kernel)(x_local[idx], size[idx])
        else:
            raise ValueError(f"unsupported geom type {int(type_value)} for geoms {idx.tolist()}")
        phis.append(phi)
        normals.append(normal)
        order.append(idx)
    # Undo the grouping with a static permutation.
    inverse = np.argsort(np.concatenate(order))
    phi = jnp.concatenate(phis)[inverse]
    normal_local = jnp.concatenate(normals)[inverse]
    return phi, _rotate(rot, normal_local)


def ellipsoid_distance_bound(colliders: Colliders, x: jax.Array, geoms) -> jax.Array:
    """A cheap lower bound of the signed distance of one point to each ellipsoid of `geoms`.

    With semi-axes a and s = |x_local / a|, every surface point y has |x - y| >= min(a) |x / a
    - y / a| >= min(a) (s - 1) (scaling by a stretches no direction by less than min(a)), so
    min(a) (s - 1) <= phi wherever it is positive: a point it puts at least d away is at least
    d away. (Inside, s < 1, it is only negative, not a bound.) No root finding: a few flops.

    Args:
      colliders: the rigid world. x: (3,) world position [m].
      geoms: static sequence of ELLIPSOID geom indices.

    Returns:
      (len(geoms),) bounds [m].
    """
    geoms = np.asarray(geoms, np.int64).reshape(-1)
    if np.any(np.asarray(colliders.geom_type)[geoms] != GeomType.ELLIPSOID):
        raise ValueError(f"geoms {geoms.tolist()} are not all ELLIPSOID geoms")
    size = colliders.size[geoms]
    x_local = _rotate(colliders.rot[geoms], x - colliders.pos[geoms], transpose=True)
    scaled = x_local / size
    return jnp.min(size, axis=-1) * (safe_norm(scaled) - 1.0)  # safe: finite gradient at the centre


def closest_geom(colliders: Colliders, x: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The geom with the smallest signed distance to one point.

    Args:
      colliders: the rigid world (G >= 1).
      x: (3,) world position [m].

    Returns:
      phi: () smallest signed distance [m]; normal: (3,) its world unit normal;
      geom_index: () int index of that geom.
    """
    if colliders.geom_count == 0:
        raise ValueError("closest_geom needs at least one geom")
    phi, normal = signed_distance(colliders, x)
    geom_index = jnp.argmin(phi)
    return phi[geom_index], normal[geom_index], geom_index
