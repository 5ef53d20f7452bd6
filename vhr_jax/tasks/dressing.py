"""Assistive dressing: a hospital gown's sleeve pulled from the fingertip to the shoulder.

The robot holds the top of the gown's armhole (the opening the hand enters) and moves it along
the arm through four waypoints, fingertip, wrist, elbow and shoulder, each perturbed uniformly
in [-5, 5] cm (the VHR paper, Sec. V-A). The gripper rides the armhole's radius above the arm's
axis, so the arm passes through the opening; the sleeve drags over the hand, bunches at the
elbow, and the panel catches on the chest and shoulder at the end.

Departures: the first waypoint leads the fingertip by ``fingertip_lead_m`` along the forearm
so the opening starts clear of the hand; a gripper point whose grasped particles would end
inside the body is lifted out (``trajectories.keep_clear``).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

from vhr_jax.sim import xpbd
from vhr_jax.sim.cloth import ClothModel, make_cloth
from vhr_jax.tasks import body as body_lib
from vhr_jax.tasks import garments
from vhr_jax.tasks import trajectories as traj
from vhr_jax.tasks.scene import Scene, assemble, camera_looking_at, solver_for_cloth
from vhr_jax.tasks.splits import Split, held_out

#: Gown particles whose exact distance to the torso ellipsoid a frame solves (the others are
#: held off it by a bound, ``SolverConfig.ellipsoid_capacity``): a full-size training
#: trajectory (scene 1, 300 frames, CPU) had at most 412 of its 4,638 within the 2 cm watched,
#: 54 on average; the torso's root search was the largest part of a CPU generation step.
ELLIPSOID_CAPACITY = 1024

#: The dressing pose: arm reaching forward and out, elbow slightly bent, hand at chest height.
DRESSING_POSE = body_lib.ArmPose(upper_arm_yaw_deg=25.0, upper_arm_pitch_deg=-10.0,
                                 forearm_yaw_deg=10.0, forearm_pitch_deg=0.0)


@dataclasses.dataclass(frozen=True)
class DressingConfig:
    """Static settings of the dressing task.

    Attributes:
      gown: gown geometry and resolution.
      material: gown fabric.
      pose: nominal arm pose and its jitter.
      trajectory: frame range, speeds, perturbation.
      solver: solver settings the scenes are built for (self-collision on for the sleeve).
      fingertip_lead_m: first waypoint ahead of the fingertip along the forearm [m].
      clearance_m: smallest distance of a grasped particle from the body [m].
      friction: skin-cloth friction coefficient [-].
      grasp_force_limit_n: the robot's force limit (``SolverConfig.grasp_force_limit``; None:
        none), set on the solver config whichever way that is given. A sleeve caught on the arm
        while the gripper pulls on is a snag a real gown would tear out of or a real robot would
        stop at; the cloth model cannot tear, so past some tens of newtons its edges stretch
        many times their length and it pushes into the arm (scene 49 of the training split:
        45 N, edges at 4-8x their length, 13.6 mm inside the arm). The five other snags of the
        blown-up six (RESULTS.md) peaked at 3.7-12.6 N in the printed frames; 15 N stops scene 49
        at frame 231 (15.5 N, largest edge stretch 2.1, as the others' 0.3-1.95), 130 frames
        before it first penetrates. With the hand a box it stopped 14 of 50 training
        trajectories on an H100 (the sleeve hooked on the box's rim); with the hand a capsule
        (``body.py``) none of 50 (largest grasp force 14.2 N, median of the per-trajectory
        largest 2.8 N; H200, RESULTS.md): the limit stays as the robot's safety stop.
      tether_slack: tethers from the grasp to every gown particle, each as long as its rest
        geodesic distance times this (None: no tethers). Without them a sleeve caught on the arm
        stretches (one iteration per substep cannot carry the tension) until it lets go at once:
        edge stretch 3.7 and 33 N at frame 300 of a full-size trajectory, 6 of 50 blown up on
        a GPU; with 1.05 the same scene stays below 1.0 and 6 N and slides off (RESULTS.md).
      train_variants, test_variants: body variant table sizes (test variants are held out).
      camera_direction, camera_distance_m: camera placement relative to the elbow. At 2.2 m
        about 85 % of the gown's particles are inside the 320 x 240 image at the start, when
        it hangs from the fingertip (at 1.4 m, with the smaller 3,786-particle gown, about
        55 %: the rest hung below and right of the frame until the grasp passed the elbow); a
        pixel there is 0.7 cm wide, under the 1.56 cm voxel. Mean cloth points on the CPU
        (2 trajectories) rose from 1,468-1,483 to 1,902-2,084 with the larger gown (paper:
        2,361), object points fell from 237-270 to 207-228 (paper: 267; RESULTS.md).
    """

    gown: garments.GownConfig = garments.GownConfig()
    material: garments.ClothMaterial = garments.GOWN_MATERIAL
    pose: body_lib.ArmPose = DRESSING_POSE
    trajectory: traj.TrajectoryConfig = traj.TrajectoryConfig(speed_range_m_s=(0.06, 0.2))
    solver: xpbd.SolverConfig | None = None
    fingertip_lead_m: float = 0.06
    clearance_m: float = 0.012
    friction: float = 0.5
    grasp_force_limit_n: float | None = 15.0
    tether_slack: float | None = 1.05
    train_variants: int = 100
    test_variants: int = 20
    camera_direction: tuple[float, float, float] = (1.0, -1.0, 0.45)
    camera_distance_m: float = 2.2

    def __post_init__(self):
        errors = []
        if self.fingertip_lead_m < self.trajectory.perturbation_m:
            errors.append(f"fingertip_lead_m {self.fingertip_lead_m} m must be >= the perturbation "
                          f"{self.trajectory.perturbation_m} m, or the opening may start on the hand")
        if not 0 < self.clearance_m < 0.05:
            errors.append(f"clearance_m must be in (0, 0.05) m, got {self.clearance_m}")
        if self.train_variants < 1 or self.test_variants < 1:
            errors.append("train_variants and test_variants must be >= 1")
        if not 0 <= self.friction <= 2:
            errors.append(f"friction must be in [0, 2], got {self.friction}")
        if self.grasp_force_limit_n is not None and not 0 < self.grasp_force_limit_n <= 1000:
            errors.append(f"grasp_force_limit_n must be in (0, 1000] N or None, got {self.grasp_force_limit_n}")
        if self.tether_slack is not None and not 1 <= self.tether_slack <= 2:
            errors.append(f"tether_slack must be in [1, 2] or None, got {self.tether_slack}")
        if errors:
            raise ValueError("invalid DressingConfig: " + "; ".join(errors))

    @property
    def solver_config(self) -> xpbd.SolverConfig:
        solver = self.solver
        if solver is None:
            cloth = gown_cloth(self.gown, self.material, self.pose, self.tether_slack)[0]  # the scenes' (cached)
            solver = solver_for_cloth(xpbd.SolverConfig(ellipsoid_capacity=ELLIPSOID_CAPACITY), self.gown.spacing_m,
                                      cloth.particle_count, True)
        return dataclasses.replace(solver, grasp_force_limit=self.grasp_force_limit_n)


def _gown_frame(pose: body_lib.ArmPose) -> np.ndarray:
    """(3, 3) rotation taking the gown's canonical frame onto the nominal forearm's."""
    _, fore = body_lib.segment_directions(pose)
    a = np.asarray(fore, np.float64)
    up = np.array([0.0, 0.0, 1.0])
    up_perp = up - up.dot(a) * a
    up_perp /= np.linalg.norm(up_perp)
    return np.stack([a, np.cross(up_perp, a), up_perp], axis=1)


@garments.host_cache
def gown_cloth(gown: garments.GownConfig, material: garments.ClothMaterial,
               pose: body_lib.ArmPose = DRESSING_POSE, tether_slack: float | None = None
               ) -> tuple[ClothModel, np.ndarray]:
    """The gown cloth, oriented along the nominal forearm, and its grasp point (3,) [m];
    with tethers to the grasp if `tether_slack` is given."""
    mesh, grasp, grasp_point = garments.gown_mesh(gown)
    rot = _gown_frame(pose)
    vertices = np.asarray(mesh.vertices) @ rot.T
    oriented = trimesh.Trimesh(vertices, mesh.faces, process=False)
    point = rot @ grasp_point
    cloth = make_cloth(oriented, **material.kwargs(), grasp_particles=grasp, grasp_point=point,
                       tethers=tether_slack is not None, tether_slack=tether_slack or 1.0)
    return cloth, point


def make(key: jax.Array, split: Split, config: DressingConfig) -> Scene:
    """One dressing scene (traceable in `key`)."""
    cloth, grasp_point = gown_cloth(config.gown, config.material, config.pose, config.tether_slack)
    k_variant, k_pose, k_perturb, k_speed = jax.random.split(key, 4)
    variant = body_lib.sample_variant(k_variant, held_out(split), config.train_variants, config.test_variants)
    shape = body_lib.body_shape(variant)
    upper, fore = body_lib.segment_directions(config.pose, k_pose)
    colliders, joints = body_lib.body_colliders(shape, upper, fore, config.friction)

    nominal = jnp.stack([joints.fingertip + config.fingertip_lead_m * fore, joints.wrist,
                         joints.elbow, joints.shoulder])
    waypoints = traj.perturb(k_perturb, nominal, config.trajectory.perturbation_m)
    t_cfg = config.trajectory
    frames, speed = traj.frame_count(k_speed, traj.polyline_length(waypoints), t_cfg.speed_range_m_s,
                                     t_cfg.frame_range, config.solver_config.frame_dt)
    # The gripper holds the top of the opening: the armhole's radius above the axis waypoints.
    lift = jnp.asarray(grasp_point, jnp.float32)
    guide = traj.interpolate(waypoints, frames, t_cfg.max_frames) + lift
    start_and_path = jnp.concatenate([waypoints[:1] + lift, guide])
    start_and_path = traj.keep_clear(colliders, start_and_path, cloth.grasp.offset, cloth.grasp.mask,
                                     config.clearance_m)
    start, path = start_and_path[0], start_and_path[1:]
    return assemble(
        colliders=colliders, cloth=cloth, x0=cloth.rest_positions + (start - lift),
        gripper_start=start, gripper_path=path, frame_count=frames,
        frame_dt=config.solver_config.frame_dt, waypoints=waypoints, nominal_waypoints=nominal,
        perturbed=jnp.ones(nominal.shape[0], bool), speed=speed, variant=variant,
        camera=camera_looking_at(joints.elbow, config.camera_direction, config.camera_distance_m),
    )


def default() -> DressingConfig:
    """The paper-sized task: a gown of about 4,600 particles, 200 to 800 frames."""
    return DressingConfig()


def smoke() -> DressingConfig:
    """A CPU-sized task: a coarse gown (about 320 particles), 20 substeps, the camera at 1.4 m
    (the smoke camera's 64 x 48 pixels are 2.3 cm wide there already), no force limit (the
    coarse gown, pulled 6-7x faster in the smoke preset's 120 frames, reads 10-23 N on most
    trajectories: 15 N ended 5 of 6 early)."""
    gown = garments.GownConfig(spacing_m=0.06)
    base = DressingConfig(gown=gown, camera_distance_m=1.4, grasp_force_limit_n=None)
    cloth = gown_cloth(gown, base.material, base.pose, base.tether_slack)[0]
    solver = solver_for_cloth(xpbd.SolverConfig(substeps=20), gown.spacing_m, cloth.particle_count, True)
    return dataclasses.replace(base, solver=solver)


GEOM_NAMES = body_lib.GEOM_NAMES
