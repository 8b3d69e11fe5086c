"""Hausdorff and surface distances against brute force and analytic geometry."""

import numpy as np
import pytest
import vtk
from scipy.spatial.distance import cdist

from LungFERegLib.distance import (directed_distances, lung_height_mm, mesh_hausdorff_floor, node_set_hausdorff,
                                   point_to_surface_distance, surface_errors)
from LungFERegLib.field_of_view import backward_kept
from LungFERegLib.geometry import ImageGeometry
from LungFERegLib.io import InputError
from LungFERegLib.surfaces import from_polydata, mask_surface

from conftest import grid_around, rotation


def unit_cube_surface():
    cube = vtk.vtkCubeSource()
    cube.SetBounds(0, 1, 0, 1, 0, 1)
    triangulate = vtk.vtkTriangleFilter()
    triangulate.SetInputConnection(cube.GetOutputPort())
    clean = vtk.vtkCleanPolyData()
    clean.SetInputConnection(triangulate.GetOutputPort())
    clean.Update()
    return from_polydata(clean.GetOutput())


def sphere_surface(radius=10.0, resolution=200):
    sphere = vtk.vtkSphereSource()
    sphere.SetRadius(radius)
    sphere.SetThetaResolution(resolution)
    sphere.SetPhiResolution(resolution)
    sphere.Update()
    return from_polydata(sphere.GetOutput())


def test_directed_and_hausdorff_match_brute_force():
    rng = np.random.default_rng(0)
    for n, m in [(50, 80), (200, 120), (1, 30)]:
        a = rng.normal(size=(n, 3)) * 5
        b = rng.normal(size=(m, 3)) * 5 + 1.0
        d = cdist(a, b)
        ab, ba = d.min(axis=1), d.min(axis=0)
        np.testing.assert_allclose(directed_distances(a, b), ab, rtol=1e-12)
        result = node_set_hausdorff(a, b)
        assert result["hausdorff_mm"] == pytest.approx(max(ab.max(), ba.max()))
        assert result["a_to_b_max"] == pytest.approx(ab.max())
        assert result["b_to_a_max"] == pytest.approx(ba.max())
        assert result["hd95_mm"] == pytest.approx(max(np.percentile(ab, 95), np.percentile(ba, 95)))
        assert result["mean_mm"] == pytest.approx(np.concatenate([ab, ba]).mean())


def test_offset_surface_gives_offset():
    points, triangles = sphere_surface(10.0, resolution=60)
    offset = np.array([0.0, 0.0, 0.7])
    result = node_set_hausdorff(points + offset, points)
    assert result["hausdorff_mm"] == pytest.approx(0.7, abs=1e-9)  # vertex set shifted along the pole axis
    # a radial offset: concentric spheres, every distance is 0.5 mm
    scaled = points * (10.5 / 10.0)
    d = point_to_surface_distance(scaled, points, triangles)
    # the polygonal sphere lies inside the true sphere by at most the chord sagitta
    sagitta = 10.0 * (1 - np.cos(np.pi / 60))
    assert np.all(np.abs(d - 0.5) <= 10.5 / 10.0 * sagitta + 1e-9)


def test_point_to_cube_surface_exact():
    points, triangles = unit_cube_surface()
    queries = np.array([
        [0.5, 0.5, 0.5], [2.0, 0.5, 0.5], [2.0, 2.0, 0.5], [2.0, 2.0, 2.0],
        [-1.0, -1.0, -1.0], [0.5, 0.5, 1.3], [0.2, 0.3, 0.4], [100.0, 0.0, 0.0], [0.3, 0.3, 0.0],
    ])
    expected = [0.5, 1.0, np.sqrt(2), np.sqrt(3), np.sqrt(3), 0.3, 0.2, 99.0, 0.0]
    np.testing.assert_allclose(point_to_surface_distance(queries, points, triangles), expected, atol=1e-12)


def test_point_to_cube_surface_random_against_analytic():
    points, triangles = unit_cube_surface()
    q = np.random.default_rng(3).uniform(-2, 3, size=(5000, 3))
    outside = np.linalg.norm(np.maximum(np.maximum(-q, q - 1), 0), axis=1)
    inside = np.min(np.concatenate([q, 1 - q], axis=1), axis=1)
    expected = np.where(outside > 0, outside, inside)
    np.testing.assert_allclose(point_to_surface_distance(q, points, triangles), expected, atol=1e-10)


