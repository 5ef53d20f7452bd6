"""Physics validation scenarios of the cloth solver: each returns its figure and target.

The same functions back the tests (at CI sizes) and ``experiments/validate_physics.py``.
Forces are compared with the weight m g of the dynamic cloth, averaged over the last frames of
a settled run.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

from vhr_jax.sim import cloth as cloth_lib
from vhr_jax.sim import xpbd
from vhr_jax.sim.colliders import Colliders, GeomType, signed_distance

#: Friction coefficient of the test geoms (MuJoCo's default sliding friction).
GEOM_FRICTION = 1.0
#: Frames averaged for a force read-out at the end of a settled run.
AVERAGE_FRAMES = 10
#: Tolerances the foundation issue sets.
REST_FORCE_TOL = 0.01
HANG_FORCE_TOL = 0.01
DRAPE_FORCE_TOL = 0.02
DRAPE_PENETRATION_M = 1e-3
HANG_STRAIN_MAX = 0.05
#: Self-collision: share of the collision distance two resting layers must keep apart.
SELF_COLLISION_KEEP = 0.9
#: Free fall: slack on the O(h) Euler term, and float32 drift allowed against exact Euler.
EULER_SLACK = 0.01
FLOAT32_DRIFT = 1e-4


#: Halvings of the ellipsoid reference's bisection (its bracket is below 1 m^2 wide: float64 rounding).
ELLIPSOID_REFERENCE_HALVINGS = 200


def ellipsoid_closest_reference(x: np.ndarray, semi_axes: np.ndarray, halvings: int = ELLIPSOID_REFERENCE_HALVINGS):
    """Closest surface points and signed distances of an axis-aligned ellipsoid, in float64 NumPy.

    An independent reference for ``colliders.ellipsoid_sdf`` (which runs Newton steps from Eberly's
    bound): the closest point y of x satisfies y_i = a_i^2 x_i / (a_i^2 - b^2 + u) with
    sum (y_i / a_i)^2 = 1, b the smallest semi-axis and u > 0 the Lagrange multiplier shifted by b^2
    (so the thin axis' denominator is u itself, without cancellation). The left side decreases in u,
    so plain bisection of [0, |a x| + max a^2] converges. Needs x off the smallest axis' plane.

    Args:
      x: (n, 3) points in the ellipsoid's frame [m]. semi_axes: (3,) or (n, 3) semi-axes a [m].

    Returns:
      (closest (n, 3) [m], phi (n,) signed distance [m], negative inside).
    """
    x = np.asarray(x, np.float64)
    a = np.broadcast_to(np.asarray(semi_axes, np.float64), x.shape)
    shift = a**2 - np.min(a, axis=1, keepdims=True) ** 2
    lo = np.zeros(len(x))
    hi = np.linalg.norm(a * x, axis=1) + np.max(a, axis=1) ** 2  # every term below (a_i x_i / |a x|)^2
    for _ in range(halvings):
        mid = 0.5 * (lo + hi)
        above = np.sum((a * x / (shift + mid[:, None])) ** 2, axis=1) > 1.0
        lo, hi = np.where(above, mid, lo), np.where(above, hi, mid)
    closest = a**2 * x / (shift + 0.5 * (lo + hi)[:, None])
    inside = np.sum((x / a) ** 2, axis=1) < 1.0
    return closest, np.where(inside, -1.0, 1.0) * np.linalg.norm(x - closest, axis=1)


@dataclasses.dataclass
class Result:
    """One scenario's outcome: `figure` against `target` (a readable condition)."""

    scenario: str
    figure: float
    target: str
    passed: bool
    details: dict = dataclasses.field(default_factory=dict)

    def row(self) -> dict:
        return {"scenario": self.scenario, "figure": self.figure, "target": self.target,
                "pass": bool(self.passed), **self.details}


def colliders_of(geoms, friction: float = GEOM_FRICTION, rotations=None) -> Colliders:
    """Colliders from [(GeomType, pos (3,), size (3,)), ...] (identity rotations by default)."""
    count = len(geoms)
    rot = np.broadcast_to(np.eye(3), (count, 3, 3)) if rotations is None else np.asarray(rotations)
    return Colliders(
        geom_type=tuple(int(g[0]) for g in geoms),
        mesh_id=(-1,) * count,
        pos=jnp.asarray(np.array([g[1] for g in geoms], np.float32).reshape(-1, 3)),
        rot=jnp.asarray(rot, jnp.float32),
        size=jnp.asarray(np.array([g[2] for g in geoms], np.float32).reshape(-1, 3)),
        friction=jnp.full(count, friction, jnp.float32),
    )


def flat_cloth(n: int, width: float, z: float, **kwargs) -> cloth_lib.ClothModel:
    """A horizontal square cloth of n x n particles centred over the origin at height z [m]."""
    return cloth_lib.make_cloth(cloth_lib.grid_mesh(width, width, n, n, z=z), **kwargs)


def hanging_cloth(n: int, width: float, top_z: float, **kwargs):
    """A vertical square sheet in the x-z plane grasped along its whole top row.

    Returns:
      (ClothModel, gripper point (3,) [m]).
    """
    flat = cloth_lib.grid_mesh(width, width, n, n)
    v = np.asarray(flat.vertices)
    v = np.stack([v[:, 0], np.zeros(len(v)), v[:, 1] - v[:, 1].max() + top_z], axis=1)
    mesh = trimesh.Trimesh(v, flat.faces, process=False)
    top = np.flatnonzero(np.isclose(v[:, 2], top_z))
    grip = np.array([0.0, 0.0, top_z])
    return cloth_lib.make_cloth(mesh, grasp_particles=top, grasp_point=grip, **kwargs), grip


def edge_strain(model: cloth_lib.ClothModel, x) -> np.ndarray:
    """|L / L0 - 1| of every stretch edge at positions x (P, 3)."""
    e = np.asarray(model.stretch.idx)
    x = np.asarray(x)
    length = np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1)
    return np.abs(length / np.asarray(model.stretch.rest) - 1.0)


