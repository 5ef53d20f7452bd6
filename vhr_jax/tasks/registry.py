"""The task registry: ``Task``, per-task configs and ``make_scene(key, task, split)``.

``make_scene`` is pure and traceable in `key` (no host work beyond cached, per-config garment
and grid building), so a batch comes from ``jax.vmap(lambda k: make_scene(k, task, split))``
and equals stacking scenes made one by one. Nothing here calls ``jax.jit``: callers do.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Callable

import jax

from vhr_jax.sim import xpbd
from vhr_jax.tasks import bathing, dish_washing, dressing, primitive_shapes
from vhr_jax.tasks.scene import Scene, solver_for_cloth
from vhr_jax.tasks.splits import Split, scene_keys


class Task(enum.IntEnum):
    """The VHR paper's four tasks."""

    DRESSING = 0
    BATHING = 1
    DISH_WASHING = 2
    PRIMITIVE_SHAPES = 3


_MODULES = {
    Task.DRESSING: dressing,
    Task.BATHING: bathing,
    Task.DISH_WASHING: dish_washing,
    Task.PRIMITIVE_SHAPES: primitive_shapes,
}

TaskConfig = (dressing.DressingConfig | bathing.BathingConfig | dish_washing.DishWashingConfig
              | primitive_shapes.PrimitiveShapesConfig)


def default_config(task: Task) -> TaskConfig:
    """The paper-sized configuration of a task (full-resolution cloth, 200 to 800 frames)."""
    return _MODULES[Task(task)].default()


def smoke_config(task: Task) -> TaskConfig:
    """A CPU-sized configuration of a task (coarse cloth, 20 substeps, same trajectories)."""
    return _MODULES[Task(task)].smoke()


def _check(task: Task, config) -> TaskConfig:
    if config is None:
        return default_config(task)
    expected = type(default_config(task))
    if not isinstance(config, expected):
        raise TypeError(f"task {Task(task).name} needs a {expected.__name__}, got {type(config).__name__}")
    return config


def make_scene(key: jax.Array, task: Task, split: Split, config: TaskConfig | None = None) -> Scene:
    """One randomised scene of `task` in `split` (same key, same scene, bit for bit).

    Args:
      key: PRNG key (``scene_keys`` gives a split's canonical keys).
      task: which task (static).
      split: which split (static): the test split draws held-out body variants / plate scales.
      config: the task's config (static; default ``default_config(task)``).

    Returns:
      The Scene.
    """
    task = Task(task)
    return _MODULES[task].make(key, Split(split), _check(task, config))


def scene_maker(task: Task, split: Split, config: TaskConfig | None = None) -> Callable[[jax.Array], Scene]:
    """``key -> Scene`` for one task, split and config (vmap and jit it at the call site)."""
    task = Task(task)
    config = _check(task, config)
    return lambda key: make_scene(key, task, split, config)


def solver_config(task: Task, config: TaskConfig | None = None) -> xpbd.SolverConfig:
    """The solver settings the task's scenes are built for (the press offsets depend on them)."""
    return _check(Task(task), config).solver_config


def scaled_config(config: TaskConfig, *, spacing_scale: float = 1.0, max_frames: int | None = None,
                  substeps: int | None = None, color_update: str | None = None,
                  kernel_layout: str | None = None, cuda_threads: int | None = None,
                  cuda_x0: str | None = None, cuda_contacts: bool | None = None) -> TaskConfig:
    """A task config with coarser or finer cloth, shorter trajectories and/or other substeps.

    Args:
      config: a task config.
      spacing_scale: multiplies the cloth's particle spacing (2 gives about a quarter of the
        particles).
      max_frames: squeeze every trajectory into at most this many frames (a faster gripper over
        the same paths; see ``TrajectoryConfig.compressed``).
      substeps: solver substeps per frame (the press offsets follow, see ``press_offset_m``).
      color_update: the solver's colour update (``xpbd.SolverConfig.color_update``).
      kernel_layout: the kernel sweep's particle layout (``xpbd.SolverConfig.kernel_layout``).
      cuda_threads, cuda_x0: the CUDA sweep's block size and where it reads x0
        (``xpbd.SolverConfig.cuda_threads``, ``cuda_x0``).
      cuda_contacts: the CUDA path's contacts kernel (``xpbd.SolverConfig.cuda_contacts``).

    Returns:
      The new config (validated).
    """
    solver = config.solver_config
    if substeps is not None:
        solver = dataclasses.replace(solver, substeps=substeps)
    if color_update is not None:
        solver = dataclasses.replace(solver, color_update=color_update)
    for name, value in (("kernel_layout", kernel_layout), ("cuda_threads", cuda_threads), ("cuda_x0", cuda_x0),
                        ("cuda_contacts", cuda_contacts)):
        if value is not None:
            solver = dataclasses.replace(solver, **{name: value})
    trajectory = config.trajectory if max_frames is None else config.trajectory.compressed(max_frames)
    if isinstance(config, dressing.DressingConfig):
        gown = dataclasses.replace(config.gown, spacing_m=config.gown.spacing_m * spacing_scale)
        cloth, _ = dressing.gown_cloth(gown, config.material, config.pose)
        solver = solver_for_cloth(solver, gown.spacing_m, cloth.particle_count, solver.self_collision)
        return dataclasses.replace(config, gown=gown, solver=solver, trajectory=trajectory)
    if isinstance(config, (bathing.BathingConfig, dish_washing.DishWashingConfig)):
        wipe = dataclasses.replace(config.wipe, spacing_m=config.wipe.spacing_m * spacing_scale)
        return dataclasses.replace(config, wipe=wipe, solver=solver, trajectory=trajectory)
    spacing = config.spacing_m * spacing_scale
    return dataclasses.replace(config, spacing_m=spacing, grasp_radius_m=max(config.grasp_radius_m, 1.2 * spacing),
                               solver=solver, trajectory=trajectory)


def cloth_model(task: Task, config: TaskConfig | None = None):
    """The task's ``ClothModel`` (the same in every scene of the config; share it across a batch)."""
    task = Task(task)
    config = _check(task, config)
    if task == Task.DRESSING:
        return dressing.gown_cloth(config.gown, config.material, config.pose, config.tether_slack)[0]
    if task in (Task.BATHING, Task.DISH_WASHING):
        return bathing.washcloth(config.wipe)
    return primitive_shapes.towel(config)[0]


def geom_names(task: Task) -> tuple[str, ...]:
    """Names of the task's geoms, in collider order."""
    return _MODULES[Task(task)].GEOM_NAMES


__all__ = ["Task", "Split", "TaskConfig", "default_config", "smoke_config", "scaled_config", "make_scene",
           "scene_maker", "scene_keys", "solver_config", "cloth_model", "geom_names"]
