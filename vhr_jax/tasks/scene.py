"""The scene record every task produces: rigid world, cloth, grasp, gripper trajectory, camera.

Shape glossary: T frames (the task's static ``max_frames``), P particles, G geoms, W waypoints.

A scene is a pytree of arrays with a fixed structure per task (cloth topology and geom types are
static), so scenes of one task stack with ``jax.tree.map(jnp.stack, ...)`` or come batched from
``jax.vmap(make_scene)`` and simulate under ``vmap`` with one compilation.

Trajectory convention: ``gripper_start`` is the gripper point before frame 0; ``gripper_path[t]``
is the gripper point at the end of frame t, the target the solver moves the gripper to during
that frame; ``gripper_velocity[t]`` is its mean velocity over frame t. Frames at and past
``frame_count`` hold the gripper still (zero velocity) and are masked out by ``frame_mask``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from vhr_jax import safe
from vhr_jax.sim import xpbd
from vhr_jax.sim.cloth import ClothModel
from vhr_jax.sim.colliders import Colliders, GeomType, signed_distance
from vhr_jax.tasks import trajectories as traj

#: World up axis (z up everywhere in vhr_jax).
UP = (0.0, 0.0, 1.0)


@struct.dataclass
class Camera:
    """A camera pose in the world [m], looking from `position` at `look_at`.

    The camera frame follows the OpenCV convention: +z forward (the optical axis), +x right,
    +y down in the image.

    Attributes:
      position: (3,) optical centre [m].
      look_at: (3,) point on the optical axis [m].
      up: (3,) world direction that appears up in the image (not parallel to the axis).
    """

    position: jax.Array
    look_at: jax.Array
    up: jax.Array

    def world_from_camera(self) -> jax.Array:
        """(4, 4) homogeneous transform from camera to world coordinates [m]."""
        forward = safe.safe_normalize(self.look_at - self.position)
        right = safe.safe_normalize(jnp.cross(forward, self.up))
        down = jnp.cross(forward, right)
        rot = jnp.stack([right, down, forward], axis=-1)  # columns: camera axes in the world
        top = jnp.concatenate([rot, self.position[..., :, None]], axis=-1)
        bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], rot.dtype), top.shape[:-2] + (1, 4))
        return jnp.concatenate([top, bottom], axis=-2)


@struct.dataclass
class Scene:
    """One randomised, simulatable scene of a task.

    Static per task (changing them recompiles): the cloth topology, the number and types of geoms,
    T, W. Everything else is an array and varies per scene.

    Attributes:
      colliders: the rigid world as the cloth sees it, with this scene's sizes and poses. Geoms a
        scene does not use are parked far below the scene (``geom_enabled`` False).
      geom_enabled: (G,) bool, the geom is part of this scene (drawn, rendered, labelled).
      cloth: the cloth model (identical for all scenes of one task and config, so a batch may
        also share one copy).
      x0: (P, 3) cloth particle positions at frame 0 [m].
      gripper_start: (3,) gripper point before frame 0 [m] (the grasp anchors sit at
        ``gripper_start + cloth.grasp.offset`` in ``x0``).
      gripper_path: (T, 3) gripper point at the end of each frame [m].
      gripper_velocity: (T, 3) mean gripper velocity over each frame [m/s].
      frame_count: () int32 frames of the trajectory (the rest of T is padding).
      frame_mask: (T,) bool, frame < frame_count.
      waypoints: (W, 3) the waypoints the trajectory interpolates [m] (after perturbation).
      nominal_waypoints: (W, 3) the waypoints before the random perturbation [m].
      perturbed: (W,) bool, the waypoint is a perturbed landmark (the others are derived, e.g.
        an approach point, or drawn at random on a surface).
      speed: () gripper speed along the waypoint polyline [m/s].
      camera: the camera pose.
      variant: () int32 body variant (dressing, bathing), plate index (dish washing) or number
        of objects (primitive shapes).
      scale: () plate scale (dish washing), else 1 [-].
    """

    colliders: Colliders
    geom_enabled: jax.Array
    cloth: ClothModel
    x0: jax.Array
    gripper_start: jax.Array
    gripper_path: jax.Array
    gripper_velocity: jax.Array
    frame_count: jax.Array
    frame_mask: jax.Array
    waypoints: jax.Array
    nominal_waypoints: jax.Array
    perturbed: jax.Array
    speed: jax.Array
    camera: Camera
    variant: jax.Array
    scale: jax.Array

    @property
    def max_frames(self) -> int:
        return self.gripper_path.shape[-2]


def assemble(*, colliders: Colliders, cloth: ClothModel, x0, gripper_start, gripper_path, frame_count,
             frame_dt: float, waypoints, speed, camera: Camera, variant, geom_enabled=None,
             nominal_waypoints=None, perturbed=None, scale=None) -> Scene:
    """A task's ``Scene`` from its pieces, with the fields that follow from them filled in.

    The gripper path is held still from frame `frame_count` on (``trajectories.hold_after``); the
    per-frame gripper velocity and the frame mask follow from it and from `frame_dt` [s]. The
    defaults: every geom enabled, waypoints not perturbed (nominal = `waypoints`), scale 1.
    """
    path = traj.hold_after(gripper_path, frame_count)
    if geom_enabled is None:
        geom_enabled = jnp.ones(colliders.geom_count, bool)
    if nominal_waypoints is None:
        nominal_waypoints = waypoints
    if perturbed is None:
        perturbed = jnp.zeros(waypoints.shape[0], bool)
    return Scene(
        colliders=colliders,
        geom_enabled=geom_enabled,
        cloth=cloth,
        x0=x0,
        gripper_start=gripper_start,
        gripper_path=path,
        gripper_velocity=traj.velocities(gripper_start, path, frame_dt),
        frame_count=frame_count,
        frame_mask=traj.frame_mask(frame_count, path.shape[0]),
        waypoints=waypoints,
        nominal_waypoints=nominal_waypoints,
        perturbed=perturbed,
        speed=speed,
        camera=camera,
        variant=jnp.asarray(variant, jnp.int32),
        scale=jnp.ones((), jnp.float32) if scale is None else jnp.asarray(scale, jnp.float32),
    )


def stack(scenes) -> Scene:
    """Stacks scenes of one task along a new leading axis B."""
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *scenes)


def unstack(scenes: Scene, index: int) -> Scene:
    """Scene `index` of a stacked batch."""
    return jax.tree.map(lambda leaf: leaf[index], scenes)


def simulate(scene: Scene, *, config: xpbd.SolverConfig, frames: int | None = None, cloth: ClothModel | None = None):
    """Roll the scene out with the XPBD solver (pure; jit and vmap at the call site).

    Args:
      scene: one scene (vmap for a batch).
      config: static solver settings (use the task's ``solver_config``).
      frames: simulate only the first `frames` frames (static), default all T.
      cloth: a cloth to use instead of ``scene.cloth`` (e.g. one copy shared by a batch).

    Returns:
      (final ``ClothState``, ``Rollout`` with a leading axis of `frames`).
    """
    model = scene.cloth if cloth is None else cloth
    path = scene.gripper_path if frames is None else scene.gripper_path[:frames]
    state = xpbd.init_state(model, scene.gripper_start, x=scene.x0)
    return xpbd.rollout(model, scene.colliders, state, path, config=config)


def penetration_depth(colliders: Colliders, x: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """Deepest particle inside any geom [m] (0 when none is inside).

    Args:
      colliders: the rigid world.
      x: (..., P, 3) positions [m].
      mask: (P,) bool particles to count (default all).

    Returns:
      () depth [m].
    """
    phi = jax.vmap(lambda p: jnp.min(signed_distance(colliders, p)[0]))(x.reshape(-1, 3))
    phi = phi.reshape(x.shape[:-1])
    if mask is not None:
        phi = jnp.where(mask, phi, jnp.inf)
    return jnp.maximum(-jnp.min(phi), 0.0)


@struct.dataclass
class ContactSummary:
    """Contact figures of one rolled-out scene (the issue's acceptance measures).

    Attributes:
      frames: () int32 valid frames counted (in the trajectory, not blown up, not after a stop
        by the robot's force limit).
      contact_frames: () int32 of those, frames where some particle touches an enabled geom.
      contact_particle_frames: () int32 sum over frames of the particles in contact.
      force_sum: () sum over frames and particles of the contact normal force [N].
      total_force: (T,) summed normal force over particles per frame [N] (0 on masked frames).
      blown_up: () bool, the solver's health check failed in a frame of the trajectory.
      stopped: () bool, the grasp force passed ``SolverConfig.grasp_force_limit`` in a frame
        of the trajectory, which ended there (at ``stop_frame``, -1 if not). Frames simulated
        past the trajectory's end (the gripper held still) do not count for either.
      grasp_force_max: () largest grasp force ``|anchor_force|`` over the valid frames [N].
      penetration: () deepest particle inside a geom over the frames [m].
      stretch_max: () largest edge stretch L / L0 - 1 over the valid frames [-].
      stretch_mean: () mean over the valid frames of the mean edge stretch (compressed edges
        count as 0) [-].
    """

    frames: jax.Array
    contact_frames: jax.Array
    contact_particle_frames: jax.Array
    force_sum: jax.Array
    total_force: jax.Array
    blown_up: jax.Array
    stopped: jax.Array
    stop_frame: jax.Array
    grasp_force_max: jax.Array
    penetration: jax.Array
    stretch_max: jax.Array
    stretch_mean: jax.Array

    @property
    def contact_frame_fraction(self) -> jax.Array:
        return safe.safe_div(self.contact_frames.astype(jnp.float32), self.frames.astype(jnp.float32))

    @property
    def mean_contact_force(self) -> jax.Array:
        """Mean normal force per contact particle and frame [N]."""
        return safe.safe_div(self.force_sum, self.contact_particle_frames.astype(jnp.float32))


def _frame_figures(scene: Scene, contacts: xpbd.Contacts, valid_frame: jax.Array):
    """Per-frame (touching (P,), force (P,)) restricted to enabled geoms and valid frames."""
    enabled = scene.geom_enabled[jnp.clip(contacts.geom, 0, None)] & (contacts.geom >= 0)
    touching = contacts.touching & enabled & scene.cloth.mask & valid_frame & contacts.valid
    return touching, jnp.where(touching, contacts.force, 0.0)


def edge_stretch(model: ClothModel, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(largest, mean) stretch L / L0 - 1 of the cloth's edges at positions x (P, 3); a
    compressed edge counts as 0 in the mean."""
    cs = model.stretch
    i, j = cs.idx[:, 0], cs.idx[:, 1]
    stretch = safe.safe_norm(x[i] - x[j]) / jnp.where(cs.mask, cs.rest, 1.0) - 1.0
    stretch = jnp.where(cs.mask, stretch, 0.0)
    count = jnp.maximum(jnp.sum(cs.mask), 1)
    return jnp.max(stretch), jnp.sum(jnp.maximum(stretch, 0.0)) / count


def _events(scene: Scene, final: xpbd.ClothState, frames: int):
    """(blown_up, stopped, stop_frame) of the first `frames` frames of the trajectory only."""
    end = jnp.minimum(scene.frame_count, frames)
    blown = final.blown_up & (final.blowup_frame < end)
    stopped = final.stopped & (final.stop_frame < end)
    return blown, stopped, jnp.where(stopped, final.stop_frame, -1)


def contact_summary(scene: Scene, rollout: xpbd.Rollout, final_state: xpbd.ClothState) -> ContactSummary:
    """Contact figures of a rollout of `scene` (its first ``rollout.x.shape[0]`` frames)."""
    contacts = rollout.contacts
    frames = contacts.force.shape[0]
    valid = scene.frame_mask[:frames] & contacts.valid
    touching, force = jax.vmap(lambda c, v: _frame_figures(scene, c, v))(contacts, valid)
    depth = penetration_depth(scene.colliders, rollout.x, scene.cloth.mask)
    s_max, s_mean = jax.vmap(lambda x: edge_stretch(scene.cloth, x))(rollout.x)
    grasp = jnp.where(valid, safe.safe_norm(contacts.anchor_force), 0.0)
    blown, stopped, stop_frame = _events(scene, final_state, frames)
    return ContactSummary(
        frames=jnp.sum(valid).astype(jnp.int32),
        contact_frames=jnp.sum(jnp.any(touching, axis=1)).astype(jnp.int32),
        contact_particle_frames=jnp.sum(touching).astype(jnp.int32),
        force_sum=jnp.sum(force),
        total_force=jnp.sum(force, axis=1),
        blown_up=blown,
        stopped=stopped,
        stop_frame=stop_frame,
        grasp_force_max=jnp.max(grasp),
        penetration=depth,
        stretch_max=jnp.max(jnp.where(valid, s_max, 0.0)),
        stretch_mean=safe.safe_div(jnp.sum(jnp.where(valid, s_mean, 0.0)), jnp.sum(valid).astype(jnp.float32)),
    )


def simulate_summary(scene: Scene, *, config: xpbd.SolverConfig, frames: int | None = None,
                     cloth: ClothModel | None = None, observe=None, observe_stride: int = 1):
    """Simulates `scene` and returns only its contact figures (pure; jit and vmap at the call site).

    Frame by frame (``xpbd.step`` in a ``lax.scan``), reducing as it goes, so memory does not
    grow with T x P: the form for large batches on an accelerator.

    Args:
      observe: optional ``observe(x, contacts, frame) -> pytree`` called on frames 0, s, 2 s, ...
        (s = `observe_stride`) with the cloth positions (P, 3) and contacts after that frame:
        e.g. an observation's point counts, so that a statistics pass need not store or re-run
        the rollout. Frames are scanned in chunks of s (the trajectory padded with masked frames
        to a multiple of s), so `observe` runs once per chunk, not masked on every frame.
      observe_stride: s, static.

    Returns:
      the ``ContactSummary``; with `observe`, ``(summary, observed, observed_valid)``: the
      pytree stacked over the K = ceil(T / s) observed frames and (K,) bool, the frame is in
      the trajectory and the solver reported it valid.
    """
    model = scene.cloth if cloth is None else cloth
    path = scene.gripper_path if frames is None else scene.gripper_path[:frames]
    mask = scene.frame_mask[: path.shape[0]]
    t = path.shape[0]
    state = xpbd.init_state(model, scene.gripper_start, x=scene.x0)
    zero_i = jnp.zeros((), jnp.int32)

    def body(carry, inputs):
        state, contact_frames, particle_frames, force_sum, depth, s_max, s_sum, grasp_max = carry
        target, valid = inputs
        state, contacts = xpbd.step(model, scene.colliders, state, target, config=config)
        touching, force = _frame_figures(scene, contacts, valid)
        ok = valid & contacts.valid
        depth = jnp.maximum(depth, jnp.where(valid, penetration_depth(scene.colliders, state.x, model.mask), 0.0))
        frame_max, frame_mean = edge_stretch(model, state.x)
        carry = (state, contact_frames + jnp.any(touching).astype(jnp.int32),
                 particle_frames + jnp.sum(touching).astype(jnp.int32), force_sum + jnp.sum(force), depth,
                 jnp.maximum(s_max, jnp.where(ok, frame_max, 0.0)), s_sum + jnp.where(ok, frame_mean, 0.0),
                 jnp.maximum(grasp_max, jnp.where(ok, safe.safe_norm(contacts.anchor_force), 0.0)))
        return carry, (jnp.sum(force), ok), contacts

    zero = jnp.zeros(())
    init = (state, zero_i, zero_i, zero, zero, zero, zero, zero)
    if observe is None:
        carry, (total, valid) = jax.lax.scan(lambda c, i: body(c, i)[:2], init, (path, mask))
        observed = None
    else:
        stride = int(observe_stride)
        if stride < 1:
            raise ValueError(f"observe_stride must be >= 1, got {observe_stride}")
        chunks = -(-t // stride)
        pad = chunks * stride - t
        padded_path = jnp.concatenate([path, jnp.repeat(path[-1:], pad, axis=0)]).reshape(chunks, stride, 3)
        padded_mask = jnp.concatenate([mask, jnp.zeros((pad,), bool)]).reshape(chunks, stride)

        def chunk(carry, inputs):
            (c_path, c_mask), index = inputs
            carry, (first_total, first_ok), contacts = body(carry, (c_path[0], c_mask[0]))
            seen = observe(carry[0].x, contacts, index * stride)
            carry, (rest_total, rest_ok) = jax.lax.scan(lambda c, i: body(c, i)[:2], carry, (c_path[1:], c_mask[1:]))
            total = jnp.concatenate([first_total[None], rest_total])
            ok = jnp.concatenate([first_ok[None], rest_ok])
            return carry, ((total, ok), (seen, first_ok))

        carry, ((total, valid), observed) = jax.lax.scan(
            chunk, init, ((padded_path, padded_mask), jnp.arange(chunks, dtype=jnp.int32)))
        total, valid = total.reshape(-1)[:t], valid.reshape(-1)[:t]
    final, contact_frames, particle_frames, force_sum, depth, s_max, s_sum, grasp_max = carry
    blown, stopped, stop_frame = _events(scene, final, t)
    summary = ContactSummary(
        frames=jnp.sum(valid).astype(jnp.int32),
        contact_frames=contact_frames,
        contact_particle_frames=particle_frames,
        force_sum=force_sum,
        total_force=total,
        blown_up=blown,
        stopped=stopped,
        stop_frame=stop_frame,
        grasp_force_max=grasp_max,
        penetration=depth,
        stretch_max=s_max,
        stretch_mean=safe.safe_div(s_sum, jnp.sum(valid).astype(jnp.float32)),
    )
    return summary if observed is None else (summary, *observed)


def distances(colliders: Colliders, x: jax.Array) -> jax.Array:
    """(N, G) signed distance of N points (N, 3) to every geom [m] (jit it for repeated use)."""
    return jax.vmap(lambda p: signed_distance(colliders, p)[0])(x)


class SceneError(ValueError):
    """A scene the simulator or the renderer cannot handle, found at build time (host side)."""


#: Largest plausible extent of an enabled geom or of the cloth [m] (larger means millimetres).
MAX_SCENE_EXTENT_M = 10.0
#: Geom types a depth renderer built on ``mjx.ray`` misses silently (see the project notes).
MJX_RAY_UNSUPPORTED = (GeomType.CYLINDER,)


def check_scene(scene: Scene, *, geom_names=None, penetration_tolerance_m: float = 1e-3,
                distance_fn=distances) -> None:
    """Host-side validation of one scene; raises ``SceneError`` naming what is wrong.

    Checks: every array finite; cloth and enabled geoms within ``MAX_SCENE_EXTENT_M``; the cloth
    starts outside every enabled geom (deeper than `penetration_tolerance_m` is an error); frame
    count within T. `distance_fn` is ``distances`` or the caller's jitted copy of it.
    """
    names = list(geom_names) if geom_names is not None else [f"#{g}" for g in range(scene.colliders.geom_count)]
    for path, leaf in jax.tree_util.tree_leaves_with_path(scene):
        array = np.asarray(leaf)
        if array.dtype.kind == "f" and not np.all(np.isfinite(array)):
            raise SceneError(f"scene field {jax.tree_util.keystr(path)} is not finite")
    enabled = np.asarray(scene.geom_enabled)
    pos = np.asarray(scene.colliders.pos)[enabled]
    x0 = np.asarray(scene.x0)[np.asarray(scene.cloth.mask)]
    points = np.concatenate([pos, x0]) if len(pos) else x0
    extent = float(np.ptp(points, axis=0).max())
    if extent > MAX_SCENE_EXTENT_M:
        raise SceneError(
            f"scene spans {extent:.3g} m (limit {MAX_SCENE_EXTENT_M} m): it looks like millimetres"
        )
    count, frames = int(scene.frame_count), scene.max_frames
    if not 1 <= count <= frames:
        raise SceneError(f"frame_count {count} outside 1..{frames} (the task's max_frames)")
    phi = np.asarray(distance_fn(scene.colliders, jnp.asarray(x0)))
    phi = np.where(enabled[None], phi, np.inf)
    worst = np.unravel_index(np.argmin(phi), phi.shape)
    if -phi[worst] > penetration_tolerance_m:
        raise SceneError(
            f"cloth particle {int(worst[0])} starts {-phi[worst] * 1e3:.1f} mm inside geom "
            f"{names[int(worst[1])]} (tolerance {penetration_tolerance_m * 1e3:.1f} mm)"
        )


def check_renderable(scene: Scene, *, geom_names=None) -> None:
    """Raises ``SceneError`` if an enabled geom is a type ``mjx.ray`` cannot see (cylinders).

    Call it before rendering a scene's depth through ``mjx.ray``; a renderer built on the
    colliders' signed distances sees every type.
    """
    names = list(geom_names) if geom_names is not None else [f"#{g}" for g in range(scene.colliders.geom_count)]
    enabled = np.asarray(scene.geom_enabled)
    if enabled.ndim > 1:
        enabled = enabled.any(axis=0)
    types = np.asarray(scene.colliders.geom_type)
    bad = [names[g] for g in range(len(types)) if enabled[g] and types[g] in MJX_RAY_UNSUPPORTED]
    if bad:
        raise SceneError(
            f"geoms {bad} are cylinders, which mjx.ray misses silently: render this scene with the "
            "colliders' signed distances, or use a task config without cylinders"
        )


def camera_looking_at(look_at: jax.Array, direction, distance_m: float) -> Camera:
    """A camera `distance_m` from `look_at` along `direction` (3,), world z up in the image."""
    direction = jnp.asarray(direction, jnp.float32)
    direction = direction / jnp.linalg.norm(direction)
    return Camera(position=look_at + distance_m * direction, look_at=look_at,
                  up=jnp.asarray(UP, jnp.float32))


#: Where geoms a scene does not use are parked, far below everything [m].
PARK_POSITION = (0.0, 0.0, -100.0)


def solver_for_cloth(base: xpbd.SolverConfig, spacing_m: float, particle_count: int,
                     self_collision: bool) -> xpbd.SolverConfig:
    """`base` with self-collision set up for a cloth of this spacing and size (or off).

    The collision distance must exceed spacing / sqrt(2) (see ``SolverConfig``); pairs within
    a little more than two spacings at rest are neighbours in the sheet and never collide.
    The neighbour list budgets follow the search radius R in spacings: a sheet layer holds
    about pi (R / s)^2 particles within R and (R / s)^2 per grid cell, and a gown bunched at
    the elbow stacks several layers (the full-size gown, R / s = 1.75, reached 56 neighbours
    and 23 per cell with the old fixed budgets of 16), so ``NEIGHBOR_LAYERS`` and
    ``CELL_LAYERS`` layers are budgeted, at least 16 each, in multiples of 8. A particle reads
    the particles of the cells it reads, not all their ``cell_capacity`` slots: the pairs are
    found over a half shell (``neighbors.neighbor_pairs``: its own cell and 13 of its 26
    neighbours, each pair once), so as many as fill those 14 cells at the density of
    ``neighbor_capacity`` particles in a ball of radius R (``candidate_capacity`` =
    14 / (4 pi / 3) K, about 3.3 K), which a sheet's layers, at most sqrt(2) 9 (R / s)^2
    particles each in the 27-cell cube against pi (R / s)^2 in the ball, reach only past the
    neighbour budget. The solve runs over a list of ``PAIRS_PER_PARTICLE`` distinct pairs per
    particle (``pair_capacity``, in multiples of 1024), not over a neighbour table's P K slots.
    """
    if not self_collision:
        return dataclasses.replace(base, self_collision=False)
    table = 1 << int(np.ceil(np.log2(max(2 * particle_count, 64))))
    distance = SELF_COLLISION_SPACINGS * spacing_m
    ratio = (distance + base.self_collision_margin) / spacing_m
    budget = lambda count: int(8 * np.ceil(max(16.0, count) / 8))  # noqa: E731
    neighbor_capacity = budget(NEIGHBOR_LAYERS * np.pi * ratio**2)
    cell_capacity = budget(CELL_LAYERS * ratio**2)
    cells = 14  # a half shell of the 27 (neighbors.neighbor_pairs)
    candidates = budget(cells / (4.0 * np.pi / 3.0) * neighbor_capacity)
    return dataclasses.replace(
        base,
        self_collision=True,
        self_collision_distance=distance,
        self_collision_exclusion=SELF_COLLISION_EXCLUSION_SPACINGS * spacing_m,
        hash_table_size=table,
        neighbor_capacity=neighbor_capacity,
        cell_capacity=cell_capacity,
        candidate_capacity=candidates if candidates < cells * cell_capacity else None,
        pair_capacity=int(1024 * np.ceil(PAIRS_PER_PARTICLE * particle_count / 1024)),
    )


#: Self-collision distance and rest exclusion radius, in cloth spacings [-].
SELF_COLLISION_SPACINGS = 0.75
SELF_COLLISION_EXCLUSION_SPACINGS = 2.2
#: Sheet layers budgeted in a self-collision neighbourhood and in one grid cell [-].
NEIGHBOR_LAYERS = 6.5
CELL_LAYERS = 10.0
#: Distinct self-collision pairs budgeted per particle [-]. The full-size gown (4,638 particles,
#: neighbour table of 64) held at most 7,130 and 7,845 pairs (1.54 and 1.69 per particle) in the
#: first 400 frames of dressing scenes 13 (the one that snags longest) and 0; 3.5 leaves 2.1x of
#: that, and is 1/9 of the table's 148,000 pair slots (each pair sits in it twice). On the 2-core CPU a paper-sized
#: dressing frame took 1.85 s with the table, 0.58 s with 8,192 pairs and 0.78 s with 32,768.
PAIRS_PER_PARTICLE = 3.5