def total_contact_force(contacts) -> np.ndarray:
    """(..., 3) sum over particles of normal plus friction force on the cloth [N]."""
    normal = np.asarray(contacts.force)[..., None] * np.asarray(contacts.normal)
    return (normal + np.asarray(contacts.friction)).sum(axis=-2)


def penetration(colliders: Colliders, x) -> float:
    """Deepest point of the cloth inside any geom [m] (0 if none is inside)."""
    phi = jax.vmap(lambda p: signed_distance(colliders, p)[0])(jnp.asarray(x))
    return float(jnp.maximum(-jnp.min(phi), 0.0))


def run(model, colliders, gripper, frames: int, config: xpbd.SolverConfig, path=None):
    """Jitted rollout holding the gripper still (or following `path` (T, 3))."""
    state = xpbd.init_state(model, jnp.asarray(gripper, jnp.float32))
    if path is None:
        path = jnp.tile(jnp.asarray(gripper, jnp.float32), (frames, 1))
    fn = jax.jit(lambda s, p: xpbd.rollout(model, colliders, s, p, config=config))
    return fn(state, path)


def _weight(model) -> float:
    return float(model.total_mass) * xpbd.STANDARD_GRAVITY


def rest_on_box(n: int = 15, seconds: float = 1.5, config: xpbd.SolverConfig | None = None) -> Result:
    """Cloth dropped 1 cm onto a box top: vector sum of contact forces against m g."""
    config = config or xpbd.SolverConfig()
    top = 0.4
    colliders = colliders_of([(GeomType.BOX, (0.0, 0.0, top - 0.1), (0.4, 0.4, 0.1))])
    model = flat_cloth(n, 0.3, top + config.contact_distance + 0.01)
    final, out = run(model, colliders, np.zeros(3), int(seconds / config.frame_dt), config)
    total = total_contact_force(out.contacts)[-AVERAGE_FRAMES:].mean(axis=0)
    ratio = float(np.linalg.norm(total) / _weight(model))
    return Result("rest_on_box", ratio, f"|sum F| / mg = 1 +- {REST_FORCE_TOL}",
                  abs(ratio - 1) <= REST_FORCE_TOL,
                  {"z_over_mg": float(total[2] / _weight(model)), "particles": n * n})


