"""Once-per-session scene batches of every task (their compilation dominates the test cost).

The 20 scenes of each task are two batches of ``BATCH`` (training keys, then validation keys),
so the second batch also shows that a new batch of one task does not compile again.
"""

import functools

import jax

from vhr_jax import tasks
from vhr_jax.tasks import scene as scene_lib

BATCH = 10
#: Scenes per task (the issue: 20 random scenes) and frames simulated per scene in CI.
SCENES = 2 * BATCH
FRAMES = 20
#: Signed distances of points to every geom, jitted once per world layout.
DISTANCES = jax.jit(scene_lib.distances)


@functools.cache
def batch_maker(task):
    """The jitted, vmapped scene builder of a task's smoke config (one compilation per task)."""
    config = tasks.smoke_config(task)
    return jax.jit(jax.vmap(tasks.scene_maker(task, tasks.Split.TRAIN, config)))


@functools.cache
def scene_batches(task):
    """Two batches of BATCH scenes: training keys, and validation keys stacked one by one."""
    maker = batch_maker(task)
    first = maker(tasks.scene_keys(task, tasks.Split.TRAIN, BATCH))
    made = maker(tasks.scene_keys(task, tasks.Split.VALIDATION, BATCH))
    second = scene_lib.stack([scene_lib.unstack(made, i) for i in range(BATCH)])
    return first, second


@functools.cache
def batch_simulator(task):
    """Jitted vmapped rollout of FRAMES frames with contact figures and penetration."""
    solver = tasks.smoke_config(task).solver_config

    def run(scene):
        final, rollout = scene_lib.simulate(scene, config=solver, frames=FRAMES)
        summary = scene_lib.contact_summary(scene, rollout, final)
        return final, rollout, summary, summary.penetration

    return jax.jit(jax.vmap(run))


@functools.cache
def simulated(task):
    """Rollouts of both batches (the second call must reuse the first compilation)."""
    simulator = batch_simulator(task)
    return tuple(simulator(batch) for batch in scene_batches(task))
