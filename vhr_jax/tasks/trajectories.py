"""Gripper trajectories: perturbed waypoints, constant-speed linear interpolation, surface following.

Shape glossary: W waypoints, T frames (static ``max_frames``), A grasped particles.

As in the VHR paper (Sec. V-A): the gripper moves by linear interpolation between waypoints,
each waypoint perturbed uniformly in [-5, 5] cm per axis, at a speed that varies between
trajectories, giving 200 to 800 frames. Two departures, both so the gripper never drives the
cloth into the body or object it works on (a real controller would not either):
``press_onto`` puts each frame's gripper point at a fixed height over the surface below it
(wiping tasks), and ``keep_clear`` lifts frames whose grasped particles would end inside a geom.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from vhr_jax import safe
from vhr_jax.sim.colliders import Colliders, closest_geom

#: The paper's waypoint perturbation: uniform in [-5, 5] cm per axis [m].
WAYPOINT_PERTURBATION_M = 0.05
#: Fixed-point steps of the surface projections (exact SDFs converge in one; unions in a few).
PROJECTION_STEPS = 4


def perturb(key: jax.Array, waypoints: jax.Array, max_offset_m: float = WAYPOINT_PERTURBATION_M,
            mask: jax.Array | None = None) -> jax.Array:
    """Waypoints moved by independent uniform offsets in [-max_offset, max_offset] per axis.

    Args:
      key: PRNG key.
      waypoints: (W, 3) nominal waypoints [m].
      max_offset_m: half width of the uniform perturbation [m].
      mask: (W,) bool, waypoints to perturb (default all).

    Returns:
      (W, 3) perturbed waypoints [m].
    """
    offset = jax.random.uniform(key, waypoints.shape, waypoints.dtype, -max_offset_m, max_offset_m)
    if mask is not None:
        offset = jnp.where(mask[:, None], offset, 0.0)
    return waypoints + offset


def polyline_length(waypoints: jax.Array) -> jax.Array:
    """() length of the polyline through (W, 3) waypoints [m]."""
    return jnp.sum(safe.safe_norm(waypoints[1:] - waypoints[:-1]))


def frame_count(key: jax.Array, length_m: jax.Array, speed_range_m_s: tuple[float, float],
                frame_range: tuple[int, int], frame_dt: float) -> tuple[jax.Array, jax.Array]:
    """Frames of a trajectory of `length_m` at a random speed, within `frame_range`.

    The speed is drawn uniformly from `speed_range_m_s`; the frame count that speed gives is
    clipped to `frame_range`, and the speed is then the one that covers the length in exactly
    that many frames.

    Returns:
      (frames () int32, speed () [m/s]).
    """
    speed = jax.random.uniform(key, (), minval=speed_range_m_s[0], maxval=speed_range_m_s[1])
    frames = jnp.clip(jnp.round(length_m / (speed * frame_dt)), frame_range[0], frame_range[1])
    frames = frames.astype(jnp.int32)
    return frames, length_m / (frames * frame_dt)


def interpolate(waypoints: jax.Array, frames: jax.Array, max_frames: int) -> jax.Array:
    """Constant-speed linear interpolation along the polyline, one point per frame end.

    Frame t (0-based) ends at arc length L * min(t + 1, frames) / frames, so frame
    ``frames - 1`` ends on the last waypoint and later (padding) frames stay there. Repeated
    waypoints (zero-length segments) are allowed.

    Args:
      waypoints: (W, 3) waypoints [m], W >= 2; the gripper starts at waypoints[0].
      frames: () int frames of the trajectory (traced is fine), 1 <= frames <= max_frames.
      max_frames: T, static.

    Returns:
      (T, 3) gripper point at the end of each frame [m].
    """
    seg = waypoints[1:] - waypoints[:-1]
    seg_len = safe.safe_norm(seg)
    cum = jnp.concatenate([jnp.zeros(1, seg_len.dtype), jnp.cumsum(seg_len)])
    total = cum[-1]
    t = jnp.arange(1, max_frames + 1, dtype=seg_len.dtype)
    s = total * jnp.minimum(t, frames) / frames
    k = jnp.clip(jnp.searchsorted(cum, s, side="right") - 1, 0, seg.shape[0] - 1)
    u = jnp.clip(safe.safe_div(s - cum[k], seg_len[k]), 0.0, 1.0)
    return waypoints[k] + u[:, None] * seg[k]


def velocities(start: jax.Array, path: jax.Array, frame_dt: float) -> jax.Array:
    """(T, 3) mean velocity over each frame [m/s] of a path (T, 3) starting at `start` (3,)."""
    previous = jnp.concatenate([start[None], path[:-1]], axis=0)
    return (path - previous) / frame_dt


def smooth(path: jax.Array, frames: jax.Array, half_window: int) -> jax.Array:
    """(T, 3) moving average over frames t - k .. t + k, clipped to the trajectory's frames.

    Rounds the corners that surface following leaves where a path passes from one geom to the
    next (a few millimetres), so the gripper never jumps within one frame.
    """
    t = jnp.arange(path.shape[0])
    offsets = jnp.arange(-half_window, half_window + 1)
    idx = jnp.clip(t[:, None] + offsets[None], 0, frames - 1)
    return jnp.mean(path[idx], axis=1)


def hold_after(path: jax.Array, frames: jax.Array) -> jax.Array:
    """(T, 3) path with every frame from `frames` on exactly at frame ``frames - 1``'s point."""
    return jnp.where(frame_mask(frames, path.shape[0])[:, None], path, path[frames - 1])


