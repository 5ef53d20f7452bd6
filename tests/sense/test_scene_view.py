"""Tests of the scene glue: a bathing scene's frame to observation and labels."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vhr_jax import tasks
from vhr_jax.sense import scene_view
from vhr_jax.sense.observation import PointKind
from vhr_jax.tasks import scene as scene_lib

TASK = tasks.Task.BATHING
#: Frames simulated: the washcloth presses on the arm from about frame 40 of scene 0.
FRAMES = 48
#: The geom disabled in the second view (bathing's forearm, seen by the camera).
HIDDEN_GEOM = tasks.geom_names(TASK).index("forearm")


@pytest.fixture(scope="module")
def frame_run():
    config = tasks.smoke_config(TASK)
    sense = scene_view.smoke_config()
    key = tasks.scene_keys(TASK, tasks.Split.TRAIN, 1)[0]
    scene = jax.jit(tasks.scene_maker(TASK, tasks.Split.TRAIN, config))(key)
    _, rollout = jax.jit(lambda s: scene_lib.simulate(s, config=config.solver_config, frames=FRAMES))(scene)

    @jax.jit
    def run(scene, x, contacts):
        view = scene_view.view_scene(sense, scene, scene_view.task_meshes(TASK, scene))
        return view, scene_view.observe_frame(sense, scene, view, x, contacts, FRAMES - 1)

    contacts = jax.tree.map(lambda leaf: leaf[FRAMES - 1], rollout.contacts)
    x = rollout.x[FRAMES - 1]
    hidden = scene.replace(geom_enabled=scene.geom_enabled.at[HIDDEN_GEOM].set(False))
    return sense, scene, hidden, run(scene, x, contacts), run(hidden, x, contacts)


def _object_distance(scene, obs):
    """|phi| of each observed object point to its nearest enabled geom [m]."""
    points = np.asarray(obs.points)[np.asarray(obs.is_kind(PointKind.OBJECT))]
    phi = np.asarray(jax.jit(scene_lib.distances)(scene.colliders, jnp.asarray(points)))
    phi = np.where(np.asarray(scene.geom_enabled)[None], np.abs(phi), np.inf)
    return points, phi.min(axis=1), phi.argmin(axis=1)


def test_object_points_lie_on_enabled_geoms(frame_run):
    sense, scene, hidden, (view, (obs, info, _)), (hidden_view, (hidden_obs, _, _)) = frame_run
    assert int(info.object_kept) > 0 and int(np.asarray(obs.is_kind(PointKind.CLOTH)).sum()) > 0
    assert not bool(obs.overflow)
    for s, o in ((scene, obs), (hidden, hidden_obs)):
        points, distance, _ = _object_distance(s, o)
        assert len(points) > 0
        assert distance.max() < sense.voxel_size_m, distance.max()
    # The disabled geom is not rendered: visible before, absent after (not even occluding).
    assert np.any(np.asarray(view.object_image.geom) == HIDDEN_GEOM)
    assert not np.any(np.asarray(hidden_view.object_image.geom) == HIDDEN_GEOM)
    assert int(hidden_view.objects.count) < int(view.objects.count)


def test_labels_conserve_force(frame_run):
    _, _, _, (_, (obs, _, labels)), _ = frame_run
    force = np.asarray(labels.force, np.float64)
    total = float(labels.total_force)
    assert total > 0 and force.sum() > 0
    assert bool(labels.valid)
    np.testing.assert_allclose(force.sum() + float(labels.unassigned_force), total, rtol=1e-4)
    # Force only on observed object points.
    assert np.all(force[~np.asarray(obs.is_kind(PointKind.OBJECT))] == 0)


def test_plate_triangles_first_built_inside_a_trace_serve_a_second_trace():
    """The cached plate bank must hold concrete arrays, not the tracer of the first jit that built it."""
    scene_view.plate_triangles.cache_clear()

    def total(scale):
        return jnp.sum(scene_view.plate_triangles().triangles) * scale

    first = jax.jit(total)(1.0)
    second = jax.jit(lambda s: total(s) + 0.0)(1.0)
    assert np.isfinite(float(first)) and float(first) == float(second)
