"""Tests of vhr_jax.tasks.garments: the gown mesh, cloth sizes and the plates' exact SDF grids."""

import numpy as np
import pytest
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from vhr_jax.tasks import garments

#: Our revolved-profile SDF against trimesh's mesh distance (the mesh is a 64-gon revolve) [m].
PLATE_SDF_ATOL_M = 5e-4


@pytest.mark.parametrize("spacing", [0.015, 0.06])
def test_gown_is_one_connected_sheet_with_an_open_armhole_and_sleeve(spacing):
    config = garments.GownConfig(spacing_m=spacing)
    mesh, grasp, point = garments.gown_mesh(config)
    edges_graph = mesh.edges_unique
    graph = coo_matrix((np.ones(len(edges_graph)), tuple(edges_graph.T)), shape=(len(mesh.vertices),) * 2)
    assert connected_components(graph, directed=False)[0] == 1
    edges = mesh.edges_unique_length
    assert edges.max() < garments.MAX_EDGE_SPACINGS * spacing and edges.min() > 0.3 * spacing
    assert mesh.area_faces.min() > 0
    # Open boundary loops: the panel border, the armhole is sewn (not a border), the cuff is.
    boundary = trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)
    boundary_vertices = np.unique(mesh.edges_sorted[boundary])
    n = config.armhole_count
    assert not np.isin(np.arange(n), boundary_vertices).any()  # armhole: panel + sleeve
    cuff = np.asarray(mesh.vertices)[-n:]
    np.testing.assert_allclose(cuff[:, 0], config.sleeve_length_m)
    np.testing.assert_allclose(np.linalg.norm(cuff[:, 1:], axis=1), config.cuff_radius_m, rtol=1e-6)
    assert np.isin(np.arange(len(mesh.vertices) - n, len(mesh.vertices)), boundary_vertices).all()
    # The grasp holds the top arc of the armhole around the grasp point.
    top = np.asarray(mesh.vertices)[grasp]
    assert np.all(np.linalg.norm(top - point, axis=1) <= 2 * config.armhole_radius_m * np.sin(np.deg2rad(20.1)))
    assert len(grasp) >= 2


def test_default_gown_is_large():
    """A real gown's front (0.70 x 1.06 m panel less the armhole, a 45 cm sleeve as a frustum):
    the mesh area equals that within 2 % (the armhole and sleeve rings are inscribed polygons)."""
    config = garments.GownConfig()
    mesh, _, _ = garments.gown_mesh(config)
    y0, y1, z0, z1 = config.panel_extent_m
    r0, r1, length = config.armhole_radius_m, config.cuff_radius_m, config.sleeve_length_m
    panel = (y1 - y0) * (z1 - z0) - np.pi * r0**2
    sleeve = np.pi * (r0 + r1) * np.hypot(length, r0 - r1)
    assert (y1 - y0, z1 - z0) == pytest.approx((0.70, 1.06))
    assert mesh.area == pytest.approx(panel + sleeve, rel=0.02)
    assert 4000 < len(mesh.vertices) < 5500


def test_gown_config_is_validated():
    with pytest.raises(ValueError, match="cuff_radius_m"):
        garments.GownConfig(cuff_radius_m=0.2)
    with pytest.raises(ValueError, match="panel_extent_m"):
        garments.GownConfig(panel_extent_m=(-0.05, 0.4, -0.7, 0.15))


@pytest.mark.parametrize("plate", garments.PLATES, ids=lambda p: p.name)
def test_plate_sdf_matches_trimesh_and_the_grid_matches_the_sdf(plate):
    mesh = garments.plate_mesh(plate, sections=128)
    assert mesh.is_watertight and mesh.volume > 0
    rng = np.random.default_rng(0)
    r = plate.radius_m
    x = rng.uniform([-1.2 * r, -1.2 * r, -0.02], [1.2 * r, 1.2 * r, 0.07], (300, 3))
    ours = garments.plate_sdf(plate, x)
    reference = -trimesh.proximity.signed_distance(mesh, x)
    np.testing.assert_allclose(ours, reference, atol=PLATE_SDF_ATOL_M)
    origin, spacing, values = garments.plate_grids(24)
    m = garments.PLATES.index(plate)
    idx = rng.integers(0, 24, (50, 3))
    nodes = origin[m] + spacing[m] * idx
    np.testing.assert_allclose(values[m][tuple(idx.T)], garments.plate_sdf(plate, nodes), atol=1e-6)


def test_plates_differ_in_size_and_depth():
    radii = [p.radius_m for p in garments.PLATES]
    depths = [max(z for _, z in p.top) - p.top[0][1] for p in garments.PLATES]
    assert len(set(radii)) == 3 and max(depths) > 2 * min(depths)