def frame_mask(frames: jax.Array, max_frames: int) -> jax.Array:
    """(T,) bool, t < frames."""
    return jnp.arange(max_frames) < frames


def project_to_level(colliders: Colliders, x: jax.Array, level_m: jax.Array,
                     steps: int = PROJECTION_STEPS) -> tuple[jax.Array, jax.Array]:
    """Moves a point along the surface normal onto the level set phi = `level_m` of the world.

    Args:
      colliders: the rigid world (its closest geom per point).
      x: (3,) start point [m].
      level_m: () target signed distance [m].

    Returns:
      (point (3,) [m], outward normal there (3,)).
    """
    def step(_, carry):
        p, _ = carry
        phi, normal, _ = closest_geom(colliders, p)
        return p - (phi - level_m) * normal, normal

    return jax.lax.fori_loop(0, steps, step, (x, jnp.zeros_like(x)))


def press_onto(colliders: Colliders, guide: jax.Array, level_m: jax.Array, probe_m: float,
               up: jax.Array, always: jax.Array | None = None) -> jax.Array:
    """Gripper points that follow the surface under a guide path at height `level_m`.

    A guide point is replaced by the point at signed distance `level_m` reached from `probe_m`
    above it along `up` where `always` is set, or where it is closer to the surface than
    `level_m` (or inside); other guide points (an approach from above, a stretch in the air)
    are kept.

    Args:
      colliders: the rigid world.
      guide: (T, 3) guide path [m] (e.g. the interpolated waypoints on a limb's axis).
      level_m: () signed distance of the gripper point from the surface [m].
      probe_m: height above the guide point the projection starts from [m].
      up: (3,) unit direction of "above".
      always: (T,) bool frames that follow the surface wherever the guide is (default none).

    Returns:
      (T, 3) gripper path [m].
    """
    if always is None:
        always = jnp.zeros(guide.shape[0], bool)

    def one(p, force):
        phi, _, _ = closest_geom(colliders, p)
        pressed, _ = project_to_level(colliders, p + probe_m * up, level_m)
        return jnp.where(force | (phi < level_m), pressed, p)

    return jax.vmap(one)(guide, always)


