"""Lungs cut by the field of view (issue 31): the phantom's EE or EI grid cropped so that its lung
base is cut, on grids with non-identity directions and anisotropic voxels.

What is measured: the detection (face, array axis, world direction, voxels, the cap of the
extracted surface), the warning and ``summary["field_of_view"]``, the surface error over the real
surface against the whole, and that the fit is not dragged by the cap (the displacement error
against the phantom's analytic truth near the cut, with the exclusion and with the private
``register(_match_cut=True)``, which matches the cap as before).
"""

from __future__ import annotations

import json
import logging
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from LungFERegLib import field_of_view as fov
from LungFERegLib import fit, io, masks, mesh_io, phantom, pipeline, regions, surfaces
from LungFERegLib.cli import main
from LungFERegLib.geometry import ImageGeometry
from LungFERegLib.mesh import boundary_facets
from LungFERegLib.pipeline import RegistrationOptions
from test_regions_fitting import ellipsoid_mesh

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


def test_a_coarsened_working_grid_keeps_its_cap_inside_the_margin(case):
    """The pipeline builds surfaces from masks coarsened by integer blocks (``masks.coarsened``),
    whose last block may end past the grid's face or stop short of it. Detected on the grid as
    given, with one working voxel in the margin, the view still holds the coarse surface's cap at
    both ends of an axis whose length is no multiple of the block."""
    ks = np.flatnonzero(case.ei_mask.any(axis=(1, 2)))
    first, last = EI_CROP, ks.max() - 7  # cut at the base and at the apex
    assert (last + 1 - first) % 3 != 0
    mask = case.ei_mask[first:last + 1]
    g = case.geometry
    origin = g.index_to_lps(np.array([[0.0, 0.0, first]]))[0]
    geometry = ImageGeometry((g.size[0], g.size[1], last + 1 - first), g.spacing, tuple(origin), g.direction)
    coarse, coarse_geometry = masks.coarsened(mask, geometry, (2, 2, 3))
    size = min(coarse_geometry.spacing)
    points, triangles = surfaces.mask_surface(coarse, coarse_geometry, size_mm=size)
    view = fov.field_of_view(mask, geometry, size, coarse_geometry.spacing)
    assert [face.direction for face in view.faces] == ["inferior", "superior"]
    normals = surfaces.vertex_normals(points, triangles)
    on_cap = np.abs(normals[:, 2]) > 0.99  # the flat caps at both ends (the lung has no flat part)
    assert on_cap.sum() > 50 and view.outside(points[on_cap]).all()
    beyond = view.beyond_mm(points)
    assert beyond.max() < 0.5 * coarse_geometry.spacing[2] + 0.05  # no surface far past the faces


# --------------------------------------------------------------------------- the pipeline

def register(ee: tuple, ei: tuple, case: phantom.Phantom, match: bool = False,
             fine: str = "pressure-field") -> pipeline.RegistrationResult:
    """One masks-only run (mesh 2 mm) of EE (mask, grid) to EI (mask, grid), the outputs on the
    phantom's grid."""
    return pipeline.register(*ee, *ei, RegistrationOptions(mesh_size_mm=MESH_SIZE, fine=fine),
                             fixed_mask=case.fixed_mask, fixed_geometry=case.geometry, reference_geometry=case.geometry,
                             _match_cut=match)


@pytest.fixture(scope="module")
def runs(case):
    """Pressure-field runs by (which grid is cropped: None, "ei" or "ee"; the private match
    switch), each with the warnings it logged."""
    cache: dict = {}

    def get(which: str | None, match: bool = False):
        if (which, match) not in cache:
            ee, ei = (case.ee_mask, case.geometry), (case.ei_mask, case.geometry)
            if which == "ei":
                ei = cropped(case.ei_mask, case.geometry, EI_CROP)
            elif which == "ee":
                ee = cropped(case.ee_mask, case.geometry, EE_CROP)
            records: list[logging.LogRecord] = []
            handler = logging.Handler(logging.WARNING)
            handler.emit = records.append
            logger = logging.getLogger("LungFERegLib")
            logger.addHandler(handler)
            try:
                cache[which, match] = register(ee, ei, case, match), [r.getMessage() for r in records]
            finally:
                logger.removeHandler(handler)
        return cache[which, match]

    return get


