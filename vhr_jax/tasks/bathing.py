"""Assistive bathing: a washcloth wiped along the arm, pressed against the skin.

The gripper holds the washcloth at its centre, comes down onto the back of the hand and wipes
along the arm through four waypoints, fingertip, wrist, elbow and shoulder, each perturbed
uniformly in [-5, 5] cm (the VHR paper, Sec. V-A). Each frame's gripper point sits over the
skin below the interpolated waypoint path (``trajectories.press_onto``) at a height that makes
the grasp press with ``press_force_n`` (``trajectories.press_offset_m``). The arm rests as on an
armrest: upper arm down and forward, forearm and hand level.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from vhr_jax import safe
from vhr_jax.safe import EXACT
from vhr_jax.sim import xpbd
from vhr_jax.sim.cloth import ClothModel, make_cloth
from vhr_jax.tasks import body as body_lib
from vhr_jax.tasks import garments
from vhr_jax.tasks import trajectories as traj
from vhr_jax.tasks.scene import UP, Scene, assemble, camera_looking_at
from vhr_jax.tasks.splits import Split, held_out

#: The bathing pose: upper arm down and forward, elbow bent, forearm and hand level, palm down.
BATHING_POSE = body_lib.ArmPose(upper_arm_yaw_deg=30.0, upper_arm_pitch_deg=-50.0,
                                forearm_yaw_deg=5.0, forearm_pitch_deg=-3.0)


@dataclasses.dataclass(frozen=True)
class WipeConfig:
    """A washcloth held at its centre and pressed onto a surface.

    Attributes:
      width_m: side of the square washcloth [m].
      spacing_m: particle spacing (the resolution) [m].
      material: fabric.
      grasp_radius_m: the grasp holds the particles within this distance of the centre [m].
      press_force_n: force the grasp presses with [N].
      approach_m: the gripper starts this far above the first waypoint [m].
    """

    width_m: float = 0.11
    spacing_m: float = 0.01
    material: garments.ClothMaterial = garments.WASHCLOTH_MATERIAL
    grasp_radius_m: float = 0.012
    press_force_n: float = 2.0
    approach_m: float = 0.06

    def __post_init__(self):
        errors = []
        if not 0.003 <= self.spacing_m <= self.width_m / 2:
            errors.append(f"spacing_m must be in [0.003, width_m / 2] m, got {self.spacing_m}")
        if self.grasp_radius_m < 0:
            errors.append(f"grasp_radius_m must be >= 0 m, got {self.grasp_radius_m}")
        if not 0 <= self.press_force_n <= 50:
            errors.append(f"press_force_n must be in [0, 50] N, got {self.press_force_n}")
        if not 0 <= self.approach_m <= 0.5:
            errors.append(f"approach_m must be in [0, 0.5] m, got {self.approach_m}")
        if errors:
            raise ValueError("invalid WipeConfig: " + "; ".join(errors))


@garments.host_cache
def washcloth(wipe: WipeConfig) -> ClothModel:
    """The flat washcloth centred on the origin, grasped at its centre (the grasp point)."""
    mesh = garments.square_cloth(wipe.width_m, wipe.spacing_m)
    v = np.asarray(mesh.vertices)
    d = np.linalg.norm(v, axis=1)
    grasp = np.flatnonzero(d <= max(wipe.grasp_radius_m, d.min() + 1e-9))
    return make_cloth(mesh, **wipe.material.kwargs(), grasp_particles=grasp, grasp_point=np.zeros(3))


def press_level(cloth: ClothModel, wipe: WipeConfig, solver: xpbd.SolverConfig) -> float:
    """Signed distance of the gripper point from the surface while wiping [m]."""
    mass = float(np.asarray(cloth.mass)[np.asarray(cloth.grasp.particle)].sum())
    return solver.contact_distance - traj.press_offset_m(wipe.press_force_n, mass, solver.h)


@dataclasses.dataclass(frozen=True)
class BathingConfig:
    """Static settings of the bathing task.

    Attributes:
      wipe: the washcloth and how it is pressed.
      pose: nominal arm pose and its jitter.
      trajectory: frame range, speeds, perturbation.
      solver: solver settings the scenes are built for.
      probe_m: the surface under a waypoint is found from this far above it [m].
      joint_blend_m: the surface-following path rounds the wrist and elbow over this arc [m].
      smooth_frames: half width of the moving average that rounds what corners remain [frames].
      friction: skin-cloth friction coefficient [-].
      train_variants, test_variants: body variant table sizes (test variants are held out).
      camera_direction, camera_distance_m: camera placement relative to the elbow.
    """

    wipe: WipeConfig = WipeConfig()
    pose: body_lib.ArmPose = BATHING_POSE
    trajectory: traj.TrajectoryConfig = traj.TrajectoryConfig(speed_range_m_s=(0.07, 0.25))
    solver: xpbd.SolverConfig = xpbd.SolverConfig()
    probe_m: float = 0.12
    joint_blend_m: float = 0.04
    smooth_frames: int = 3
    friction: float = 0.5
    train_variants: int = 100
    test_variants: int = 20
    camera_direction: tuple[float, float, float] = (0.5, -1.0, 1.0)
    camera_distance_m: float = 1.0

    def __post_init__(self):
        if self.train_variants < 1 or self.test_variants < 1:
            raise ValueError("invalid BathingConfig: train_variants and test_variants must be >= 1")
        if not 0.02 <= self.probe_m <= 0.5:
            raise ValueError(f"invalid BathingConfig: probe_m must be in [0.02, 0.5] m, got {self.probe_m}")

    @property
    def solver_config(self) -> xpbd.SolverConfig:
        return self.solver


def make(key: jax.Array, split: Split, config: BathingConfig) -> Scene:
    """One bathing scene (traceable in `key`)."""
    cloth = washcloth(config.wipe)
    level = press_level(cloth, config.wipe, config.solver)
    k_variant, k_pose, k_perturb, k_speed = jax.random.split(key, 4)
    variant = body_lib.sample_variant(k_variant, held_out(split), config.train_variants, config.test_variants)
    shape = body_lib.body_shape(variant)
    upper, fore = body_lib.segment_directions(config.pose, k_pose)
    colliders, joints = body_lib.body_colliders(shape, upper, fore, config.friction)

    up = jnp.asarray(UP, jnp.float32)
    arm = jnp.stack([joints.fingertip, joints.wrist, joints.elbow, joints.shoulder])
    arm_perturbed = traj.perturb(k_perturb, arm, config.trajectory.perturbation_m)

    # Surface points are found from this far beyond the skin: above any vertical perturbation.
    margin = level + config.trajectory.perturbation_m + config.wipe.approach_m

    square_up = lambda d: safe.safe_normalize(up - jnp.dot(up, d, precision=EXACT) * d)
    fore_up, upper_up = square_up(fore), square_up(upper)
    hand_up = fore_up  # the hand capsule continues the forearm
    hand_r = body_lib.hand_radius(shape)

    def first_contact(points):
        """Where the wipe starts: on the back of the hand at the first landmark."""
        hand = body_lib.subset(colliders, (body_lib.HAND,))
        start = points[0] + (hand_r + margin) * hand_up
        return traj.project_to_level(hand, start, level)[0]

    first = first_contact(arm_perturbed)
    nominal = jnp.concatenate([(first_contact(arm) + config.wipe.approach_m * up)[None], arm])
    waypoints = jnp.concatenate([(first + config.wipe.approach_m * up)[None], arm_perturbed])
    approach = jnp.linalg.norm(waypoints[1] - waypoints[0])
    t_cfg = config.trajectory
    total = traj.polyline_length(waypoints)
    frames, speed = traj.frame_count(k_speed, total, t_cfg.speed_range_m_s, t_cfg.frame_range,
                                     config.solver.frame_dt)
    guide = traj.interpolate(waypoints, frames, t_cfg.max_frames)
    wiping = traj.arc_fraction(frames, t_cfg.max_frames) * total > approach
    # Wiping: each frame's gripper point is on the skin of its segment's own geom (hand, forearm,
    # upper arm), found from `margin` above the guide point along the up direction square to the
    # segment (so never on the underside). Around the wrist and
    # the elbow the two segments' points are blended over ``joint_blend_m`` of arc.
    cum = jnp.concatenate([jnp.zeros(1), jnp.cumsum(jnp.linalg.norm(waypoints[1:] - waypoints[:-1], axis=1))])
    arc = traj.arc_fraction(frames, t_cfg.max_frames) * total

    def on_geom(geom, radius, lift):
        single = body_lib.subset(colliders, (geom,))
        project = lambda g: traj.project_to_level(single, g + (radius + margin) * lift, level)[0]
        return jax.vmap(project)(guide)

    on_segment = jnp.stack([
        on_geom(body_lib.HAND, hand_r, hand_up),
        on_geom(body_lib.HAND, hand_r, hand_up),
        on_geom(body_lib.FOREARM, shape.forearm_radius, fore_up),
        on_geom(body_lib.UPPER_ARM, shape.upper_arm_radius, upper_up),
    ])  # (4 segments, T, 3)
    weight = jax.nn.one_hot(jnp.zeros(arc.shape, jnp.int32), 4)
    for joint in range(1, 4):
        blend = jnp.clip((arc - cum[joint]) / (2 * config.joint_blend_m) + 0.5, 0.0, 1.0)[:, None]
        weight = (1 - blend) * weight + blend * jax.nn.one_hot(joint, 4)
    path = jnp.einsum("tk,ktd->td", weight, on_segment, precision=EXACT)
    descent = waypoints[0] + jnp.clip(arc / approach, 0.0, 1.0)[:, None] * (first - waypoints[0])
    path = jnp.where(wiping[:, None], path, descent)
    path = traj.smooth(path, frames, config.smooth_frames)
    # No grasped particle deeper than the press level: the flat grasp patch on curved skin, and
    # the shoulder and torso in the way near the shoulder.
    path = traj.keep_clear(colliders, path, cloth.grasp.offset, cloth.grasp.mask, level)
    start = waypoints[0]
    return assemble(
        colliders=colliders, cloth=cloth, x0=cloth.rest_positions + start, gripper_start=start,
        gripper_path=path, frame_count=frames, frame_dt=config.solver.frame_dt,
        waypoints=waypoints, nominal_waypoints=nominal,
        perturbed=jnp.array([False, True, True, True, True]), speed=speed, variant=variant,
        camera=camera_looking_at(joints.elbow, config.camera_direction, config.camera_distance_m),
    )


def default() -> BathingConfig:
    """The paper-sized task: an 11 cm washcloth of 12 x 12 particles, 200 to 800 frames."""
    return BathingConfig()


def smoke() -> BathingConfig:
    """A CPU-sized task: 9 x 9 particles, 20 substeps."""
    return BathingConfig(wipe=WipeConfig(spacing_m=0.01375), solver=xpbd.SolverConfig(substeps=20))


GEOM_NAMES = body_lib.GEOM_NAMES