def hanging(n: int = 15, seconds: float = 2.0, config: xpbd.SolverConfig | None = None) -> list[Result]:
    """Sheet hanging from its top row: anchor reaction against m g, and edge strain."""
    config = config or xpbd.SolverConfig(damping=2.0)
    model, grip = hanging_cloth(n, 0.5, 1.0)
    final, out = run(model, None, grip, int(seconds / config.frame_dt), config)
    anchor = np.asarray(out.contacts.anchor_force)[-AVERAGE_FRAMES:].mean(axis=0)
    ratio = float(anchor[2] / _weight(model))
    strain = float(edge_strain(model, final.x).max())
    return [
        Result("hanging_anchor_force", ratio, f"anchor Fz / mg = 1 +- {HANG_FORCE_TOL}",
               abs(ratio - 1) <= HANG_FORCE_TOL, {"particles": n * n}),
        Result("hanging_strain", strain, f"max edge strain < {HANG_STRAIN_MAX}",
               strain < HANG_STRAIN_MAX, {"particles": n * n}),
    ]


def sphere_drape(n: int = 15, seconds: float = 2.5, config: xpbd.SolverConfig | None = None) -> list[Result]:
    """Cloth dropped centred onto a sphere, held there by friction."""
    config = config or xpbd.SolverConfig(damping=2.0)
    radius, top = 0.15, 0.45
    colliders = colliders_of([(GeomType.SPHERE, (0.0, 0.0, top - radius), (radius, 0.0, 0.0))])
    model = flat_cloth(n, 0.5, top + config.contact_distance + 0.01)
    final, out = run(model, colliders, np.zeros(3), int(seconds / config.frame_dt), config)
    total = total_contact_force(out.contacts)[-AVERAGE_FRAMES:].mean(axis=0)
    ratio = float(total[2] / _weight(model))
    depth = penetration(colliders, final.x)
    return [
        Result("sphere_drape_force", ratio, f"(normal + friction) z / mg = 1 +- {DRAPE_FORCE_TOL}",
               abs(ratio - 1) <= DRAPE_FORCE_TOL, {"particles": n * n}),
        Result("sphere_drape_penetration", depth, f"penetration < {DRAPE_PENETRATION_M} m",
               depth < DRAPE_PENETRATION_M, {"particles": n * n}),
    ]


def free_fall(seconds: float = 0.5, config: xpbd.SolverConfig | None = None) -> Result:
    """An unconstrained cloth falls 1/2 g t^2 (no damping).

    Symplectic Euler substeps fall h^2 g n (n + 1) / 2 after n substeps, 1/2 g t^2 + 1/2 g h t:
    the drop must match that to float32 precision, and 1/2 g t^2 up to the O(h) term.
    """
    config = config or xpbd.SolverConfig(damping=0.0)
    model = flat_cloth(5, 0.2, 1.0)
    frames = int(round(seconds / config.frame_dt))
    final, out = run(model, None, np.zeros(3), frames, config)
    t = frames * config.frame_dt
    g = -config.gravity[2]
    n = frames * config.substeps
    drop = float(np.mean(np.asarray(model.rest_positions)[:, 2] - np.asarray(final.x)[:, 2]))
    expected = 0.5 * g * t * t
    euler = config.h**2 * g * n * (n + 1) / 2
    error = abs(drop - expected)
    euler_error = abs(drop - euler) / euler
    passed = error <= 0.5 * g * config.h * t * (1 + EULER_SLACK) and euler_error < FLOAT32_DRIFT
    return Result("free_fall", error, "|drop - g t^2 / 2| <= g h t / 2 (the Euler O(h) term), "
                  f"|drop / Euler - 1| < {FLOAT32_DRIFT}", passed,
                  {"drop_m": drop, "expected_m": expected, "euler_relative_error": euler_error})


