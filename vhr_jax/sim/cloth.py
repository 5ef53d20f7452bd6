"""Cloth from a triangle mesh: particles, stretch / shear / bend constraint sets and a point grasp.

Shape glossary: P particles, F faces, E stretch (edge) constraints, T shear (triangle)
constraints, H bend (hinge) constraints, A grasped particles, K colours, S constraints per colour.

Materials are given as continuum moduli and turned into per-constraint XPBD compliances, so a
finer mesh of the same material behaves the same (up to discretisation error):
- stretch: one distance constraint per edge, spring stiffness k_e = Y * A_e / L_e^2 with Y the 2D
  stretch modulus [N/m] and A_e a third of the area of the triangles beside the edge
  (the energy of a uniformly strained membrane, 0.5 * Y * strain^2 * area, shared among edges);
- shear: one constraint per triangle on the normalised in-plane shear strain
  C = f1 . f2 / (|f1| |f2|) of the deformation gradient F = [f1 f2] (Mueller et al. 2014,
  strain based dynamics), stiffness G * A_t with G the 2D shear modulus [N/m];
- bend: one hinge per interior edge, B the bending modulus [N m]. Default ("isometric"): the
  quadratic bending energy of Bergou et al. 2006, B 3 / (A_1 + A_2) |sum_a K_a x_a|^2 / 2 with
  cotangent weights K, a vector constraint linear in the positions (flat rest state). The
  alternative ("dihedral"): the dihedral angle of the two triangles, stiffness
  B * 3 |e|^2 / (A_1 + A_2) (the discrete-shell hinge of Grinspun et al. 2003), with the
  mesh's rest angles. The two agree to second order in the bend angle.
XPBD compliance is the inverse stiffness, alpha = 1 / k.

A triangle whose three edges are stiff cannot shear, so the shear term matters only where the
stretch compliance is not small; both are kept because cloth from a mesh has no warp and weft.

Tethers (optional, ``make_cloth(..., tethers=True)``): long-range attachments (Kim, Chentanez,
Mueller 2012), one unilateral constraint per particle that keeps it within its rest geodesic
distance (shortest path along mesh edges) of the nearest grasp anchor. They cost one parallel
projection per iteration and stop a cloth hanging from the gripper from stretching under its own
weight, which the edge constraints alone reach only with many substeps (XPBD's iteration-count
dependence); slack, they do nothing. Their pull is part of the gripper's anchor force.

Limitations: no anisotropy (warp / weft), no strain limiting beyond tethers; the colouring
for Gauss-Seidel is greedy and then balanced (not minimal). With few substeps a stiff bending modulus is not
reached (XPBD's iteration-count dependence): a clamped strip of B = 0.02 N m sags 3x more at
40 substeps than at 160.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import trimesh
from flax import struct

#: Defaults for a light woven cotton; the paper's FleX stiffnesses have no SI counterpart.
DEFAULT_DENSITY_KG_M2 = 0.2
DEFAULT_STRETCH_MODULUS_N_M = 1.0e3
DEFAULT_SHEAR_MODULUS_N_M = 1.0e2
DEFAULT_BEND_MODULUS_N_M = 1.0e-5

#: Bending models of ``make_cloth``.
BENDING_MODELS = ("isometric", "dihedral")
#: Bounds beyond which a cloth mesh is almost certainly not in metres.
MAX_PLAUSIBLE_EDGE_M = 0.5
MAX_PLAUSIBLE_EXTENT_M = 10.0


@struct.dataclass
class ConstraintSet:
    """Constraints of one kind: each touches `arity` particles.

    Attributes:
      idx: (C, arity) int32 particle indices (padding rows point at particle 0).
      rest: (C,) rest value of the constraint function (length [m] / angle [rad]; 0 for shear).
      compliance: (C,) XPBD compliance alpha = 1 / stiffness (units of C^2 / energy).
      mask: (C,) bool, False for padding rows.
      colors: (K, S) int32 indices into the rows above: constraints of one colour share no
        particle, so one colour is solved in parallel without conflicts (Gauss-Seidel across
        colours). Padding entries point at row C (one past the end) and are dropped.
      aux: (C, ...) extra per-constraint constants (the shear rest-frame inverse), or zeros.
    """

    idx: jax.Array
    rest: jax.Array
    compliance: jax.Array
    mask: jax.Array
    colors: jax.Array
    aux: jax.Array

    @property
    def count(self) -> int:
        return self.idx.shape[0]


@struct.dataclass
class Grasp:
    """Rigid anchors from the gripper point to grasped particles (the paper's point grasp).

    Attributes:
      particle: (A,) int32 grasped particle indices.
      offset: (A, 3) particle position relative to the gripper point at grasp time [m].
      mask: (A,) bool.
    """

    particle: jax.Array
    offset: jax.Array
    mask: jax.Array


@struct.dataclass
class Tethers:
    """Long-range attachments: particle p stays within `length[p]` of grasp anchor `anchor[p]`.

    Attributes:
      anchor: (P,) int32 row of ``Grasp`` whose anchor point tethers the particle.
      length: (P,) largest allowed distance to that anchor point [m] (rest geodesic x slack).
      mask: (P,) bool, False for grasped, padding and unreachable particles.
    """

    anchor: jax.Array
    length: jax.Array
    mask: jax.Array


@struct.dataclass
class ClothModel:
    """Constant data of one cloth: topology, rest state, masses and compliances.

    Attributes:
      rest_positions: (P, 3) rest positions [m].
      mass: (P,) particle mass [kg] (0 for padding particles).
      inv_mass: (P,) inverse mass [1/kg] (0 for padding particles).
      mask: (P,) bool, False for padding particles.
      faces: (F, 3) int32 triangles (for rendering and observation).
      stretch: distance constraint per edge (arity 2).
      shear: in-plane shear per triangle (arity 3, aux = (T, 2, 2) rest-frame inverse).
      bend: one hinge per interior edge (arity 4: edge i, j, opposite k, l). With
        ``bending == "isometric"`` (the default) a vector constraint linear in the positions,
        c = sum_a K_a x_a with the hinge's cotangent weights K in aux (H, 4) (Bergou et al.
        2006); with ``"dihedral"`` the dihedral angle minus its rest value (aux unused).
      grasp: the anchored particles.
      tethers: long-range attachments to the grasp anchors, or None (none; the default).
      bending: static, ``"isometric"`` or ``"dihedral"`` (which constraint `bend` holds).
    """

    rest_positions: jax.Array
    mass: jax.Array
    inv_mass: jax.Array
    mask: jax.Array
    faces: jax.Array
    stretch: ConstraintSet
    shear: ConstraintSet
    bend: ConstraintSet
    grasp: Grasp
    tethers: Tethers | None = None
    bending: str = struct.field(pytree_node=False, default="isometric")

    @property
    def particle_count(self) -> int:
        return self.rest_positions.shape[0]

    @property
    def total_mass(self) -> jax.Array:
        return jnp.sum(self.mass)


def greedy_colors(idx: np.ndarray) -> np.ndarray:
    """Colour constraints so that no two of one colour share a particle (host, greedy).

    A first-fit greedy pass fixes the number of colours K; a second pass moves constraints out
    of over-full colours into the emptiest colour none of their particles uses, so the colours
    come out nearly equal in size. The table is padded to the largest colour and every padded
    slot is wasted work in each substep, so balance matters (for the hinges of a 64 x 64 grid
    it cuts the table from 19 x 1024 to 19 x 630).

    Args:
      idx: (C, arity) particle indices.

    Returns:
      (K, S) colour table of row indices, padded with C.
    """
    count = idx.shape[0]
    if count == 0:
        return np.zeros((1, 1), np.int32)
    idx = np.asarray(idx, np.int64)
    particle_colors: dict[int, set[int]] = {}
    color_of = np.empty(count, np.int64)
    for c, row in enumerate(idx):
        used = set()
        for p in row:
            used |= particle_colors.get(int(p), set())
        k = 0
        while k in used:
            k += 1
        color_of[c] = k
        for p in row:
            particle_colors.setdefault(int(p), set()).add(k)
    colors = int(color_of.max()) + 1
    # Rebalance: uses[p, k] counts the constraints of colour k touching particle p.
    uses = np.zeros((int(idx.max()) + 1, colors), np.int32)
    np.add.at(uses, (idx, np.repeat(color_of[:, None], idx.shape[1], axis=1)), 1)
    load = np.bincount(color_of, minlength=colors)
    target = -(-count // colors)
    for c in np.argsort(-load[color_of], kind="stable"):
        k = color_of[c]
        if load[k] <= target:
            continue
        row = idx[c]
        free = ~uses[row].any(axis=0) & (load < target)
        if free.any():
            candidates = np.flatnonzero(free)
            k_new = int(candidates[np.argmin(load[candidates])])
            uses[row, k] -= 1
            uses[row, k_new] += 1
            load[k] -= 1
            load[k_new] += 1
            color_of[c] = k_new
    members = [np.flatnonzero(color_of == k) for k in range(colors)]
    width = max(len(m) for m in members)
    table = np.full((colors, width), count, np.int32)
    for k, m in enumerate(members):
        table[k, : len(m)] = m
    return table


def _make_set(idx, rest, compliance, aux, arity) -> ConstraintSet:
    idx = np.asarray(idx, np.int32).reshape(-1, arity)
    count = idx.shape[0]
    if count == 0:
        # One masked row keeps every shape non-empty (static shapes downstream).
        idx = np.zeros((1, arity), np.int32)
        rest = np.zeros(1)
        compliance = np.ones(1)
        aux = np.zeros((1,) + np.shape(aux)[1:])
        mask = np.zeros(1, bool)
    else:
        mask = np.ones(count, bool)
    return ConstraintSet(
        idx=jnp.asarray(idx),
        rest=jnp.asarray(rest, jnp.float32),
        compliance=jnp.asarray(compliance, jnp.float32),
        mask=jnp.asarray(mask),
        colors=jnp.asarray(greedy_colors(idx) if mask.any() else np.zeros((1, 1), np.int32)),
        aux=jnp.asarray(aux, jnp.float32),
    )


def dihedral_angle(xi, xj, xk, xl):
    """Signed dihedral angle [rad] of triangles (i, j, k) and (j, i, l) across edge (i, j).

    0 for a flat pair; atan2 keeps it smooth through 0 and +-pi where acos is not.
    """
    from vhr_jax.safe import EXACT, safe_atan2, safe_normalize

    e = safe_normalize(xj - xi)
    n1 = jnp.cross(xj - xi, xk - xi)
    n2 = jnp.cross(xi - xj, xl - xj)
    return safe_atan2(jnp.dot(jnp.cross(n1, n2), e, precision=EXACT), jnp.dot(n1, n2, precision=EXACT))


def _triangle_frame_inverse(x0, x1, x2):
    """Inverse of the 2x2 rest edge matrix of a triangle in its own orthonormal frame."""
    e1 = x1 - x0
    e2 = x2 - x0
    u = e1 / np.linalg.norm(e1)
    n = np.cross(e1, e2)
    v = np.cross(n / np.linalg.norm(n), u)
    q = np.array([[e1 @ u, e2 @ u], [e1 @ v, e2 @ v]])
    return np.linalg.inv(q)


def check_mesh_units(vertices: np.ndarray, edge_lengths: np.ndarray, *, name: str = "cloth") -> None:
    """Raise if a cloth mesh looks like it is in millimetres rather than metres."""
    extent = float(np.ptp(vertices, axis=0).max()) if len(vertices) else 0.0
    longest = float(edge_lengths.max()) if len(edge_lengths) else 0.0
    if extent > MAX_PLAUSIBLE_EXTENT_M or longest > MAX_PLAUSIBLE_EDGE_M:
        raise ValueError(
            f"{name} mesh spans {extent:.3g} m with edges up to {longest:.3g} m (limits "
            f"{MAX_PLAUSIBLE_EXTENT_M} m, {MAX_PLAUSIBLE_EDGE_M} m): it looks like millimetres; "
            f"pass units='mm' or scale the mesh to metres"
        )


def make_cloth(
    mesh: trimesh.Trimesh,
    *,
    density_kg_m2: float = DEFAULT_DENSITY_KG_M2,
    stretch_modulus_n_m: float = DEFAULT_STRETCH_MODULUS_N_M,
    shear_modulus_n_m: float = DEFAULT_SHEAR_MODULUS_N_M,
    bend_modulus_n_m: float = DEFAULT_BEND_MODULUS_N_M,
    bending: str = "isometric",
    flat_rest_bending: bool = False,
    units: str = "m",
    grasp_particles: np.ndarray | None = None,
    grasp_point: np.ndarray | None = None,
    tethers: bool = False,
    tether_slack: float = 1.0,
) -> ClothModel:
    """Build a cloth from a triangle mesh: one particle per vertex.

    Args:
      mesh: triangle mesh of the cloth in its rest shape (vertices in `units`).
      density_kg_m2: areal density [kg/m^2]; a vertex gets a third of its triangles' mass.
      stretch_modulus_n_m: 2D stretch modulus Y [N/m]; inf makes edges inextensible.
      shear_modulus_n_m: 2D shear modulus G [N/m]; 0 turns shear off.
      bend_modulus_n_m: bending modulus B [N m]; 0 turns bending off.
      bending: ``"isometric"``: the quadratic bending energy of Bergou et al. 2006,
        E = B 3 / (A1 + A2) |sum_a K_a x_a|^2 / 2 per hinge, exact for isometric deformations
        of a flat rest state (woven fabric is flat; the curvature of a sewn garment is
        stress, not rest shape). Linear in the positions, so a projection is a few
        multiply-adds and no trigonometry (about 6x cheaper than the dihedral). Equal to the
        dihedral model to second order in the bend angle. ``"dihedral"``: the angle between
        the two triangles, with rest angles from the mesh (or 0, see next).
      flat_rest_bending: dihedral model only: rest angle 0 (flat) instead of the mesh's own.
      units: 'm' or 'mm' (converted once here).
      grasp_particles: (A,) particles anchored to the gripper, or None for no grasp.
      grasp_point: (3,) gripper point at grasp time [m]; required with `grasp_particles`.
      tethers: add long-range attachments to the grasp anchors (needs `grasp_particles`).
      tether_slack: tether length over the rest geodesic distance (>= 1; 1 = inextensible).

    Returns:
      The ClothModel.
    """
    if units not in ("m", "mm"):
        raise ValueError(f"units must be 'm' or 'mm', got {units!r}")
    if bending not in BENDING_MODELS:
        raise ValueError(f"bending must be one of {BENDING_MODELS}, got {bending!r}")
    faces = np.asarray(mesh.faces, np.int64)
    if faces.size == 0:
        raise ValueError("cloth mesh has no faces: a cloth needs at least one triangle")
    vertices = np.asarray(mesh.vertices, np.float64) * (1e-3 if units == "mm" else 1.0)
    if not np.all(np.isfinite(vertices)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(vertices), axis=1))[0])
        raise ValueError(f"cloth mesh vertex {bad} is not finite: {vertices[bad]}")
    # Rebuild adjacency from the faces alone (no merging: the caller's vertices are the particles).
    tm = trimesh.Trimesh(vertices, faces, process=False)
    edges = np.asarray(tm.edges_unique, np.int64)
    edge_len = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    check_mesh_units(vertices, edge_len)
    area = np.asarray(tm.area_faces)
    if np.any(area <= 0):
        raise ValueError(f"cloth mesh has {int(np.sum(area <= 0))} degenerate (zero-area) faces")

    particle_count = len(vertices)
    mass = np.zeros(particle_count)
    np.add.at(mass, faces.ravel(), np.repeat(area / 3.0 * density_kg_m2, 3))
    inv_mass = np.where(mass > 0, 1.0 / np.where(mass > 0, mass, 1.0), 0.0)

    # Stretch: a third of each adjacent triangle's area per edge.
    edge_area = np.zeros(len(edges))
    np.add.at(edge_area, tm.faces_unique_edges.ravel(), np.repeat(area / 3.0, 3))
    stretch_k = stretch_modulus_n_m * edge_area / edge_len**2
    stretch = _make_set(edges, edge_len, _inverse(stretch_k), np.zeros((len(edges), 1)), 2)

    # Shear: per triangle, rest frame inverse in aux.
    shear_k = shear_modulus_n_m * area
    tri_inv = np.stack([_triangle_frame_inverse(*vertices[f]) for f in faces])
    keep = shear_k > 0
    shear = _make_set(faces[keep], np.zeros(keep.sum()), _inverse(shear_k[keep]), tri_inv[keep], 3)

    # Bend: hinges of interior edges, ordered (i, j, k, l) with triangles (i, j, k), (j, i, l).
    hinges = _hinges(faces, tm)
    if len(hinges) and bend_modulus_n_m > 0:
        xi, xj, xk, xl = (vertices[hinges[:, c]] for c in range(4))
        e_len = np.linalg.norm(xj - xi, axis=1)
        a1 = 0.5 * np.linalg.norm(np.cross(xj - xi, xk - xi), axis=1)
        a2 = 0.5 * np.linalg.norm(np.cross(xi - xj, xl - xj), axis=1)
        if bending == "isometric":
            # Compliance of the vector constraint: E = |c|^2 / (2 alpha), alpha = (A1+A2) / (3 B).
            weights = isometric_bending_weights(xi, xj, xk, xl)
            bend = _make_set(hinges, np.zeros(len(hinges)), (a1 + a2) / (3.0 * bend_modulus_n_m),
                             weights, 4)
        else:
            bend_k = bend_modulus_n_m * 3.0 * e_len**2 / (a1 + a2)
            if flat_rest_bending:
                theta0 = np.zeros(len(hinges))
            else:
                theta0 = np.asarray(jax.vmap(dihedral_angle)(*(jnp.asarray(a) for a in (xi, xj, xk, xl))))
            bend = _make_set(hinges, theta0, 1.0 / bend_k, np.zeros((len(hinges), 1)), 4)
    else:
        bend = _make_set(np.zeros((0, 4)), np.zeros(0), np.zeros(0), np.zeros((0, 4 if bending == "isometric" else 1)), 4)

    grasp = make_grasp(vertices, grasp_particles, grasp_point)
    tether_set = None
    if tethers:
        if grasp_particles is None or len(grasp_particles) == 0:
            raise ValueError("tethers=True needs grasp_particles: a tether ends at a grasp anchor")
        tether_set = make_tethers(edges, edge_len, particle_count, grasp_particles, tether_slack)
    return ClothModel(
        rest_positions=jnp.asarray(vertices, jnp.float32),
        mass=jnp.asarray(mass, jnp.float32),
        inv_mass=jnp.asarray(inv_mass, jnp.float32),
        mask=jnp.asarray(mass > 0),
        faces=jnp.asarray(faces, jnp.int32),
        stretch=stretch,
        shear=shear,
        bend=bend,
        grasp=grasp,
        tethers=tether_set,
        bending=bending,
    )


def isometric_bending_weights(xi, xj, xk, xl) -> np.ndarray:
    """(H, 4) hinge weights K of the quadratic bending model (Bergou et al. 2006), host-side.

    For the hinge (i, j, k, l) (edge i-j, triangles (i, j, k) and (j, i, l)) in its rest
    state, K = (cot_j^A + cot_j^B, cot_i^A + cot_i^B, -cot_i^A - cot_j^A, -cot_i^B - cot_j^B)
    with cot_v^T the cotangent of the interior angle at v in triangle T. sum_a K_a = 0 and, for
    the flat rest state, sum_a K_a x_a = 0; bent by a small angle theta about the edge,
    |sum_a K_a x_a| = |e| theta.
    """

    def cot(a, b):
        return np.sum(a * b, axis=-1) / np.linalg.norm(np.cross(a, b), axis=-1)

    e = xj - xi
    cot_i_a, cot_i_b = cot(e, xk - xi), cot(e, xl - xi)
    cot_j_a, cot_j_b = cot(-e, xk - xj), cot(-e, xl - xj)
    return np.stack(
        [cot_j_a + cot_j_b, cot_i_a + cot_i_b, -cot_i_a - cot_j_a, -cot_i_b - cot_j_b], axis=-1
    )


def make_grasp(vertices, particles, point) -> Grasp:
    """Anchors from `point` to `particles` (no particles: one masked anchor keeps shapes fixed)."""
    if particles is None or len(particles) == 0:
        return Grasp(
            particle=jnp.zeros(1, jnp.int32), offset=jnp.zeros((1, 3)), mask=jnp.zeros(1, bool)
        )
    if point is None:
        raise ValueError("grasp_point is required with grasp_particles")
    particles = np.asarray(particles, np.int64)
    if particles.min() < 0 or particles.max() >= len(vertices):
        raise ValueError(
            f"grasp particle index out of range: {particles.min()}..{particles.max()} "
            f"for {len(vertices)} particles"
        )
    offset = np.asarray(vertices)[particles] - np.asarray(point)[None]
    return Grasp(
        particle=jnp.asarray(particles, jnp.int32),
        offset=jnp.asarray(offset, jnp.float32),
        mask=jnp.ones(len(particles), bool),
    )


def make_tethers(edges, edge_len, particle_count: int, grasp_particles, slack: float = 1.0) -> Tethers:
    """Tether every particle to its nearest grasp anchor along the mesh edges (host-side).

    The length is the shortest edge path in the rest mesh (multi-source Dijkstra), never shorter
    than the true geodesic: at rest no tether is stretched, and a particle in a straight edge line
    with its anchor sits exactly at its length (a slack above 1 leaves it room).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    if not slack >= 1.0:
        raise ValueError(f"tether_slack must be >= 1 (a tether shorter than the cloth pulls it), got {slack}")
    grasp_particles = np.asarray(grasp_particles, np.int64)
    edges = np.asarray(edges, np.int64)
    graph = coo_matrix((np.asarray(edge_len, np.float64), (edges[:, 0], edges[:, 1])),
                       shape=(particle_count, particle_count)).tocsr()
    dist, _, source = dijkstra(graph, directed=False, indices=grasp_particles, min_only=True,
                               return_predecessors=True)
    reachable = np.isfinite(dist) & (source >= 0)
    row_of = np.full(particle_count, 0, np.int64)
    row_of[grasp_particles] = np.arange(len(grasp_particles))
    anchor = np.where(reachable, row_of[np.where(reachable, source, 0)], 0)
    mask = reachable.copy()
    mask[grasp_particles] = False
    return Tethers(
        anchor=jnp.asarray(anchor, jnp.int32),
        length=jnp.asarray(np.where(mask, dist * slack, 0.0), jnp.float32),
        mask=jnp.asarray(mask),
    )


