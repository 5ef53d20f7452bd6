"""Tests of vhr_jax.labels: force distribution vs NumPy brute force, conservation, d = 0, contacts."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vhr_jax import labels as labels_lib
from vhr_jax.labels import LabelConfig, distribute_forces, make_labels
from vhr_jax.sense.observation import PointKind, make_observation
from vhr_jax.sim import xpbd

EPS = labels_lib.PAPER_LABEL_RADIUS_M
XI = labels_lib.PAPER_LABEL_EXPONENT
#: float32 against a float64 reference [N].
FORCE_ATOL = 1e-5


def numpy_distribute(points, contact_points, forces, eps=EPS, xi=XI):
    """Reference: the paper's Eq. (2) contact by contact, float64."""
    f = np.zeros(len(points))
    unassigned = 0.0
    for x_j, f_j in zip(np.asarray(contact_points, np.float64), np.asarray(forces, np.float64)):
        d = np.linalg.norm(np.asarray(points, np.float64) - x_j, axis=1)
        near = d < eps
        if not near.any():
            unassigned += f_j
            continue
        if (d[near] == 0).any():
            w = (d == 0).astype(float)
        else:
            w = np.where(near, d, np.inf) ** -xi
        f += f_j * w / w.sum()
    return f, unassigned


def _distribute(points, point_mask, cp, cf, cm):
    fn = jax.jit(lambda *a: distribute_forces(*a, radius=EPS, exponent=XI))
    return fn(jnp.asarray(points, jnp.float32), jnp.asarray(point_mask), jnp.asarray(cp, jnp.float32),
              jnp.asarray(cf, jnp.float32), jnp.asarray(cm))


def test_matches_numpy_and_conserves_force():
    rng = np.random.default_rng(0)
    points = rng.uniform(0, 0.2, (300, 3))
    point_mask = rng.random(300) < 0.9
    cp = rng.uniform(-0.05, 0.25, (120, 3))  # some contacts far from every point
    cf = rng.uniform(0, 2.0, 120)
    cm = rng.random(120) < 0.8
    force, unassigned = _distribute(points, point_mask, cp, cf, cm)
    expected, expected_unassigned = numpy_distribute(points[point_mask], cp[cm], cf[cm])
    force = np.asarray(force)
    np.testing.assert_allclose(force[point_mask], expected, atol=FORCE_ATOL)
    assert (force[~point_mask] == 0).all()
    assert expected_unassigned > 0  # the test has unreachable contacts
    assert float(unassigned) == pytest.approx(expected_unassigned, rel=1e-5)
    assert force.sum() + float(unassigned) == pytest.approx(cf[cm].sum(), rel=1e-5)


def test_weights_kept_or_computed_again_give_the_same_bits_and_gradients():
    """``recompute`` (the accelerator default) computes the weights a second time for the sum
    over contacts: the same forces bit for bit, exact contacts included, and the same gradient."""
    rng = np.random.default_rng(3)
    points = jnp.asarray(rng.uniform(0, 0.2, (200, 3)), jnp.float32)
    mask = jnp.asarray(rng.random(200) < 0.9)
    cp = jnp.concatenate([points[:5], jnp.asarray(rng.uniform(-0.05, 0.25, (60, 3)), jnp.float32)])
    cf = jnp.asarray(rng.uniform(0, 2.0, 65), jnp.float32)
    cm = jnp.asarray(rng.random(65) < 0.8)

    def spread(p, recompute):
        return distribute_forces(p, mask, cp, cf, cm, radius=EPS, exponent=XI, recompute=recompute)

    kept, again = (jax.jit(functools.partial(spread, recompute=r))(points) for r in (False, True))
    assert float(jnp.abs(kept[0]).max()) > 0.1
    for a, b in zip(kept, again):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    grads = [jax.jit(jax.grad(lambda p, r=r: jnp.sum(spread(p, r)[0] ** 2)))(points) for r in (False, True)]
    assert float(jnp.abs(grads[0]).max()) > 0
    np.testing.assert_allclose(np.asarray(grads[1]), np.asarray(grads[0]), rtol=1e-5,
                               atol=1e-6 * float(jnp.abs(grads[0]).max()))


def test_contact_exactly_on_points():
    points = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.01, 0.0, 0.0]])
    mask = np.ones(4, bool)
    # On point 0 alone: all of it there. On the duplicated point 1 / 3: split in two.
    force, unassigned = _distribute(points, mask, [[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]], [1.0, 2.0],
                                    np.ones(2, bool))
    np.testing.assert_allclose(np.asarray(force), [1.0, 1.0, 0.0, 1.0], atol=1e-7)
    assert float(unassigned) == 0.0
    grad = jax.jit(jax.grad(lambda p: jnp.sum(distribute_forces(
        p, jnp.asarray(mask), p[:2], jnp.ones(2), jnp.ones(2, bool), radius=EPS, exponent=XI)[0] ** 2)))(
        jnp.asarray(points, jnp.float32))
    assert np.isfinite(np.asarray(grad)).all()
    # The limit d -> 0 agrees: a contact 1 nm from point 0 gives it nearly all the force.
    near, _ = _distribute(points, mask, [[1e-9, 0.0, 0.0]], [1.0], np.ones(1, bool))
    assert float(near[0]) > 0.99


