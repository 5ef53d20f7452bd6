"""Cloth construction: masses, constraint sets, compliances, colouring, grasp and units."""

import jax
import numpy as np
import pytest
import trimesh

from vhr_jax.sim import cloth as cloth_lib


def _mesh():
    return cloth_lib.grid_mesh(0.4, 0.3, 9, 7, z=0.2)


def test_mass_is_areal_density_times_area_shared_by_vertices():
    mesh = _mesh()
    model = cloth_lib.make_cloth(mesh, density_kg_m2=0.25)
    assert float(model.total_mass) == pytest.approx(0.25 * 0.4 * 0.3, rel=1e-6)
    # Brute force: each face gives a third of its mass to each of its vertices.
    ref = np.zeros(len(mesh.vertices))
    for f in mesh.faces:
        a = 0.5 * np.linalg.norm(np.cross(*(mesh.vertices[f[1:]] - mesh.vertices[f[0]])))
        ref[f] += 0.25 * a / 3
    np.testing.assert_allclose(model.mass, ref, rtol=1e-5)
    np.testing.assert_allclose(model.inv_mass, 1 / ref, rtol=1e-5)


def test_constraint_sets_follow_the_mesh_topology():
    mesh = _mesh()
    model = cloth_lib.make_cloth(mesh)
    edges = {tuple(sorted(e)) for f in mesh.faces for e in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))}
    assert {tuple(sorted(e)) for e in np.asarray(model.stretch.idx)} == edges
    assert model.shear.count == len(mesh.faces)
    interior = sum(1 for e in edges if sum(set(e) <= set(f) for f in mesh.faces) == 2)
    assert model.bend.count == interior
    np.testing.assert_allclose(model.bend.rest, 0.0, atol=1e-6)  # a flat mesh
    # Every hinge (i, j, k, l): faces (i, j, k) and (j, i, l) share the edge (i, j).
    faces = {tuple(sorted(f)) for f in mesh.faces}
    for i, j, k, l in np.asarray(model.bend.idx):
        assert tuple(sorted((i, j, k))) in faces and tuple(sorted((i, j, l))) in faces


def test_stretch_compliance_is_resolution_independent():
    """Halving the spacing: the cloth's stiffness against a uniform strain stays the same.

    A uniform strain e stores 0.5 * sum_k k_e (e L_e)^2; it must equal 0.5 * Y * A * e^2 summed
    over edges in both meshes (the spring network's energy)."""
    for n in (5, 9, 17):
        model = cloth_lib.make_cloth(cloth_lib.grid_mesh(0.4, 0.4, n, n), stretch_modulus_n_m=800.0)
        k = 1.0 / np.asarray(model.stretch.compliance)
        energy_per_strain2 = 0.5 * np.sum(k * np.asarray(model.stretch.rest) ** 2)
        assert energy_per_strain2 == pytest.approx(0.5 * 800.0 * 0.16, rel=1e-5)


def test_colours_share_no_particle_and_cover_every_constraint():
    model = cloth_lib.make_cloth(_mesh())
    for cs in (model.stretch, model.shear, model.bend):
        table = np.asarray(cs.colors)
        rows = table[table < cs.count]
        assert sorted(rows.tolist()) == list(range(cs.count))
        for colour in table:
            members = colour[colour < cs.count]
            particles = np.asarray(cs.idx)[members].ravel()
            assert len(particles) == len(set(particles.tolist()))


def test_grasp_anchors_the_closest_particles_at_their_offsets():
    mesh = _mesh()
    point = np.array([0.2, 0.15, 0.25])
    chosen = cloth_lib.closest_particles(mesh.vertices, point, 3)
    d = np.linalg.norm(mesh.vertices - point, axis=1)
    assert set(chosen.tolist()) == set(np.argsort(d)[:3].tolist())
    model = cloth_lib.make_cloth(mesh, grasp_particles=chosen, grasp_point=point)
    np.testing.assert_allclose(model.grasp.offset, mesh.vertices[chosen] - point, atol=1e-6)
    with pytest.raises(ValueError, match="grasp_point"):
        cloth_lib.make_cloth(mesh, grasp_particles=chosen)
    with pytest.raises(ValueError, match="out of range"):
        cloth_lib.make_cloth(mesh, grasp_particles=[10_000], grasp_point=point)


