"""The gripper-offset input feature: its values, the config that switches it, and the invariances it keeps."""

import dataclasses

import jax
import numpy as np
import pytest
from model_fixtures import init_params, padded_observation, random_cloud, small_gns, small_mlp, small_pointnet2

from vhr_jax import config as config_lib
from vhr_jax.models import common, make_model
from vhr_jax.models.common import Target
from vhr_jax.sense.observation import PointKind


def test_offset_features_equal_reference():
    rng = np.random.default_rng(0)
    points, kind = random_cloud(rng, 20, 12)
    obs = padded_observation(points, kind, capacity=40, pad_value=0.3)
    plain = common.point_inputs(obs, Target.FORCE)
    inputs = common.point_inputs(obs, Target.FORCE, gripper_offset=True)
    assert inputs.features.shape == (40, common.feature_size(Target.FORCE, gripper_offset=True)) == (40, 9)
    np.testing.assert_array_equal(np.asarray(inputs.features[:, :6]), np.asarray(plain.features))
    grip = points[kind == PointKind.GRIPPER][0].astype(np.float64)
    want = (points - grip) / common.GRIPPER_OFFSET_SCALE_M
    np.testing.assert_allclose(np.asarray(inputs.features[: len(points), 6:]), want, rtol=1e-5, atol=1e-5)
    assert np.all(np.asarray(inputs.features[len(points):]) == 0)  # padding stays 0
    no_gripper = padded_observation(points[kind != PointKind.GRIPPER], kind[kind != PointKind.GRIPPER], capacity=40)
    assert np.all(np.asarray(common.point_inputs(no_gripper, Target.FORCE, gripper_offset=True).features[:, 6:]) == 0)
    # Contact models drop the gripper point: the switch changes nothing there.
    contact = common.point_inputs(obs, Target.CONTACT, gripper_offset=True)
    assert contact.features.shape == (40, common.feature_size(Target.CONTACT, gripper_offset=True)) == (40, 1)


def test_model_config_switches_every_family():
    on = config_lib.ModelConfig(gripper_offset=True)
    assert on.gns.gripper_offset and on.pointnet2.gripper_offset and on.mlp.gripper_offset
    off = config_lib.ModelConfig()
    assert not (off.gns.gripper_offset or off.pointnet2.gripper_offset or off.mlp.gripper_offset)


FAMILIES = {
    "gns": dataclasses.replace(small_gns(), gripper_offset=True),
    "pointnet2": dataclasses.replace(small_pointnet2(), gripper_offset=True),
    "mlp": dataclasses.replace(small_mlp(), gripper_offset=True),
}


@pytest.mark.parametrize("name", list(FAMILIES))
def test_offset_models_see_the_gripper_and_stay_translation_invariant_and_equivariant(name):
    """Points on a 2^-10 m grid shifted by a grid multiple: exact for the GNS (no positions), to
    rounding for the centred families; permuted points permute the outputs (GNS, PointNet++)."""
    model = make_model(name, FAMILIES[name])
    capacity = 40
    params = init_params(model, capacity)
    rng = np.random.default_rng(1)
    points, kind = random_cloud(rng, 22, 14)
    points = (np.round(points * 1024) / 1024).astype(np.float32)
    apply = jax.jit(model.apply)
    a = apply(params, padded_observation(points, kind, capacity=capacity))
    b = apply(params, padded_observation(points + np.float32([0.25, -0.5, 0.125]), kind, capacity=capacity))
    assert np.any(np.asarray(a.value) != 0)
    if name == "gns":
        np.testing.assert_array_equal(np.asarray(a.value), np.asarray(b.value))
    else:
        np.testing.assert_allclose(np.asarray(a.value), np.asarray(b.value), rtol=1e-4, atol=1e-5)
    # Moving only the gripper point changes the other points' outputs: the offset reaches them all.
    g = int(np.nonzero(kind == PointKind.GRIPPER)[0][0])
    moved = points.copy()
    moved[g] += np.float32([0.05, 0.0, 0.0])
    c = apply(params, padded_observation(moved, kind, capacity=capacity))
    # Points beyond two GNS hops (2 x 3.75 cm) of the gripper point would not see it without the feature.
    distance = np.linalg.norm(np.pad(points, ((0, capacity - len(points)), (0, 0))) - points[g], axis=1)
    far = np.asarray(a.valid) & (distance > 0.08)
    assert far.any()
    assert np.all(np.abs(np.asarray(c.value) - np.asarray(a.value))[far] > 0)
    if name != "mlp":
        perm = rng.permutation(len(points))
        p = apply(params, padded_observation(points[perm], kind[perm], capacity=capacity))
        np.testing.assert_allclose(np.asarray(p.value)[: len(points)], np.asarray(a.value)[: len(points)][perm],
                                   rtol=1e-5, atol=1e-5)
