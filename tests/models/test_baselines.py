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
