"""Tests for LungFERegLib.masks: clean-up, volume, height, smoothed signed distance."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import grid_around
from scipy import ndimage
from scipy.spatial.transform import Rotation

from LungFERegLib import masks
from LungFERegLib.geometry import ImageGeometry
from LungFERegLib.io import InputError

IDENTITY = (1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0)
FLIP_XY = (-1.0, 0, 0, 0, -1.0, 0, 0, 0, 1.0)
OBLIQUE = tuple(Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix().ravel())




def sphere_mask(radius, spacing, direction, centre=(3.3, -5.1, 7.7)):
    g = grid_around(centre, 1.3 * radius + 3 * max(spacing), spacing, direction)
    r = np.linalg.norm(g.voxel_centres_lps() - np.asarray(centre), axis=-1)
    return r < radius, g, r - radius


def supersampled_volume(phi, geometry, factor=5):
    """Volume (mm^3) of {trilinear phi < 0} by counting factor^3 sub-points per voxel."""
    axes = [(np.arange(n * factor) + 0.5) / factor - 0.5 for n in phi.shape]
    k, j, i = np.meshgrid(*axes, indexing="ij")
    values = ndimage.map_coordinates(phi, [k.ravel(), j.ravel(), i.ravel()], order=1, mode="nearest")
    return np.count_nonzero(values < 0) * geometry.voxel_volume_mm3 / factor ** 3


def test_clean_drops_speck_fills_hole_and_counts_components():
    g = ImageGeometry(size=(40, 30, 20), spacing=(1.0, 1.5, 2.0), origin=(0, 0, 0), direction=FLIP_XY)
    m = np.zeros(g.array_shape, bool)
    m[3:17, 3:14, 3:18] = True  # lung 1
    m[3:17, 16:27, 22:37] = True  # lung 2
    hole = (slice(8, 11), slice(6, 9), slice(8, 12))
    m[hole] = False  # an airway cavity enclosed by lung 1
    m[1, 1, 38] = True  # a one-voxel speck
    clean, kept = masks.clean_lung_mask(m, g)
    assert kept == 2
    assert not clean[1, 1, 38]
    assert clean[hole].all()
    expected = np.zeros_like(m)
    expected[3:17, 3:14, 3:18] = True
    expected[3:17, 16:27, 22:37] = True
    assert np.array_equal(clean, expected)


def test_clean_uses_26_connectivity():
    g = ImageGeometry(size=(10, 10, 10), spacing=(1, 1, 1), origin=(0, 0, 0), direction=IDENTITY)
    m = np.zeros(g.array_shape, bool)
    m[1:4, 1:4, 1:4] = True
    m[4:7, 4:7, 4:7] = True  # touches the first block at one corner only
    _, kept = masks.clean_lung_mask(m, g)
    assert kept == 1


@pytest.mark.parametrize("func", [
    lambda m, g: masks.clean_lung_mask(m, g),
    lambda m, g: masks.mask_volume_mm3(m, g),
    lambda m, g: masks.superior_inferior_extent_mm(m, g),
    lambda m, g: masks.lung_level_set(m, g, 1.0),
])
def test_empty_mask_raises_input_error(func):
    g = ImageGeometry(size=(8, 8, 8), spacing=(1, 1, 1), origin=(0, 0, 0), direction=IDENTITY)
    with pytest.raises(InputError, match="empty"):
        func(np.zeros(g.array_shape, bool), g)


def test_wrong_shape_raises_input_error():
    g = ImageGeometry(size=(8, 9, 10), spacing=(1, 1, 1), origin=(0, 0, 0), direction=IDENTITY)
    with pytest.raises(InputError, match="shape"):
        masks.mask_volume_mm3(np.ones((8, 9, 10), bool), g)  # (i, j, k) instead of (k, j, i)


def test_volume_uses_anisotropic_spacing():
    g = ImageGeometry(size=(10, 10, 10), spacing=(0.5, 1.0, 3.0), origin=(0, 0, 0), direction=OBLIQUE)
    m = np.zeros(g.array_shape, bool)
    m[2:5, 1:8, 3:4] = True  # 3 * 7 * 1 voxels
    assert masks.mask_volume_mm3(m, g) == pytest.approx(21 * 1.5)


@pytest.mark.parametrize("direction", [IDENTITY, FLIP_XY, OBLIQUE])
def test_superior_inferior_extent_matches_box_corners(direction):
    g = ImageGeometry(size=(20, 16, 12), spacing=(0.8, 1.2, 2.0), origin=(10, -4, 3), direction=direction)
    m = np.zeros(g.array_shape, bool)
    m[2:9, 3:11, 4:15] = True  # k 2..8, j 3..10, i 4..14
    lo = np.array([4, 3, 2]) - 0.5
    hi = np.array([14, 10, 8]) + 0.5
    corners = np.array([[hi[n] if (c >> n) & 1 else lo[n] for n in range(3)] for c in range(8)])
    z = g.index_to_lps(corners)[:, 2]
    assert masks.superior_inferior_extent_mm(m, g) == pytest.approx(z.max() - z.min())


@pytest.mark.parametrize("spacing,direction", [((1.0, 1.0, 1.0), FLIP_XY), ((0.8, 1.2, 2.0), OBLIQUE)])
@pytest.mark.parametrize("smoothing", [0.0, 1.0, 2.5])
def test_level_set_volume_matches_mask(spacing, direction, smoothing):
    mask, g, _ = sphere_mask(9.0, spacing, direction)
    phi = masks.lung_level_set(mask, g, smoothing)
    assert phi.shape == mask.shape
    assert phi.dtype == np.float32
    volume = supersampled_volume(phi, g)
    assert volume == pytest.approx(masks.mask_volume_mm3(mask, g), rel=0.01)


@pytest.mark.parametrize("spacing,direction", [((1.0, 1.0, 1.0), IDENTITY), ((0.8, 1.2, 2.0), OBLIQUE)])
def test_level_set_is_a_signed_distance(spacing, direction):
    mask, g, true_distance = sphere_mask(10.0, spacing, direction)
    phi = masks.lung_level_set(mask, g, 0.0)
    near = np.abs(true_distance) < 3.0  # phi is clamped at 4 voxels outside (the default margin)
    # voxelisation moves the surface by up to half a voxel diagonal; EDT to voxel centres adds a bit
    assert np.abs(phi[near] - true_distance[near]).max() < 0.75 * max(spacing)
    assert (phi[mask] < 0).all() and (phi[~mask] > 0).all()


def test_level_set_smoothing_keeps_sign_far_from_surface_and_clamps():
    mask, g, true_distance = sphere_mask(10.0, (1.0, 1.0, 1.0), IDENTITY)
    phi = masks.lung_level_set(mask, g, 2.0, margin_mm=3.0)
    assert phi.max() <= 3.0
    assert (phi[true_distance < -3] < 0).all()
    assert (phi[true_distance > 3] > 0).all()


def test_level_set_treats_image_border_as_outside():
    g = ImageGeometry(size=(20, 20, 20), spacing=(1, 1, 1), origin=(0, 0, 0), direction=IDENTITY)
    m = np.zeros(g.array_shape, bool)
    m[:, 5:15, 5:15] = True  # runs through the k = 0 and k = 19 faces of the image
    phi = masks.lung_level_set(m, g, 0.0)
    # half a voxel from the image face (plus the small volume-matching shift)
    assert -0.8 < phi[0, 10, 10] < -0.4
    assert phi[10, 10, 10] < phi[0, 10, 10]


def test_block_factors_never_refine_and_reach_the_target():
    g = ImageGeometry((10, 10, 10), (0.7, 0.7, 2.5), (0.0, 0.0, 0.0), IDENTITY)
    assert masks.block_factors(g, 2.1) == (3, 3, 1)
    assert masks.block_factors(g, 0.5) == (1, 1, 1)


@pytest.mark.parametrize("spacing,direction", [((0.5, 0.5, 0.5), FLIP_XY), ((0.4, 0.6, 0.5), OBLIQUE)])
def test_coarsened_mask_keeps_volume_and_place(spacing, direction):
    """Block occupancy keeps the sphere's volume and its world centroid (the coarse origin sits at
    the centre of the first block, along the grid's own axes)."""
    mask, g, _ = sphere_mask(9.0, spacing, direction)
    factors = (3, 2, 4)
    coarse, cg = masks.coarsened(mask, g, factors)
    assert cg.direction == g.direction
    np.testing.assert_allclose(cg.spacing, np.asarray(g.spacing) * factors)
    assert coarse.shape == cg.array_shape and coarse.dtype == bool
    assert masks.mask_volume_mm3(coarse, cg) == pytest.approx(masks.mask_volume_mm3(mask, g), rel=0.03)

    def centroid(m, geometry):
        return geometry.index_to_lps(np.argwhere(m)[:, ::-1].astype(float)).mean(axis=0)

    assert np.linalg.norm(centroid(coarse, cg) - centroid(mask, g)) < 0.1 * max(cg.spacing)
    same, sg = masks.coarsened(mask, g, (1, 1, 1))
    assert same is mask and sg is g
    with pytest.raises(InputError, match="block factors"):
        masks.coarsened(mask, g, (0, 1, 1))