def closest_particles(vertices: np.ndarray, point: np.ndarray, count: int) -> np.ndarray:
    """The `count` particles closest to `point` (the paper's point grasp)."""
    d = np.linalg.norm(np.asarray(vertices) - np.asarray(point)[None], axis=1)
    return np.argsort(d, kind="stable")[:count]


def grid_mesh(width_m: float, height_m: float, nx: int, ny: int, *, z: float = 0.0) -> trimesh.Trimesh:
    """A flat rectangular cloth of nx x ny vertices in the z = `z` plane, centred on the origin.

    Quads are split along alternating diagonals so the mesh has no preferred shear direction.
    """
    if nx < 2 or ny < 2:
        raise ValueError(f"a grid cloth needs at least 2 x 2 vertices, got {nx} x {ny}")
    xs = np.linspace(-width_m / 2, width_m / 2, nx)
    ys = np.linspace(-height_m / 2, height_m / 2, ny)
    gx, gy = np.meshgrid(xs, ys, indexing="xy")
    vertices = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], axis=1)
    faces = []
    for j in range(ny - 1):
        for i in range(nx - 1):
            a, b, c, d = j * nx + i, j * nx + i + 1, (j + 1) * nx + i, (j + 1) * nx + i + 1
            if (i + j) % 2 == 0:
                faces += [(a, b, d), (a, d, c)]
            else:
                faces += [(a, b, c), (b, d, c)]
    return trimesh.Trimesh(vertices, np.asarray(faces), process=False)