#: Geoms of every fuzz scene; the scene's object is one of them, the others are parked far away.
FUZZ_GEOM_TYPES = (GeomType.PLANE, GeomType.SPHERE, GeomType.CAPSULE, GeomType.BOX,
                   GeomType.CYLINDER, GeomType.ELLIPSOID)
FUZZ_PARK_Z = -100.0
FUZZ_MAX_DROP_M = 0.3
FUZZ_MAX_GRIPPER_SPEED = 0.5
FUZZ_SIZE_RANGE_M = (0.05, 0.2)
FUZZ_CLOTH_WIDTH_M = 0.3
#: Penetration allowed in the fuzz: the contact separation d absorbs fast impacts, so no particle
#: may end a frame deeper than this inside a geom.
FUZZ_PENETRATION_M = 2e-3


def _random_rotation(key):
    q = jax.random.normal(key, (4,))
    q = q / jnp.linalg.norm(q)
    w, x, y, z = q
    return jnp.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def fuzz_cloth(n: int = 8) -> cloth_lib.ClothModel:
    """The fuzz cloth: a flat square at z = 0 grasped at one corner."""
    mesh = cloth_lib.grid_mesh(FUZZ_CLOTH_WIDTH_M, FUZZ_CLOTH_WIDTH_M, n, n)
    corner = np.array([0])
    return cloth_lib.make_cloth(mesh, grasp_particles=corner, grasp_point=np.asarray(mesh.vertices)[0])


def random_scene(key, model: cloth_lib.ClothModel, frames: int, frame_dt: float):
    """One random scene: a primitive of random type, size and pose on a floor, the cloth dropped
    from a random height above it, its corner dragged at a random speed for half the frames.

    Returns:
      (Colliders, initial positions (P, 3) [m], gripper path (T, 3) [m]).
    """
    k_type, k_size, k_rot, k_xy, k_drop, k_vel, k_stop = jax.random.split(key, 7)
    count = len(FUZZ_GEOM_TYPES)
    chosen = jax.random.randint(k_type, (), 1, count)  # never the plane: it is the floor
    size = jax.random.uniform(k_size, (count, 3), minval=FUZZ_SIZE_RANGE_M[0], maxval=FUZZ_SIZE_RANGE_M[1])
    bound = jnp.linalg.norm(size[chosen]) + size[chosen, 0]  # bounding-sphere radius, all types
    xy = jax.random.uniform(k_xy, (2,), minval=-0.05, maxval=0.05)
    centre = jnp.array([xy[0], xy[1], bound])
    parked = jnp.array([0.0, 0.0, FUZZ_PARK_Z])
    idx = jnp.arange(count)
    pos = jnp.where((idx == chosen)[:, None], centre, parked)
    pos = pos.at[0].set(0.0)  # floor through the origin
    rot = jnp.broadcast_to(jnp.eye(3), (count, 3, 3))
    rot = jnp.where((idx == chosen)[:, None, None], _random_rotation(k_rot), rot)
    colliders = Colliders(
        geom_type=tuple(int(t) for t in FUZZ_GEOM_TYPES), mesh_id=(-1,) * count,
        pos=pos, rot=rot, size=size, friction=jnp.full(count, GEOM_FRICTION),
    )
    drop = jax.random.uniform(k_drop, (), minval=0.02, maxval=FUZZ_MAX_DROP_M)
    lift = jnp.array([0.0, 0.0, 2 * bound + drop])
    x0 = model.rest_positions + lift
    grip0 = x0[model.grasp.particle[0]] - model.grasp.offset[0]
    vel = jax.random.uniform(k_vel, (3,), minval=-1.0, maxval=1.0)
    vel = vel.at[2].set(jnp.abs(vel[2]))  # never into the object
    vel = FUZZ_MAX_GRIPPER_SPEED * vel / jnp.maximum(jnp.linalg.norm(vel), 1.0)
    t = (jnp.arange(frames) + 1) * frame_dt
    moving = jnp.minimum(t, 0.5 * frames * frame_dt)
    path = grip0 + moving[:, None] * vel
    return colliders, x0, path


