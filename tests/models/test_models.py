"""The shared face of every model family: jit / vmap / scan / grad, empty clouds, bad input, no retracing."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from model_fixtures import init_params, padded_observation, random_cloud, small_gns, small_mlp, small_pointnet2, stack

from vhr_jax.models import Family, Target, baselines, check_params, make_model

CAPACITY = 56

CONFIGS = {
    "gns": small_gns(),
    "pointnet2": small_pointnet2(),
    "mlp": small_mlp(),
    "constant": baselines.ConstantForceConfig(),
    "neighbourhood": baselines.NeighbourhoodConfig(),
    "gripper_distance": baselines.GripperDistanceConfig(bins=4),
}
LEARNED = ("gns", "pointnet2", "mlp")


def frames(seed, count=3):
    rng = np.random.default_rng(seed)
    return [padded_observation(*random_cloud(rng, 28, 18), capacity=CAPACITY) for _ in range(count)]


@pytest.fixture(scope="module", params=list(CONFIGS))
def family(request):
    name = request.param
    model = make_model(name, CONFIGS[name])
    params = init_params(model, CAPACITY)
    if name == "constant":
        params = {"force": jnp.asarray(0.7, jnp.float32)}
    if name == "gripper_distance":
        params = {"edges": jnp.asarray([0.02, 0.05, 0.1], jnp.float32), "force": jnp.asarray([0.9, 0.5, 0.2, 0.1])}
    return name, model, params, jax.jit(model.apply)


def test_empty_cloud_gives_masked_finite_outputs(family):
    """RELIABILITY row 1: 0 valid points through every layer under jit."""
    name, model, params, apply = family
    obs = frames(1, 1)[0]
    empty = obs.replace(mask=jnp.zeros_like(obs.mask))
    pred = apply(params, empty)
    assert np.all(np.isfinite(np.asarray(pred.value)))
    assert not np.any(np.asarray(pred.valid)) and np.all(np.asarray(pred.value) == 0)
    # One valid point only, an object point.
    single = obs.replace(mask=jnp.zeros_like(obs.mask).at[0].set(True), kind=obs.kind.at[0].set(0))
    pred = apply(params, single)
    assert np.all(np.isfinite(np.asarray(pred.value))) and np.asarray(pred.valid).tolist() == [True] + [False] * (CAPACITY - 1)


def test_gradients_are_finite(family):
    """RELIABILITY row 16: d prediction / d points and d loss / d params finite, incl. coincident points."""
    name, model, params, _ = family
    obs = frames(2, 1)[0]
    obs = obs.replace(points=obs.points.at[1].set(obs.points[0]))  # two coincident points

    def total(p, points):
        return jnp.sum(model.apply(p, obs.replace(points=points)).value ** 2)

    g_params, g_points = jax.jit(jax.grad(total, argnums=(0, 1)))(params, obs.points)
    leaves = jax.tree_util.tree_leaves(g_params) + [g_points]
    assert all(np.all(np.isfinite(np.asarray(x))) for x in leaves)
    if name in ("gns", "pointnet2", "neighbourhood"):  # these read positions; the constant does not
        assert np.any(np.asarray(g_points) != 0)


def test_vmap_matches_loop_and_params_do_not_retrace(family):
    """RELIABILITY rows 14 and 18: vmap and apply_batch = per frame; new params reuse the compile."""
    name, model, params, apply = family
    batch = frames(3)
    batched = [jax.jit(model.apply_batch)(params, stack(batch))]
    if name == "gns":  # its apply_batch is its own (one flat graph), so vmap is checked too
        batched.append(jax.jit(jax.vmap(model.apply, in_axes=(None, 0)))(params, stack(batch)))
    for b, obs in enumerate(batch):
        single = apply(params, obs)
        for out in batched:
            np.testing.assert_allclose(np.asarray(out.value[b]), np.asarray(single.value), rtol=1e-5, atol=1e-5)
            np.testing.assert_array_equal(np.asarray(out.valid[b]), np.asarray(single.valid))
            assert bool(out.overflow[b]) == bool(single.overflow)
    other = jax.tree_util.tree_map(lambda x: x * 1.5, params)
    assert not np.allclose(np.asarray(apply(other, batch[1]).value), np.asarray(apply(params, batch[1]).value))
    assert apply._cache_size() == 1


def test_unbatched_contract_and_float64(family):
    """RELIABILITY row 18: a batch passed to apply fails with a hint; float64 input is cast."""
    name, model, params, apply = family
    batch = stack(frames(4, 2))
    with pytest.raises(ValueError, match="jax.vmap"):
        jax.eval_shape(model.apply, params, batch)
    if name == "gns":
        with pytest.raises(ValueError, match="for one frame use model.apply"):
            jax.eval_shape(model.apply_batch, params, frames(4, 1)[0])
    obs = frames(4, 1)[0]
    with jax.enable_x64(True):
        wide = obs.replace(points=jnp.asarray(np.asarray(obs.points), jnp.float64), gripper_velocity=jnp.zeros(3, jnp.float64))
        assert wide.points.dtype == jnp.float64
        pred = jax.eval_shape(model.apply, params, wide)
    assert pred.value.dtype == jnp.float32 and pred.value.shape == (CAPACITY,)


def test_non_finite_points_are_dropped(family):
    """A NaN point acts as padding: the other points' outputs equal those with it masked."""
    name, model, params, apply = family
    obs = frames(5, 1)[0]
    nan = obs.replace(points=obs.points.at[3].set(jnp.nan))
    masked = obs.replace(mask=obs.mask.at[3].set(False))
    a, b = apply(params, nan), apply(params, masked)
    np.testing.assert_array_equal(np.asarray(a.value), np.asarray(b.value))
    assert not bool(a.valid[3])