def _inverse(k: np.ndarray) -> np.ndarray:
    """Compliance from stiffness; an infinite stiffness is a rigid (alpha = 0) constraint."""
    k = np.asarray(k, np.float64)
    return np.where(np.isinf(k), 0.0, 1.0 / np.where(k > 0, k, 1.0))


def _hinges(faces: np.ndarray, tm: trimesh.Trimesh) -> np.ndarray:
    """(H, 4) hinges (i, j, k, l): edge (i, j) of face (i, j, k), opposite l in the other face."""
    pairs = np.asarray(tm.face_adjacency, np.int64)
    shared = np.asarray(tm.face_adjacency_edges, np.int64)
    if len(pairs) == 0:
        return np.zeros((0, 4), np.int64)
    out = []
    for (fa, fb), (u, v) in zip(pairs, shared):
        a, b = faces[fa], faces[fb]
        # Orient the edge as it runs in face a, so (i, j, k) keeps face a's winding.
        pos = {int(p): n for n, p in enumerate(a)}
        i, j = (u, v) if (pos[int(u)] + 1) % 3 == pos[int(v)] else (v, u)
        k = int(next(p for p in a if p != u and p != v))
        l = int(next(p for p in b if p != u and p != v))
        out.append((i, j, k, l))
    return np.asarray(out, np.int64)


def empty_cloth(particle_capacity: int) -> ClothModel:
    """A cloth of `particle_capacity` padding particles and no valid particle or constraint.

    Stands in for a scene without cloth in a batch of fixed shapes: the solver leaves it still
    and reports no contact.
    """
    if particle_capacity < 1:
        raise ValueError(f"particle_capacity must be >= 1, got {particle_capacity}")
    empty = lambda arity, aux: _make_set(np.zeros((0, arity)), np.zeros(0), np.zeros(0), aux, arity)
    return ClothModel(
        rest_positions=jnp.zeros((particle_capacity, 3), jnp.float32),
        mass=jnp.zeros(particle_capacity, jnp.float32),
        inv_mass=jnp.zeros(particle_capacity, jnp.float32),
        mask=jnp.zeros(particle_capacity, bool),
        faces=jnp.zeros((1, 3), jnp.int32),
        stretch=empty(2, np.zeros((0, 1))),
        shear=empty(3, np.zeros((0, 2, 2))),
        bend=empty(4, np.zeros((0, 4))),
        grasp=make_grasp(None, None, None),
    )