def near_cut_error(result: pipeline.RegistrationResult, case: phantom.Phantom, which: str) -> tuple[float, float]:
    """(RMS displacement error against the truth, mm; mean error of u_z, mm) over the EE nodes
    near the cut: those whose true EI position (EI cut) or EE position (EE cut) lies less than
    6 mm above the cut plane, or below it."""
    points = result.ee_mesh.points
    truth = phantom.truth_displacement_at(points, case.parameters["map"])
    crop = EI_CROP if which == "ei" else EE_CROP
    plane_z = case.geometry.index_to_lps(np.array([[0.0, 0.0, crop - 0.5]]))[0, 2]
    z = points[:, 2] + (truth[:, 2] if which == "ei" else 0.0)
    near = z < plane_z + 6.0
    assert near.sum() > 300
    error = result.displacement[near] - truth[near]
    return float(np.sqrt(np.mean(np.sum(error**2, axis=1)))), float(error[:, 2].mean())


def test_an_uncut_case_is_reported_uncut_and_fits_as_before(runs):
    result, warnings = runs(None)
    views = result.summary["field_of_view"]
    assert not views["ee"]["cut"] and not views["ei"]["cut"] and views["excluded_from_fit"]
    assert views["ee"]["unmatched_nodes"] == views["ei"]["unmatched_vertices"] == 0
    errors = result.summary["surface_error"]
    assert errors["left_out"] == {"predicted_nodes": 0, "ei_vertices": 0}
    assert {k: errors[k] for k in errors["whole_surface"]} == errors["whole_surface"]
    assert not [w for w in warnings if "field of view" in w]
    assert result.surface_node_real.all() and result.ei_surface_real.all()
    # with nothing cut the exclusion is a no-op: the same fit to the last bit
    np.testing.assert_array_equal(runs(None, match=True)[0].displacement, result.displacement)


@pytest.mark.parametrize("which", ["ei", "ee"])
def test_the_cut_is_detected_warned_about_and_in_the_summary(runs, case, which):
    result, warnings = runs(which)
    views = result.summary["field_of_view"]
    other = "ee" if which == "ei" else "ei"
    assert views[which]["cut"] and not views[other]["cut"]
    (face,) = views[which]["faces"]
    mask = case.ei_mask if which == "ei" else case.ee_mask
    crop = EI_CROP if which == "ei" else EE_CROP
    assert (face["axis"], face["array_axis"], face["side"], face["index"]) == ("k", 0, "first", 0)
    assert face["voxels"] == int(mask[crop].sum()) and face["direction"] == "inferior"
    assert 0.05 < views[which]["cut_fraction"] < 0.3
    unmatched = views["ei"]["unmatched_vertices"] if which == "ei" else views["ee"]["unmatched_nodes"]
    assert unmatched > 50
    (warning,) = [w for w in warnings if "field of view" in w]
    assert f"the {which.upper()} lung mask" in warning and "k = 0 (inferior" in warning
    assert f"{100 * views[which]['cut_fraction']:.1f} %" in warning


@pytest.mark.parametrize("which", ["ei", "ee"])
def test_the_real_surface_error_stays_near_the_uncut_one_and_the_whole_shows_the_cut(runs, which):
    """Uncut, the pressure field's Hausdorff distance is 6.8 % (mean 0.23 mm); cut, over the real
    surface 4.0 % (EI) and 4.6 % (EE) (mean 0.13 / 0.12 mm; the cut also takes the recess tips,
    where the worst points lie), over the whole surface 12.3 % and 35 %: the EE nodes below the EI
    scan, or the EI lung below the EE scan, have no partner."""
    uncut = runs(None)[0].summary["surface_error"]
    errors = runs(which)[0].summary["surface_error"]
    assert errors["hausdorff_percent"] <= uncut["hausdorff_percent"] + 0.5
    assert errors["mean_mm"] <= uncut["mean_mm"] + 0.05
    assert errors["whole_surface"]["hausdorff_percent"] >= uncut["hausdorff_percent"] + 4.0
    assert errors["whole_surface"]["hausdorff_percent"] >= errors["hausdorff_percent"] + 6.0
    assert errors["left_out"]["predicted_nodes"] > 50 and errors["left_out"]["ei_vertices"] > 500