def test_millimetre_mesh_is_caught_and_units_mm_converts():
    mesh = _mesh()
    mm = trimesh.Trimesh(mesh.vertices * 1000.0, mesh.faces, process=False)
    with pytest.raises(ValueError, match="looks like millimetres"):
        cloth_lib.make_cloth(mm)
    a = cloth_lib.make_cloth(mesh)
    b = cloth_lib.make_cloth(mm, units="mm")
    np.testing.assert_allclose(a.rest_positions, b.rest_positions, atol=1e-7)
    np.testing.assert_allclose(a.mass, b.mass, rtol=1e-5)
    np.testing.assert_allclose(a.stretch.compliance, b.stretch.compliance, rtol=1e-4)


def test_bad_meshes_are_rejected_with_the_reason():
    with pytest.raises(ValueError, match="no faces"):
        cloth_lib.make_cloth(trimesh.Trimesh(np.zeros((3, 3)), np.zeros((0, 3), int), process=False))
    v = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]) * 0.1
    with pytest.raises(ValueError, match="zero-area"):
        cloth_lib.make_cloth(trimesh.Trimesh(v, [[0, 1, 2]], process=False))
    nan = np.array([[0, 0, 0], [0.1, 0, 0], [0, np.nan, 0]])
    with pytest.raises(ValueError, match="not finite"):
        cloth_lib.make_cloth(trimesh.Trimesh(nan, [[0, 1, 2]], process=False))


def _random_hinges(rng, count):
    """Flat random hinges (i, j, k, l) in the z = 0 plane: k above the edge i-j, l below."""
    out = []
    for _ in range(count):
        xi = np.zeros(3)
        xj = np.array([rng.uniform(0.5, 1.5), 0.0, 0.0])
        xk = np.array([rng.uniform(-0.5, 1.5), rng.uniform(0.3, 1.0), 0.0])
        xl = np.array([rng.uniform(-0.5, 1.5), -rng.uniform(0.3, 1.0), 0.0])
        out.append((xi, xj, xk, xl))
    return [np.stack(c) for c in zip(*out)]


def test_isometric_bending_weights_vanish_when_flat_and_measure_the_bend_angle():
    """sum K = 0 and sum K x = 0 on a flat hinge; |sum K x| = |e| theta for a small bend."""
    rng = np.random.default_rng(3)
    xi, xj, xk, xl = _random_hinges(rng, 20)
    k = cloth_lib.isometric_bending_weights(xi, xj, xk, xl)
    np.testing.assert_allclose(k.sum(axis=1), 0.0, atol=1e-12)
    flat = np.einsum("ha,had->hd", k, np.stack([xi, xj, xk, xl], axis=1))
    np.testing.assert_allclose(flat, 0.0, atol=1e-12)
    theta = 1e-2
    c, s = np.cos(theta), np.sin(theta)
    rot = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])  # about the edge (x axis)
    bent = np.einsum("ha,had->hd", k, np.stack([xi, xj, xk, xl @ rot.T], axis=1))
    # Independent reference: the geometric dihedral angle of the bent hinge.
    angle = np.abs(np.asarray(jax.vmap(cloth_lib.dihedral_angle)(xi, xj, xk, xl @ rot.T)))
    np.testing.assert_allclose(angle, theta, rtol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(bent, axis=1), np.linalg.norm(xj - xi, axis=1) * theta,
                               rtol=1e-4)


def test_colours_are_balanced():
    """Rebalanced greedy colouring: no colour much larger than an equal share."""
    model = cloth_lib.make_cloth(cloth_lib.grid_mesh(0.5, 0.5, 24, 24))
    for cs in (model.shear, model.bend):
        colours, width = np.asarray(cs.colors).shape
        assert width <= 1.1 * cs.count / colours + 1, (cs.count, colours, width)


def test_unknown_bending_model_is_rejected():
    with pytest.raises(ValueError, match="bending must be one of"):
        cloth_lib.make_cloth(_mesh(), bending="quadratic")
