"""Tests of vhr_jax.tasks.trajectories: interpolation, timing, perturbation, surface following."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vhr_jax.sim.colliders import Colliders, GeomType
from vhr_jax.tasks import trajectories as traj

WAYPOINTS = jnp.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.3, 0.4, 0.0], [0.3, 0.4, 0.0], [0.3, 0.4, 0.2]])


def test_interpolation_is_constant_speed_on_the_polyline_and_holds_after_the_end():
    frames, max_frames = 37, 50
    path = np.asarray(traj.interpolate(WAYPOINTS, jnp.asarray(frames), max_frames))
    length = float(traj.polyline_length(WAYPOINTS))
    np.testing.assert_allclose(length, 0.9, rtol=1e-6)
    steps = np.linalg.norm(np.diff(np.concatenate([np.asarray(WAYPOINTS[:1]), path]), axis=0), axis=1)
    # Frames inside a segment cover L / frames; frames that turn a corner cut it (shorter chord).
    assert np.all(steps[:frames] <= length / frames + 1e-6)
    assert np.sum(np.isclose(steps[:frames], length / frames, rtol=1e-4)) >= frames - 3
    np.testing.assert_allclose(path[frames - 1], WAYPOINTS[-1], atol=1e-6)
    assert np.all(path[frames:] == path[frames - 1])
    # Every point lies on one of the segments.
    a, b = np.asarray(WAYPOINTS[:-1]), np.asarray(WAYPOINTS[1:])
    for p in path:
        ab = b - a
        t = np.clip(np.sum((p - a) * ab, 1) / np.maximum(np.sum(ab * ab, 1), 1e-12), 0, 1)
        assert np.min(np.linalg.norm(a + t[:, None] * ab - p, axis=1)) < 1e-6


def test_velocities_integrate_back_to_the_path():
    start = WAYPOINTS[0]
    path = traj.interpolate(WAYPOINTS, jnp.asarray(40), 60)
    dt = 1 / 60
    v = traj.velocities(start, path, dt)
    np.testing.assert_allclose(start + jnp.cumsum(v, axis=0) * dt, path, atol=1e-5)
    assert jnp.all(v[40:] == 0)


@pytest.mark.parametrize("length", [0.05, 0.8, 5.0])
def test_frame_count_stays_in_range_and_speed_matches(length):
    keys = jax.random.split(jax.random.PRNGKey(0), 200)
    frames, speed = jax.vmap(lambda k: traj.frame_count(k, jnp.asarray(length), (0.06, 0.2), (200, 800), 1 / 60))(keys)
    assert int(frames.min()) >= 200 and int(frames.max()) <= 800
    np.testing.assert_allclose(speed * frames / 60, length, rtol=1e-5)
    if length == 0.8:  # inside the range: the drawn speeds vary, so do the counts
        assert len(np.unique(np.asarray(frames))) > 50


def test_perturbation_is_uniform_within_bounds_and_masked():
    keys = jax.random.split(jax.random.PRNGKey(1), 500)
    mask = jnp.array([True, False, True, True, True])
    moved = jax.vmap(lambda k: traj.perturb(k, WAYPOINTS, 0.05, mask))(keys) - WAYPOINTS
    assert float(jnp.max(jnp.abs(moved))) <= 0.05 + 1e-7
    assert jnp.all(moved[:, 1] == 0)
    # Uniform on [-5, 5] cm: mean ~0, std ~ 0.1 / sqrt(12).
    sample = np.asarray(moved[:, mask])
    assert abs(sample.mean()) < 0.003 and abs(sample.std() - 0.1 / np.sqrt(12)) < 0.002


def _ball(radius=0.1):
    return Colliders(geom_type=(int(GeomType.SPHERE),), mesh_id=(-1,), pos=jnp.zeros((1, 3)),
                     rot=jnp.eye(3)[None], size=jnp.array([[radius, 0.0, 0.0]]), friction=jnp.ones(1))


def test_press_onto_follows_the_surface_and_keeps_points_in_the_air():
    ball = _ball()
    guide = jnp.array([[0.0, 0.0, 0.0], [0.05, 0.0, 0.02], [0.0, 0.0, 0.5]])
    up = jnp.array([0.0, 0.0, 1.0])
    path = traj.press_onto(ball, guide, jnp.asarray(0.003), 0.3, up)
    r = np.linalg.norm(np.asarray(path), axis=1)
    np.testing.assert_allclose(r[:2], 0.103, atol=1e-6)
    assert path[0, 2] > 0 and path[1, 2] > 0  # reached from above
    np.testing.assert_allclose(path[2], guide[2])  # far from the surface: kept


def test_keep_clear_lifts_every_grasped_particle_out():
    ball = _ball()
    offsets = jnp.array([[0.0, 0.0, 0.0], [0.03, 0.0, -0.01], [9.0, 9.0, 9.0]])
    mask = jnp.array([True, True, False])  # the third anchor is padding
    path = jnp.array([[0.0, 0.0, 0.09], [0.02, 0.0, 0.2]])
    out = traj.keep_clear(ball, path, offsets, mask, 0.01)
    for g in np.asarray(out):
        d = np.linalg.norm(g[None] + np.asarray(offsets[:2]), axis=1) - 0.1
        assert d.min() >= 0.01 - 1e-5
    np.testing.assert_allclose(out[1], path[1])  # already clear: unchanged


def test_press_offset_gives_the_force_through_the_solver_multiplier():
    h = 1 / 2400
    delta = traj.press_offset_m(2.0, 1e-4, h)
    np.testing.assert_allclose(1e-4 * delta / h**2, 2.0)


def test_trajectory_config_validates_and_compresses():
    with pytest.raises(ValueError, match="frame_range"):
        traj.TrajectoryConfig(frame_range=(300, 200))
    with pytest.raises(ValueError, match="speed_range"):
        traj.TrajectoryConfig(speed_range_m_s=(0.0, 0.1))
    small = traj.TrajectoryConfig().compressed(40)
    assert small.frame_range == (10, 40) and small.max_frames == 40
    assert small.speed_range_m_s[0] == pytest.approx(0.06 * 20)