def fuzz_speed_bound(config: xpbd.SolverConfig) -> float:
    """Fastest plausible particle [m/s]: free fall from the highest start, plus the gripper.

    The cloth starts at most 2 * (|size| + size_x) + max drop above the floor; a dragged cloth
    can whip its free end, so the sum is doubled.
    """
    size = np.sqrt(3) * FUZZ_SIZE_RANGE_M[1]
    height = 2 * (size + FUZZ_SIZE_RANGE_M[1]) + FUZZ_MAX_DROP_M
    return 2.0 * (np.sqrt(2 * -config.gravity[2] * height) + FUZZ_MAX_GRIPPER_SPEED)


def fuzz(count: int = 50, frames: int = 600, n: int = 8, seed: int = 0,
         config: xpbd.SolverConfig | None = None) -> list[Result]:
    """`count` random scenes of `frames` frames under one vmapped rollout."""
    config = config or xpbd.SolverConfig()
    model = fuzz_cloth(n)
    keys = jax.random.split(jax.random.PRNGKey(seed), count)

    def one(key):
        colliders, x0, path = random_scene(key, model, frames, config.frame_dt)
        state = xpbd.init_state(model, path[0], x=x0).replace(gripper=path[0])
        final, out = xpbd.rollout(model, colliders, state, path, config=config)
        phi = jax.vmap(jax.vmap(lambda p: signed_distance(colliders, p)[0]))(out.x)  # (T, P, G)
        depth = jnp.maximum(-jnp.min(phi), 0.0)
        finite = jnp.all(jnp.isfinite(out.x)) & ~final.blown_up
        return finite, jnp.max(out.max_speed), depth

    finite, speed, depth = jax.jit(jax.vmap(one))(keys)
    finite, speed, depth = np.asarray(finite), np.asarray(speed), np.asarray(depth)
    bound = fuzz_speed_bound(config)
    details = {"scenes": count, "frames": frames, "particles": n * n}
    return [
        Result("fuzz_finite", float(finite.mean()), "all scenes finite, none blown up",
               bool(finite.all()), details),
        Result("fuzz_max_speed", float(speed.max()), f"max particle speed < {bound:.2f} m/s",
               bool(speed.max() < bound), details),
        Result("fuzz_penetration", float(depth.max()), f"max penetration < {FUZZ_PENETRATION_M} m",
               bool(depth.max() < FUZZ_PENETRATION_M), details),
    ]


def bowl_mesh(radius: float = 0.15, depth: float = 0.06, wall: float = 0.01, segments: int = 48) -> trimesh.Trimesh:
    """A watertight, non-convex bowl: a revolved closed profile with a wall thickness [m]."""
    t = np.linspace(0.0, np.pi / 2, 12)
    outer = np.stack([radius * np.sin(t), depth * (1 - np.cos(t))], axis=1)
    inner = np.stack([(radius - wall) * np.sin(t[::-1]), depth * (1 - np.cos(t[::-1])) + wall], axis=1)
    profile = np.concatenate([[[0.0, 0.0]], outer[1:], inner[:-1], [[0.0, wall]]])
    return trimesh.creation.revolve(profile, sections=segments)