def test_surface_errors_for_a_scaled_sphere():
    geometry = ImageGeometry((36, 36, 36), (1.0, 1.0, 1.0), (17.5, 17.5, -17.5),
                             tuple(np.diag([-1.0, -1.0, 1.0]).ravel()))
    mask = np.linalg.norm(geometry.voxel_centres_lps(), axis=-1) <= 12.0
    true_points, true_triangles = mask_surface(mask, geometry)
    pred_points = true_points * 1.05  # a 5 % inflation, ~0.6 mm radial error
    r = np.linalg.norm(true_points, axis=1)
    result = surface_errors(pred_points, true_points, true_triangles, true_triangles,
                            characteristic_length_mm=lung_height_mm(true_points))
    per_node = result.pop("per_node_mm")
    assert per_node.shape == (pred_points.shape[0],)
    # the radial offset 0.05 r bounds each point-to-surface distance from above
    assert np.all(per_node <= 0.05 * r + 1e-9)
    assert np.median(per_node / (0.05 * r)) > 0.95
    assert result["hausdorff_mm"] == pytest.approx(node_set_hausdorff(pred_points, true_points)["hausdorff_mm"])
    assert result["hausdorff_mm"] >= result["surface_hausdorff_mm"] >= result["hd95_mm"] >= result["mean_mm"] > 0
    assert result["hausdorff_percent"] == pytest.approx(100 * result["hausdorff_mm"] / result["characteristic_length_mm"])
    assert result["characteristic_length_mm"] == pytest.approx(np.ptp(true_points[:, 2]))
    assert all(isinstance(value, float) for value in result.values())  # JSON-ready once per_node_mm is popped
    # without predicted triangles the true->pred direction is node-set (>= point-to-surface)
    nodes_only = surface_errors(pred_points, true_points, true_triangles, characteristic_length_mm=24.0)
    assert nodes_only["mean_mm"] >= result["mean_mm"]


def test_identical_surfaces_have_zero_error():
    points, triangles = sphere_surface(5.0, resolution=30)
    result = surface_errors(points, points, triangles, triangles, characteristic_length_mm=10.0)
    assert result["hausdorff_mm"] == 0.0
    assert result["hd95_mm"] < 1e-9 and result["mean_mm"] < 1e-9


def test_bad_input_raises():
    with pytest.raises(InputError):
        directed_distances(np.zeros((0, 3)), np.zeros((3, 3)))
    with pytest.raises(InputError):
        node_set_hausdorff(np.zeros((4, 2)), np.zeros((3, 3)))
    points, triangles = unit_cube_surface()
    with pytest.raises(InputError, match="characteristic_length_mm"):
        surface_errors(points, points, triangles, characteristic_length_mm=0.0)


