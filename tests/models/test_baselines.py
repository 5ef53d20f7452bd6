"""Baselines: the constant is the contact-point median, the neighbourhood rule and its grid search."""

import jax
import numpy as np
import pytest
from model_fixtures import padded_observation, random_cloud, random_force, stack

from vhr_jax.models import baselines
from vhr_jax.models.common import Target
from vhr_jax.sense.observation import PointKind


def test_constant_is_the_median_over_contact_points():
    force = np.array([[0.0, 1.0, 5.0, 2.0], [3.0, 0.0, 100.0, 0.0]], np.float32)
    mask = np.array([[True, True, True, True], [True, True, False, True]])
    params = baselines.fit_constant_force(force, mask)
    assert float(params["force"]) == pytest.approx(np.median([1.0, 5.0, 2.0, 3.0]))
    assert float(baselines.fit_constant_force(np.zeros((2, 3)), np.ones((2, 3), bool))["force"]) == 0.0
    points, kind = random_cloud(np.random.default_rng(0), 10, 5)
    obs = padded_observation(points, kind, capacity=20)
    model = baselines.make_constant()
    pred = jax.jit(model.apply)(params, obs)
    object_points = np.asarray(obs.is_kind(PointKind.OBJECT))
    np.testing.assert_array_equal(np.asarray(pred.valid), object_points)
    np.testing.assert_allclose(np.asarray(pred.value), np.where(object_points, 2.5, 0.0))


def test_nearest_cloth_distance_equals_reference():
    rng = np.random.default_rng(1)
    points, kind = random_cloud(rng, 25, 15)
    obs = padded_observation(points, kind, capacity=48, pad_value=0.07)
    got = np.asarray(jax.jit(baselines.nearest_cloth_distance)(obs))[: len(points)]
    cloth = points[kind == PointKind.CLOTH].astype(np.float64)
    want = np.sqrt(((points[:, None, :] - cloth[None]) ** 2).sum(-1)).min(1)
    seen = kind != PointKind.GRIPPER
    np.testing.assert_allclose(got[seen], want[seen], rtol=1e-5, atol=1e-6)
    assert np.all(got[~seen] == baselines.NO_CLOTH_DISTANCE)
    none = padded_observation(points[kind != PointKind.CLOTH], kind[kind != PointKind.CLOTH])
    assert np.all(np.asarray(baselines.nearest_cloth_distance(none)) == baselines.NO_CLOTH_DISTANCE)


def test_neighbourhood_grid_search_and_decision():
    rng = np.random.default_rng(2)
    observations, forces = [], []
    for _ in range(3):
        points, kind = random_cloud(rng, 30, 20)
        observations.append(padded_observation(points, kind))
        forces.append(random_force(rng, points, kind, contact_fraction=1.0, reach=0.02))
    obs = stack(observations)
    force = np.stack(forces)
    mask = np.asarray(obs.is_kind(PointKind.OBJECT))
    distance = np.asarray(jax.jit(jax.vmap(baselines.nearest_cloth_distance))(obs))
    params = baselines.fit_neighbourhood(distance, force, mask)
    threshold = float(params["threshold"])
    grid = baselines.DEFAULT_THRESHOLDS
    scores = [baselines.f1_score((distance < t)[mask], (force > 0)[mask]) for t in grid]
    assert threshold == pytest.approx(grid[int(np.argmax(scores))])
    assert max(scores) == pytest.approx(1.0)  # labels are exactly "cloth within 2 cm"
    model = baselines.make_neighbourhood()
    pred = jax.jit(jax.vmap(model.apply, in_axes=(None, 0)))(params, obs)
    in_contact = np.asarray(pred.value) > 0
    np.testing.assert_array_equal(in_contact & mask, (distance < threshold) & mask)


def test_f1_score():
    assert baselines.f1_score([1, 1, 0, 0], [1, 0, 1, 0]) == pytest.approx(0.5)
    assert baselines.f1_score([0, 0], [0, 0]) == 1.0


def test_configs_reject_the_other_target():
    with pytest.raises(ValueError, match="predicts forces"):
        baselines.ConstantForceConfig(target=Target.CONTACT)
    with pytest.raises(ValueError, match="predicts contact"):
        baselines.NeighbourhoodConfig(target=Target.FORCE)
    with pytest.raises(ValueError, match="thresholds"):
        baselines.NeighbourhoodConfig(thresholds=())


