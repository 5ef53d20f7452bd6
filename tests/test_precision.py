"""Geometry in full float32 on every backend (``vhr_jax.safe.EXACT``).

A float32 dot, einsum or matmul with the default precision runs in TF32 on a recent NVIDIA GPU
(a 10-bit mantissa: 0.4 mm on a coordinate of 0.8 m), while the CPU computes it in full float32,
so CPU and GPU would build, simulate and observe different scenes. Every dot of a scene build,
a simulated frame and its observation must therefore ask for HIGHEST precision. The programs
are lowered for CUDA (no GPU needed): what a GPU would compile.
"""

import re

import jax
import pytest

from vhr_jax import tasks
from vhr_jax.sense import scene_view
from vhr_jax.sim import xpbd
from vhr_jax.tasks import registry


def _dots(task):
    """The dot_general ops of building one scene of `task`, one frame and its observation."""
    config = tasks.smoke_config(task)
    make = tasks.scene_maker(task, tasks.Split.TRAIN, config)
    cloth = registry.cloth_model(task, config)
    sense = scene_view.smoke_config()

    def one(key):
        scene = make(key)
        state = xpbd.init_state(cloth, scene.gripper_start, x=scene.x0)
        state, contacts = xpbd.step(cloth, scene.colliders, state, scene.gripper_path[0],
                                    config=config.solver_config)
        view = scene_view.view_scene(sense, scene, scene_view.task_meshes(task, scene))
        return scene_view.observe_frame(sense, scene.replace(cloth=cloth), view, state.x, contacts, 0)

    key = tasks.scene_keys(task, tasks.Split.TRAIN, 1)[0]
    text = jax.jit(one).trace(key).lower(lowering_platforms=("cuda",)).as_text()
    return re.findall(r"stablehlo\.dot_general[^\n]*", text)


@pytest.mark.parametrize("task", [tasks.Task.DISH_WASHING, tasks.Task.PRIMITIVE_SHAPES, tasks.Task.DRESSING],
                         ids=lambda t: t.name.lower())
def test_every_dot_of_scene_simulation_and_observation_is_full_float32(task):
    """Mesh plates (dish washing), boxes, cylinders and spheres (primitive shapes), the body's
    capsules and the gown (dressing): no dot of theirs may fall back to TF32."""
    dots = _dots(task)
    assert len(dots) >= 10  # the frames, the collider transforms, the camera rays
    loose = [d for d in dots if "precision = [HIGHEST, HIGHEST]" not in d]
    assert not loose, f"{len(loose)} of {len(dots)} dots without HIGHEST precision, e.g. {loose[0][:200]}"
