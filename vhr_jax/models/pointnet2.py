"""PointNet++ with multi-scale grouping for per-point outputs (Qi et al. 2017), in Flax Linen.

The segmentation variant the VHR authors used (``pointnet2_sem_seg_msg``): four
set-abstraction levels (farthest point sampling, ball query at two radii, a shared
mini-PointNet per radius with max pooling), four feature-propagation levels (inverse squared
distance interpolation from the 3 nearest coarse points, skip features, a shared MLP) and a
per-point head. Inputs: positions made zero-mean over the valid points (translation
invariance), concatenated with the per-point features of
:func:`vhr_jax.models.common.point_inputs`; the level-0 features include those centred
positions, as in the reference layout. Shape glossary: N points, S_l centroids of level l,
K_s neighbours of scale s, C channels.

Padding: every level carries a mask. Padded points are never sampled, never grouped and
never interpolated from, so they do not influence valid outputs; a cloud with fewer valid
points than a level's S_l fills the first slots with its points and marks the rest invalid
(RELIABILITY row 4). With 0 valid points every output is 0 and finite (row 1).

Departures from Qi et al. 2017, marked where they are made:

- Farthest point sampling starts at the valid point farthest from the valid points' mean
  (the reference starts at a random point), so the sample, and with it the model, is
  permutation equivariant and deterministic. Coarser levels take prefixes of the finest
  level's FPS order, which is exactly FPS of the level above started at its first point
  (the first m picks of FPS are the FPS of any superset that they prefix): one FPS per
  frame, not one per level.
- Ball query returns the K nearest points within the radius (like
  ``scipy.spatial.cKDTree.query(k, distance_upper_bound)``), not the first K in index order,
  which depends on the point order. One top-K per level serves every scale: the K_s nearest
  within r_s are the first K_s of the max-K nearest within max r, filtered by r_s.
- Grouped features are max-pooled with padded slots set to 0, not filled with copies of the
  first neighbour: the MLP ends in a ReLU, so both give the same maximum.
- The first layer of each grouped MLP acts on ``[f_j, x_j - c]``; it is applied to the N
  source points (``W_f f_j + W_x x_j``) before grouping and ``W_x c`` is subtracted after,
  the same function with S_l K / N_l times fewer multiply-adds for that layer.

Farthest point sampling is sequential (pick k depends on picks 1..k-1); it is made fast by
a ``lax.fori_loop`` that carries only the running minimum squared distance of every point to
the picked set: each step is one fused O(N) update and one argmax, O(N S) in all with O(N)
memory, no N x S distance matrix and no Python loop; batched frames share every step, and
the nested levels above run it once per frame (1,024 sequential picks instead of 1,360).
On the CPU the argmax is two plain reductions (twice as fast there); 1,024 picks from 2,629
points took about 12 ms on a shared 2-core CPU. On an accelerator the cost per pick is the
loop's overhead, which ``PointNet2Config.fps_unroll`` amortises.

Static (recompiles): :class:`PointNet2Config` and N. Dynamic: parameters and observations.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from vhr_jax import safe
from vhr_jax.models import common
from vhr_jax.models import fps_kernel
from vhr_jax.models.common import MLP, Model, Target
from vhr_jax.sense.observation import Observation

#: Added to squared distances before inverting them in interpolation [m^2] (the reference's
#: 1e-8): a coarse point 0.1 mm away already dominates its two companions.
INTERPOLATION_EPS = 1e-8

#: Nearest coarse points used by feature propagation (Qi et al. 2017).
INTERPOLATION_NEIGHBOURS = 3


@dataclasses.dataclass(frozen=True)
class SetAbstractionLevel:
    """One multi-scale-grouping set-abstraction level.

    Attributes:
      point_count: S, centroids (capped at the level below's count).
      radii: ball radius per scale [m].
      sample_counts: K, neighbours per scale.
      mlp_widths: shared-MLP widths per scale.
    """

    point_count: int
    radii: tuple[float, ...]
    sample_counts: tuple[int, ...]
    mlp_widths: tuple[tuple[int, ...], ...]

    def __post_init__(self):
        common.check_positive("point_count", self.point_count)
        scales = len(self.radii)
        if scales == 0 or len(self.sample_counts) != scales or len(self.mlp_widths) != scales:
            raise ValueError(
                f"a level needs one sample count and one MLP per radius, got {scales} radii, "
                f"{len(self.sample_counts)} sample counts, {len(self.mlp_widths)} MLPs"
            )
        for r in self.radii:
            common.check_positive("radius", r)
        for k in self.sample_counts:
            common.check_positive("sample_count", k)
        for widths in self.mlp_widths:
            if not widths or min(widths) < 1:
                raise ValueError(f"MLP widths must be non-empty and positive, got {widths}")

    @property
    def out_channels(self) -> int:
        return sum(w[-1] for w in self.mlp_widths)


#: The ``pointnet2_sem_seg_msg`` levels (Qi et al. 2017; the VHR authors' fork).
MSG_LEVELS = (
    SetAbstractionLevel(1024, (0.05, 0.1), (16, 32), ((16, 16, 32), (32, 32, 64))),
    SetAbstractionLevel(256, (0.1, 0.2), (16, 32), ((64, 64, 128), (64, 96, 128))),
    SetAbstractionLevel(64, (0.2, 0.4), (16, 32), ((128, 196, 256), (128, 196, 256))),
    SetAbstractionLevel(16, (0.4, 0.8), (16, 32), ((256, 256, 512), (256, 384, 512))),
)

#: Feature-propagation widths, coarsest level first.
MSG_PROPAGATION = ((256, 256), (256, 256), (256, 128), (128, 128, 128))


@dataclasses.dataclass(frozen=True)
class PointNet2Config:
    """Static PointNet++ settings (hashable; a change recompiles).

    Attributes:
      target: ``Target.FORCE`` or ``Target.CONTACT``.
      levels: set-abstraction levels, finest first; point counts must not increase.
      propagation_widths: one MLP per level, coarsest first (the finest gets no skip
        features, as in the reference).
      head_width: hidden width of the per-point head.
      fps_unroll: unroll factor of the FPS loop (a speed knob; same result).
      fps_method: ``"loop"`` or ``"kernel"`` (one Pallas program per cloud; same result).
      gripper_offset: force models also see each point's offset from the gripper point
        (``common.point_inputs``; not in the paper, off by default).
    """

    target: Target = Target.FORCE
    levels: tuple[SetAbstractionLevel, ...] = MSG_LEVELS
    propagation_widths: tuple[tuple[int, ...], ...] = MSG_PROPAGATION
    head_width: int = 128
    fps_unroll: int = 1
    fps_method: str = "loop"
    gripper_offset: bool = False

    def __post_init__(self):
        object.__setattr__(self, "target", Target(self.target))
        if not self.levels:
            raise ValueError("PointNet2Config needs at least one set-abstraction level")
        if len(self.propagation_widths) != len(self.levels):
            raise ValueError(
                f"need one propagation MLP per level: {len(self.levels)} levels, "
                f"{len(self.propagation_widths)} propagation MLPs"
            )
        counts = [lv.point_count for lv in self.levels]
        if any(b > a for a, b in zip(counts, counts[1:])):
            raise ValueError(f"level point counts must not increase (nested FPS), got {counts}")
        for widths in self.propagation_widths:
            if not widths or min(widths) < 1:
                raise ValueError(f"propagation widths must be non-empty and positive, got {widths}")
        common.check_positive("head_width", self.head_width)
        common.check_positive("fps_unroll", self.fps_unroll)
        if self.fps_method not in ("loop", "kernel"):
            raise ValueError(f"fps_method must be 'loop' or 'kernel', got {self.fps_method!r}")

    def level_sizes(self, point_count: int) -> tuple[int, ...]:
        """S_l of every level for observations of capacity N."""
        sizes, prev = [], point_count
        for lv in self.levels:
            prev = min(lv.point_count, prev)
            sizes.append(prev)
        return tuple(sizes)


def _squared_distances(a: jax.Array, b: jax.Array) -> jax.Array:
    """(A, B) squared distances [m^2] between a (A, 3) and b (B, 3), by differences (exact sign)."""
    d = a[:, None, :] - b[None, :, :]
    return jnp.sum(d * d, axis=-1)


def _first_argmax(x: jax.Array, index: jax.Array) -> jax.Array:
    """Index of the first maximum of a vector, int32.

    The same as ``jnp.argmax``; on CPU as a max and a min over an equality mask, which XLA's
    CPU backend runs about twice as fast as its variadic argmax reduction (measured inside
    the FPS loop at N = 2,629: 16 ms against 40 ms per 1,024 picks).
    """

    def two_reductions(x):
        return jnp.min(jnp.where(x == jnp.max(x), index, x.shape[0])).astype(jnp.int32)

    def argmax(x):
        return jnp.argmax(x).astype(jnp.int32)

    return jax.lax.platform_dependent(x, cpu=two_reductions, default=argmax)


def farthest_point_sampling(
    points: jax.Array, mask: jax.Array, count: int, *, start=None, unroll: int = 1, method: str = "loop"
) -> tuple[jax.Array, jax.Array]:
    """Farthest point sampling of the valid points (see the module docstring for the speed).

    Start rule: ``start`` if given (a valid point's index), else the valid point farthest
    from the valid points' mean (ties to the lowest index), which does not depend on the
    point order. Each later pick is the unpicked valid point with the largest distance to the
    picked set (ties to the lowest index); picked points are never picked again, even when
    other points coincide with them. Positions pass through ``stop_gradient``.

    Args:
      points: (N, 3) positions [m].
      mask: (N,) bool valid points.
      count: k, picks (static).
      start: optional index of the first pick.
      unroll: ``fori_loop`` unroll factor (static).
      method: ``"loop"`` (a ``lax.fori_loop`` of XLA ops) or ``"kernel"`` (one Pallas program
        per cloud, :mod:`vhr_jax.models.fps_kernel`; the same picks).

    Returns:
      idx: (k,) int32 picked indices; slots past the number of valid points n repeat the
        first pick (so gathers stay in range).
      valid: (k,) bool, ``arange(k) < n``.
    """
    n = points.shape[0]
    mask = jnp.asarray(mask, bool)
    valid_count = jnp.sum(mask, dtype=jnp.int32)
    valid = jnp.arange(count) < valid_count
    if n == 0:
        return jnp.zeros((count,), jnp.int32), valid
    x = jnp.where(mask[:, None], jax.lax.stop_gradient(points), 0.0).T  # (3, N): one pass per axis
    if start is None:
        mean = safe.safe_div(jnp.sum(x, axis=1), valid_count.astype(x.dtype))
        d0 = jnp.sum((x - mean[:, None]) ** 2, axis=0)
        first = jnp.argmax(jnp.where(mask, d0, -1.0)).astype(jnp.int32)
    else:
        first = jnp.asarray(start, jnp.int32)
    if method == "kernel":
        idx = fps_kernel.sample(x, mask, first, count)
        return jnp.where(valid, idx, idx[0]), valid
    if method != "loop":
        raise ValueError(f"FPS method must be 'loop' or 'kernel', got {method!r}")
    min_d = jnp.where(mask, jnp.inf, -jnp.inf).astype(x.dtype)  # -inf: picked or invalid
    point_index = jnp.arange(n, dtype=jnp.int32)

    def body(i, carry):
        min_d, idx, current = carry
        idx = idx.at[i].set(current)
        d = jnp.sum((x - x[:, current][:, None]) ** 2, axis=0)
        min_d = jnp.where(point_index == current, -jnp.inf, jnp.minimum(min_d, d))
        return min_d, idx, _first_argmax(min_d, point_index)

    carry = (min_d, jnp.zeros((count,), jnp.int32), first)
    _, idx, _ = jax.lax.fori_loop(0, count, body, carry, unroll=unroll)
    return jnp.where(valid, idx, idx[0]), valid


def _nearest_within(points, mask, centres, centre_mask, radius, count):
    """The ``count`` nearest valid points within ``radius`` of each centre, nearest first.

    Returns idx (S, count) int32 (N where empty) and d2 (S, count) [m^2] (inf where empty).
    """
    n = points.shape[0]
    x = jax.lax.stop_gradient(points)
    d2 = _squared_distances(jax.lax.stop_gradient(centres), x)
    inside = mask[None, :] & centre_mask[:, None] & (d2 <= radius * radius)
    key = jnp.where(inside, d2, jnp.inf)
    if n < count:
        key = jnp.concatenate([key, jnp.full((key.shape[0], count - n), jnp.inf, key.dtype)], axis=1)
    neg, idx = jax.lax.top_k(-key, count)
    found = jnp.isfinite(neg)
    return jnp.where(found, idx, n).astype(jnp.int32), jnp.where(found, -neg, jnp.inf)


def ball_query(
    points: jax.Array, mask: jax.Array, centres: jax.Array, radius, count: int, centre_mask=None
) -> tuple[jax.Array, jax.Array]:
    """The ``count`` nearest valid points within ``radius`` (inclusive) of each centre.

    Same result as ``cKDTree(points[mask]).query(centres, count, distance_upper_bound=radius)``
    mapped back to indices (up to ties and the boundary): nearest first, empty slots hold N.
    Positions pass through ``stop_gradient``.

    Args:
      points: (N, 3) [m]. mask: (N,) bool. centres: (S, 3) [m]. radius: [m]. count: K (static).
      centre_mask: optional (S,) bool; invalid centres get no neighbours.

    Returns:
      idx: (S, K) int32 neighbour indices, N in empty slots. valid: (S, K) bool.
    """
    centre_mask = jnp.ones(centres.shape[:1], bool) if centre_mask is None else centre_mask
    idx, _ = _nearest_within(points, jnp.asarray(mask, bool), centres, centre_mask, radius, count)
    return idx, idx < points.shape[0]


def interpolate(
    dst: jax.Array, src: jax.Array, src_mask: jax.Array, src_features: jax.Array
) -> jax.Array:
    """Inverse squared distance interpolation from the 3 nearest valid source points (Qi et al. 2017).

    Args:
      dst: (M, 3) query positions [m]. src: (S, 3) [m]. src_mask: (S,) bool.
      src_features: (S, C).

    Returns:
      (M, C) interpolated features; 0 where no source point is valid.
    """
    s = src.shape[0]
    k = INTERPOLATION_NEIGHBOURS
    key = jnp.where(src_mask[None, :], _squared_distances(jax.lax.stop_gradient(dst), jax.lax.stop_gradient(src)), jnp.inf)
    if s < k:
        key = jnp.concatenate([key, jnp.full((key.shape[0], k - s), jnp.inf, key.dtype)], axis=1)
    neg, idx = jax.lax.top_k(-key, k)
    found = jnp.isfinite(neg)
    idx = jnp.where(found, idx, 0)
    d = dst[:, None, :] - src[idx]  # differentiable distances of the chosen neighbours
    w = jnp.where(found, 1.0 / (jnp.sum(d * d, axis=-1) + INTERPOLATION_EPS), 0.0)
    w = safe.safe_div(w, jnp.sum(w, axis=-1, keepdims=True))
    return jnp.sum(w[..., None] * src_features[idx], axis=1)


class GroupedPointNet(nn.Module):
    """The shared mini-PointNet of one scale: MLP on [f_j, x_j - c] of each group, max-pooled.

    The first layer is applied before grouping (module docstring); its kernel has the shape
    of the concatenated layer, (C + 3, width), xavier-normal like the authors' Conv2d.
    """

    widths: Sequence[int]

    @nn.compact
    def __call__(self, xyz, features, centres, idx, valid):
        """xyz (N, 3), features (N, C), centres (S, 3), idx / valid (S, K) -> (S, widths[-1])."""
        init = nn.initializers.xavier_normal()
        c_in = features.shape[-1]
        kernel = self.param("first_kernel", init, (c_in + 3, self.widths[0]))
        bias = self.param("first_bias", nn.initializers.zeros, (self.widths[0],))
        per_point = features @ kernel[:c_in] + xyz @ kernel[c_in:] + bias  # (N, width)
        per_centre = centres @ kernel[c_in:]
        safe_idx = jnp.minimum(idx, xyz.shape[0] - 1)
        h = nn.relu(per_point[safe_idx] - per_centre[:, None, :])  # (S, K, width)
        if len(self.widths) > 1:
            h = MLP(tuple(self.widths[1:]), activate_final=True, kernel_init=init, name="mlp")(h)
        return jnp.max(jnp.where(valid[..., None], h, 0.0), axis=1)  # h >= 0: 0 == absent


class SetAbstraction(nn.Module):
    """One multi-scale-grouping level: group around the given centroids at every radius."""

    level: SetAbstractionLevel

    @nn.compact
    def __call__(self, xyz, features, mask, centre_idx, centre_valid):
        """Returns the centroids (S, 3) and their features (S, sum of the scales' widths)."""
        lv = self.level
        centres = xyz[centre_idx]
        k_max = max(lv.sample_counts)
        with jax.named_scope("ball_query"):
            idx, d2 = _nearest_within(xyz, mask, centres, centre_valid, max(lv.radii), k_max)
        outs = []
        for s, (radius, k, widths) in enumerate(zip(lv.radii, lv.sample_counts, lv.mlp_widths)):
            valid = d2[:, :k] <= radius * radius  # first k of the k_max nearest (module docstring)
            outs.append(GroupedPointNet(widths, name=f"scale_{s}")(xyz, features, centres, idx[:, :k], valid))
        out = jnp.concatenate(outs, axis=-1)
        return centres, jnp.where(centre_valid[:, None], out, 0.0)


class FeaturePropagation(nn.Module):
    """Interpolate coarse features onto finer points, concatenate skip features, shared MLP."""

    widths: Sequence[int]

    @nn.compact
    def __call__(self, dst, dst_mask, skip, src, src_mask, src_features):
        with jax.named_scope("interpolate"):
            x = interpolate(dst, src, src_mask, src_features)
        if skip is not None:
            x = jnp.concatenate([skip, x], axis=-1)
        x = MLP(tuple(self.widths), activate_final=True, name="mlp")(x)
        return jnp.where(dst_mask[:, None], x, 0.0)


class PointNet2(nn.Module):
    """(centred xyz (N, 3), features (N, F), mask (N,)) -> (N,) per-point output."""

    config: PointNet2Config

    @nn.compact
    def __call__(self, xyz, features, mask):
        c = self.config
        sizes = c.level_sizes(xyz.shape[0])
        with jax.named_scope("farthest_point_sampling"):
            order, order_valid = farthest_point_sampling(xyz, mask, sizes[0], unroll=c.fps_unroll,
                                                          method=c.fps_method)
        xyzs, feats, masks = [xyz], [jnp.concatenate([xyz, features], axis=-1)], [mask]
        for l, (level, size) in enumerate(zip(c.levels, sizes)):
            if l == 0:
                idx, valid = order, order_valid
            else:  # nested FPS: the previous level's centroids are in FPS order
                idx, valid = jnp.arange(size, dtype=jnp.int32), masks[-1][:size]
            new_xyz, new_feat = SetAbstraction(level, name=f"sa_{l}")(xyzs[-1], feats[-1], masks[-1], idx, valid)
            xyzs.append(new_xyz)
            feats.append(new_feat)
            masks.append(valid)
        x = feats[-1]
        top = len(c.levels)
        for j, widths in enumerate(c.propagation_widths):
            lvl = top - 1 - j
            skip = feats[lvl] if lvl > 0 else None
            x = FeaturePropagation(widths, name=f"fp_{j}")(xyzs[lvl], masks[lvl], skip, xyzs[lvl + 1], masks[lvl + 1], x)
        return MLP((c.head_width, 1), name="head")(x)[:, 0]


def make_pointnet2(config: PointNet2Config = PointNet2Config()) -> Model:
    """PointNet++ MSG as a :class:`~vhr_jax.models.common.Model` (``init`` / ``apply``)."""
    network = PointNet2(config)

    def prepare(obs: Observation):
        common.check_single_frame(obs, "pointnet2")
        inputs = common.point_inputs(obs, config.target, config.gripper_offset)
        return inputs, common.centre(inputs.points, inputs.mask)

    def init(key: jax.Array, example: Observation) -> common.Params:
        inputs, xyz = prepare(example)
        return network.init(key, xyz, inputs.features, inputs.mask)["params"]

    def apply(params: common.Params, obs: Observation) -> common.Prediction:
        inputs, xyz = prepare(obs)
        out = network.apply({"params": params}, xyz, inputs.features, inputs.mask)
        return common.make_prediction(out, inputs, obs.overflow)

    return Model(name="pointnet2", config=config, init=init, apply=apply)
