"""Tests for LungFERegLib.meshing: isosurface stuffing of lung-like masks."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import grid_around
from scipy import ndimage
from scipy.spatial.transform import Rotation

from LungFERegLib import masks, meshing
from LungFERegLib.geometry import ImageGeometry
from LungFERegLib.io import InputError
from LungFERegLib.mesh import (
    TetMesh,
    TET_FACES,
    boundary_facets,
    face_neighbours,
    facet_normals,
    tet_signed_volumes,
)

IDENTITY = (1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0)
FLIP_XY = (-1.0, 0, 0, 0, -1.0, 0, 0, 0, 1.0)
OBLIQUE = tuple(Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix().ravel())
CENTRE = np.array([3.31, -5.17, 7.73])




def ellipsoid_mask(semi_axes, spacing, direction, centre=CENTRE):
    g = grid_around(centre, 1.2 * max(semi_axes) + 3 * max(spacing), spacing, direction)
    x = (g.voxel_centres_lps() - centre) / np.asarray(semi_axes)
    return np.einsum("...i,...i->...", x, x) < 1.0, g


def lung_like_mask(spacing, direction):
    """A half-ellipsoid (apex up, +z superior) whose base is a concave diaphragm dome."""
    g = grid_around(CENTRE, 32.0, spacing, direction)
    x = g.voxel_centres_lps() - CENTRE
    body = (x[..., 0] / 18) ** 2 + (x[..., 1] / 24) ** 2 + (x[..., 2] / 28) ** 2 < 1
    dome = x[..., 2] > -12 + 10 * np.exp(-(x[..., 0] ** 2 + x[..., 1] ** 2) / (2 * 9.0 ** 2))
    return body & dome, g


def boundary_is_closed_manifold(tets: np.ndarray) -> bool:
    """Every edge of the boundary triangulation lies in exactly two boundary triangles."""
    facets, _ = boundary_facets(tets)
    edges = np.sort(facets[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return bool((counts == 2).all())


def test_face_neighbours_and_boundary_facets_on_a_meshed_sphere():
    mask, g = ellipsoid_mask((9.0, 9.0, 9.0), (1.0, 1.0, 1.0), IDENTITY)
    mesh = meshing.mesh_mask(mask, g, size_mm=2.5)
    tets = mesh.tets
    neighbours = face_neighbours(tets)
    faces = np.sort(tets[:, TET_FACES], axis=2)  # (m, 4, 3)
    t, a = np.nonzero(neighbours >= 0)
    s = neighbours[t, a]
    # the neighbour holds the same face and points back
    back = np.nonzero((faces[s] == faces[t, a][:, None, :]).all(axis=2))
    assert back[0].size == t.size and np.array_equal(neighbours[s[back[0]], back[1]], t[back[0]])
    # the boundary faces are exactly the faces that occur once
    _, inverse, counts = np.unique(faces.reshape(-1, 3), axis=0, return_inverse=True, return_counts=True)
    assert np.array_equal(counts[inverse.ravel()].reshape(-1, 4) == 1, neighbours < 0)
    facets, owner = boundary_facets(tets)
    assert facets.shape[0] == int((neighbours < 0).sum())
    assert np.all(np.isin(facets, tets[owner]).reshape(-1, 3).all(axis=1))
    # outward orientation: the divergence theorem gives sum(A n . c) = 3 V
    normals, areas = facet_normals(mesh.points, facets)
    centroids = mesh.points[facets].mean(axis=1)
    flux = np.sum(areas * np.einsum("ij,ij->i", normals, centroids - CENTRE))
    assert flux == pytest.approx(3.0 * tet_signed_volumes(mesh.points, tets).sum(), rel=1e-9)


def check_quality_bars(mesh: TetMesh, phi, geometry, h, mask_volume, n_components, volume_rtol=0.01):
    q = meshing.mesh_quality(mesh)
    assert q.inverted_elements == 0
    assert q.min_volume_mm3 > 1e-6 * h ** 3
    assert q.min_dihedral_deg >= 10.0
    assert q.n_below_10_deg == 0
    assert q.max_dihedral_deg < 170.0
    assert meshing.boundary_isosurface_error(mesh, phi, geometry) <= 0.1 * h
    assert q.volume_mm3 == pytest.approx(mask_volume, rel=volume_rtol)
    assert q.n_components == n_components
    assert np.unique(mesh.tets).size == mesh.n_nodes  # only used nodes
    assert boundary_is_closed_manifold(mesh.tets)
    return q


def test_sphere_volume_and_area_converge():
    radius = 10.0
    mask, g = ellipsoid_mask((radius,) * 3, (0.5, 0.5, 0.5), IDENTITY)
    volume_errors, area_errors = [], []
    for h in (4.0, 2.0, 1.0):
        phi = masks.lung_level_set(mask, g, 0.25 * h)
        mesh = meshing.mesh_level_set(phi, g, h)
        facets, _ = boundary_facets(mesh.tets)
        _, areas = facet_normals(mesh.points, facets)
        volume = tet_signed_volumes(mesh.points, mesh.tets).sum()
        volume_errors.append(abs(volume / (4 / 3 * np.pi * radius ** 3) - 1))
        area_errors.append(abs(areas.sum() / (4 * np.pi * radius ** 2) - 1))
    assert volume_errors[0] > volume_errors[1] > volume_errors[2]
    assert area_errors[0] > area_errors[2]
    assert volume_errors[-1] < 0.01
    assert area_errors[-1] < 0.015


def test_ellipsoid_volume_converges():
    semi = np.array([12.0, 8.0, 6.0])
    mask, g = ellipsoid_mask(semi, (0.6, 0.6, 0.6), FLIP_XY)
    errors = []
    for h in (3.0, 1.5, 0.75):
        phi = masks.lung_level_set(mask, g, 0.25 * h)
        mesh = meshing.mesh_level_set(phi, g, h)
        errors.append(abs(tet_signed_volumes(mesh.points, mesh.tets).sum() / (4 / 3 * np.pi * semi.prod()) - 1))
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 0.01


def test_quality_bars_ellipsoid_flipped_direction():
    mask, g = ellipsoid_mask((14.0, 10.0, 8.0), (1.0, 1.0, 1.0), FLIP_XY)
    h = 2.0
    phi = masks.lung_level_set(mask, g, 0.5 * h)
    mesh = meshing.mesh_level_set(phi, g, h)
    check_quality_bars(mesh, phi, g, h, masks.mask_volume_mm3(mask, g), 1)
    # the mesh sits where the mask is in the world (LPS), whatever the direction matrix
    assert np.allclose(mesh.points.mean(axis=0), CENTRE, atol=0.3)
    assert np.ptp(mesh.points, axis=0) == pytest.approx([28.0, 20.0, 16.0], abs=1.0)


def test_quality_bars_oblique_anisotropic():
    mask, g = ellipsoid_mask((16.0, 12.0, 10.0), (0.8, 1.2, 2.0), OBLIQUE)
    h = 2.0
    phi = masks.lung_level_set(mask, g, 0.5 * h)
    mesh = meshing.mesh_level_set(phi, g, h)
    check_quality_bars(mesh, phi, g, h, masks.mask_volume_mm3(mask, g), 1)
    assert np.allclose(mesh.points.mean(axis=0), CENTRE, atol=0.3)


def test_two_blobs_give_two_components():
    g = grid_around(CENTRE, 30.0, (1.0, 1.2, 1.5), FLIP_XY)
    x = g.voxel_centres_lps() - CENTRE
    left = np.linalg.norm(x - [-13, 0, 0], axis=-1) < 9
    right = np.linalg.norm((x - [13, 2, 1]) / [1, 1.3, 1.5], axis=-1) < 8
    mask = left | right
    h = 1.5
    phi = masks.lung_level_set(mask, g, 0.5 * h)
    mesh = meshing.mesh_level_set(phi, g, h)
    check_quality_bars(mesh, phi, g, h, masks.mask_volume_mm3(mask, g), 2)


def test_lung_like_shape_via_mesh_mask():
    mask, g = lung_like_mask((1.0, 1.0, 1.5), OBLIQUE)
    h = 2.0
    mesh = meshing.mesh_mask(mask, g, size_mm=h)
    phi = masks.lung_level_set(mask, g, 0.5 * h)  # mesh_mask's default smoothing
    q = check_quality_bars(mesh, phi, g, h, masks.mask_volume_mm3(mask, g), 1)
    json.dumps(q.as_dict())


def test_same_shape_on_differently_oriented_grids_has_same_volume():
    semi = (13.0, 9.0, 7.0)
    volumes = []
    for spacing, direction in (((1.0, 1.0, 1.0), IDENTITY), ((0.8, 1.2, 1.6), OBLIQUE)):
        mask, g = ellipsoid_mask(semi, spacing, direction)
        mesh = meshing.mesh_mask(mask, g, size_mm=1.5)
        volumes.append(tet_signed_volumes(mesh.points, mesh.tets).sum())
        assert volumes[-1] == pytest.approx(masks.mask_volume_mm3(mask, g), rel=0.01)
    # the two voxelisations of this small shape differ by ~0.5 %; the meshes agree as well
    assert volumes[0] == pytest.approx(volumes[1], rel=0.01)
    assert volumes[0] == pytest.approx(4 / 3 * np.pi * np.prod(semi), rel=0.02)


def test_random_level_sets_keep_angle_bounds_and_conformity():
    rng = np.random.default_rng(7)
    g = ImageGeometry(size=(28, 28, 28), spacing=(1.0, 1.0, 1.0), origin=(0, 0, 0), direction=OBLIQUE)
    worst = 180.0
    for _ in range(6):
        field = ndimage.gaussian_filter(rng.standard_normal(g.array_shape), rng.uniform(1.5, 3.0))
        phi = field / field.std() + rng.uniform(-0.5, 0.5)
        phi[:3], phi[-3:], phi[:, :3], phi[:, -3:], phi[:, :, :3], phi[:, :, -3:] = (1.0,) * 6
        h = rng.uniform(1.0, 2.5)
        mesh = meshing.mesh_level_set(phi.astype(np.float32), g, h)
        angles = meshing.dihedral_angles_deg(mesh.points, mesh.tets)
        worst = min(worst, angles.min())
        assert (tet_signed_volumes(mesh.points, mesh.tets) > 0).all()
        # conforming: no face in more than two tets (random fields may pinch at an edge or vertex,
        # so the boundary need not be a manifold here)
        faces = np.sort(mesh.tets[:, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]].reshape(-1, 3), axis=1)
        assert np.unique(faces, axis=0, return_counts=True)[1].max() <= 2
        assert meshing.boundary_isosurface_error(mesh, phi, g) < 1e-4 * h
    assert worst >= 10.7  # the paper's bound


def test_stencil_table_covers_the_inside_of_a_planar_cut_exactly():
    """A linear phi is reproduced exactly by trilinear interpolation, so the mesh of a slab
    {|n . x - c| < w} must have exactly the slab's volume inside the lattice box."""
    g = ImageGeometry(size=(40, 40, 40), spacing=(1, 1, 1), origin=(0, 0, 0), direction=IDENTITY)
    n = np.array([0.3, 0.5, 0.81])
    n /= np.linalg.norm(n)
    x = g.voxel_centres_lps()
    phi = np.abs(x @ n - (x @ n).mean()) - 6.0  # |linear| is not trilinear only at its kink, inside
    phi = np.maximum(phi, np.abs(x - 19.5).max(axis=-1) - 12.2)  # cut to a box (kinks outside too)
    mesh = meshing.mesh_level_set(phi.astype(np.float32), g, 1.7)
    assert (tet_signed_volumes(mesh.points, mesh.tets) > 0).all()
    assert boundary_is_closed_manifold(mesh.tets)
    facets, _ = boundary_facets(mesh.tets)
    normals, areas = facet_normals(mesh.points, facets)
    # divergence theorem: the volume from the boundary alone equals the sum of the tets
    centroids = mesh.points[facets].mean(axis=1)
    volume_from_boundary = np.sum(np.einsum("ij,ij->i", centroids, normals) * areas) / 3.0
    assert tet_signed_volumes(mesh.points, mesh.tets).sum() == pytest.approx(volume_from_boundary, rel=1e-9)


