"""Lungs cut by the field of view (issue 31): the phantom's EE or EI grid cropped so that its lung
base is cut, on grids with non-identity directions and anisotropic voxels.

What is measured: the detection (face, array axis, world direction, voxels, the cap of the
extracted surface), the warning and ``summary["field_of_view"]``, the surface error over the real
surface against the whole, and that the fit is not dragged by the cap (the displacement error
against the phantom's analytic truth near the cut, with the exclusion and with the private
``register(_match_cut=True)``, which matches the cap as before).
"""

from __future__ import annotations

import logging

import numpy as np
import pytest

from LungFERegLib import field_of_view as fov
from LungFERegLib import fit, phantom, pipeline, surfaces
from LungFERegLib.geometry import ImageGeometry
from LungFERegLib.mesh import boundary_facets
from LungFERegLib.pipeline import RegistrationOptions

MESH_SIZE = 2.0
#: the EI grid starts 24 slices up the phantom's grid, 8.4 mm above the EI lung's lowest voxel and
#: 2.4 mm above the EE lung's: the diaphragm descends past the EI scan's last slice (as POPI's
#: EI lung, deformed from its EE lung, leaves its field of view)
EI_CROP = 24
#: the EE grid starts 30 slices up, 6 mm above the EE lung's lowest voxel
EE_CROP = 30


def cropped(mask: np.ndarray, geometry: ImageGeometry, first_k: int) -> tuple[np.ndarray, ImageGeometry]:
    """The mask (k, j, i) and its grid without the slices k < first_k (the same voxels, LPS)."""
    origin = geometry.index_to_lps(np.array([[0.0, 0.0, first_k]]))[0]
    size = (geometry.size[0], geometry.size[1], geometry.size[2] - first_k)
    return mask[first_k:], ImageGeometry(size, geometry.spacing, tuple(origin), geometry.direction)


def regridded(mask: np.ndarray, geometry: ImageGeometry, axes: tuple[int, int, int],
              flips: tuple[bool, bool, bool]) -> tuple[np.ndarray, ImageGeometry]:
    """The same voxels (k, j, i) on another grid: new index axis a (i, j, k order) is old axis
    axes[a], reversed where flips[a]. Every voxel keeps its LPS centre, so the masks are exactly
    the same lung; only the array layout, the direction matrix and the spacing order change."""
    old = geometry.index_to_lps_matrix()
    columns = old[:3, :3] / np.asarray(geometry.spacing)  # unit LPS direction of old i, j, k
    spacing = tuple(geometry.spacing[a] for a in axes)
    size = tuple(geometry.size[a] for a in axes)
    direction = np.stack([(-1.0 if f else 1.0) * columns[:, a] for a, f in zip(axes, flips)], axis=1)
    start = np.array([geometry.size[a] - 1 if f else 0 for a, f in zip(axes, flips)], dtype=float)
    old_start = np.zeros(3)
    old_start[list(axes)] = start
    origin = geometry.index_to_lps(old_start[None])[0]
    # array (k, j, i): numpy axis 2 - a is index axis a
    array = np.transpose(mask, [2 - axes[2 - n] for n in range(3)])
    for a, f in enumerate(flips):
        if f:
            array = np.flip(array, axis=2 - a)
    return np.ascontiguousarray(array), ImageGeometry(size, spacing, tuple(origin), tuple(direction.ravel()))


@pytest.fixture(scope="module")
def case() -> phantom.Phantom:
    return phantom.make_phantom(seed=0)


@pytest.fixture(scope="module")
def anisotropic() -> phantom.Phantom:
    """The phantom on an oblique grid (20 degrees about (1, 2, 3)) with anisotropic voxels."""
    return phantom.make_phantom(seed=0, spacing=(0.6, 0.7, 0.9), direction="oblique")


# --------------------------------------------------------------------------- detection

def test_regridded_keeps_every_voxel_centre(case):
    """Premise of the orientation tests: ``regridded`` moves no voxel."""
    mask, geometry = regridded(case.ei_mask, case.geometry, (2, 0, 1), (True, False, True))
    k, j, i = np.nonzero(mask)
    old_k, old_j, old_i = np.nonzero(case.ei_mask)
    new = np.sort(np.round(geometry.index_to_lps(np.stack([i, j, k], 1)), 6), axis=0)
    old = np.sort(np.round(case.geometry.index_to_lps(np.stack([old_i, old_j, old_k], 1)), 6), axis=0)
    np.testing.assert_allclose(new, old, atol=1e-6)


