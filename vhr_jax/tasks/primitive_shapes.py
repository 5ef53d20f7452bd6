"""Primitive shapes: a rectangular towel pulled over one to three cylinders, cubes and spheres.

Each of the ``MAX_OBJECTS`` slots holds one object of random type, size and pose; the objects
stand in a row along +x (as if on a table, touching or a little apart). The gripper holds the
middle of the towel's leading edge, starts in the air before the first object, pulls the towel
across the objects through two random points on each object's upper contour, pressing there
with ``press_force_n``, and ends past the last object. Between contour points the gripper
follows the contour of the combined objects (``trajectories.press_onto``).

Static layout for one compilation: every slot has one geom of each type (sphere, box,
cylinder); the unused ones, and every geom of an unused slot, are parked far below
(``geom_enabled`` False). So G = 3 * MAX_OBJECTS always, whatever a scene draws.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from vhr_jax.safe import EXACT
from vhr_jax.sim import xpbd
from vhr_jax.sim.cloth import ClothModel, make_cloth
from vhr_jax.sim.colliders import Colliders, GeomType
from vhr_jax.tasks import garments
from vhr_jax.tasks import trajectories as traj
from vhr_jax.tasks.scene import PARK_POSITION, UP, Scene, assemble, camera_looking_at
from vhr_jax.tasks.splits import Split

MAX_OBJECTS = 3
#: Geom types of each slot, in order.
SLOT_TYPES = (GeomType.SPHERE, GeomType.BOX, GeomType.CYLINDER)
GEOM_NAMES = tuple(f"object{i}_{t.name.lower()}" for i in range(MAX_OBJECTS) for t in SLOT_TYPES)
#: Contour waypoints per object.
POINTS_PER_OBJECT = 2


@dataclasses.dataclass(frozen=True)
class PrimitiveShapesConfig:
    """Static settings of the primitive shapes task.

    Attributes:
      towel_size_m: (length along the pull, width) of the towel [m].
      spacing_m: particle spacing [m].
      material: towel fabric.
      grasp_radius_m: the grasp holds the leading edge's particles within this distance of its
        middle [m].
      press_force_n: force the grasp presses with at the contour points [N].
      sphere_radius_m, cube_half_m, cylinder_radius_m, cylinder_half_height_m: size ranges [m].
        Chosen against the paper's Table 1 (it gives no sizes): 0.8x these gave 201 object
        points after the crop (all 50 CPU trajectories observed; the paper 370, outside the 1.5x
        aim); these gave 269 on 10 (RESULTS.md).
      gap_m: range of the gap between neighbouring objects' bounding boxes (negative: they
        overlap) [m].
      lateral_jitter_m: objects are moved sideways (y) within +- this [m].
      table_height_m: objects stand on this height [m].
      air_margin_m: the path starts and ends this far beyond the objects, this high above the
        tallest [m].
      probe_m: the contour under a point is found from this far above it [m].
      trajectory: frame range and speeds.
      solver: solver settings the scenes are built for.
      friction: object-cloth friction coefficient [-].
      tether_slack: tethers from the grasp to every towel particle, each as long as its rest
        geodesic distance times this (None: no tethers). A towel dragged over objects against
        friction stretched its edges by up to 121 % without them (one iteration per substep
        carries the pull only a few edges); with 1.02, 66 % at most and a mean of 0.28 %
        (0.34 % before), the mean force per contact particle 4 % lower (10 CPU trajectories,
        RESULTS.md).
      camera_direction, camera_distance_m: camera placement relative to the objects' centre.
    """

    towel_size_m: tuple[float, float] = (0.40, 0.30)
    spacing_m: float = 0.0125
    material: garments.ClothMaterial = garments.TOWEL_MATERIAL
    grasp_radius_m: float = 0.02
    press_force_n: float = 3.0
    sphere_radius_m: tuple[float, float] = (0.05, 0.125)
    cube_half_m: tuple[float, float] = (0.04375, 0.10)
    cylinder_radius_m: tuple[float, float] = (0.0375, 0.10)
    cylinder_half_height_m: tuple[float, float] = (0.05, 0.15)
    gap_m: tuple[float, float] = (-0.02, 0.06)
    lateral_jitter_m: float = 0.04
    table_height_m: float = 0.75
    air_margin_m: float = 0.08
    probe_m: float = 0.4
    trajectory: traj.TrajectoryConfig = traj.TrajectoryConfig(speed_range_m_s=(0.06, 0.22))
    solver: xpbd.SolverConfig = xpbd.SolverConfig()
    friction: float = 0.5
    tether_slack: float | None = 1.02
    camera_direction: tuple[float, float, float] = (-0.35, -1.0, 0.8)
    camera_distance_m: float = 1.2

    def __post_init__(self):
        errors = []
        for name in ("sphere_radius_m", "cube_half_m", "cylinder_radius_m", "cylinder_half_height_m"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi <= 0.5:
                errors.append(f"{name} must satisfy 0 < low <= high <= 0.5 m, got {(lo, hi)}")
        if not 0.002 <= self.spacing_m <= min(self.towel_size_m) / 2:
            errors.append(f"spacing_m must be in [0.002, towel side / 2] m, got {self.spacing_m}")
        if self.probe_m < 2 * max(self.sphere_radius_m[1], self.cylinder_radius_m[1],
                                  self.cylinder_half_height_m[1], np.sqrt(3) * self.cube_half_m[1]):
            errors.append(f"probe_m {self.probe_m} m must exceed the tallest object")
        if self.tether_slack is not None and not 1 <= self.tether_slack <= 2:
            errors.append(f"tether_slack must be in [1, 2] or None, got {self.tether_slack}")
        if errors:
            raise ValueError("invalid PrimitiveShapesConfig: " + "; ".join(errors))

    @property
    def solver_config(self) -> xpbd.SolverConfig:
        return self.solver


@garments.host_cache
def towel(config: PrimitiveShapesConfig) -> tuple[ClothModel, np.ndarray]:
    """The flat towel centred on the origin, grasped at the middle of its +x edge (the point)."""
    length, width = config.towel_size_m
    mesh = garments.square_cloth(length, config.spacing_m, height_m=width)
    v = np.asarray(mesh.vertices)
    point = np.array([0.5 * length, 0.0, 0.0])
    d = np.linalg.norm(v - point, axis=1)
    grasp = np.flatnonzero(d <= max(config.grasp_radius_m, d.min() + 1e-9))
    cloth = make_cloth(mesh, **config.material.kwargs(), grasp_particles=grasp, grasp_point=point,
                       tethers=config.tether_slack is not None, tether_slack=config.tether_slack or 1.0)
    return cloth, point


def _random_rotation(key):
    q = jax.random.normal(key, (4,))
    w, x, y, z = q / jnp.linalg.norm(q)
    return jnp.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _half_extents(kind, size, rot):
    """(3,) world axis-aligned half extents of a sphere / box / cylinder of MuJoCo `size`."""
    sphere = jnp.full(3, size[0])
    box = jnp.matmul(jnp.abs(rot), size, precision=EXACT)
    axis = rot[:, 2]
    radial = size[0] * jnp.sqrt(jnp.clip(1.0 - axis**2, 0.0, 1.0))
    cylinder = radial + size[1] * jnp.abs(axis)
    return jnp.select([kind == 0, kind == 1], [sphere, box], cylinder)


def make(key: jax.Array, split: Split, config: PrimitiveShapesConfig) -> Scene:
    """One primitive shapes scene (traceable in `key`). Splits differ by their keys only."""
    del split
    cloth, grasp_point = towel(config)
    mass = float(np.asarray(cloth.mass)[np.asarray(cloth.grasp.particle)].sum())
    level = config.solver.contact_distance - traj.press_offset_m(config.press_force_n, mass, config.solver.h)
    k_count, k_kind, k_size, k_rot, k_gap, k_lat, k_points, k_speed = jax.random.split(key, 8)
    count = jax.random.randint(k_count, (), 1, MAX_OBJECTS + 1)
    kind = jax.random.randint(k_kind, (MAX_OBJECTS,), 0, len(SLOT_TYPES))
    u = jax.random.uniform(k_size, (MAX_OBJECTS, 2))

    def lerp(bounds, t):
        return bounds[0] + (bounds[1] - bounds[0]) * t

    sphere_size = jnp.stack([lerp(config.sphere_radius_m, u[:, 0]), jnp.zeros(MAX_OBJECTS), jnp.zeros(MAX_OBJECTS)], 1)
    cube_size = jnp.repeat(lerp(config.cube_half_m, u[:, 0])[:, None], 3, axis=1)
    cyl_size = jnp.stack([lerp(config.cylinder_radius_m, u[:, 0]), lerp(config.cylinder_half_height_m, u[:, 1]),
                          jnp.zeros(MAX_OBJECTS)], 1)
    chosen_size = jnp.select([kind[:, None] == 0, kind[:, None] == 1], [sphere_size, cube_size], cyl_size)
    rot = jax.vmap(_random_rotation)(jax.random.split(k_rot, MAX_OBJECTS))
    half = jax.vmap(_half_extents)(kind, chosen_size, rot)  # (O, 3)

    gaps = jax.random.uniform(k_gap, (MAX_OBJECTS,), minval=config.gap_m[0], maxval=config.gap_m[1])
    lateral = jax.random.uniform(k_lat, (MAX_OBJECTS,), minval=-config.lateral_jitter_m,
                                 maxval=config.lateral_jitter_m)
    # Centres along x: each object starts one gap after the previous one ends.
    widths = 2 * half[:, 0]
    starts = jnp.concatenate([jnp.zeros(1), jnp.cumsum(widths[:-1] + gaps[1:])])
    centre = jnp.stack([starts + half[:, 0], lateral, config.table_height_m + half[:, 2]], axis=1)
    active = jnp.arange(MAX_OBJECTS) < count
    # Centre the row on x = 0.
    row_end = jnp.max(jnp.where(active, centre[:, 0] + half[:, 0], -jnp.inf))
    centre = centre.at[:, 0].add(-0.5 * row_end)

    slot = jnp.repeat(jnp.arange(MAX_OBJECTS), len(SLOT_TYPES))
    slot_type = jnp.tile(jnp.arange(len(SLOT_TYPES)), MAX_OBJECTS)
    enabled = active[slot] & (kind[slot] == slot_type)
    park = jnp.asarray(PARK_POSITION, jnp.float32)
    sizes = jnp.stack([sphere_size, cube_size, cyl_size], axis=1).reshape(-1, 3)
    colliders = Colliders(
        geom_type=tuple(int(t) for _ in range(MAX_OBJECTS) for t in SLOT_TYPES),
        mesh_id=(-1,) * (MAX_OBJECTS * len(SLOT_TYPES)),
        pos=jnp.where(enabled[:, None], centre[slot], park),
        rot=rot[slot],
        size=sizes,
        friction=jnp.full(MAX_OBJECTS * len(SLOT_TYPES), config.friction, jnp.float32),
    )

    # Waypoints: air before the row, two contour points per object, air after the row.
    up = jnp.asarray(UP, jnp.float32)
    top = jnp.max(jnp.where(active, centre[:, 2] + half[:, 2], -jnp.inf))
    first = centre[0, 0] - half[0, 0]
    air = top + config.air_margin_m
    begin = jnp.stack([first - config.air_margin_m, centre[0, 1], air])
    end = jnp.stack([-first + config.air_margin_m, centre[count - 1, 1], air])
    v = jax.random.uniform(k_points, (MAX_OBJECTS, POINTS_PER_OBJECT, 2), minval=-0.6, maxval=0.6)
    v = v.at[..., 0].set(jnp.sort(v[..., 0], axis=1))  # the two points of an object in pull order
    contour = centre[:, None, :] + jnp.concatenate([v * half[:, None, :2], jnp.zeros(v.shape[:-1] + (1,))], -1)
    contour = contour.reshape(-1, 3)
    contour_active = jnp.repeat(active, POINTS_PER_OBJECT)
    # Unused slots repeat the last used contour point (zero-length segments).
    last = contour[POINTS_PER_OBJECT * count - 1]
    contour = jnp.where(contour_active[:, None], contour, last)
    pressed = jax.vmap(lambda p: traj.project_to_level(colliders, p + config.probe_m * up, level)[0])(contour)
    waypoints = jnp.concatenate([begin[None], pressed, end[None]])

    t_cfg = config.trajectory
    total = traj.polyline_length(waypoints)
    frames, speed = traj.frame_count(k_speed, total, t_cfg.speed_range_m_s, t_cfg.frame_range,
                                     config.solver.frame_dt)
    guide = traj.interpolate(waypoints, frames, t_cfg.max_frames)
    # From the guide point itself: closest-point projection onto the level set is continuous
    # along a chord (a probe from above would jump to the top of a tall neighbour).
    path = traj.press_onto(colliders, guide, level, 0.0, up)
    # A tilted face or an edge under the grasp: no grasped particle deeper than the press level.
    path = traj.keep_clear(colliders, path, cloth.grasp.offset, cloth.grasp.mask, level)
    start = waypoints[0]
    look_at = jnp.stack([jnp.zeros(()), jnp.mean(centre[:, 1]), config.table_height_m + 0.5 * (top - config.table_height_m)])
    return assemble(
        colliders=colliders, geom_enabled=enabled, cloth=cloth,
        x0=cloth.rest_positions + (start - jnp.asarray(grasp_point, jnp.float32)),
        gripper_start=start, gripper_path=path, frame_count=frames, frame_dt=config.solver.frame_dt,
        waypoints=waypoints, speed=speed, variant=count,
        camera=camera_looking_at(look_at, config.camera_direction, config.camera_distance_m),
    )


def default() -> PrimitiveShapesConfig:
    """The paper-sized task: a 40 x 30 cm towel of 33 x 25 particles, 200 to 800 frames."""
    return PrimitiveShapesConfig()


def smoke() -> PrimitiveShapesConfig:
    """A CPU-sized task: 13 x 10 particles, 20 substeps."""
    return PrimitiveShapesConfig(spacing_m=0.033, grasp_radius_m=0.04, solver=xpbd.SolverConfig(substeps=20))
