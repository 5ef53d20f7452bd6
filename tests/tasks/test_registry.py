"""Tests of every task through the registry: 20 random scenes build and simulate, reproducibly,
under one compilation; trajectories keep their frame counts and perturbation bounds; splits."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vhr_jax import tasks
from vhr_jax.tasks import body as body_lib
from vhr_jax.tasks import dish_washing
from vhr_jax.tasks import scene as scene_lib

from task_batches import DISTANCES, BATCH, FRAMES, SCENES, batch_maker, batch_simulator, scene_batches, simulated

#: No particle may end a frame deeper than this inside a geom [m] (contact distance is 5 mm).
PENETRATION_TOLERANCE_M = 2e-3
#: Fastest particle allowed in the first frames: free fall over them plus the gripper [m/s].
MAX_SPEED_M_S = 15.0
#: Surface following may round a corner (wrist, elbow) by up to ~2 cm within one frame [m/s].
MAX_CORNER_SPEED_M_S = 1.2


def test_twenty_scenes_build_valid_and_simulate_without_nan_or_penetration(task):
    names = tasks.geom_names(task)
    touched = 0
    for scenes, (final, rollout, summary, depth) in zip(scene_batches(task), simulated(task)):
        assert scenes.x0.shape[0] == BATCH and len(names) == scenes.colliders.geom_count
        for i in range(BATCH):
            scene_lib.check_scene(scene_lib.unstack(scenes, i), geom_names=names, distance_fn=DISTANCES)
        assert rollout.x.shape[:2] == (BATCH, FRAMES)
        assert bool(jnp.all(jnp.isfinite(rollout.x))) and bool(jnp.all(jnp.isfinite(rollout.contacts.force)))
        assert not bool(jnp.any(final.blown_up)), np.flatnonzero(np.asarray(final.blown_up))
        assert float(jnp.max(depth)) < PENETRATION_TOLERANCE_M, np.asarray(depth)
        assert float(jnp.max(rollout.max_speed)) < MAX_SPEED_M_S
        touched += int(jnp.sum(summary.contact_frames > 0))
    if task != tasks.Task.PRIMITIVE_SHAPES:  # the towel starts in the air before the objects
        # The cloth reaches the object within the first frames in most scenes.
        assert touched >= SCENES // 2


def test_a_batch_of_scenes_compiles_once(task):
    simulated(task)  # two batches built and simulated, the second stacked from single scenes
    assert batch_maker(task)._cache_size() == 1
    assert batch_simulator(task)._cache_size() == 1


def test_same_key_same_scene_bit_for_bit_wherever_it_sits_in_a_batch(task):
    keys = tasks.scene_keys(task, tasks.Split.TRAIN, BATCH)
    batch = scene_batches(task)[0]
    order = np.roll(np.arange(BATCH), 3)
    shuffled = batch_maker(task)(keys[order])
    for a, b in zip(jax.tree.leaves(batch), jax.tree.leaves(shuffled)):
        assert np.array_equal(np.asarray(a)[order], np.asarray(b))
    assert not jnp.array_equal(batch.gripper_path[0], batch.gripper_path[1])


def test_trajectories_respect_frame_counts_and_perturbation_bounds(task):
    config = tasks.smoke_config(task)
    scenes = scene_lib.stack([scene_lib.unstack(b, i) for b in scene_batches(task) for i in range(BATCH)])
    lo, hi = config.trajectory.frame_range
    frames = np.asarray(scenes.frame_count)
    assert frames.min() >= lo and frames.max() <= hi <= scenes.max_frames
    assert len(np.unique(frames)) > 1 and len(np.unique(np.asarray(scenes.speed))) == SCENES
    mask = np.asarray(scenes.frame_mask)
    np.testing.assert_array_equal(mask.sum(axis=1), frames)
    path, velocity = np.asarray(scenes.gripper_path), np.asarray(scenes.gripper_velocity)
    dt = config.solver_config.frame_dt
    for i, n in enumerate(frames):
        assert np.all(path[i, n:] == path[i, n - 1]) and np.all(velocity[i, n:] == 0)
        start = np.asarray(scenes.gripper_start[i])
        np.testing.assert_allclose(start + np.cumsum(velocity[i], 0) * dt, path[i], atol=2e-4)
    moved = np.abs(np.asarray(scenes.waypoints - scenes.nominal_waypoints))
    perturbed = np.asarray(scenes.perturbed)
    if perturbed.any():
        assert moved[perturbed].max() <= config.trajectory.perturbation_m + 1e-6
        assert moved[perturbed].max() > 0.5 * config.trajectory.perturbation_m
    assert np.all(moved[~perturbed] == 0) or task in (tasks.Task.BATHING,)
    # The gripper never jumps: no frame moves more than a few times the mean speed.
    fastest = np.linalg.norm(velocity, axis=-1).max(axis=1)
    assert np.all(fastest < 6 * np.asarray(scenes.speed) + MAX_CORNER_SPEED_M_S)


def test_the_cloth_is_the_same_in_every_scene_of_a_task(task):
    cloth = scene_batches(task)[0].cloth
    for leaf in jax.tree.leaves(cloth):
        assert jnp.all(leaf == leaf[:1])


def test_default_configs_have_paper_sized_cloth_and_trajectories():
    from vhr_jax.tasks import bathing, dressing, primitive_shapes

    for task in tasks.Task:
        assert tasks.default_config(task).trajectory.frame_range == (200, 800)
    config = tasks.default_config(tasks.Task.DRESSING)
    gown, _ = dressing.gown_cloth(config.gown, config.material)
    # The paper sees about 2,400 gown points after its 1.56 cm voxel filter.
    assert 3000 <= int(gown.mask.sum()) <= 5000
    assert config.solver_config.self_collision
    # An 11 cm washcloth at 1 cm: 144 particles, about Table 1's 76-79 points once voxel filtered.
    assert 100 <= int(bathing.washcloth(tasks.default_config(tasks.Task.BATHING).wipe).mask.sum()) <= 600
    towel, _ = primitive_shapes.towel(tasks.default_config(tasks.Task.PRIMITIVE_SHAPES))
    assert 500 <= int(towel.mask.sum()) <= 1500


def test_splits_use_disjoint_keys_and_held_out_bodies_and_plate_scales():
    keys = {s: np.asarray(jax.random.key_data(tasks.scene_keys(0, s, 50))) for s in tasks.Split}
    rows = {s: {tuple(k) for k in keys[s]} for s in tasks.Split}
    assert not rows[tasks.Split.TRAIN] & rows[tasks.Split.VALIDATION]
    assert not rows[tasks.Split.TRAIN] & rows[tasks.Split.TEST]
    assert not rows[tasks.Split.VALIDATION] & rows[tasks.Split.TEST]

    draw = jax.vmap(lambda k, held: body_lib.sample_variant(k, held, 100, 20), in_axes=(0, None))
    keys = jax.random.split(jax.random.PRNGKey(0), 2000)
    train, test = np.asarray(draw(keys, False)), np.asarray(draw(keys, True))
    assert train.min() == 0 and train.max() == 99 and len(np.unique(train)) == 100
    assert test.min() >= 100 and test.max() < 120
    scale = jax.vmap(lambda k: dish_washing.sample_scale(k, tasks.Split.TEST, tasks.default_config(tasks.Task.DISH_WASHING)))
    test_scales = np.asarray(scale(jax.random.split(jax.random.PRNGKey(0), 200)))
    lo, hi = tasks.default_config(tasks.Task.DISH_WASHING).train_scale_range
    assert np.all((test_scales <= lo) | (test_scales >= hi))
    assert (test_scales < lo).any() and (test_scales > hi).any()


def test_body_variants_are_distinct_adult_shapes():
    shapes = jax.vmap(body_lib.body_shape)(jnp.arange(120))
    lengths = np.asarray(shapes.upper_arm_length)
    assert len(np.unique(lengths)) == 120
    for name, (lo, hi) in {**body_lib.LENGTH_RANGES_M, **body_lib.GIRTH_RANGES_M}.items():
        values = np.asarray(getattr(shapes, name))
        assert values.min() >= lo - 1e-6 and values.max() <= hi + 1e-6, name
    # The shared size factor correlates lengths.
    assert np.corrcoef(lengths, np.asarray(shapes.forearm_length))[0, 1] > 0.5


def test_the_body_geoms_meet_at_the_arm_landmarks():
    shape = body_lib.mean_body()
    upper, fore = body_lib.segment_directions(body_lib.ArmPose(20.0, -10.0, 10.0, 0.0))
    colliders, joints = body_lib.body_colliders(shape, upper, fore, 0.5)
    phi = lambda p: np.asarray(DISTANCES(colliders, p[None]))[0]
    # The fingertip is the hand capsule's tip; the wrist inside the forearm capsule's cap.
    np.testing.assert_allclose(phi(joints.fingertip)[body_lib.HAND], 0.0, atol=1e-6)
    assert phi(joints.wrist)[body_lib.FOREARM] < 0 and phi(joints.elbow)[body_lib.UPPER_ARM] < 0
    assert phi(joints.shoulder)[body_lib.SHOULDERS] < 0
    for r in np.asarray(colliders.rot):
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-5)
        assert np.linalg.det(r) > 0


def test_the_hand_capsule_has_the_girth_of_the_hand():
    """The hand capsule's circumference equals the perimeter of a rounded slab of the hand's
    breadth and thickness (ends rounded with half the thickness), measured from a densely sampled
    outline; the capsule spans wrist to fingertip along the forearm."""
    shapes = jax.vmap(body_lib.body_shape)(jnp.arange(120))
    radius = np.asarray(jax.vmap(body_lib.hand_radius)(shapes))
    for b, t, r in zip(np.asarray(shapes.hand_breadth), np.asarray(shapes.hand_thickness), radius):
        a = np.linspace(-np.pi / 2, np.pi / 2, 2001)
        right = np.stack([(b - t) / 2 + t / 2 * np.cos(a), t / 2 * np.sin(a)], 1)
        outline = np.concatenate([right, -right, right[:1]])
        perimeter = np.linalg.norm(np.diff(outline, axis=0), axis=1).sum()
        np.testing.assert_allclose(2 * np.pi * r, perimeter, rtol=1e-5)
    assert 0.027 < radius.min() and radius.max() < 0.038  # girths 17-24 cm
    shape = body_lib.mean_body()
    upper, fore = body_lib.segment_directions(body_lib.ArmPose(20.0, -10.0, 10.0, 0.0))
    colliders, joints = body_lib.body_colliders(shape, upper, fore, 0.5)
    size, rot = np.asarray(colliders.size[body_lib.HAND]), np.asarray(colliders.rot[body_lib.HAND])
    np.testing.assert_allclose(rot[:, 2], np.asarray(fore), atol=1e-6)
    np.testing.assert_allclose(2 * (size[0] + size[1]), float(shape.hand_length), rtol=1e-6)


def test_wrong_config_type_is_rejected():
    with pytest.raises(TypeError, match="DressingConfig"):
        tasks.make_scene(jax.random.PRNGKey(0), tasks.Task.DRESSING, tasks.Split.TRAIN,
                         tasks.smoke_config(tasks.Task.BATHING))