def test_mesh_hausdorff_floor_shrinks_with_the_mesh_and_sees_a_fin_thinner_than_the_lattice():
    """The floor of a smooth shape falls as the lattice refines; a thin fin that no lattice tet can
    hold stays in the surface and sets the floor (the costophrenic-recess case of real lungs)."""
    direction = rotation([1, 2, 3], 25.0)
    geometry = grid_around((4.0, -3.0, 2.0), 23.0, (0.5, 0.6, 0.7), tuple(direction.ravel()))
    body = (geometry.voxel_centres_lps() - np.array([4.0, -3.0, 2.0])) @ direction  # a rotated body frame
    sphere = np.linalg.norm(body, axis=-1) <= 11.0
    fin = (np.abs(body[..., 2]) <= 0.8) & (np.abs(body[..., 1]) <= 6.0) & (body[..., 0] > 0) & (body[..., 0] <= 21.0)
    floors, points_of = {}, {}
    for name, mask in {"sphere": sphere, "fin": sphere | fin}.items():
        points_of[name] = mask_surface(mask, geometry, size_mm=min(geometry.spacing))[0]
        for h in (4.0, 2.0):
            floors[name, h] = mesh_hausdorff_floor(mask, geometry, h, points_of[name], characteristic_length_mm=22.0)
    coarse, fine = floors["sphere", 4.0], floors["sphere", 2.0]
    assert fine["hausdorff_mm"] < coarse["hausdorff_mm"] < 0.75 * 4.0  # about the circumradius of a facet
    assert fine["tets"] > 4 * coarse["tets"]
    assert coarse["hausdorff_percent"] == pytest.approx(100 * coarse["hausdorff_mm"] / 22.0)
    assert coarse["mesh_size_mm"] == 4.0
    nodes = coarse.pop("boundary_points")
    assert coarse["a_to_b_max"] == pytest.approx(directed_distances(nodes, points_of["sphere"]).max())
    assert all(isinstance(value, (int, float, str, type(None))) for value in coarse.values())  # JSON-ready
    assert coarse["mesher"] == "stuffing" and coarse["surface_size_mm"] is None
    # the fin's tip (10 mm beyond the sphere) is surface that no 4 mm node comes near
    fin_floor = floors["fin", 4.0]
    assert fin_floor["b_to_a_max"] > 5.0
    assert fin_floor["b_to_a_max"] > fin_floor["a_to_b_max"]
    assert fine["hausdorff_mm"] < floors["fin", 2.0]["hausdorff_mm"] < fin_floor["hausdorff_mm"] - 3.0
    with pytest.raises(InputError, match="characteristic_length_mm"):
        mesh_hausdorff_floor(sphere, geometry, 4.0, points_of["sphere"], characteristic_length_mm=0.0)


def directed_nearest(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Index of the nearest point of b (m, 3) to each point of a (n, 3), by brute force."""
    return cdist(a, b).argmin(axis=1)


def test_surface_errors_over_the_real_surface_and_the_whole():
    """Predicted points on a sphere of 10 mm, 0.1 mm out, two of them 4 mm out and one true vertex
    3 mm in, marked as not real (the true vertices nearest those two nodes with them, as
    ``field_of_view.backward_kept`` does): the statistics over the real points ignore them,
    ``whole_surface`` does not (the real figure is the node spacing, 0.8 mm, where the two nodes
    are missing), and ``left_out`` counts them; per_node_mm still has every node."""
    points, triangles = sphere_surface(10.0, resolution=40)
    predicted = points * 1.01  # 0.1 mm out everywhere
    far = [0, 5]
    predicted[far] *= 1.4 / 1.01
    true_points = points.copy()
    true_points[7] *= 0.7
    pred_kept = np.ones(len(points), bool)
    pred_kept[far] = False
    true_real = np.ones(len(points), bool)
    true_real[7] = False
    true_kept = backward_kept(true_real, directed_nearest(true_points, predicted), pred_kept)
    errors = surface_errors(predicted, true_points, triangles, triangles, characteristic_length_mm=20.0,
                            pred_kept=pred_kept, true_kept=true_kept)
    assert errors["hausdorff_mm"] < 0.9 and errors["surface_hausdorff_mm"] < 0.9
    assert errors["hausdorff_percent"] == pytest.approx(5 * errors["hausdorff_mm"])
    assert errors["whole_surface"]["hausdorff_mm"] == pytest.approx(4.0, abs=0.05)
    assert errors["whole_surface"]["mean_mm"] > errors["mean_mm"]
    assert errors["left_out"] == {"predicted_nodes": 2, "ei_vertices": int(np.count_nonzero(~true_kept))}
    assert np.count_nonzero(~true_kept) == 1  # no true vertex is nearer a spike than its neighbours
    assert errors["per_node_mm"].shape == (len(points),) and errors["per_node_mm"][far].min() > 3.5
    plain = surface_errors(predicted, true_points, triangles, triangles, characteristic_length_mm=20.0)
    assert "whole_surface" not in plain and plain["hausdorff_mm"] == errors["whole_surface"]["hausdorff_mm"]
    with pytest.raises(InputError, match="no real lung surface"):
        surface_errors(predicted, true_points, triangles, characteristic_length_mm=20.0,
                       pred_kept=np.zeros(len(points), bool))