def test_inside_a_scan_like_a_controller():
    model = make_model("mlp", CONFIGS["mlp"])
    batch = frames(6)
    params = init_params(model, CAPACITY)

    def control(carry, obs):
        return carry + jnp.sum(model.apply(params, obs).value), None

    total, _ = jax.jit(lambda obs: jax.lax.scan(control, 0.0, obs))(stack(batch))
    want = sum(float(jnp.sum(jax.jit(model.apply)(params, o).value)) for o in batch)
    assert float(total) == pytest.approx(want, rel=1e-5)


@pytest.mark.parametrize("name", ["gns", "pointnet2"])
def test_contact_models_ignore_the_gripper(name):
    """Contact models drop the gripper point: moving it changes nothing."""
    config = {"gns": small_gns(Target.CONTACT), "pointnet2": small_pointnet2(Target.CONTACT)}[name]
    model = make_model(name, config)
    obs = frames(7, 1)[0]
    params = init_params(model)
    gripper = int(np.flatnonzero(np.asarray(obs.kind) == 2)[0])
    moved = obs.replace(points=obs.points.at[gripper].add(jnp.array([0.01, 0.0, -0.01])), gripper_velocity=jnp.ones(3))
    apply = jax.jit(model.apply)
    np.testing.assert_array_equal(np.asarray(apply(params, obs).value), np.asarray(apply(params, moved).value))


def test_make_model_errors():
    with pytest.raises(ValueError, match="unknown model family 'gnn'"):
        make_model("gnn")
    with pytest.raises(ValueError, match="takes a GNSConfig"):
        make_model(Family.GNS, small_mlp())
    assert make_model("mlp").name == "mlp"


def test_check_params_names_a_feature_mismatch():
    """RELIABILITY row 5: force-model params (6 features) offered to a contact config (1)."""
    example = frames(8, 1)[0]
    force = make_model("gns", CONFIGS["gns"])
    params = jax.eval_shape(force.init, jax.random.key(0), example)
    check_params(force, params, example)  # fits
    contact = make_model("gns", small_gns(Target.CONTACT))
    with pytest.raises(ValueError, match=r"params\['node_encoder'\]\['dense_0'\]\['kernel'\] has shape \(6, 32\), .* expects \(1, 32\)"):
        check_params(contact, params, example)
    mlp_model = make_model("mlp", CONFIGS["mlp"])
    with pytest.raises(ValueError, match="capacity N = 60"):
        check_params(mlp_model, jax.eval_shape(mlp_model.init, jax.random.key(0), example), padded_observation(*random_cloud(np.random.default_rng(0), 30, 20), capacity=60))