def test_gripper_distance_equals_reference_and_is_rigid_invariant():
    rng = np.random.default_rng(4)
    points, kind = random_cloud(rng, 20, 15)
    obs = padded_observation(points, kind, capacity=40, pad_value=0.05)
    got = np.asarray(jax.jit(baselines.gripper_distance)(obs))
    grip = points[kind == PointKind.GRIPPER][0].astype(np.float64)
    want = np.linalg.norm(points.astype(np.float64) - grip, axis=1)
    np.testing.assert_allclose(got[: len(points)], want, rtol=1e-5, atol=1e-6)
    assert np.all(got[len(points):] == baselines.NO_CLOTH_DISTANCE)  # padding
    # A rotation about an arbitrary axis plus a translation leaves every distance as it was.
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    moved = padded_observation(points @ q.T.astype(np.float32) + np.float32([1.5, -2.0, 0.3]), kind, capacity=40)
    np.testing.assert_allclose(np.asarray(baselines.gripper_distance(moved))[: len(points)], want, rtol=1e-4, atol=2e-6)
    # No gripper point (a NaN one is dropped as padding): every point is "far".
    nan = obs.replace(points=obs.points.at[int(np.nonzero(kind == PointKind.GRIPPER)[0][0])].set(np.nan))
    assert np.all(np.asarray(baselines.gripper_distance(nan)) == baselines.NO_CLOTH_DISTANCE)


def test_gripper_distance_fit_recovers_a_step_law_and_predicts_by_bins():
    """Force = 1 N nearer the gripper than d0 (the 30th percentile of the distances), 0.1 N beyond:
    quantile bins give each side its median, and the prediction equals a NumPy lookup of the bins."""
    rng = np.random.default_rng(5)
    observations = [padded_observation(*random_cloud(rng, 20, 60, extent=0.2), capacity=96) for _ in range(6)]
    d_all = np.stack([np.asarray(baselines.gripper_distance(o)) for o in observations])
    obj_all = np.stack([np.asarray(o.is_kind(PointKind.OBJECT)) for o in observations])
    d0 = np.quantile(d_all[obj_all], 0.3)
    forces = [np.where(obj, np.where(d < d0, 1.0, 0.1), 0.0).astype(np.float32) * (rng.uniform(size=d.shape) < 0.8)
              for d, obj in zip(d_all, obj_all)]
    obs, force = stack(observations), np.stack(forces)
    mask = np.asarray(obs.is_kind(PointKind.OBJECT))
    distance = np.asarray(jax.jit(jax.vmap(baselines.gripper_distance))(obs))
    params = baselines.fit_gripper_distance(distance, force, mask, bins=8)
    edges, table = np.asarray(params["edges"]), np.asarray(params["force"])
    assert edges.shape == (7,) and table.shape == (8,) and np.all(np.diff(edges) >= 0)
    d_contact = distance[mask & (force > 0)]
    np.testing.assert_allclose(edges, np.quantile(d_contact, np.arange(1, 8) / 8), rtol=1e-6)
    lo, hi = np.concatenate([[0.0], edges]), np.concatenate([edges, [np.inf]])
    for b in range(8):  # each bin's value is the median force of the contact points in it
        inside = (d_contact >= lo[b]) & (d_contact < hi[b])
        assert table[b] == pytest.approx(np.median(force[mask & (force > 0)][inside]))
    assert table[0] == pytest.approx(1.0) and table[-1] == pytest.approx(0.1)
    model = baselines.make_gripper_distance(baselines.GripperDistanceConfig(bins=8))
    pred = jax.jit(jax.vmap(model.apply, in_axes=(None, 0)))(params, obs)
    want = table[np.searchsorted(edges, distance, side="right")]
    np.testing.assert_array_equal(np.asarray(pred.valid), mask)
    np.testing.assert_allclose(np.asarray(pred.value)[mask], want[mask], rtol=1e-6)
    # Its MAE on the contact points beats the constant's on a law that depends on the distance.
    contact = mask & (force > 0)
    constant = float(baselines.fit_constant_force(force, mask)["force"])
    assert np.abs(np.asarray(pred.value) - force)[contact].mean() < 0.5 * np.abs(constant - force)[contact].mean()


def test_gripper_distance_fit_with_repeated_distances_and_no_contacts():
    distance = np.array([[0.1, 0.1, 0.1, 0.1, 0.3, 0.3]], np.float32)
    force = np.array([[1.0, 2.0, 3.0, 4.0, 10.0, 12.0]])
    mask = np.ones_like(force, bool)
    params = baselines.fit_gripper_distance(distance, force, mask, bins=4)
    edges = np.asarray(params["edges"])
    # Quantiles 0.1, 0.1, 0.25 -> two distinct inner edges; the unused slot is +inf (never chosen).
    np.testing.assert_allclose(edges, [0.1, 0.25, np.inf], rtol=1e-6)
    assert float(params["force"][0]) == pytest.approx(3.5)  # bin 0 (d < 0.1) is empty: the overall median
    model = baselines.make_gripper_distance(baselines.GripperDistanceConfig(bins=4))
    k = np.searchsorted(edges, distance[0], side="right")
    np.testing.assert_allclose(np.asarray(params["force"])[k], [2.5, 2.5, 2.5, 2.5, 11.0, 11.0])
    empty = baselines.fit_gripper_distance(distance, np.zeros_like(force), mask, bins=4)
    assert np.all(np.asarray(empty["force"]) == 0)
    with pytest.raises(ValueError, match="forces"):
        baselines.GripperDistanceConfig(target=Target.CONTACT)
    assert model.name == "gripper_distance"
