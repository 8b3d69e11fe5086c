"""Mask surfaces: watertight, outward, accurate on rotated/reflected anisotropic grids."""

import numpy as np
import pytest
import vtk
from scipy.spatial.transform import Rotation

from LungFERegLib.geometry import ImageGeometry
from LungFERegLib.io import InputError
from LungFERegLib.masks import lung_level_set
from LungFERegLib.surfaces import (enclosed_volume, from_polydata, is_watertight, level_set_surface, mask_surface,
                                   surface_area, to_polydata, vertex_normals)

SPACING = (0.8, 1.1, 1.4)
GRIDS = {
    "flip_xy": np.diag([-1.0, -1.0, 1.0]),
    "oblique": Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix(),
    "reflected_oblique": np.diag([1.0, 1.0, -1.0]) @ Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix(),
}


def sphere_mask(direction: np.ndarray, radius: float = 10.0, centre_ijk=(19.3, 15.2, 12.4)):
    geometry = ImageGeometry((40, 32, 26), SPACING, (12.0, -30.0, 5.0), tuple(direction.ravel()))
    centre = geometry.index_to_lps(np.array([centre_ijk]))[0]
    mask = np.linalg.norm(geometry.voxel_centres_lps() - centre, axis=-1) <= radius
    return mask, geometry, centre


@pytest.mark.parametrize("name", list(GRIDS))
@pytest.mark.parametrize("size_mm", [None, 1.0])
def test_sphere_surface_matches_analytic(name, size_mm):
    radius = 10.0
    mask, geometry, centre = sphere_mask(GRIDS[name], radius)
    calls = []
    points, triangles = mask_surface(mask, geometry, size_mm=size_mm,
                                     progress=lambda fraction, message: calls.append(fraction))
    assert calls[0] == 0.0 and calls[-1] == 1.0 and calls == sorted(calls)
    assert is_watertight(triangles)
    volume = enclosed_volume(points, triangles)
    assert volume > 0  # outward, even with a reflecting direction matrix
    assert volume == pytest.approx(4 / 3 * np.pi * radius**3, rel=0.03)
    assert surface_area(points, triangles) == pytest.approx(4 * np.pi * radius**2, rel=0.03)
    r = np.linalg.norm(points - centre, axis=1)
    assert np.abs(r - radius).max() < 0.5 * max(SPACING)
    assert abs(np.mean(r - radius)) < 0.1
    normals = vertex_normals(points, triangles)
    assert np.einsum("ij,ij->i", normals, (points - centre) / r[:, None]).min() > 0.9


@pytest.mark.parametrize("size_mm", [1.3, 2.2, 3.1, 4.7])
def test_level_set_surface_is_closed_keeps_the_volume_and_sits_on_the_sphere(size_mm):
    """Triangles of about size_mm on the zero set of the volume-keeping level set, for resampling
    steps of 1.6-6 voxels (a step longer than the crop's margin once left the surface open where
    the last sample fell short of the lung's end), also where the sphere is cut by the grid. The
    contour of the resampled level set cuts corners: its volume falls short by about (s / R)^2
    (measured 1.3 / 4.7 / 9.4 % at s = 1.3 / 2.2 / 3.1 mm, R = 9 mm)."""
    radius = 9.0
    for centre_ijk in ((19.3, 15.2, 12.4), (3.0, 15.2, 12.4)):
        mask, geometry, centre = sphere_mask(GRIDS["reflected_oblique"], radius, centre_ijk)
        phi = lung_level_set(mask, geometry, 1.0)
        points, triangles = level_set_surface(phi, geometry, size_mm)
        assert is_watertight(triangles)
        volume = enclosed_volume(points, triangles)
        assert volume > 0
        edges = np.linalg.norm(points[triangles] - points[np.roll(triangles, 1, axis=1)], axis=2)
        assert 0.4 * size_mm < np.median(edges) < 1.2 * size_mm
        if centre_ijk[0] > 10 and size_mm < 4:
            expected = mask.sum() * np.prod(SPACING)
            assert 1 - 1.2 * (size_mm / radius) ** 2 - 0.01 < volume / expected < 1.005
            r = np.linalg.norm(points - centre, axis=1)
            assert np.abs(r - radius).max() < 0.1 * size_mm**2 + 0.4
    with pytest.raises(InputError, match="no inside"):
        level_set_surface(np.ones_like(phi), geometry, 2.0)


def test_mask_touching_border_is_closed():
    mask, geometry, centre = sphere_mask(GRIDS["oblique"], radius=10.0, centre_ijk=(3.0, 15.2, 12.4))
    assert mask[:, :, 0].any()  # the sphere is cut by the grid's i = 0 face
    points, triangles = mask_surface(mask, geometry)
    assert is_watertight(triangles)
    assert enclosed_volume(points, triangles) == pytest.approx(mask.sum() * np.prod(SPACING), rel=0.05)


def test_two_components_both_closed_and_outward():
    geometry = ImageGeometry((30, 20, 20), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), tuple(np.eye(3).ravel()))
    x = geometry.voxel_centres_lps()
    mask = (np.linalg.norm(x - (7, 10, 10), axis=-1) < 5.5) | (np.linalg.norm(x - (22, 10, 10), axis=-1) < 5.5)
    points, triangles = mask_surface(mask, geometry)
    assert is_watertight(triangles)
    assert enclosed_volume(points, triangles) == pytest.approx(2 * 4 / 3 * np.pi * 5.5**3, rel=0.05)


def test_is_watertight_detects_holes_and_flips():
    cube = vtk.vtkCubeSource()
    triangulate = vtk.vtkTriangleFilter()
    triangulate.SetInputConnection(cube.GetOutputPort())
    clean = vtk.vtkCleanPolyData()
    clean.SetInputConnection(triangulate.GetOutputPort())
    clean.Update()
    points, triangles = from_polydata(clean.GetOutput())
    assert triangles.shape == (12, 3) and is_watertight(triangles)
    assert enclosed_volume(points, triangles) == pytest.approx(1.0)
    assert not is_watertight(triangles[1:])  # a hole
    flipped = triangles.copy()
    flipped[0] = flipped[0, [0, 2, 1]]
    assert not is_watertight(flipped)  # inconsistent orientation
    assert not is_watertight(np.vstack([triangles, triangles]))  # every edge shared by four triangles
    assert is_watertight(np.vstack([triangles, triangles + 8]))  # two separate closed cubes
    assert enclosed_volume(points, triangles[:, [0, 2, 1]]) == pytest.approx(-1.0)
    assert surface_area(points, triangles) == pytest.approx(6.0)


def test_polydata_round_trip():
    rng = np.random.default_rng(1)
    points = rng.normal(size=(20, 3))
    triangles = rng.integers(0, 20, size=(30, 3))
    displacement = rng.normal(size=(20, 3))
    polydata = to_polydata(points, triangles, {"displacement": displacement})
    assert polydata.GetPointData().GetArray("displacement").GetNumberOfComponents() == 3
    p2, t2 = from_polydata(polydata)
    np.testing.assert_array_equal(p2, points)
    np.testing.assert_array_equal(t2, triangles)


def test_bad_masks_raise():
    mask, geometry, _ = sphere_mask(GRIDS["flip_xy"])
    with pytest.raises(InputError, match="empty"):
        mask_surface(np.zeros_like(mask), geometry)
    with pytest.raises(InputError, match="shape"):
        mask_surface(mask[:-1], geometry)