def bowl_drape(n: int = 13, seconds: float = 2.0, config: xpbd.SolverConfig | None = None) -> list[Result]:
    """Cloth dropped into a bowl (a mesh collider on a signed-distance grid): it comes to rest
    on the non-convex inner surface, its weight carried by contact and friction, not inside the
    wall (checked against trimesh's exact distance to the mesh)."""
    from vhr_jax.sim.colliders import build_mesh_grid, make_mesh_grids

    config = config or xpbd.SolverConfig(damping=2.0)
    mesh = bowl_mesh()
    grid = build_mesh_grid(mesh, resolution=48)
    colliders = Colliders(
        geom_type=(int(GeomType.MESH),), mesh_id=(0,),
        pos=jnp.zeros((1, 3)), rot=jnp.eye(3)[None], size=jnp.zeros((1, 3)),
        friction=jnp.full(1, GEOM_FRICTION), meshes=make_mesh_grids([grid]),
    )
    model = flat_cloth(n, 0.16, 0.09)
    final, out = run(model, colliders, np.zeros(3), int(seconds / config.frame_dt), config)
    total = total_contact_force(out.contacts)[-AVERAGE_FRAMES:].mean(axis=0)
    ratio = float(total[2] / _weight(model))
    x = np.asarray(final.x, np.float64)
    inside = trimesh.proximity.signed_distance(mesh, x)  # trimesh: positive inside
    depth = float(max(inside.max(), 0.0))
    lowest = float(x[:, 2].min())
    return [
        Result("bowl_drape_force", ratio, f"(normal + friction) z / mg = 1 +- {DRAPE_FORCE_TOL}",
               abs(ratio - 1) <= DRAPE_FORCE_TOL, {"particles": n * n, "lowest_z_m": lowest}),
        Result("bowl_drape_penetration", depth, f"penetration (exact mesh distance) < {DRAPE_PENETRATION_M} m",
               depth < DRAPE_PENETRATION_M and lowest < 0.06, {"particles": n * n, "lowest_z_m": lowest}),
    ]


def stacked_layers(n: int = 8, seconds: float = 1.5, self_collision: bool = True,
                   config: xpbd.SolverConfig | None = None) -> list[Result]:
    """Two separate square sheets, one 4 cm above the other, dropped on a box.

    With self-collision the top sheet comes to rest on the bottom one (at least ~the collision
    distance above it) and the box carries both weights; without, it falls through. Cloth-on-
    cloth friction keeps the top sheet from sliding into the dimples between the bottom
    sheet's particles; a truncated neighbour list fails the scenario (missed pairs).
    """
    base = config or xpbd.SolverConfig(damping=2.0)
    config = dataclasses.replace(base, self_collision=self_collision)
    top = 0.4
    colliders = colliders_of([(GeomType.BOX, (0.0, 0.0, top - 0.1), (0.4, 0.4, 0.1))])
    gap = 0.04
    lower = cloth_lib.grid_mesh(0.2, 0.2, n, n, z=top + 0.02)
    upper = cloth_lib.grid_mesh(0.2, 0.2, n, n, z=top + 0.02 + gap)
    mesh = trimesh.Trimesh(np.concatenate([lower.vertices, upper.vertices]),
                           np.concatenate([lower.faces, upper.faces + len(lower.vertices)]), process=False)
    model = cloth_lib.make_cloth(mesh)
    final, out = run(model, colliders, np.zeros(3), int(seconds / config.frame_dt), config)
    x = np.asarray(final.x)
    overflow = bool(np.any(np.asarray(out.neighbor_overflow)))
    separation = float(np.median(x[n * n:, 2] - x[: n * n, 2]))
    total = total_contact_force(out.contacts)[-AVERAGE_FRAMES:].mean(axis=0)
    ratio = float(total[2] / _weight(model))
    need = SELF_COLLISION_KEEP * config.self_collision_distance
    return [
        Result("self_collision_separation", separation,
               f"median layer gap >= {need:.4f} m, no neighbour overflow",
               separation >= need and not overflow,
               {"self_collision": self_collision, "neighbor_overflow": overflow, "particles": 2 * n * n}),
        Result("self_collision_force", ratio, f"box carries both layers: z / mg = 1 +- {REST_FORCE_TOL}",
               abs(ratio - 1) <= REST_FORCE_TOL, {"self_collision": self_collision}),
    ]