def _contacts(touching, point, force, valid=True):
    p = len(force)
    return xpbd.Contacts(
        touching=jnp.asarray(touching), point=jnp.asarray(point, jnp.float32),
        normal=jnp.zeros((p, 3)), force=jnp.asarray(force, jnp.float32),
        friction=jnp.zeros((p, 3)), geom=jnp.zeros(p, jnp.int32), anchor_force=jnp.zeros(3),
        valid=jnp.asarray(valid),
    )


def test_labels_of_an_observation_only_reach_object_points():
    rng = np.random.default_rng(1)
    n = 64
    points = rng.uniform(0, 0.1, (n, 3))
    kind = rng.integers(0, 3, n)
    mask = rng.random(n) < 0.8
    obs = make_observation(points, kind, mask, overflow=False)
    cp = rng.uniform(0, 0.1, (40, 3))
    cf = rng.uniform(0, 1, 40)
    touching = rng.random(40) < 0.7
    cf_given = np.where(rng.random(40) < 0.2, 0.0, cf)  # some touching with zero force
    contacts = _contacts(touching, cp, cf_given)
    labels = jax.jit(make_labels)(obs, contacts)
    on_object = mask & (kind == int(PointKind.OBJECT))
    real = touching & (cf_given > 0)
    expected, unassigned = numpy_distribute(points[on_object], cp[real], cf_given[real])
    force = np.asarray(labels.force)
    np.testing.assert_allclose(force[on_object], expected, atol=FORCE_ATOL)
    assert (force[~on_object] == 0).all()
    np.testing.assert_array_equal(np.asarray(labels.contact), force > 0)
    np.testing.assert_array_equal(np.asarray(labels.mask), on_object)
    assert float(labels.total_force) == pytest.approx(cf_given[real].sum(), rel=1e-6)
    assert float(labels.unassigned_force) == pytest.approx(unassigned, abs=1e-6)
    assert bool(labels.valid)
    overflowed = jax.jit(make_labels)(obs.replace(overflow=jnp.asarray(True)), contacts)
    blown_up = jax.jit(make_labels)(obs, _contacts(touching, cp, cf_given, valid=False))
    assert not bool(overflowed.valid) and not bool(blown_up.valid)


