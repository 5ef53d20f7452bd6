"""Tests of vhr_jax.tasks.scene: camera transform, host checks, contact summary."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vhr_jax import tasks
from vhr_jax.tasks import registry
from vhr_jax.tasks import scene as scene_lib

from task_batches import DISTANCES, scene_batches, simulated


def test_camera_transform_looks_at_its_target_with_world_up_up():
    camera = scene_lib.camera_looking_at(jnp.array([0.5, 0.0, 1.0]), (1.0, -1.0, 0.5), 1.5)
    t = np.asarray(camera.world_from_camera())
    rot = t[:3, :3]
    np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-6)
    assert np.linalg.det(rot) > 0
    np.testing.assert_allclose(t[:3, 3], camera.position, atol=1e-6)
    forward = rot[:, 2]
    to_target = np.asarray(camera.look_at - camera.position)
    np.testing.assert_allclose(forward, to_target / np.linalg.norm(to_target), atol=1e-6)
    assert rot[2, 1] < 0  # image down (+y) points down in the world
    np.testing.assert_allclose(np.linalg.norm(to_target), 1.5, rtol=1e-6)


def test_check_scene_names_a_penetrating_cloth_and_millimetres():
    scene = scene_lib.unstack(scene_batches(tasks.Task.BATHING)[0], 0)
    scene_lib.check_scene(scene, geom_names=tasks.geom_names(tasks.Task.BATHING), distance_fn=DISTANCES)
    hand = scene.colliders.pos[6]
    inside = scene.replace(x0=scene.x0.at[5].set(hand))
    with pytest.raises(scene_lib.SceneError, match="particle 5 starts .* inside geom hand"):
        scene_lib.check_scene(inside, geom_names=tasks.geom_names(tasks.Task.BATHING), distance_fn=DISTANCES)
    millimetres = scene.replace(x0=scene.x0 * 1000.0)
    with pytest.raises(scene_lib.SceneError, match="millimetres"):
        scene_lib.check_scene(millimetres, distance_fn=DISTANCES)
    bad = scene.replace(gripper_path=scene.gripper_path.at[3, 0].set(jnp.nan))
    with pytest.raises(scene_lib.SceneError, match="gripper_path"):
        scene_lib.check_scene(bad, distance_fn=DISTANCES)


def test_cylinders_are_refused_for_mjx_ray_rendering_only_when_present():
    scenes = scene_batches(tasks.Task.PRIMITIVE_SHAPES)[0]
    names = tasks.geom_names(tasks.Task.PRIMITIVE_SHAPES)
    types = np.asarray(scenes.colliders.geom_type)
    enabled = np.asarray(scenes.geom_enabled)
    with_cylinder = [i for i in range(len(enabled)) if (enabled[i] & (types == 5)).any()]
    without = [i for i in range(len(enabled)) if not (enabled[i] & (types == 5)).any()]
    assert with_cylinder and without
    with pytest.raises(scene_lib.SceneError, match="cylinder"):
        scene_lib.check_renderable(scene_lib.unstack(scenes, with_cylinder[0]), geom_names=names)
    scene_lib.check_renderable(scene_lib.unstack(scenes, without[0]), geom_names=names)
    scene_lib.check_renderable(scene_lib.unstack(scene_batches(tasks.Task.BATHING)[0], 0))


def test_primitive_scenes_enable_one_geom_per_used_slot_and_park_the_rest():
    scenes = scene_batches(tasks.Task.PRIMITIVE_SHAPES)[0]
    enabled = np.asarray(scenes.geom_enabled).reshape(len(scenes.variant), 3, 3)
    count = np.asarray(scenes.variant)
    assert set(count) <= {1, 2, 3} and len(set(count)) > 1
    np.testing.assert_array_equal(enabled.sum(axis=(1, 2)), count)
    assert np.all(enabled.sum(axis=2) <= 1)
    parked = np.asarray(scenes.colliders.pos)[~np.asarray(scenes.geom_enabled)]
    assert np.all(parked[:, 2] <= scene_lib.PARK_POSITION[2])


def test_contact_summary_counts_valid_frames_only():
    final, rollout, summary, _ = simulated(tasks.Task.DISH_WASHING)[0]
    assert np.all(np.asarray(summary.frames) == rollout.x.shape[1])
    assert np.all(np.asarray(summary.contact_frames) <= np.asarray(summary.frames))
    force = np.asarray(summary.total_force)
    assert np.all(force >= 0) and np.isfinite(np.asarray(summary.mean_contact_force)).all()


def test_the_streaming_summary_equals_the_rollout_summary():
    task = tasks.Task.DISH_WASHING
    scene = scene_lib.unstack(scene_batches(task)[0], 1)
    solver = tasks.smoke_config(task).solver_config
    streamed = jax.jit(lambda s: scene_lib.simulate_summary(s, config=solver, frames=20))(scene)
    final, rollout, summary, _ = simulated(task)[0]
    one = jax.tree.map(lambda a: a[1], summary)
    # One scene against a lane of a vmapped batch: float32 rounding differs a little.
    assert int(streamed.frames) == int(one.frames)
    for name in ("contact_frames", "contact_particle_frames"):
        assert abs(int(getattr(streamed, name)) - int(getattr(one, name))) <= 1
    np.testing.assert_allclose(streamed.force_sum, one.force_sum, rtol=1e-3)
    np.testing.assert_allclose(streamed.total_force, one.total_force, rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(streamed.penetration, one.penetration, atol=1e-7)
    np.testing.assert_allclose(streamed.stretch_max, one.stretch_max, rtol=1e-3, atol=1e-6)
    np.testing.assert_allclose(streamed.stretch_mean, one.stretch_mean, rtol=1e-3, atol=1e-7)
    np.testing.assert_allclose(streamed.grasp_force_max, one.grasp_force_max, rtol=1e-3)
    assert not bool(streamed.stopped) and int(streamed.stop_frame) == -1


def test_the_summary_of_a_force_limited_scene_ends_at_its_stop():
    """With the robot's force limit between two of a rollout's grasp forces, the summary counts
    the frames up to the first that passes it, and its largest grasp force is that frame's."""
    task = tasks.Task.DISH_WASHING
    scene = scene_lib.unstack(scene_batches(task)[0], 1)
    solver = tasks.smoke_config(task).solver_config
    frames = 20
    _, rollout = jax.jit(lambda s: scene_lib.simulate(s, config=solver, frames=frames))(scene)
    grasp = np.linalg.norm(np.asarray(rollout.contacts.anchor_force), axis=-1)
    # The first frame whose grasp force clearly exceeds every earlier one's; the limit halfway.
    first = next(k for k in range(3, frames) if grasp[k] > 1.05 * grasp[:k].max())
    limit = 0.5 * (grasp[first] + grasp[:first].max())
    limited = dataclasses.replace(solver, grasp_force_limit=float(limit))
    summary = jax.jit(lambda s: scene_lib.simulate_summary(s, config=limited, frames=frames))(scene)
    free = jax.jit(lambda s: scene_lib.simulate_summary(s, config=solver, frames=frames))(scene)
    assert bool(summary.stopped) and int(summary.stop_frame) == first
    assert int(summary.frames) == first + 1 < int(free.frames)
    np.testing.assert_allclose(summary.grasp_force_max, grasp[first], rtol=1e-4)
    np.testing.assert_allclose(free.grasp_force_max, grasp.max(), rtol=1e-4)
    np.testing.assert_allclose(summary.total_force[: first + 1], free.total_force[: first + 1], rtol=1e-5, atol=1e-6)
    assert not np.any(np.asarray(summary.total_force[first + 1:]))
    # A stop after the trajectory's end (there the gripper is held still) is not the trajectory's.
    short = scene.replace(frame_count=jnp.asarray(first, jnp.int32),
                          frame_mask=jnp.arange(scene.frame_mask.shape[0]) < first)
    after = jax.jit(lambda s: scene_lib.simulate_summary(s, config=limited, frames=frames))(short)
    assert not bool(after.stopped) and int(after.stop_frame) == -1 and int(after.frames) == first