@pytest.mark.parametrize("axes, flips", [((0, 1, 2), (False, False, False)), ((2, 0, 1), (True, False, True)),
                                         ((1, 2, 0), (False, True, False))])
def test_the_cut_face_is_found_in_array_axes_and_world_direction(case, axes, flips):
    """The EI lung cut at its base: whatever array axis and side the cut lies on, the face reports
    that axis, side and index, the voxels of that layer, and faces inferior (LPS -z)."""
    mask, geometry = regridded(*cropped(case.ei_mask, case.geometry, EI_CROP), axes, flips)
    faces = fov.border_contact(mask, geometry)
    assert len(faces) == 1
    face = faces[0]
    a = int(np.flatnonzero(np.asarray(axes) == 2)[0])  # the new index axis that was old k
    assert face.axis == "ijk"[a] and face.array_axis == 2 - a
    assert (face.side, face.index) == (("last", geometry.size[a] - 1) if flips[a] else ("first", 0))
    assert face.voxels == int(case.ei_mask[EI_CROP].sum()) > 100
    assert face.direction == "inferior"
    np.testing.assert_allclose(face.normal_lps, (0.0, 0.0, -1.0), atol=1e-12)
    # the plane: the lower faces of slice EI_CROP, z = z(slice) - half a voxel
    z_plane = case.geometry.index_to_lps(np.array([[0.0, 0.0, EI_CROP - 0.5]]))[0, 2]
    assert -face.offset_mm == pytest.approx(z_plane, abs=1e-9)


def test_an_oblique_anisotropic_grid_names_its_faces_by_their_normal(anisotropic):
    """On the oblique grid each face's normal is a rotated grid axis; the cut face at the lung
    base is k = 0 and faces inferior, 20 degrees or less off -z; the superior face (k last), cut
    as well, faces superior."""
    g = anisotropic.geometry
    ks = np.flatnonzero(anisotropic.ei_mask.any(axis=(1, 2)))
    first, last = ks.min() + 6, ks.max() - 6
    mask = anisotropic.ei_mask[first:last + 1]
    origin = g.index_to_lps(np.array([[0.0, 0.0, first]]))[0]
    geometry = ImageGeometry((g.size[0], g.size[1], last + 1 - first), g.spacing, tuple(origin), g.direction)
    faces = {face.side: face for face in fov.border_contact(mask, geometry) if face.axis == "k"}
    assert faces["first"].direction == "inferior" and faces["last"].direction == "superior"
    k_axis = g.direction_matrix[:, 2]
    np.testing.assert_allclose(faces["first"].normal_lps, -k_axis, atol=1e-12)
    assert np.degrees(np.arccos(-faces["first"].normal_lps[2])) <= 20.0 + 1e-9
    # every voxel of the border layer lies half a voxel (0.45 mm) inside the plane
    k, j, i = np.nonzero(mask[:1])
    centres = geometry.index_to_lps(np.stack([i, j, k], 1))
    view = fov.FieldOfView((faces["first"],), (0.0,))
    np.testing.assert_allclose(view.beyond_mm(centres)[:, 0], -0.45, atol=1e-9)


def test_a_lung_inside_its_grid_is_not_cut(case):
    assert fov.border_contact(case.ee_mask, case.geometry) == ()
    view = fov.field_of_view(case.ee_mask, case.geometry, 1.0)
    assert not view.cut and not view.outside(np.zeros((4, 3))).any()


def test_the_cap_of_the_extracted_surface_is_what_lies_outside_the_view(case):
    """``surfaces.mask_surface`` closes the cut lung with a flat cap on the grid's face: the
    triangles on that plane are all outside the view, their area is the lung's cross-section
    there (plus the rounded rim within the margin), and nothing far from the plane is."""
    mask, geometry = regridded(*cropped(case.ei_mask, case.geometry, EI_CROP), (2, 0, 1), (True, False, True))
    size = min(geometry.spacing)
    points, triangles = surfaces.mask_surface(mask, geometry, size_mm=size)
    view = fov.field_of_view(mask, geometry, size)
    cut = fov.cut_triangles(view, points, triangles)
    centroid_beyond = view.beyond_mm(points[triangles].mean(axis=1))[:, 0]
    assert cut[np.abs(centroid_beyond) < 0.1].all()  # the flat cap
    assert not cut[centroid_beyond < -view.margins_mm[0]].any()
    record = fov.cut_record(view, points, triangles)
    cross_section = case.ei_mask[EI_CROP].sum() * case.geometry.spacing[0] * case.geometry.spacing[1]
    assert 1.0 <= record["cut_area_mm2"] / cross_section <= 1.6
    assert record["cut"] and record["faces"][0]["direction"] == "inferior"
    assert record["cut_fraction"] == pytest.approx(record["cut_area_mm2"] / record["surface_area_mm2"])