def keep_clear(colliders: Colliders, path: jax.Array, offsets: jax.Array, anchor_mask: jax.Array,
               clearance_m: float, steps: int = PROJECTION_STEPS) -> jax.Array:
    """Shifts each gripper point so that every grasped particle is at least `clearance_m` out.

    A grasped particle is rigidly attached (``gripper + offset``); inside a geom it would fight
    the contact constraint with an unbounded force. Each step moves the gripper along the normal
    of its worst grasped particle by that particle's deficit.

    Args:
      colliders: the rigid world.
      path: (T, 3) gripper points [m].
      offsets: (A, 3) grasp offsets [m]. anchor_mask: (A,) bool real anchors.
      clearance_m: smallest signed distance allowed for a grasped particle [m].

    Returns:
      (T, 3) gripper points [m].
    """
    def one(g):
        def step(_, g):
            phi, normal, _ = jax.vmap(lambda o: closest_geom(colliders, g + o))(offsets)
            phi = jnp.where(anchor_mask, phi, jnp.inf)
            worst = jnp.argmin(phi)
            deficit = jnp.maximum(clearance_m - phi[worst], 0.0)
            return g + deficit * normal[worst]

        return jax.lax.fori_loop(0, steps, step, g)

    return jax.vmap(one)(path)


@dataclasses.dataclass(frozen=True)
class TrajectoryConfig:
    """How a task's trajectories are timed (static).

    Attributes:
      frame_range: (min, max) frames of one trajectory (the paper: 200 to 800).
      max_frames: T, the padded length of every trajectory of the task (>= frame_range[1]).
      speed_range_m_s: the gripper speed is drawn uniformly from this range [m/s].
      perturbation_m: half width of the uniform waypoint perturbation per axis [m].
    """

    frame_range: tuple[int, int] = (200, 800)
    max_frames: int = 800
    speed_range_m_s: tuple[float, float] = (0.06, 0.2)
    perturbation_m: float = WAYPOINT_PERTURBATION_M

    def __post_init__(self):
        errors = []
        lo, hi = self.frame_range
        if not 1 <= lo <= hi <= self.max_frames:
            errors.append(f"need 1 <= frame_range[0] <= frame_range[1] <= max_frames, got {self.frame_range}, {self.max_frames}")
        vlo, vhi = self.speed_range_m_s
        if not 0 < vlo <= vhi <= 5.0:
            errors.append(f"speed_range_m_s must satisfy 0 < low <= high <= 5 m/s, got {self.speed_range_m_s}")
        if not 0 <= self.perturbation_m <= 0.2:
            errors.append(f"perturbation_m must be in [0, 0.2] m, got {self.perturbation_m}")
        if errors:
            raise ValueError("invalid TrajectoryConfig: " + "; ".join(errors))

    def compressed(self, max_frames: int) -> "TrajectoryConfig":
        """The same paths squeezed into at most `max_frames` frames (faster gripper; CPU runs)."""
        hi = min(self.frame_range[1], max_frames)
        factor = self.frame_range[1] / hi
        lo = max(1, int(round(self.frame_range[0] / factor)))
        speeds = (self.speed_range_m_s[0] * factor, self.speed_range_m_s[1] * factor)
        return dataclasses.replace(self, frame_range=(lo, hi), max_frames=hi, speed_range_m_s=speeds)


def press_offset_m(press_force_n: float, grasped_mass_kg: float, substep_s: float) -> float:
    """How far inside the contact level the gripper must hold the grasp to press with a force [m].

    A grasped particle is pinned by a rigid anchor; held `delta` inside the contact level, the
    contact constraint pushes it back out every substep, with multiplier delta * m, i.e. force
    m * delta / h^2. So a total press force F over grasped mass M needs delta = F h^2 / M.
    (This ties the offset to the substep length h: a scene is built for its solver config.)
    """
    return press_force_n * substep_s**2 / grasped_mass_kg


def arc_fraction(frames: jax.Array, max_frames: int) -> jax.Array:
    """(T,) fraction of the polyline's length covered at the end of each frame [-]."""
    t = jnp.arange(1, max_frames + 1, dtype=jnp.float32)
    return jnp.minimum(t, frames) / frames
