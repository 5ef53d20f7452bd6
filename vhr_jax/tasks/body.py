"""Parametric human (torso, neck, head, right upper arm, forearm, hand) as geoms, in a static pose.

Our stand-in for the VHR paper's 100 SMPL-X bodies. The person stands facing +x with z up, the
torso centred on the z axis, the right arm on the -y side. Segment lengths and girths are drawn
from adult ranges, roughly the 5th percentile of women to the 95th percentile of men in ANSUR II
(Gordon et al. 2014, "2012 Anthropometric Survey of U.S. Army Personnel"); a shared size factor
and a shared girth factor correlate them, so tall bodies tend to have long arms and heavy bodies
thick arms.

Body variants are indexed: ``body_shape(variant)`` is a fixed function of the index, so a split
that draws variants from a disjoint index range sees body shapes no other split saw.

Geoms, in order (``GEOM_NAMES``): torso ellipsoid, shoulder girdle capsule (acromion to
acromion), neck capsule, head sphere, upper arm capsule (shoulder joint to elbow), forearm
capsule (elbow to wrist, one radius between the forearm's and the wrist's), hand capsule (wrist
to fingertip, its girth the hand's: ``hand_radius``).

Why the hand is a capsule: the cloth collides through its particles only, so a cloth edge (1.5 cm
in the paper-sized gown) can straddle any rim sharper than itself. A hand box (and, less often, an
ellipsoid, whose rim radius is thickness^2 / (2 breadth), about 0.5 cm) hooked the sleeve that way:
edges cut through the hand's rim and stretched to 2-3x their length, the grasp force rose past
the robot's 15 N limit in 14 of 50 training trajectories, and the cloth was pulled into the
forearm. A real sleeve passes a hand whose loop is as long as the hand's girth; the capsule has
that girth and no rim (RESULTS.md, "The hand").
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from vhr_jax import safe
from vhr_jax.safe import EXACT
from vhr_jax.sim.colliders import Colliders, GeomType

#: Seed of the body variant table (each variant's key is fold_in(PRNGKey(BODY_SEED), index)).
BODY_SEED = 20_220_301

#: (low, high) of each dimension [m]; girths are given as radii, circumference / (2 pi).
#: After ANSUR II (Gordon et al. 2014): acromial height, biacromial breadth, chest depth and
#: breadth, acromion-radiale (upper arm), radiale-stylion (forearm), hand length and breadth,
#: relaxed upper arm, forearm-and-wrist mean, neck and head circumferences. Torso length
#: (shoulder joint to iliac crest) and hand thickness are not ANSUR measures; their ranges are
#: set to match.
LENGTH_RANGES_M = {
    "acromial_height": (1.22, 1.53),
    "biacromial_breadth": (0.335, 0.445),
    "chest_breadth": (0.26, 0.36),
    "torso_length": (0.45, 0.58),
    "upper_arm_length": (0.29, 0.39),
    "forearm_length": (0.22, 0.29),
    "hand_length": (0.165, 0.21),
    "hand_breadth": (0.074, 0.097),
}
GIRTH_RANGES_M = {
    "chest_depth": (0.21, 0.30),
    "upper_arm_radius": (0.038, 0.059),
    "forearm_radius": (0.029, 0.041),
    "hand_thickness": (0.024, 0.034),
    "shoulder_radius": (0.050, 0.065),
    "neck_radius": (0.048, 0.067),
    "head_radius": (0.084, 0.097),
}
#: Weight of the shared factor in each dimension (the rest is the dimension's own draw) [-].
SHARED_FACTOR_WEIGHT = 0.75
#: Shoulder joint below the acromion [m].
SHOULDER_JOINT_DROP_M = 0.035
#: Neck centre and head centre above the shoulder joint [m]; neck capsule half length [m].
NECK_CENTRE_M = 0.09
NECK_HALF_LENGTH_M = 0.05
HEAD_CENTRE_M = 0.24
#: Top of the torso ellipsoid above the shoulder joint [m].
TORSO_TOP_M = 0.06

GEOM_NAMES = ("torso", "shoulders", "neck", "head", "upper_arm", "forearm", "hand")
GEOM_TYPES = (GeomType.ELLIPSOID, GeomType.CAPSULE, GeomType.CAPSULE, GeomType.SPHERE,
              GeomType.CAPSULE, GeomType.CAPSULE, GeomType.CAPSULE)
#: Index of each geom in ``GEOM_NAMES``.
TORSO, SHOULDERS, NECK, HEAD, UPPER_ARM, FOREARM, HAND = range(len(GEOM_NAMES))


@struct.dataclass
class BodyShape:
    """One body's dimensions [m], each a () array (see ``LENGTH_RANGES_M``, ``GIRTH_RANGES_M``)."""

    acromial_height: jax.Array
    biacromial_breadth: jax.Array
    chest_breadth: jax.Array
    torso_length: jax.Array
    upper_arm_length: jax.Array
    forearm_length: jax.Array
    hand_length: jax.Array
    hand_breadth: jax.Array
    chest_depth: jax.Array
    upper_arm_radius: jax.Array
    forearm_radius: jax.Array
    hand_thickness: jax.Array
    shoulder_radius: jax.Array
    neck_radius: jax.Array
    head_radius: jax.Array