def test_overlap_of_one_lung_on_two_grids_is_complete_and_of_a_far_copy_nil(caplog):
    """The same sphere sampled on an LPS grid and on an oblique anisotropic one overlaps itself
    (up to the voxels along its surface, where the two samplings differ); moved by 3 radii it
    does not overlap at all and is refused with the offset in LPS; moved by 0.8 radii it is
    accepted with a warning."""
    radius = 20.0
    a, ga, _ = sphere_mask(radius, (1.5, 1.5, 1.5), IDENTITY)
    b, gb, _ = sphere_mask(radius, (1.1, 1.9, 1.4), OBLIQUE)
    assert masks.overlap_fraction(a, ga, b, gb) > 0.9 and masks.overlap_fraction(b, gb, a, ga) > 0.9
    offset = np.array([0.0, 0.0, 3.0 * radius])
    far = ImageGeometry(gb.size, gb.spacing, tuple(np.asarray(gb.origin) + offset), gb.direction)
    assert masks.overlap_fraction(a, ga, b, far) == 0.0
    with pytest.raises(InputError, match=r"not in one patient frame: only 0 % .*\(\+0, \+0, \+60\) mm LPS"):
        masks.check_lungs_overlap(a, ga, b, far)
    near = ImageGeometry(gb.size, gb.spacing, tuple(np.asarray(gb.origin) + offset * 0.8 / 3.0), gb.direction)
    fraction = masks.overlap_fraction(a, ga, b, near)
    assert masks.MIN_OVERLAP < fraction < masks.WARN_OVERLAP  # two spheres 0.8 r apart: 0.42 analytically
    assert fraction == pytest.approx(1 - 3 * 0.4 / 2 + 0.4 ** 3 / 2, abs=0.05)
    with caplog.at_level("WARNING", logger="LungFERegLib.masks"):
        assert masks.check_lungs_overlap(a, ga, b, near) == fraction
    assert "one patient frame" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="LungFERegLib.masks"):
        masks.check_lungs_overlap(a, ga, b, gb)
    assert not caplog.text
