"""Dish washing: a washcloth wiped across a plate between random points on its surface.

One of three plates (``garments.PLATES``: dinner, soup and side plate, revolved profiles standing
in for the paper's three ShapeNet plates) at a random scale, position, heading and small tilt.
The gripper holds the washcloth at its centre, comes down onto the first point and wipes through
the others, each frame's gripper point on the plate's upper surface below the straight path
between waypoints, at the height that presses with ``press_force_n``.

The plate's signed-distance grid is built once per plate on the host (exactly, from its
profile); a scene scales it by s (phi_s(x) = s phi(x / s): origin, spacing and values times s),
so the colliders' grid arrays differ per scene while the geom type stays static. The test split
draws scales outside the training interval.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from vhr_jax import safe
from vhr_jax.safe import EXACT
from vhr_jax.sim import xpbd
from vhr_jax.sim.colliders import Colliders, GeomType, MeshGrids
from vhr_jax.tasks import garments
from vhr_jax.tasks import trajectories as traj
from vhr_jax.tasks.bathing import WipeConfig, press_level, washcloth
from vhr_jax.tasks.scene import Scene, assemble, camera_looking_at
from vhr_jax.tasks.splits import Split, held_out

GEOM_NAMES = ("plate",)


@dataclasses.dataclass(frozen=True)
class DishWashingConfig:
    """Static settings of the dish washing task.

    Attributes:
      wipe: the washcloth and how it is pressed.
      trajectory: frame range, speeds (waypoints are random points, not perturbed landmarks).
      solver: solver settings the scenes are built for.
      wipe_points: waypoints on the plate after the approach.
      wipe_radius_fraction: waypoints lie within this fraction of the plate's radius [-].
      train_scale_range: plate scales of the training and validation splits [-].
      test_scale_ranges: the held-out scales of the test split, below and above [-].
      plate_position_m: nominal centre of the plate's base [m]; position_jitter_m around it.
      max_tilt_deg: the plate is tilted up to this about a random horizontal axis.
      friction: plate-cloth friction coefficient [-].
      grid_resolution: nodes per axis of the plate grids.
      camera_direction, camera_distance_m: camera placement relative to the plate centre.
    """

    wipe: WipeConfig = WipeConfig()
    trajectory: traj.TrajectoryConfig = traj.TrajectoryConfig(speed_range_m_s=(0.03, 0.12))
    solver: xpbd.SolverConfig = xpbd.SolverConfig()
    wipe_points: int = 4
    wipe_radius_fraction: float = 0.85
    train_scale_range: tuple[float, float] = (0.85, 1.10)
    test_scale_ranges: tuple[tuple[float, float], tuple[float, float]] = ((0.75, 0.85), (1.10, 1.20))
    plate_position_m: tuple[float, float, float] = (0.5, 0.0, 0.8)
    position_jitter_m: float = 0.05
    max_tilt_deg: float = 8.0
    friction: float = 0.4
    grid_resolution: int = garments.PLATE_GRID_RESOLUTION
    camera_direction: tuple[float, float, float] = (-0.7, -0.3, 1.0)
    camera_distance_m: float = 0.7

    def __post_init__(self):
        errors = []
        if self.wipe_points < 2:
            errors.append(f"wipe_points must be >= 2, got {self.wipe_points}")
        if not 0 < self.wipe_radius_fraction < 1:
            errors.append(f"wipe_radius_fraction must be in (0, 1), got {self.wipe_radius_fraction}")
        lo, hi = self.train_scale_range
        (a0, a1), (b0, b1) = self.test_scale_ranges
        if not (0.3 <= a0 <= a1 <= lo < hi <= b0 <= b1 <= 3.0):
            errors.append(f"test_scale_ranges {self.test_scale_ranges} must lie outside train_scale_range "
                          f"{self.train_scale_range}, within [0.3, 3]")
        if not 0 <= self.max_tilt_deg <= 30:
            errors.append(f"max_tilt_deg must be in [0, 30], got {self.max_tilt_deg}")
        if self.grid_resolution < 16:
            errors.append(f"grid_resolution must be >= 16, got {self.grid_resolution}")
        if errors:
            raise ValueError("invalid DishWashingConfig: " + "; ".join(errors))

    @property
    def solver_config(self) -> xpbd.SolverConfig:
        return self.solver


@garments.host_cache
def _plate_tables(resolution: int):
    origin, spacing, values = garments.plate_grids(resolution)
    radii, heights = garments.plate_top_curves()
    slopes = np.stack([np.gradient(h, r) for r, h in zip(radii, heights)]).astype(np.float32)
    plate_radius = np.array([p.radius_m for p in garments.PLATES], np.float32)
    return tuple(jnp.asarray(a) for a in (origin, spacing, values, radii, heights, slopes, plate_radius))


def _rotation(yaw, tilt_axis_angle, tilt):
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    r_yaw = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    k = jnp.array([jnp.cos(tilt_axis_angle), jnp.sin(tilt_axis_angle), 0.0])
    kx = jnp.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    r_tilt = jnp.eye(3) + jnp.sin(tilt) * kx + (1 - jnp.cos(tilt)) * jnp.matmul(kx, kx, precision=EXACT)  # Rodrigues
    return jnp.matmul(r_tilt, r_yaw, precision=EXACT)


def sample_scale(key: jax.Array, split: Split, config: DishWashingConfig) -> jax.Array:
    """() plate scale: the training interval, or (test) one of the held-out intervals."""
    k_side, k_u = jax.random.split(key)
    u = jax.random.uniform(k_u)
    if held_out(split):
        (a0, a1), (b0, b1) = config.test_scale_ranges
        return jnp.where(jax.random.bernoulli(k_side), a0 + (a1 - a0) * u, b0 + (b1 - b0) * u)
    lo, hi = config.train_scale_range
    return lo + (hi - lo) * u


def make(key: jax.Array, split: Split, config: DishWashingConfig) -> Scene:
    """One dish washing scene (traceable in `key`)."""
    cloth = washcloth(config.wipe)
    level = press_level(cloth, config.wipe, config.solver)
    origin, spacing, values, radii, heights, slopes, plate_radius = _plate_tables(config.grid_resolution)
    k_plate, k_scale, k_pos, k_rot, k_points, k_speed = jax.random.split(key, 6)
    plate = jax.random.randint(k_plate, (), 0, len(garments.PLATES))
    scale = sample_scale(k_scale, split, config)
    jitter = jax.random.uniform(k_pos, (2,), minval=-config.position_jitter_m, maxval=config.position_jitter_m)
    pos = jnp.asarray(config.plate_position_m, jnp.float32) + jnp.concatenate([jitter, jnp.zeros(1)])
    angles = jax.random.uniform(k_rot, (3,))
    rot = _rotation(2 * jnp.pi * angles[0], 2 * jnp.pi * angles[1], jnp.deg2rad(config.max_tilt_deg) * angles[2])
    colliders = Colliders(
        geom_type=(int(GeomType.MESH),), mesh_id=(0,),
        pos=pos[None], rot=rot[None], size=jnp.zeros((1, 3)),
        friction=jnp.full(1, config.friction, jnp.float32),
        meshes=MeshGrids(origin=(origin[plate] * scale)[None], spacing=(spacing[plate] * scale)[None],
                         values=(values[plate] * scale)[None]),
    )
    r_curve, z_curve, slope_curve = radii[plate], heights[plate], slopes[plate]
    edge = plate_radius[plate]

    def on_surface(local_xy, height):
        """World point `height` above the upper surface, along its normal, at plate-local xy."""
        r = jnp.minimum(safe.safe_norm(local_xy), edge * scale)
        radial = safe.safe_normalize(local_xy)
        z = jnp.interp(r / scale, r_curve, z_curve) * scale
        slope = jnp.interp(r / scale, r_curve, slope_curve)
        normal = safe.safe_normalize(jnp.concatenate([-slope * radial, jnp.ones(1)]))
        local = jnp.concatenate([radial * r, z[None]]) + height * normal
        return pos + jnp.matmul(rot, local, precision=EXACT)

    k_r, k_theta = jax.random.split(k_points)
    r = config.wipe_radius_fraction * edge * scale * jnp.sqrt(jax.random.uniform(k_r, (config.wipe_points,)))
    theta = 2 * jnp.pi * jax.random.uniform(k_theta, (config.wipe_points,))
    points_xy = jnp.stack([r * jnp.cos(theta), r * jnp.sin(theta)], axis=1)
    surface = jax.vmap(lambda xy: on_surface(xy, 0.0))(points_xy)
    up = rot[:, 2]
    start = on_surface(points_xy[0], level) + config.wipe.approach_m * up
    waypoints = jnp.concatenate([start[None], surface])
    t_cfg = config.trajectory
    total = traj.polyline_length(waypoints)
    frames, speed = traj.frame_count(k_speed, total, t_cfg.speed_range_m_s, t_cfg.frame_range,
                                     config.solver.frame_dt)
    guide = traj.interpolate(waypoints, frames, t_cfg.max_frames)
    wiping = traj.arc_fraction(frames, t_cfg.max_frames) * total > jnp.linalg.norm(waypoints[1] - waypoints[0])

    def follow(g, wipe):
        local = jnp.matmul(rot.T, g - pos, precision=EXACT)
        pressed = on_surface(local[:2], level)
        above = jnp.dot(g - pressed, up, precision=EXACT) > 0
        return jnp.where(wipe | ~above, pressed, g)

    def lift(g):
        """Raises the gripper along `up` until every grasped particle is `level` above the upper
        surface (vertically, plate-local). The grasp patch is flat: on a steep, thin well its
        outer particles would reach through the wall, and ``keep_clear`` would then push them
        out on the underside, pinning the cloth across the plate."""
        local = jnp.matmul(g[None] + cloth.grasp.offset - pos, rot, precision=EXACT)  # rows of rot.T @ (p - pos)
        r = jnp.minimum(safe.safe_norm(local[:, :2]), edge * scale)
        top = jnp.interp(r / scale, r_curve, z_curve) * scale
        deficit = jnp.max(jnp.where(cloth.grasp.mask, level - (local[:, 2] - top), -jnp.inf))
        return g + jnp.maximum(deficit, 0.0) * up

    path = jax.vmap(lift)(jax.vmap(follow)(guide, wiping))
    # The flat grasp patch in a concave well: no grasped particle deeper than the press level.
    path = traj.keep_clear(colliders, path, cloth.grasp.offset, cloth.grasp.mask, level)
    return assemble(
        colliders=colliders, cloth=cloth, x0=cloth.rest_positions + start, gripper_start=start,
        gripper_path=path, frame_count=frames, frame_dt=config.solver.frame_dt,
        waypoints=waypoints, speed=speed, variant=plate, scale=scale,
        camera=camera_looking_at(pos + 0.02 * up, config.camera_direction, config.camera_distance_m),
    )


def default() -> DishWashingConfig:
    """The paper-sized task: an 11 cm washcloth of 12 x 12 particles, 200 to 800 frames."""
    return DishWashingConfig()


def smoke() -> DishWashingConfig:
    """A CPU-sized task: 9 x 9 particles, 20 substeps, coarser plate grids."""
    return DishWashingConfig(wipe=WipeConfig(spacing_m=0.01375), solver=xpbd.SolverConfig(substeps=20),
                             grid_resolution=48)