def test_default_mesh_size_targets_tet_count():
    mask, g = ellipsoid_mask((16.0, 12.0, 10.0), (1.0, 1.0, 1.0), IDENTITY)
    h = meshing.default_mesh_size(mask, g, target_tets=20_000)
    mesh = meshing.mesh_mask(mask, g, size_mm=h)
    assert 0.75 * 20_000 < mesh.n_tets < 1.3 * 20_000
    assert meshing.default_mesh_size(mask, g, target_tets=10 ** 9) == pytest.approx(1.0)


def test_progress_is_reported_monotonically():
    mask, g = ellipsoid_mask((8.0, 8.0, 8.0), (1.0, 1.0, 1.0), IDENTITY)
    calls = []
    meshing.mesh_mask(mask, g, size_mm=2.0, progress=lambda f, m: calls.append((f, m)))
    fractions = [f for f, _ in calls]
    assert fractions == sorted(fractions) and fractions[0] == 0.0 and fractions[-1] == 1.0


def test_bad_input_raises_input_error():
    g = ImageGeometry(size=(10, 10, 10), spacing=(1, 1, 1), origin=(0, 0, 0), direction=IDENTITY)
    with pytest.raises(InputError, match="empty"):
        meshing.mesh_mask(np.zeros(g.array_shape, bool), g, size_mm=2.0)
    with pytest.raises(InputError, match="no inside"):
        meshing.mesh_level_set(np.ones(g.array_shape, np.float32), g, 2.0)
    with pytest.raises(InputError, match="positive"):
        meshing.mesh_level_set(-np.ones(g.array_shape, np.float32), g, 0.0)
    with pytest.raises(InputError, match="shape"):
        meshing.mesh_level_set(-np.ones((9, 10, 11), np.float32), g, 2.0)