def sample_body(key: jax.Array) -> BodyShape:
    """A random adult body shape (traceable)."""
    k_size, k_girth, k_len, k_gir = jax.random.split(key, 4)
    size = jax.random.uniform(k_size)
    girth = jax.random.uniform(k_girth)
    own_len = jax.random.uniform(k_len, (len(LENGTH_RANGES_M),))
    own_gir = jax.random.uniform(k_gir, (len(GIRTH_RANGES_M),))
    w = SHARED_FACTOR_WEIGHT
    values = {}
    for i, (name, (lo, hi)) in enumerate(LENGTH_RANGES_M.items()):
        values[name] = lo + (hi - lo) * (w * size + (1 - w) * own_len[i])
    for i, (name, (lo, hi)) in enumerate(GIRTH_RANGES_M.items()):
        values[name] = lo + (hi - lo) * (w * girth + (1 - w) * own_gir[i])
    return BodyShape(**values)


def body_shape(variant: jax.Array) -> BodyShape:
    """Body variant number `variant` (a fixed table; traceable in `variant`)."""
    return sample_body(jax.random.fold_in(jax.random.PRNGKey(BODY_SEED), variant))


def mean_body() -> BodyShape:
    """The body at the middle of every range (used to lay out garments)."""
    mid = {n: jnp.asarray(0.5 * (lo + hi), jnp.float32) for n, (lo, hi) in {**LENGTH_RANGES_M, **GIRTH_RANGES_M}.items()}
    return BodyShape(**mid)


@dataclasses.dataclass(frozen=True)
class ArmPose:
    """Static nominal arm pose [deg] and the per-scene jitter around it.

    Yaw turns a segment from +x (forward) toward -y (outward for the right arm); pitch lifts it
    above the horizontal.

    Attributes:
      upper_arm_yaw_deg, upper_arm_pitch_deg: shoulder joint to elbow.
      forearm_yaw_deg, forearm_pitch_deg: elbow to wrist (the hand continues the forearm).
      jitter_deg: each angle is moved uniformly within +- this per scene.
    """

    upper_arm_yaw_deg: float
    upper_arm_pitch_deg: float
    forearm_yaw_deg: float
    forearm_pitch_deg: float
    jitter_deg: float = 5.0

    def __post_init__(self):
        for name in ("upper_arm_pitch_deg", "forearm_pitch_deg"):
            if not -90.0 < getattr(self, name) < 90.0:
                raise ValueError(f"ArmPose.{name} must be in (-90, 90) deg, got {getattr(self, name)}")
        if not 0.0 <= self.jitter_deg <= 20.0:
            raise ValueError(f"ArmPose.jitter_deg must be in [0, 20] deg, got {self.jitter_deg}")


def _direction(yaw, pitch):
    return jnp.stack([jnp.cos(pitch) * jnp.cos(yaw), -jnp.cos(pitch) * jnp.sin(yaw), jnp.sin(pitch)])


def _frame_from_axes(x_axis, z_axis):
    """(3, 3) rotation with local x close to `x_axis` and local z exactly `z_axis` (columns)."""
    z = safe.safe_normalize(z_axis)
    x = safe.safe_normalize(x_axis - jnp.dot(x_axis, z, precision=EXACT) * z)
    y = jnp.cross(z, x)
    return jnp.stack([x, y, z], axis=-1)