def test_observing_inside_the_summary_pass_sees_the_rollouts_frames():
    """``simulate_summary(observe=...)`` hands `observe` frames 0, s, 2 s, ... of the same
    simulation as ``simulate``'s rollout (45 frames, s = 7: the last chunk padded), and the
    summary itself is unchanged by the chunked scan."""
    task = tasks.Task.DISH_WASHING
    scene = scene_lib.unstack(scene_batches(task)[0], 1)
    solver = tasks.smoke_config(task).solver_config
    stride, frames = 7, 45

    def observe(x, contacts, frame):
        return {"x": x, "force": contacts.force, "frame": frame}

    plain = jax.jit(lambda s: scene_lib.simulate_summary(s, config=solver, frames=frames))(scene)
    summary, seen, seen_valid = jax.jit(lambda s: scene_lib.simulate_summary(
        s, config=solver, frames=frames, observe=observe, observe_stride=stride))(scene)
    _, rollout = jax.jit(lambda s: scene_lib.simulate(s, config=solver, frames=frames))(scene)
    picked = np.arange(0, frames, stride)
    np.testing.assert_array_equal(np.asarray(seen["frame"]), picked)
    np.testing.assert_allclose(np.asarray(seen["x"]), np.asarray(rollout.x)[picked], atol=1e-6)
    np.testing.assert_allclose(np.asarray(seen["force"]), np.asarray(rollout.contacts.force)[picked], atol=1e-5)
    np.testing.assert_array_equal(np.asarray(seen_valid), np.asarray(rollout.contacts.valid)[picked])
    assert np.asarray(seen["force"]).sum() > 0  # the washcloth touches the plate in these frames
    for name in ("frames", "contact_frames", "contact_particle_frames"):
        assert int(getattr(summary, name)) == int(getattr(plain, name)), name
    for name in ("force_sum", "total_force", "penetration", "stretch_max", "stretch_mean"):
        np.testing.assert_allclose(getattr(summary, name), getattr(plain, name), rtol=1e-5, atol=1e-7, err_msg=name)
    with pytest.raises(ValueError, match="observe_stride"):
        scene_lib.simulate_summary(scene, config=solver, frames=frames, observe=observe, observe_stride=0)


