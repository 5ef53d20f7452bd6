"""Train / validation / test splits: disjoint scene seeds, held-out bodies and plate scales.

A scene's key is ``fold_in(fold_in(fold_in(PRNGKey(seed), task), split), index)``, so the three
splits never share a key. The test split also draws from parameter ranges the other two never
see: body variants past the training table, plate scales outside the training interval.
"""

from __future__ import annotations

import enum

import jax
import jax.numpy as jnp


class Split(enum.IntEnum):
    """Dataset split."""

    TRAIN = 0
    VALIDATION = 1
    TEST = 2


#: The paper's trajectory counts per split (primitive shapes: 1800 / 200 / 90).
PAPER_TRAJECTORIES = {Split.TRAIN: 600, Split.VALIDATION: 60, Split.TEST: 30}
PAPER_PRIMITIVE_TRAJECTORIES = {Split.TRAIN: 1800, Split.VALIDATION: 200, Split.TEST: 90}


def scene_keys(task: int, split: Split, count: int, seed: int = 0) -> jax.Array:
    """(count, 2) keys of scenes 0..count-1 of a task's split (disjoint across splits)."""
    base = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), int(task)), int(split))
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(count))


def held_out(split: Split) -> bool:
    """The split whose body variants and plate scales no other split sees."""
    return Split(split) == Split.TEST