@pytest.mark.parametrize("which", ["ei", "ee"])
def test_the_fit_is_not_dragged_by_the_cap(runs, case, which):
    """Near the cut (nodes within 6 mm of the cut plane, or past it), against the analytic truth:
    matching the cap as lung surface holds the EE base up at the EI cap (EI cut: RMS 3.3 mm, u_z
    3.1 mm too high) or pulls the EE cap down onto the EI diaphragm (EE cut: 3.5 mm, 3.4 mm too
    low); left out, the mechanics carries those nodes (2.2 mm, u_z 1.9 mm too high, in both: the
    lung beyond the cut is unknown, and the loads fitted elsewhere move it less). Uncut: 0.65 /
    0.73 mm."""
    matched, matched_dz = near_cut_error(runs(which, match=True)[0], case, which)
    excluded, excluded_dz = near_cut_error(runs(which)[0], case, which)
    uncut, _ = near_cut_error(runs(None)[0], case, which)
    assert excluded < 0.75 * matched
    assert abs(excluded_dz) < 0.75 * abs(matched_dz)
    assert uncut < excluded  # what the cut costs: the surface beyond it is unknown
    assert not runs(which, match=True)[0].summary["field_of_view"]["excluded_from_fit"]


def test_lungfereg_run_on_a_cut_ei_lung_keeps_the_output_contract(case, tmp_path, capsys):
    """The command line on an EI mask cut by its (smaller) grid: exit 0, the CLI contract checker
    passes, ``summary.json`` has ``field_of_view`` and ``surface_error.whole_surface``, the
    surface files mark the real surface, and the printed summary names the cut."""
    ei_mask, ei_geometry = cropped(case.ei_mask, case.geometry, EI_CROP)
    io.write_image(tmp_path / "ee.nii.gz", case.ee_mask.astype(np.uint8), case.geometry)
    io.write_image(tmp_path / "ei.nii.gz", ei_mask.astype(np.uint8), ei_geometry)
    io.write_image(tmp_path / "fixed.nii.gz", case.fixed_mask.astype(np.uint8), case.geometry)
    out = tmp_path / "out"
    assert main(["run", "--ee", str(tmp_path / "ee.nii.gz"), "--ei", str(tmp_path / "ei.nii.gz"), "--out", str(out),
                 "--fixed", str(tmp_path / "fixed.nii.gz"), "--mesh-size", str(MESH_SIZE), "--fine", "none"]) == 0
    printed = capsys.readouterr().out
    assert "field of view: cut (EI: inferior); whole surface with the cut" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["field_of_view"]["ei"]["faces"][0]["direction"] == "inferior"
    assert summary["surface_error"]["whole_surface"]["hausdorff_mm"] >= summary["surface_error"]["hausdorff_mm"]
    _, _, point_data, _ = mesh_io.read_vtp(out / "surface_error.vtp")
    assert 0 < point_data["real_surface"].sum() < len(point_data["real_surface"])
    checker = Path(__file__).resolve().parents[1].parent / "shared" / "tools" / "check_run_output.py"
    if checker.exists():
        proc = subprocess.run([sys.executable, str(checker), str(out)], capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stdout + proc.stderr


def test_a_cut_on_an_oblique_anisotropic_permuted_grid_is_found_and_left_out(anisotropic):
    """End to end on the oblique phantom with anisotropic voxels (0.6, 0.7, 0.9 mm), its EI grid
    cropped at the base and its axes permuted and flipped (the cut is then the last i layer): the
    summary names that face, facing inferior (its normal 12 degrees off -z), with a margin of the
    EI surface's 0.6 mm plus the 0.9 mm voxel across it, and the real-surface error stays near the
    uncut fit's (Hausdorff 4.6 against 6.3 %) while the whole-surface one shows the cut (18.3 %)."""
    g = anisotropic.geometry
    first = int(np.flatnonzero(anisotropic.ei_mask.any(axis=(1, 2))).min()) + 14
    ei, ei_geometry = regridded(*cropped(anisotropic.ei_mask, g, first), (2, 0, 1), (True, False, False))
    options = RegistrationOptions(mesh_size_mm=MESH_SIZE, fine="pressure-field")
    kwargs = dict(fixed_mask=anisotropic.fixed_mask, fixed_geometry=g)
    cut = pipeline.register(anisotropic.ee_mask, g, ei, ei_geometry, options, **kwargs)
    uncut = pipeline.register(anisotropic.ee_mask, g, anisotropic.ei_mask, g, options, **kwargs)
    (face,) = cut.summary["field_of_view"]["ei"]["faces"]
    assert (face["axis"], face["array_axis"], face["side"]) == ("i", 2, "last")
    assert face["index"] == ei_geometry.size[0] - 1 and face["direction"] == "inferior"
    assert face["voxels"] == int(anisotropic.ei_mask[first].sum())
    assert face["margin_mm"] == pytest.approx(min(ei_geometry.spacing) + ei_geometry.spacing[0])
    errors, reference = cut.summary["surface_error"], uncut.summary["surface_error"]
    assert errors["hausdorff_percent"] <= reference["hausdorff_percent"] + 0.5
    assert errors["whole_surface"]["hausdorff_percent"] >= reference["hausdorff_percent"] + 3.0


def test_a_stray_voxel_on_the_border_is_a_note_not_a_warning(case, caplog):
    """A mask whose only border voxels belong to a speck the clean-up drops touches the grid but
    its surface does not: the record says cut with no cut area, and the log says so at info."""
    mask = case.ei_mask.copy()
    mask[0, 5, 5] = True  # far from the lung, in the first slice
    face = fov.border_contact(mask, case.geometry)[0]
    assert (face.axis, face.index, face.voxels) == ("k", 0, 1)
    clean, _ = masks.clean_lung_mask(mask, case.geometry)
    points, triangles = surfaces.mask_surface(clean, case.geometry, size_mm=0.6)
    record = fov.cut_record(fov.field_of_view(mask, case.geometry, 0.6), points, triangles)
    assert record["cut"] and record["cut_area_mm2"] == 0.0
    with caplog.at_level(logging.INFO, logger="LungFERegLib.field_of_view"):
        fov.warn_if_cut("EI", record)
    assert [r.levelname for r in caplog.records] == ["INFO"] and "does not reach it" in caplog.records[0].message


def test_a_problem_with_no_lung_surface_left_is_refused_before_the_assembly():
    """A view that holds none of the EE surface leaves the fit nothing to match: InputError."""
    mesh = ellipsoid_mesh()
    facets, _ = boundary_facets(mesh.tets)
    labelled = regions.label_boundary(mesh, facets, 3.0)
    nodes = np.unique(facets)
    target = fit.target_surface(mesh.points[nodes], np.searchsorted(nodes, facets))
    everything = fov.FieldOfView((fov.GridFace("k", "first", 0, 1, (0.0, 0.0, -1.0), "inferior", -1e6),), (0.0,))
    with pytest.raises(fov.InputError, match="no lung surface is left to fit"):
        fit.build_problem(mesh, labelled, target, 1.0, 0.3, 3.0, ee_view=everything)


def test_the_image_step_leaves_out_voxels_mapped_beyond_the_ei_scan(case, monkeypatch):
    """EI CT and mask cut 8.4 mm above the EI lung's base: the EE voxels whose tissue descends
    past the EI scan's last slice have no EI intensity, and drop out of the image term instead of
    comparing with the border slice's values. Measured near the cut (nodes within 6 mm of it or
    past it, against the truth): 0.52 mm RMS left out, 0.57 mm compared with the border (uncut
    0.43); over the whole lung 0.32 against 0.34 mm."""
    from LungFERegLib.fit import image_mismatch

    ei_mask, ei_geometry = cropped(case.ei_mask, case.geometry, EI_CROP)

    def image_run():
        return pipeline.register(case.ee_mask, case.geometry, ei_mask, ei_geometry,
                                 RegistrationOptions(mesh_size_mm=MESH_SIZE, fine="image"),
                                 fixed_mask=case.fixed_mask, fixed_geometry=case.geometry,
                                 reference_geometry=case.geometry, ee_ct=case.ee_ct, ei_ct=case.ei_ct[EI_CROP:],
                                 ei_ct_geometry=ei_geometry)

    def whole_error(result) -> float:
        truth = phantom.truth_displacement_at(result.ee_mesh.points, case.parameters["map"])
        return float(np.sqrt(np.mean(np.sum((result.displacement - truth) ** 2, axis=1))))

    left_out = image_run()
    at_level = image_mismatch.ImageMismatch.at_level.__func__
    monkeypatch.setattr(image_mismatch.ImageMismatch, "at_level",
                        classmethod(lambda cls, *args, view=None, **fields: at_level(cls, *args, **fields)))
    bordered = image_run()
    assert near_cut_error(left_out, case, "ei")[0] < 0.95 * near_cut_error(bordered, case, "ei")[0]
    assert whole_error(left_out) < whole_error(bordered)
