"""Tests of vhr_jax.viz (matplotlib comes with the test extra)."""

import sys

import jax
import matplotlib  # noqa: F401  (the test extra installs it; viz imports it lazily)
import numpy as np
import pytest

from vhr_jax import tasks, viz
from vhr_jax.sim.colliders import GeomType



@pytest.mark.parametrize("geom_type", [GeomType.SPHERE, GeomType.ELLIPSOID, GeomType.CAPSULE, GeomType.CYLINDER,
                                       GeomType.BOX, GeomType.MESH])
def test_geom_meshes_are_placed_and_sized(geom_type):
    size = np.array([0.05, 0.1, 0.02])
    mesh = viz.geom_mesh(geom_type, size, np.array([1.0, 2.0, 3.0]), np.eye(3), plate=1, scale=1.1)
    extent = mesh.bounds[1] - mesh.bounds[0]
    assert np.all(extent > 0) and np.all(extent < 0.4)
    np.testing.assert_allclose(mesh.bounds.mean(axis=0)[:2], [1.0, 2.0], atol=0.02)


def test_draw_scene_at_three_frames(tmp_path):
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent / "tasks"))
    from task_batches import scene_batches, simulated

    from vhr_jax.tasks import scene as scene_lib

    task = tasks.Task.DISH_WASHING
    scene = scene_lib.unstack(scene_batches(task)[0], 0)
    rollout = jax.tree.map(lambda a: a[0], simulated(task)[0][1])
    out = tmp_path / "dish.png"
    viz.save_scene_figure(str(out), scene, np.asarray(rollout.x), frames=[0, 10, 19],
                          force=np.asarray(rollout.contacts.force), title="dish washing")
    assert out.stat().st_size > 10_000
    fig = viz.draw_scene(scene)
    assert len(fig.axes) == 1