def segment_directions(pose: ArmPose, key: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Unit directions (3,) of the upper arm and the forearm, jittered if `key` is given."""
    angles = jnp.deg2rad(jnp.array([pose.upper_arm_yaw_deg, pose.upper_arm_pitch_deg,
                                    pose.forearm_yaw_deg, pose.forearm_pitch_deg], jnp.float32))
    if key is not None:
        angles = angles + jnp.deg2rad(pose.jitter_deg) * jax.random.uniform(key, (4,), minval=-1.0, maxval=1.0)
    return _direction(angles[0], angles[1]), _direction(angles[2], angles[3])


@struct.dataclass
class Joints:
    """Landmarks of the right arm [m], each (3,): the paper's waypoints."""

    shoulder: jax.Array
    elbow: jax.Array
    wrist: jax.Array
    fingertip: jax.Array


def arm_joints(shape: BodyShape, upper_dir: jax.Array, fore_dir: jax.Array) -> Joints:
    """Shoulder joint, elbow, wrist and fingertip positions of the right arm [m]."""
    shoulder = jnp.stack([jnp.zeros(()), -(0.5 * shape.biacromial_breadth - shape.shoulder_radius),
                          shape.acromial_height - SHOULDER_JOINT_DROP_M])
    elbow = shoulder + shape.upper_arm_length * upper_dir
    wrist = elbow + shape.forearm_length * fore_dir
    fingertip = wrist + shape.hand_length * fore_dir
    return Joints(shoulder=shoulder, elbow=elbow, wrist=wrist, fingertip=fingertip)


def hand_radius(shape: BodyShape) -> jax.Array:
    """() radius of the hand capsule [m]: the girth of a hand of the shape's breadth and thickness
    (a rounded slab, 2 (b - t) + pi t) over 2 pi; 2.8-3.7 cm over the ranges, 17.5-23.3 cm of
    girth, about ANSUR II's hand circumference)."""
    b, t = shape.hand_breadth, shape.hand_thickness
    return (2.0 * (b - t) + jnp.pi * t) / (2.0 * jnp.pi)


def body_colliders(shape: BodyShape, upper_dir: jax.Array, fore_dir: jax.Array,
                   friction: float) -> tuple[Colliders, Joints]:
    """The body's geoms (order ``GEOM_NAMES``) and its arm landmarks.

    Args:
      shape: body dimensions.
      upper_dir, fore_dir: (3,) unit directions of the upper arm and the forearm.
      friction: skin-cloth Coulomb friction coefficient [-].

    Returns:
      (Colliders with G = 7 geoms, Joints).
    """
    j = arm_joints(shape, upper_dir, fore_dir)
    z_s = j.shoulder[2]
    ex, ey, ez = jnp.eye(3)
    zero = jnp.zeros(())
    half_torso = 0.5 * shape.torso_length
    torso_pos = jnp.stack([zero, zero, z_s + TORSO_TOP_M - half_torso])
    shoulders_pos = jnp.stack([zero, zero, z_s])
    neck_pos = jnp.stack([zero, zero, z_s + NECK_CENTRE_M])
    head_pos = jnp.stack([zero, zero, z_s + HEAD_CENTRE_M])
    upper_pos = 0.5 * (j.shoulder + j.elbow)
    fore_pos = 0.5 * (j.elbow + j.wrist)
    hand_pos = 0.5 * (j.wrist + j.fingertip)
    hand_r = hand_radius(shape)
    eye = jnp.eye(3)
    rot = jnp.stack([
        eye,
        _frame_from_axes(ex, ey),          # shoulder girdle along y
        eye,
        eye,
        _frame_from_axes(ez, upper_dir),   # capsules along their local z
        _frame_from_axes(ez, fore_dir),
        _frame_from_axes(ez, fore_dir),    # the hand continues the forearm
    ])
    size = jnp.stack([
        jnp.stack([0.5 * shape.chest_depth, 0.5 * shape.chest_breadth, half_torso]),
        jnp.stack([shape.shoulder_radius, 0.5 * shape.biacromial_breadth - shape.shoulder_radius, zero]),
        jnp.stack([shape.neck_radius, jnp.asarray(NECK_HALF_LENGTH_M), zero]),
        jnp.stack([shape.head_radius, zero, zero]),
        jnp.stack([shape.upper_arm_radius, 0.5 * shape.upper_arm_length, zero]),
        jnp.stack([shape.forearm_radius, 0.5 * shape.forearm_length, zero]),
        jnp.stack([hand_r, 0.5 * shape.hand_length - hand_r, zero]),
    ])
    pos = jnp.stack([torso_pos, shoulders_pos, neck_pos, head_pos, upper_pos, fore_pos, hand_pos])
    colliders = Colliders(
        geom_type=tuple(int(t) for t in GEOM_TYPES),
        mesh_id=(-1,) * len(GEOM_TYPES),
        pos=pos.astype(jnp.float32),
        rot=rot.astype(jnp.float32),
        size=size.astype(jnp.float32),
        friction=jnp.full(len(GEOM_TYPES), friction, jnp.float32),
    )
    return colliders, j


def variant_range(held_out: bool, train_variants: int, test_variants: int) -> tuple[int, int]:
    """[start, stop) of the body variant indices a split draws from.

    Training and validation share [0, train_variants); the test split draws from the held-out
    [train_variants, train_variants + test_variants).
    """
    if held_out:
        return train_variants, train_variants + test_variants
    return 0, train_variants


def sample_variant(key: jax.Array, held_out: bool, train_variants: int, test_variants: int) -> jax.Array:
    """() int32 body variant drawn uniformly from the split's range (see ``variant_range``)."""
    lo, hi = variant_range(held_out, train_variants, test_variants)
    return jax.random.randint(key, (), lo, hi).astype(jnp.int32)


#: The arm's geoms (what a wipe along the arm follows).
ARM_GEOMS = (UPPER_ARM, FOREARM, HAND)


def subset(colliders: Colliders, geoms) -> Colliders:
    """The colliders of the given geom indices only (static selection)."""
    idx = np.asarray(geoms)
    return Colliders(geom_type=tuple(int(t) for t in np.asarray(colliders.geom_type)[idx]),
                     mesh_id=tuple(int(m) for m in np.asarray(colliders.mesh_id)[idx]),
                     pos=colliders.pos[idx], rot=colliders.rot[idx], size=colliders.size[idx],
                     friction=colliders.friction[idx], meshes=colliders.meshes)