def test_edge_stretch_equals_a_numpy_reference():
    cloth = registry.cloth_model(tasks.Task.BATHING, tasks.smoke_config(tasks.Task.BATHING))
    rng = np.random.default_rng(0)
    x = np.asarray(cloth.rest_positions) * rng.uniform(0.9, 1.2, (1, 3)) + rng.normal(0, 2e-3, cloth.rest_positions.shape)
    got_max, got_mean = scene_lib.edge_stretch(cloth, jnp.asarray(x, jnp.float32))
    idx, rest, mask = (np.asarray(a) for a in (cloth.stretch.idx, cloth.stretch.rest, cloth.stretch.mask))
    stretch = np.array([np.linalg.norm(x[i] - x[j]) / r - 1 for (i, j), r, m in zip(idx, rest, mask) if m])
    assert stretch.min() < 0 < stretch.max()  # both stretched and compressed edges
    np.testing.assert_allclose(float(got_max), stretch.max(), rtol=1e-4)
    np.testing.assert_allclose(float(got_mean), np.maximum(stretch, 0).mean(), rtol=1e-4)


def test_dish_washing_grasp_stays_on_the_upper_side_of_the_plate():
    """Every grasped particle, on every frame of the path, is at least the press level above the
    plate's upper surface (plate-local height over the revolved top profile, NumPy): a flat patch
    on a steep, thin well once reached through the wall and wiped the plate's underside."""
    from vhr_jax.tasks import dish_washing, garments

    task = tasks.Task.DISH_WASHING
    config = tasks.default_config(task)
    cloth = registry.cloth_model(task, config)
    level = float(dish_washing.press_level(cloth, config.wipe, config.solver))
    scenes = jax.jit(jax.vmap(tasks.scene_maker(task, tasks.Split.TEST, config)))(
        tasks.scene_keys(task, tasks.Split.TEST, 24))
    radii, heights = garments.plate_top_curves()
    offsets = np.asarray(cloth.grasp.offset)[np.asarray(cloth.grasp.mask)]
    worst = np.inf
    for i in range(24):
        plate, scale = int(scenes.variant[i]), float(scenes.scale[i])
        pos, rot = np.asarray(scenes.colliders.pos[i, 0]), np.asarray(scenes.colliders.rot[i, 0])
        frames = int(scenes.frame_count[i])
        grasped = np.asarray(scenes.gripper_path[i, :frames])[:, None, :] + offsets[None]
        local = (grasped - pos) @ rot
        r = np.minimum(np.hypot(local[..., 0], local[..., 1]), garments.PLATES[plate].radius_m * scale)
        top = np.interp(r / scale, radii[plate], heights[plate]) * scale
        worst = min(worst, float((local[..., 2] - top).min()))
    assert worst >= level - 1e-4, (worst, level)