def test_the_margin_is_the_rounding_plus_one_working_voxel(case):
    mask, geometry = cropped(case.ei_mask, case.geometry, EI_CROP)
    view = fov.field_of_view(mask, geometry, 1.0, working_spacing_mm=(0.6, 0.6, 1.8))
    assert view.margins_mm == (pytest.approx(2.8),)
    with pytest.raises(fov.InputError):
        fov.field_of_view(mask, geometry, -1.0)


def test_which_correspondences_count():
    """forward: a node counts when it is real surface, its nearest EI vertex too, and it has not
    left the EI view; backward: an EI vertex counts when it is real and its nearest node is."""
    face = fov.GridFace("k", "first", 0, 1, (0.0, 0.0, -1.0), "inferior", 0.0)  # beyond: z < 0
    view = fov.FieldOfView((face,), (1.0,))
    positions = np.array([[0, 0, 5.0], [0, 0, 5.0], [0, 0, 5.0], [0, 0, 0.5], [0, 0, -3.0]])
    kept = fov.forward_kept(positions, np.array([True, False, True, True, True]), np.array([0, 0, 1, 0, 0]),
                            np.array([True, False]), view)
    assert kept.tolist() == [True, False, False, False, False]
    assert fov.backward_kept(np.array([True, True, False]), np.array([0, 1, 0]),
                             np.array([True, False])).tolist() == [True, False, False]


# --------------------------------------------------------------------------- the fit's terms

def test_the_fit_terms_leave_the_caps_out():
    """One small problem: EI vertices on z = 0 (real) and a cap vertex at x = 10 (not matchable);
    EE node 0 near the real surface, node 1 nearest the cap, node 2 on the EE cap. Only node 0 has
    a forward row and a spring; the EI vertex nearest node 2 pulls nothing backward."""
    real = np.array([[x, 0.0, 0.0] for x in range(5)], dtype=float)
    points = np.vstack([real, [[10.0, 0.0, 0.0]], [[2.0, 0.0, 3.0]]])
    normals = np.vstack([np.tile([0.0, 0.0, 1.0], (5, 1)), [[1.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]]])
    target = fit.TargetSurface(points, normals, np.ones(7), np.array([True] * 5 + [False, True]))
    surf = fit.SurfaceNodes(np.arange(3), np.array([[1.0, 0, 1], [9.5, 0, 0.5], [2.0, 0, 2.5]]), np.ones(3),
                            np.array([True, True, False]))
    positions = surf.reference
    sensitivities = np.ones((3, 3, 1))
    jacobian, residual, rms = fit.terms.linearised_mismatch(positions, sensitivities, surf, target, target.tree)
    assert residual[:3].tolist() == [pytest.approx(np.sqrt(0.5 / 2.0)), 0.0, 0.0]  # area share of 2 real nodes
    assert jacobian[1:3].tolist() == [[0.0], [0.0]]
    assert rms == pytest.approx(1.0, rel=0.05)  # node 0 and the real vertices nearest it, all 1 mm off
    planes = fit.spring_planes(positions, surf, target, target.tree, np.ones(3), np.ones(7))
    assert planes.nodes.tolist() == [0] * 6  # forward from node 0; backward from vertices 0-4 only
    assert fit.terms.surface_plane_rms(np.zeros((3, 3)), surf, target, target.tree) == pytest.approx(1.0)
    everything = fit.SurfaceNodes(np.arange(3), positions, np.ones(3))
    all_target = fit.TargetSurface(points, normals, np.ones(7))
    assert len(fit.spring_planes(positions, everything, all_target, all_target.tree, np.ones(3)).nodes) == 3