def _squashed(mesh: TetMesh, fraction: float) -> tuple[TetMesh, int]:
    """The mesh with one interior node moved ``fraction`` of the way to the opposite face of one
    of its tets (a sliver), and that node."""
    facets, _ = boundary_facets(mesh.tets)
    interior = np.setdiff1d(np.unique(mesh.tets), facets)
    node = int(interior[len(interior) // 2])
    tet = mesh.tets[np.flatnonzero(np.any(mesh.tets == node, axis=1))[0]]
    face = mesh.points[tet[tet != node]]
    normal = np.cross(face[1] - face[0], face[2] - face[0])
    normal /= np.linalg.norm(normal)
    height = np.dot(mesh.points[node] - face[0], normal)
    points = mesh.points.copy()
    points[node] -= fraction * height * normal
    return TetMesh(points, mesh.tets), node


def test_relax_slivers_lifts_an_interior_sliver_above_10_degrees_without_touching_the_boundary():
    mask, g = ellipsoid_mask((9.0, 8.0, 7.0), (1.0, 1.2, 0.9), OBLIQUE)
    clean = meshing.mesh_mask(mask, g, size_mm=2.5)
    squashed, node = next((m, n) for m, n in (_squashed(clean, f) for f in (0.9, 0.85, 0.8, 0.7))
                          if meshing.mesh_quality(m).inverted_elements == 0)
    assert meshing.mesh_quality(squashed).min_dihedral_deg < 8.0
    relaxed = meshing.relax_slivers(squashed)
    quality = meshing.mesh_quality(relaxed)
    assert quality.min_dihedral_deg >= 10.0 and quality.inverted_elements == 0
    moved = np.flatnonzero(np.any(relaxed.points != squashed.points, axis=1))
    assert moved.tolist() == [node]  # only the sliver's interior node; the boundary stays put
    np.testing.assert_allclose(quality.volume_mm3, meshing.mesh_quality(squashed).volume_mm3, rtol=1e-12)
    np.testing.assert_array_equal(relaxed.tets, squashed.tets)
    # a mesh with nothing below the bar is returned as it is
    np.testing.assert_array_equal(meshing.relax_slivers(clean).points, clean.points)


def test_relax_slivers_leaves_a_sliver_of_boundary_nodes_alone():
    """Four nearly coplanar boundary nodes: nothing may move (it would change the surface)."""
    points = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.05]], dtype=float)
    sliver = TetMesh(points, np.array([[0, 1, 2, 3]]))
    if tet_signed_volumes(points, sliver.tets)[0] < 0:
        sliver = TetMesh(points, np.array([[0, 2, 1, 3]]))
    relaxed = meshing.relax_slivers(sliver)
    np.testing.assert_array_equal(relaxed.points, sliver.points)