def test_packed_contacts_give_the_same_labels_up_to_the_exact_capacity():
    """With contact_capacity M the touching particles are packed before the test: the labels
    equal the unpacked ones (and the NumPy reference) whenever at most M touch, M included; one
    contact more flags the frame and takes it out of the valid ones."""
    rng = np.random.default_rng(4)
    n, p = 96, 200
    points = rng.uniform(0, 0.1, (n, 3))
    kind = np.where(rng.random(n) < 0.7, int(PointKind.OBJECT), int(PointKind.CLOTH))
    obs = make_observation(points, kind, np.ones(n, bool), overflow=False)
    cp = rng.uniform(-0.02, 0.12, (p, 3))
    cf = np.where(rng.random(p) < 0.1, 0.0, rng.uniform(0, 1, p))  # some touching with zero force
    touching = rng.random(p) < 0.3
    real = touching & (cf > 0)
    m = int(real.sum())
    assert 20 < m < p // 2
    contacts = _contacts(touching, cp, cf)
    dense = jax.jit(make_labels)(obs, contacts)
    on_object = kind == int(PointKind.OBJECT)
    expected, unassigned = numpy_distribute(points[on_object], cp[real], cf[real])
    assert int(dense.contact_count) == m and not bool(dense.contact_overflow)
    for capacity in (m, m + 5, p - 1):
        packed = jax.jit(lambda o, c, k=capacity: make_labels(o, c, LabelConfig(contact_capacity=k)))(obs, contacts)
        np.testing.assert_allclose(np.asarray(packed.force), np.asarray(dense.force), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(np.asarray(packed.force)[on_object], expected, atol=FORCE_ATOL)
        np.testing.assert_array_equal(np.asarray(packed.contact), np.asarray(dense.contact))
        assert float(packed.unassigned_force) == pytest.approx(unassigned, abs=1e-6)
        assert float(packed.total_force) == pytest.approx(float(dense.total_force), rel=1e-6)
        assert bool(packed.valid) and not bool(packed.contact_overflow) and int(packed.contact_count) == m
    short = make_labels(obs, contacts, LabelConfig(contact_capacity=m - 1))
    assert bool(short.contact_overflow) and not bool(short.valid) and int(short.contact_count) == m


def test_no_contacts_and_no_points_give_zero_finite_labels():
    obs = make_observation(np.zeros((8, 3)), np.zeros(8, int), np.zeros(8, bool))
    contacts = _contacts(np.ones(3, bool), np.zeros((3, 3)), np.ones(3))
    labels = jax.jit(make_labels)(obs, contacts)
    assert (np.asarray(labels.force) == 0).all() and not np.asarray(labels.contact).any()
    assert float(labels.unassigned_force) == pytest.approx(3.0)


def test_label_config_validation():
    with pytest.raises(ValueError, match="millimetres"):
        LabelConfig(radius_m=31.2)
    with pytest.raises(ValueError, match="exponent"):
        LabelConfig(exponent=-1.0)
    with pytest.raises(ValueError, match="contact_capacity"):
        LabelConfig(contact_capacity=0)


def test_labels_of_a_simulated_drape_conserve_force():
    from vhr_jax.sense import camera, observe, raycast
    from vhr_jax.sim import validation
    from vhr_jax.sim.colliders import GeomType

    radius = 0.08
    colliders = validation.colliders_of([(GeomType.SPHERE, (0.0, 0.0, radius), (radius, 0.0, 0.0))])
    cloth = validation.flat_cloth(6, 0.2, 2 * radius + 0.006)
    solver = xpbd.SolverConfig(substeps=8)
    sense = observe.SenseConfig(camera=camera.CameraConfig(intrinsics=camera.d435i_intrinsics(5.0),
                                                           raster_window_px=16),
                                object_voxel_capacity=256, cloth_voxel_capacity=256, capacity=512)
    pose = camera.look_at((0.0, -0.35, 0.55), (0.0, 0.0, radius))
    frames = 12

    @jax.jit
    def run():
        state = xpbd.init_state(cloth, jnp.zeros(3))
        _, out = xpbd.rollout(cloth, colliders, state, jnp.zeros((frames, 3)), config=solver)
        contacts = jax.tree.map(lambda a: a[-1], out.contacts)
        image = raycast.render_geoms(sense.camera, pose, colliders)
        objects = observe.object_cloud(sense, pose, image)
        obs, info = observe.observe(sense, pose, image, objects, out.x[-1], cloth.faces,
                                    jnp.zeros(3), jnp.zeros(3))
        return contacts, obs, info, make_labels(obs, contacts)

    contacts, obs, info, labels = run()
    total = float(np.sum(np.where(np.asarray(contacts.touching), np.asarray(contacts.force), 0.0)))
    assert total > 0 and bool(labels.valid)
    assigned = float(np.sum(np.asarray(labels.force)))
    assert assigned > 0.5 * total  # the top of the sphere, where the cloth rests, is in view
    assert assigned + float(labels.unassigned_force) == pytest.approx(total, rel=1e-5)
    assert float(labels.total_force) == pytest.approx(total, rel=1e-6)
    # Contact points lie within eps of the object points that got force.
    hot = np.asarray(obs.points)[np.asarray(labels.contact)]
    touching = np.asarray(contacts.point)[np.asarray(contacts.touching) & (np.asarray(contacts.force) > 0)]
    assert (np.linalg.norm(hot[:, None] - touching[None], axis=-1).min(axis=1) < EPS).all()


def test_object_slots_label_only_the_leading_points_and_flag_strays():
    rng = np.random.default_rng(5)
    n, slots = 60, 25
    points = rng.uniform(0, 0.1, (n, 3))
    kind = np.where(np.arange(n) < slots, int(PointKind.OBJECT), int(PointKind.CLOTH))
    obs = make_observation(points, kind, rng.random(n) < 0.9)
    contacts = _contacts(np.ones(30, bool), rng.uniform(0, 0.1, (30, 3)), rng.uniform(0, 1, 30))
    everything = jax.jit(make_labels)(obs, contacts)
    leading = jax.jit(lambda o, c: make_labels(o, c, object_slots=slots))(obs, contacts)
    # Fewer terms per row sum: the same values to float32 rounding.
    np.testing.assert_allclose(np.asarray(leading.force), np.asarray(everything.force), rtol=1e-6, atol=1e-9)
    assert bool(leading.valid)
    # An object point past the slots would get no force: the frame is marked not valid.
    stray = make_observation(points, np.full(n, int(PointKind.OBJECT)), obs.mask)
    assert not bool(jax.jit(lambda o, c: make_labels(o, c, object_slots=slots))(stray, contacts).valid)


def test_paper_exponent_weights_match_pow_to_float32_rounding():
    d2 = jnp.asarray(np.random.default_rng(6).uniform(1e-10, EPS * EPS, 10_000), jnp.float32)
    fast = np.asarray(jax.jit(lambda d: labels_lib._inverse_distance_weight(d, XI))(d2))
    np.testing.assert_allclose(fast, np.asarray(d2, np.float64) ** (-0.5 * XI), rtol=2e-7)
