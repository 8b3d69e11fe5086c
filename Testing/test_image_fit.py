"""Tests of the image-informed fine step (LungFERegLib.fit.image, issue 8) and of the gradient-jump
penalty it uses as its smoothness prior (fem.gradient_jump_matrix).

The image test is a constant strain field with a known answer: an ellipsoidal "lung" with a smooth
analytic texture, expanded by an anisotropic affine map about a fixed hilum point on its surface.
The EI texture is the EE texture carried by the map with the mass-preserving density change
(HU + 1000 divided by det A), so the true displacement, strain and J are known exactly and the
step must recover them from the two images (the coarse fit alone cannot: its normal pressures do not
produce this shear). Geometry is oblique with anisotropic voxels.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from LungFERegLib import fem, fit
from LungFERegLib import pipeline, regions
from LungFERegLib.geometry import ImageGeometry
from LungFERegLib.io import InputError
from LungFERegLib.mesh import interior_faces
from LungFERegLib.pipeline import RegistrationOptions
from LungFERegLib.strain import strain_measures
from test_mechanics import OBLIQUE, box_mesh, rotation, transformed


# ----------------------------------------------------------------------------- image sampling

def test_sampled_gradient_is_the_world_gradient_inside_and_follows_the_clamped_value_outside(any_geometry):
    """On a linear image I = c . x (LPS) the sampled gradient is c wherever the trilinear value is
    exact; beyond the grid the value is the border's, and the gradient is the derivative of that
    clamped value (zero along the axes the point is beyond), checked by central differences."""
    from LungFERegLib.fit.image_mismatch import sample_with_gradient

    c = np.array([0.3, -0.7, 1.1])
    image = any_geometry.voxel_centres_lps() @ c
    size = np.asarray(any_geometry.size, dtype=float)
    rng = np.random.default_rng(5)
    inside = any_geometry.index_to_lps(rng.uniform(0.5, size - 1.5, size=(50, 3)))
    value, gradient = sample_with_gradient(image, any_geometry, inside)
    np.testing.assert_allclose(value, inside @ c, atol=1e-9)
    np.testing.assert_allclose(gradient, np.broadcast_to(c, gradient.shape), atol=1e-9)
    # beyond the grid along i only (j, k inside), and beyond along all three axes
    ijk = np.array([[size[0] + 2.0, 0.5 * size[1], 0.5 * size[2]], [-3.0, -2.5, size[2] + 4.0]])
    outside = any_geometry.index_to_lps(ijk)
    _, gradient = sample_with_gradient(image, any_geometry, outside)
    step = 1e-3
    for axis in range(3):
        offset = np.zeros(3)
        offset[axis] = step
        plus, _ = sample_with_gradient(image, any_geometry, outside + offset)
        minus, _ = sample_with_gradient(image, any_geometry, outside - offset)
        np.testing.assert_allclose(gradient[:, axis], (plus - minus) / (2 * step), atol=1e-6)
    np.testing.assert_allclose(gradient[1], 0.0, atol=1e-12)  # beyond on every axis: constant


# ----------------------------------------------------------------------------- gradient jumps

def test_gradient_jumps_vanish_for_affine_fields_only():
    mesh = transformed(box_mesh((4, 3, 5), (2.0, 1.5, 3.0), jitter=0.3), OBLIQUE, (1.0, -2.0, 0.5))
    P = fem.gradient_jump_matrix(mesh)
    assert abs(P - P.T).max() < 1e-12
    rng = np.random.default_rng(3)
    affine = mesh.points @ rng.normal(size=(3, 3)).T + rng.normal(size=3)
    noise = rng.normal(size=mesh.points.shape)
    assert abs(affine.ravel() @ (P @ affine.ravel())) < 1e-10 * (noise.ravel() @ (P @ noise.ravel()))
    assert noise.ravel() @ (P @ noise.ravel()) > 0


def test_gradient_jump_penalty_of_a_smooth_field_falls_like_h_squared():
    """For a quadratic field the jump across a face is D2u times the centroid distance, so the
    penalty is O(h^2) and halving h divides it by about four; element-scale noise is not damped."""
    def penalty(n: int) -> float:
        mesh = transformed(box_mesh((n, n, n), (1.0, 1.0, 1.0)), rotation((1.0, 2.0, -0.5), 0.4))
        x = mesh.points
        u = np.stack([x[:, 0] ** 2, x[:, 0] * x[:, 1], 0.5 * x[:, 2] ** 2], axis=1)
        return float(u.ravel() @ (fem.gradient_jump_matrix(mesh) @ u.ravel()))

    coarse, fine = penalty(4), penalty(8)
    assert 3.0 < coarse / fine < 5.0, (coarse, fine)


def test_interior_faces_pair_every_shared_face_once():
    mesh = box_mesh((2, 2, 2))
    faces, left, right = interior_faces(mesh.tets)
    assert np.all(left != right)
    # 4 faces per tet = 2 per interior face + 1 per boundary face (6 sides x 2 x 2 x 2 triangles)
    assert 2 * len(faces) + 6 * 2 * 2 * 2 == 4 * mesh.n_tets
    for side in (left, right):  # the face's three nodes belong to the tet on either side
        assert np.all((mesh.tets[side][:, :, None] == faces[:, None, :]).any(axis=1))
    assert len(np.unique(np.sort(faces, axis=1), axis=0)) == len(faces)


def test_trilinear_basis_reproduces_affine_fields_and_holds_fixed_nodes():
    """The coarse level's control-point grid (world LPS axes) interpolates any affine field exactly
    at the free nodes of an oblique, irregular point cloud, and moves no fixed node."""
    from LungFERegLib.fit.image import trilinear_basis

    rng = np.random.default_rng(2)
    points = rng.uniform(-1.0, 1.0, (400, 3)) * [12.0, 7.0, 20.0] @ rotation((1.0, 2.0, 0.5), 0.7).T + 30.0
    fixed = np.flatnonzero(points[:, 2] < np.percentile(points[:, 2], 5))
    basis, controls = trilinear_basis(points, 4.0, fixed)
    assert basis.shape == (3 * len(points), 3 * len(controls))
    gradient, shift = rng.normal(size=(3, 3)), rng.normal(size=3)
    nodal = basis @ (controls @ gradient.T + shift).ravel()
    free = np.setdiff1d(np.arange(len(points)), fixed)
    np.testing.assert_allclose(nodal.reshape(-1, 3)[free], points[free] @ gradient.T + shift, atol=1e-9)
    assert np.all(nodal.reshape(-1, 3)[fixed] == 0.0)
    assert np.all(np.asarray(abs(basis).sum(axis=0)).ravel() > 0)  # every control point moves a node
    steps = (controls - controls.min(axis=0)) / 4.0  # on a grid 4 mm apart along x, y, z
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-9)


# ----------------------------------------------------------------------------- the image step

RADII = np.array([13.0, 11.0, 17.0])  # mm, ellipsoid semi-axes in its own frame
AFFINE = np.array([[1.06, 0.03, 0.00],
                   [0.00, 1.04, 0.05],
                   [0.02, 0.00, 1.14]])  # x = c + A (X - c), det 1.26


def _texture(points: np.ndarray, rng_seed: int = 5) -> np.ndarray:
    """Lung-like HU at points (p, 3) LPS mm: -850 plus Gaussian 'vessels' of 1.5-2.5 mm."""
    rng = np.random.default_rng(rng_seed)
    centres = rng.uniform(-1.3, 1.3, (260, 3)) * RADII
    widths = rng.uniform(1.5, 2.5, 260)
    heights = rng.uniform(150.0, 350.0, 260)
    hu = np.full(len(points), -850.0)
    for start in range(0, len(points), 20000):  # chunks bound the (p, 260) temporaries
        d2 = ((points[start:start + 20000, None, :] - centres[None]) ** 2).sum(axis=2)
        hu[start:start + 20000] += (heights * np.exp(-0.5 * d2 / widths**2)).sum(axis=1)
    return hu


@pytest.fixture(scope="module")
def affine_case():
    direction = rotation((0.2, -0.4, 1.0), 0.5) @ np.diag([-1.0, 1.0, 1.0])
    spacing = (0.9, 0.8, 1.1)
    size = tuple(int(2 * 1.45 * r / s) for r, s in zip(RADII[[0, 1, 2]], spacing))
    centre_index = (np.asarray(size) - 1) / 2.0
    origin = -direction @ (np.asarray(spacing) * centre_index)
    geometry = ImageGeometry(size, spacing, tuple(origin), direction)
    x = geometry.voxel_centres_lps().reshape(-1, 3)
    hilum = np.array([RADII[0], 0.0, 0.0])  # on the medial surface
    inverse = np.linalg.inv(AFFINE)
    X_of_x = hilum + (x - hilum) @ inverse.T
    ee_mask = (((x / RADII) ** 2).sum(axis=1) <= 1.0).reshape(geometry.array_shape)
    ei_mask = (((X_of_x / RADII) ** 2).sum(axis=1) <= 1.0).reshape(geometry.array_shape)
    fixed = (np.linalg.norm(x - hilum, axis=1) <= 3.5).reshape(geometry.array_shape)
    air = -1000.0
    ee_ct = np.where(ee_mask, _texture(x).reshape(geometry.array_shape), 40.0)
    ei_inside = (_texture(X_of_x) - air) / np.linalg.det(AFFINE) + air
    ei_ct = np.where(ei_mask, ei_inside.reshape(geometry.array_shape), 40.0)
    return geometry, ee_mask, ei_mask, fixed, ee_ct, ei_ct


def _register(case, fine: str, **options):
    geometry, ee_mask, ei_mask, fixed, ee_ct, ei_ct = case
    return pipeline.register(ee_mask, geometry, ei_mask, geometry,
                             RegistrationOptions(mesh_size_mm=2.0, fine=fine, **options),
                             fixed_mask=fixed, fixed_geometry=geometry,
                             ee_ct=ee_ct if fine == "image" else None,
                             ei_ct=ei_ct if fine == "image" else None)


@pytest.fixture(scope="module")
def image_run(affine_case):
    return _register(affine_case, "image")


def _deep_lung(result, mask: np.ndarray, geometry: ImageGeometry, margin_mm: float = 3.0) -> np.ndarray:
    from scipy import ndimage

    depth = ndimage.distance_transform_edt(mask, sampling=geometry.spacing[::-1])
    return result.grid_lung_mask & (depth > margin_mm)


def _displacement_error(result, geometry: ImageGeometry, deep: np.ndarray) -> float:
    """RMS (mm) over the ``deep`` voxels of the run's grid displacement against the truth
    x = c + A (X - c), c the hilum point on the medial surface."""
    x = geometry.voxel_centres_lps()[deep]
    expected = (x - np.array([RADII[0], 0.0, 0.0])) @ (AFFINE - np.eye(3)).T
    return float(np.sqrt(np.mean(np.sum((result.grid_displacement[deep] - expected) ** 2, axis=1))))


def test_image_step_recovers_a_constant_strain_field(affine_case, image_run):
    geometry, ee_mask = affine_case[0], affine_case[1]
    truth = strain_measures(AFFINE - np.eye(3))
    image = image_run
    surface_only = _register(affine_case, "pressure-field")
    assert (image.summary["options"]["hilum"], surface_only.summary["options"]["hilum"]) == ("deform", "fixed")
    deep = _deep_lung(image, ee_mask, geometry)
    assert image.summary["mesh"]["inverted_elements"] == 0
    errors = {}
    for name, result in (("image", image), ("pressure-field", surface_only)):
        J = result.grid_strain["J"][deep]
        shear = result.grid_strain["yz"][deep]
        errors[name] = (float(np.sqrt(np.mean((J - truth["J"]) ** 2))),
                        float(np.sqrt(np.mean((shear - truth["yz"]) ** 2))))
    rms_J, rms_yz = errors["image"]
    assert rms_J < 0.03, errors
    assert rms_yz < 0.02, errors
    assert rms_J < 0.5 * errors["pressure-field"][0], errors  # the images, not the surface, carry this
    assert _displacement_error(image, geometry, deep) < 0.3  # x = c + A (X - c) on the CT grid
    intensity_rms = image.summary["loads"]["fine_info"]["image_rms_HU"]
    assert intensity_rms[-1] < 0.5 * intensity_rms[0], intensity_rms
    counts = image.summary["loads"]["fine_info"]["iterations_per_level"]
    assert counts == [5, 4] and len(intensity_rms) == sum(counts)  # one entry per Gauss-Newton step


def _image_options(monkeypatch, **changes):
    """Make the pipeline run its image step with these ``fit.ImageOptions`` changed."""
    real = pipeline._fine_options
    monkeypatch.setattr(pipeline, "_fine_options", lambda options: dataclasses.replace(real(options), **changes))


def test_the_coarse_level_on_a_control_grid_matches_nodal_unknowns(affine_case, image_run, monkeypatch):
    """The first level solves for control-point displacements (a grid 3 mesh sizes apart) instead
    of every node; with nodal unknowns at both levels the fit recovers the same constant strain."""
    info = image_run.summary["loads"]["fine_info"]
    assert info["coarse_grid_mm"] == pytest.approx(3.0 * image_run.summary["options"]["mesh_size_mm"])
    coarse_dofs, nodal_dofs = info["level_unknowns"]
    assert 0 < coarse_dofs < nodal_dofs / 5
    first = info["iterations_per_level"][0]
    rms_start, rms_level_end = info["image_rms_HU"][0], info["image_rms_HU"][first - 1]
    assert rms_level_end < 0.9 * rms_start, info["image_rms_HU"]  # the control-grid steps do the work
    _image_options(monkeypatch, coarse_grid=None)
    nodal = _register(affine_case, "image")
    assert nodal.summary["loads"]["fine_info"]["level_unknowns"] == [nodal_dofs, nodal_dofs]
    geometry, ee_mask = affine_case[0], affine_case[1]
    truth = strain_measures(AFFINE - np.eye(3))
    deep = _deep_lung(nodal, ee_mask, geometry)
    rms = {name: float(np.sqrt(np.mean((result.grid_strain["J"][deep] - truth["J"]) ** 2)))
           for name, result in (("grid", image_run), ("nodal", nodal))}
    assert rms["grid"] < 0.03 and rms["nodal"] < 0.03, rms
    assert abs(rms["grid"] - rms["nodal"]) < 0.01, rms


def test_a_sample_of_the_lung_voxels_recovers_the_same_strain(affine_case, image_run, monkeypatch):
    """max_voxels: the image term on a fixed-seed random half of the voxels (what a clinical CT
    with millions of lung voxels gets) still recovers the constant strain."""
    geometry, ee_mask = affine_case[0], affine_case[1]
    full = image_run.summary["loads"]["fine_info"]["n_lung_voxels"]
    _image_options(monkeypatch, max_voxels=full // 2)
    sampled = _register(affine_case, "image")
    info = sampled.summary["loads"]["fine_info"]
    assert info["n_voxels"] == full // 2 and info["n_lung_voxels"] == full
    truth = strain_measures(AFFINE - np.eye(3))
    deep = _deep_lung(sampled, ee_mask, geometry)
    rms_J = float(np.sqrt(np.mean((sampled.grid_strain["J"][deep] - truth["J"]) ** 2)))
    assert rms_J < 0.03, rms_J


def test_an_hu_offset_between_the_scans_is_fitted_by_default_and_reported_without_the_fit(affine_case, image_run,
                                                                                          caplog):
    """Mass preservation reads absolute HU (HU + 1000 scales by 1 / J), so an EI CT calibrated 30 HU
    brighter passes for less expansion. By default (``fit_hu_offset``) the step fits the offset with
    u, recovers about -30 HU and the strain of the unshifted pair, and on the calibrated pair finds
    next to nothing; with ``fit_hu_offset=False`` it says so (the offset it would take, and a warning
    naming --fit-hu-offset) and J is biased."""
    import logging

    geometry, ee_mask, ei_mask, fixed, ee_ct, ei_ct = affine_case
    brighter = (geometry, ee_mask, ei_mask, fixed, ee_ct, ei_ct + 30.0)
    truth = strain_measures(AFFINE - np.eye(3))["J"]

    def rms_J(result) -> float:
        deep = _deep_lung(result, ee_mask, geometry)
        return float(np.sqrt(np.mean((result.grid_strain["J"][deep] - truth) ** 2)))

    plain = image_run.summary["loads"]["fine_info"]
    assert image_run.summary["options"]["fit_hu_offset"] is True
    assert abs(plain["ei_offset_HU"]) < 3.0 and abs(plain["ei_offset_suggested_HU"]) < 3.0  # none to find
    with caplog.at_level(logging.WARNING, logger="LungFERegLib.fit.image_mismatch"):
        ignored = _register(brighter, "image", fit_hu_offset=False)
    info = ignored.summary["loads"]["fine_info"]
    assert info["ei_offset_HU"] is None and info["ei_offset_suggested_HU"] < -10.0
    assert "--fit-hu-offset" in caplog.text
    fitted = _register(brighter, "image")
    info = fitted.summary["loads"]["fine_info"]
    assert info["ei_offset_HU"] == pytest.approx(-30.0, abs=3.0)
    assert fitted.summary["options"]["fit_hu_offset"] is True
    assert rms_J(fitted) < 0.03 and abs(rms_J(fitted) - rms_J(image_run)) < 0.005
    assert rms_J(ignored) > 2.0 * rms_J(fitted), (rms_J(ignored), rms_J(fitted))


def test_the_image_step_fits_a_moved_hilum(affine_case, image_run):
    """An EI scan of the same map with the whole lung, hilum included, moved by t = (2.5, -1.5,
    3.0) mm (a carina that moved between the phases): with --hilum fixed the fit cannot follow it
    there; with --hilum translate the image step fits each lung's hilum translation with u (the
    coarse fit's shift corrected) and recovers t; by default (auto: deform, the hilum released to
    the CTs) it recovers the displacement field as closely. Where the hilum did not move the
    default is closer to the truth than the fixed-hilum fit."""
    geometry, ee_mask, _, fixed, ee_ct, _ = affine_case
    t = np.array([2.5, -1.5, 3.0])
    x = geometry.voxel_centres_lps().reshape(-1, 3)
    hilum = np.array([RADII[0], 0.0, 0.0])
    X_of_x = hilum + (x - t - hilum) @ np.linalg.inv(AFFINE).T
    ei_mask = (((X_of_x / RADII) ** 2).sum(axis=1) <= 1.0).reshape(geometry.array_shape)
    ei_inside = (_texture(X_of_x) + 1000.0) / np.linalg.det(AFFINE) - 1000.0
    ei_ct = np.where(ei_mask, ei_inside.reshape(geometry.array_shape), 40.0)
    moved = (geometry, ee_mask, ei_mask, fixed, ee_ct, ei_ct)
    deep = _deep_lung(image_run, ee_mask, geometry)
    points = geometry.voxel_centres_lps()[deep]
    expected = t + (points - hilum) @ (AFFINE - np.eye(3)).T

    def rms(result) -> float:
        return float(np.sqrt(np.mean(np.sum((result.grid_displacement[deep] - expected) ** 2, axis=1))))

    held = _register(moved, "image", hilum="fixed")
    translated = _register(moved, "image", hilum="translate")
    released = _register(moved, "image")
    assert released.summary["options"]["hilum"] == "deform"  # auto, resolved
    info = translated.summary["loads"]["fine_info"]
    (lung, shift), = translated.summary["loads"]["hilum_shift_mm"].items()
    assert set(info["hilum_translation_mm"]) == {lung}
    np.testing.assert_allclose(shift, t, atol=0.2)  # within 0.11 mm
    for result in (translated, released):
        assert result.summary["mesh"]["inverted_elements"] == 0
        assert rms(result) < 0.15 and rms(held) > 5 * rms(result), (rms(held), rms(result))  # 0.09, 0.93
    hilum_nodes = np.unique(released.facets[released.facet_regions == regions.FIXED])
    np.testing.assert_allclose(released.displacement[hilum_nodes].mean(axis=0), t, atol=0.3)
    # a hilum point that did not move: on the unmoved pair (x = c + A (X - c), c in the hilum) the
    # released hilum is closer to the truth than the held one, whose ball cannot stretch about c
    still = _register(affine_case, "image", hilum="fixed")
    errors = (_displacement_error(image_run, geometry, deep), _displacement_error(still, geometry, deep))
    assert errors[0] < 0.05 and errors[0] < errors[1], errors  # 0.026, 0.085 mm


def test_a_released_hilum_follows_the_cts_where_a_translation_cannot(affine_case):
    """--hilum deform with the image step: no node is held, so the hilum region stretches with the
    lung. The map x = A X about the lung's centre moves a 6 mm hilum ball on the medial surface by
    (A - I) X, a shift of about 0.8 mm plus a stretch of up to 0.9 mm about it across the ball, which one
    translation per lung cannot follow; the released hilum does, the interior gets closer too, and
    the summary says how far the hilum moved."""
    geometry, ee_mask, _, _, ee_ct, _ = affine_case
    x = geometry.voxel_centres_lps().reshape(-1, 3)
    hilum = np.array([RADII[0], 0.0, 0.0])
    fixed = (np.linalg.norm(x - hilum, axis=1) <= 6.0).reshape(geometry.array_shape)
    X_of_x = x @ np.linalg.inv(AFFINE).T
    ei_mask = (((X_of_x / RADII) ** 2).sum(axis=1) <= 1.0).reshape(geometry.array_shape)
    ei_inside = (_texture(X_of_x) + 1000.0) / np.linalg.det(AFFINE) - 1000.0
    ei_ct = np.where(ei_mask, ei_inside.reshape(geometry.array_shape), 40.0)
    case = (geometry, ee_mask, ei_mask, fixed, ee_ct, ei_ct)
    runs = {hilum_mode: _register(case, "image", hilum=hilum_mode) for hilum_mode in ("translate", "deform")}
    translated, released = runs["translate"], runs["deform"]

    def hilum_error(result) -> float:  # RMS (mm) at the hilum's nodes against u = (A - I) X
        nodes = np.unique(result.facets[result.facet_regions == regions.FIXED])
        expected = result.ee_mesh.points[nodes] @ (AFFINE - np.eye(3)).T
        return float(np.sqrt(np.mean(np.sum((result.displacement[nodes] - expected) ** 2, axis=1))))

    info = released.summary["loads"]["fine_info"]
    assert info["hilum_released"]
    assert "hilum_translation_mm" not in info and not translated.summary["loads"]["fine_info"]["hilum_released"]
    assert 0.0 < info["hilum_motion_mm"]["mean"] <= info["hilum_motion_mm"]["max"]
    errors = {name: hilum_error(result) for name, result in runs.items()}
    assert errors["deform"] < 0.2 * errors["translate"], errors  # 0.03 against 0.64 mm
    deep = _deep_lung(released, ee_mask, geometry)
    expected = geometry.voxel_centres_lps()[deep] @ (AFFINE - np.eye(3)).T
    interior = {name: float(np.sqrt(np.mean(np.sum((result.grid_displacement[deep] - expected) ** 2, axis=1))))
                for name, result in runs.items()}
    assert interior["deform"] < 0.6 * interior["translate"], interior  # 0.03 against 0.15 mm
    assert released.summary["mesh"]["inverted_elements"] == 0


def test_the_pipeline_locates_the_ct_voxels_once_and_reports_the_released_hilums_shift(affine_case, image_run,
                                                                                     monkeypatch):
    """With both CTs the voxels in the mesh are located once, for the image step and the output
    volumes (the same fit as ``image_run``, which located them so); the released hilum's shift
    in the summary is its nodes' mean displacement."""
    from LungFERegLib import resample

    calls = []
    real = resample.locate_inside

    def counted(mesh, geometry):
        calls.append(geometry)
        return real(mesh, geometry)

    monkeypatch.setattr(resample, "locate_inside", counted)
    monkeypatch.setattr(fit.image, "locate_inside", counted)
    again = _register(affine_case, "image")
    assert len(calls) == 1
    np.testing.assert_allclose(again.grid_displacement, image_run.grid_displacement, atol=1e-9)  # threaded sums
    (lung, shift), = again.summary["loads"]["hilum_shift_mm"].items()
    hilum = np.unique(again.facets[again.facet_regions == regions.FIXED])
    np.testing.assert_allclose(shift, again.displacement[hilum].mean(axis=0), rtol=1e-9)


def test_ct_grids_larger_than_the_lung_give_the_same_fit(affine_case, image_run):
    """CTs that extend far beyond the lung (a clinical field of view; here 24 voxels of soft
    tissue around the test CT) are cropped to what the fit reads before smoothing, so the fit is
    the same as on the tight grid, and the crop is smaller than the grid."""
    geometry, ee_mask, ei_mask, fixed, ee_ct, ei_ct = affine_case
    pad = 24  # beyond the EI crop's 10 mm motion margin plus the smoothing support
    big = ImageGeometry(tuple(n + 2 * pad for n in geometry.size), geometry.spacing,
                        tuple(geometry.index_to_lps(np.full((1, 3), -float(pad)))[0]), geometry.direction)
    result = pipeline.register(ee_mask, geometry, ei_mask, geometry, RegistrationOptions(mesh_size_mm=2.0, fine="image"),
                               fixed_mask=fixed, fixed_geometry=geometry, reference_geometry=big,
                               ee_ct=np.pad(ee_ct, pad, constant_values=40.0),
                               ei_ct=np.pad(ei_ct, pad, constant_values=40.0), ei_ct_geometry=big)
    np.testing.assert_allclose(result.displacement, image_run.displacement, atol=1e-5)
    info = result.summary["loads"]["fine_info"]
    for key in ("ee_ct_crop_size", "ei_ct_crop_size"):
        assert all(c < n for c, n in zip(info[key], big.size)), (key, info[key], big.size)


def test_an_ei_ct_that_misses_the_lung_is_an_input_error(affine_case):
    geometry, ee_mask, ei_mask, fixed, ee_ct, ei_ct = affine_case
    elsewhere = ImageGeometry(geometry.size, geometry.spacing, tuple(np.asarray(geometry.origin) + 300.0),
                              geometry.direction)
    with pytest.raises(InputError, match="--ct-ei covers the EI lung"):
        pipeline.register(ee_mask, geometry, ei_mask, geometry, RegistrationOptions(mesh_size_mm=3.0, fine="image"),
                          fixed_mask=fixed, fixed_geometry=geometry, ee_ct=ee_ct, ei_ct=ei_ct,
                          ei_ct_geometry=elsewhere)


def test_iteration_counts_and_the_coarse_grid_are_checked():
    from LungFERegLib.fit.image import fine_image

    with pytest.raises(ValueError, match="3 iteration counts for 2 smoothing levels"):
        fine_image(None, None, fit.ImageOptions(levels_mm=(1.5, 0.5), iterations_per_level=(4, 3, 2)))
    for spacing in (0.0, -3.0):
        with pytest.raises(ValueError, match="coarse_grid must be a positive"):
            fine_image(None, None, fit.ImageOptions(coarse_grid=spacing))


# ----------------------------------------------------------------------------- the distance step

@pytest.mark.parametrize("mass_preserving", [True, False])
def test_image_mismatch_jacobian_matches_finite_differences(mass_preserving):
    """d r / d u of the image residual, with the density change (r = J (I + 1000) - ref) and without
    it (r = I - ref, the distance step's), against central differences of r on a jittered oblique
    box with a linear image (whose trilinear samples and central-difference gradient are exact, so
    the two must agree to round-off): the residual's own derivative, not a re-derivation."""
    from LungFERegLib.fit.image_mismatch import ImageMismatch, interpolation_matrix
    from LungFERegLib.resample import locate_inside

    mesh = transformed(box_mesh((3, 3, 3), (12.0, 10.0, 14.0), jitter=0.2, seed=2), OBLIQUE, (-5.0, -4.0, -6.0))
    centre = mesh.points.mean(axis=0)
    direction = rotation((0.3, 1.0, -0.2), 0.4)
    geometry = ImageGeometry((26, 24, 28), (0.9, 0.8, 1.0), tuple(centre - direction @ (np.array([12.5, 11.5, 13.5])
                                                                                        * (0.9, 0.8, 1.0))), direction)
    x = geometry.voxel_centres_lps() - centre
    image = -700.0 + x @ np.array([6.0, -4.0, 3.0])  # linear: trilinear sampling and its gradient are exact
    flat, tet_of_voxel, weights = locate_inside(mesh, geometry)
    k, j, i = np.unravel_index(flat, geometry.array_shape)
    voxels = geometry.index_to_lps(np.stack([i, j, k], axis=1))
    mismatch = ImageMismatch.at_level(0.0, image, geometry, image, geometry, (k, j, i), mesh=mesh,
                                      shape_gradients=fem.element_gradient_operators(mesh), voxels=voxels,
                                      tet_of_voxel=tet_of_voxel, weights=weights,
                                      shape_functions=interpolation_matrix(mesh.n_nodes, mesh.tets, tet_of_voxel,
                                                                           weights),
                                      mass_preserving=mass_preserving)
    rng = np.random.default_rng(4)
    u = 0.4 * rng.normal(size=mesh.points.shape)
    du = rng.normal(size=mesh.points.shape)
    jacobian = mismatch.jacobian(mismatch.state(u, 0.0))
    step = 1e-4
    numeric = (mismatch.state(u + step * du, 0.0).residual - mismatch.state(u - step * du, 0.0).residual) / (2 * step)
    analytic = jacobian @ du.ravel()
    error = np.linalg.norm(analytic - numeric) / np.linalg.norm(numeric)
    assert error < 1e-6, error
    state = mismatch.state(u, 0.0)
    if mass_preserving:
        assert not np.allclose(state.volume_ratio, 1.0)
    else:  # r = I_EI(X + u) - I_EE(X), J plays no part
        np.testing.assert_array_equal(state.volume_ratio, 1.0)
        np.testing.assert_allclose(state.residual, state.value - (mismatch.reference - 1000.0))


def test_signed_distance_image_is_the_depth_clamped_and_scaled():
    """The distance step's image of a ball: minus the depth inside, the distance outside, clamped
    at the clamp and divided by the scale; a scale that is not positive is an input error."""
    from LungFERegLib import masks

    geometry = ImageGeometry((60, 56, 50), (0.8, 0.9, 1.1), (0.0, 0.0, 0.0), tuple(np.eye(3).ravel()))
    x = geometry.voxel_centres_lps()
    centre = geometry.index_to_lps(np.array([[29.5, 27.5, 24.5]]))[0]
    radius = np.linalg.norm(x - centre, axis=-1)
    ball = radius <= 18.0
    phi = masks.signed_distance_image(ball, geometry, clamp_mm=10.0)
    exact = np.clip(radius - 18.0, -10.0, 10.0)
    near = np.abs(radius - 18.0) < 12.0
    assert np.abs(phi - exact)[near].max() < 1.0  # voxel-centre distances, within a voxel
    assert phi.min() == pytest.approx(-10.0) and phi.max() == pytest.approx(10.0)
    np.testing.assert_allclose(masks.signed_distance_image(ball, geometry, scale=2.0, clamp_mm=10.0), phi / 2.0,
                               rtol=1e-6)
    with pytest.raises(InputError, match="scale must be positive"):
        masks.signed_distance_image(ball, geometry, scale=0.0)
    # the ball cut by the grid's last k slices (a lung leaving the field of view): the cut face is
    # not a surface (the ball goes on beyond it as its border slice), and farther from it than the
    # clamp the image is the uncut one
    cut = ball[:40]  # k < 40: the plane k = 39.5 runs 15 voxels (16.5 mm) above the centre
    phi_cut = masks.signed_distance_image(cut, ImageGeometry((60, 56, 40), geometry.spacing, geometry.origin,
                                                             geometry.direction), clamp_mm=10.0)
    # the last slice's centre lies 0.55 mm below the cut face and about 7 mm from the ball's
    # surface below it (the rim of the cut): its depth is that, not the half voxel to the face
    top = cut[-1] & (radius[39] < 16.2)
    assert top.any() and phi_cut[-1][top].max() < -5.0
    far = np.arange(40) < 39.5 - 10.0 / 1.1 - 1  # k more than the clamp below the cut
    np.testing.assert_allclose(phi_cut[far], phi[:40][far], atol=0.01)  # the volume-matching level moves


def test_the_distance_step_recovers_the_expansion_from_the_masks_alone(affine_case):
    """Masks only, the distance step (the image step on the masks' signed distances, the EI depth
    scaled by the volume ratio) recovers the anisotropic expansion's displacement closer than the
    pressure field (measured: 0.172 against 0.320 mm RMS in the deep lung) with J almost as close
    (RMS(J) 0.037 against 0.023: its prior, depth kept in proportion, is exact for an isotropic
    expansion only), holds the hilum by default, and inverts nothing."""
    geometry, ee_mask = affine_case[0], affine_case[1]
    truth = strain_measures(AFFINE - np.eye(3))
    deep = None
    errors = {}
    for fine in ("distance", "pressure-field"):
        result = _register(affine_case, fine)
        assert result.summary["mesh"]["inverted_elements"] == 0
        deep = _deep_lung(result, ee_mask, geometry) if deep is None else deep
        errors[fine] = (float(np.sqrt(np.mean((result.grid_strain["J"][deep] - truth["J"]) ** 2))),
                        _displacement_error(result, geometry, deep))
        if fine == "distance":
            assert result.summary["options"]["hilum"] == "fixed"  # masks alone do not show a moved hilum
            assert "ei_offset_HU" in result.summary["loads"]["fine_info"]
    assert errors["distance"][1] < 0.7 * errors["pressure-field"][1], errors  # the interior's motion
    assert errors["distance"][0] < 0.05, errors  # its volume change stays close, if not closer


def test_distance_then_hyperelastic_keeps_the_interior_and_brings_the_surface_closer(affine_case):
    """``distance-hyperelastic``: the hyperelastic step started from the distance step's state, with
    the load that holds that state, matches the EI surface closer than the distance step alone
    while the interior stays where the distance step put it (measured: HD95 0.222 -> 0.125 mm, mean
    distance 0.082 -> 0.045 mm, deep-lung displacement error 0.1723 -> 0.1726 mm), inverts nothing,
    and records both steps."""
    geometry, ee_mask = affine_case[0], affine_case[1]
    # this map holds the hilum still: hold it in both (auto deforms it in distance-hyperelastic)
    results = {fine: _register(affine_case, fine, hilum="fixed") for fine in ("distance", "distance-hyperelastic")}
    chained = results["distance-hyperelastic"]
    assert chained.summary["mesh"]["inverted_elements"] == 0
    info = chained.summary["loads"]["fine_info"]
    assert "stopped" in info and "image_rms_HU" in info["distance"]
    assert chained.summary["options"]["material"] == "neo-hookean"
    deep = _deep_lung(results["distance"], ee_mask, geometry)
    error = {f: _displacement_error(r, geometry, deep) for f, r in results.items()}
    surface = {f: (r.summary["surface_error"]["hd95_mm"], r.summary["surface_error"]["mean_mm"])
               for f, r in results.items()}
    assert all(c < 0.7 * d for c, d in zip(surface["distance-hyperelastic"], surface["distance"])), surface
    assert error["distance-hyperelastic"] < 1.05 * error["distance"], error


def test_the_balancing_load_holds_a_state_in_equilibrium(affine_case):
    """``fit.hyperelastic.balanced_state``: the neo-Hookean internal force at the state's
    displacement, so the residual of the model under that load vanishes there (to round-off), and
    an inverted state is refused."""
    from LungFERegLib.fit.hyperelastic import balanced_state

    mesh = transformed(box_mesh((3, 3, 3), (9.0, 8.0, 10.0), jitter=0.2, seed=1), OBLIQUE)
    rng = np.random.default_rng(2)
    u = 0.3 * rng.normal(size=mesh.points.shape)
    problem = dataclasses.make_dataclass("P", ["mesh", "youngs_modulus_kpa", "poisson_ratio"])(mesh, 1.0, 0.3)
    state = fit.FitResult(u, {}, 0, 0.0, [], {})
    load = balanced_state(problem, state).load
    lam, mu = (np.full(mesh.n_tets, v) for v in fem.lame_parameters(1.0, 0.3))
    G = fem.element_gradient_operators(mesh)
    volumes = np.abs(np.linalg.det(mesh.points[mesh.tets[:, 1:]] - mesh.points[mesh.tets[:, :1]])) / 6.0

    def energy(v):
        F = fem.displacement_gradient(mesh, v.reshape(-1, 3), G) + np.eye(3)
        return fem.neo_hookean_energy(F, lam, mu, volumes) - load @ v.ravel()

    step = 1e-6
    direction = rng.normal(size=u.size)
    slope = (energy(u.ravel() + step * direction) - energy(u.ravel() - step * direction)) / (2 * step)
    assert abs(slope) < 1e-6 * np.linalg.norm(load) * np.linalg.norm(direction)
    folded = u.copy()
    folded[mesh.tets[0, 0]] = (mesh.points[mesh.tets[0, 1:]].mean(axis=0) * 2 - mesh.points[mesh.tets[0, 0]]
                               - mesh.points[mesh.tets[0, 0]])
    with pytest.raises(ValueError, match="inverted"):
        balanced_state(problem, fit.FitResult(folded, {}, 0, 0.0, [], {}))


def test_the_image_step_starts_from_a_folded_fit_relaxed_around_the_fold(affine_case, monkeypatch):
    """A previous fit that inverts elements admits no update of the image step that inverts
    nothing (its first level stalled on COPD 1's graded mesh), so the step starts from it relaxed
    around the fold, as the hyperelastic step does: here the coarse fit with one interior node
    pushed three mesh sizes through its star; the fit still lowers its mismatch from the first
    iteration on, inverts nothing and lands where the unfolded fit does (measured: 0.17 mm deep-lung
    displacement error either way)."""
    from LungFERegLib.fit import inverted_elements

    real = pipeline.run_step

    def folded_coarse(name, problem, previous, options=None, progress=None):
        result = real(name, problem, previous, options, progress)
        if name != "coarse":
            return result
        mesh = problem.mesh
        inner = np.setdiff1d(np.arange(mesh.n_nodes), np.unique(problem.regions.facets))
        centre = inner[np.argmin(np.linalg.norm(mesh.points[inner] - mesh.points.mean(axis=0), axis=1))]
        u = result.displacement.copy()
        u[centre, 0] += 3.0 * problem.mesh_size_mm
        assert inverted_elements(mesh, u) > 0
        return dataclasses.replace(result, displacement=u)

    monkeypatch.setattr(pipeline, "run_step", folded_coarse)
    geometry, ee_mask = affine_case[0], affine_case[1]
    result = _register(affine_case, "distance")
    info = result.summary["loads"]["fine_info"]
    assert result.summary["mesh"]["inverted_elements"] == 0
    assert info["start_scale"] < 1.0
    rms = info["image_rms_HU"]
    assert rms[1] < rms[0], rms  # the first level moves
    assert _displacement_error(result, geometry, _deep_lung(result, ee_mask, geometry)) < 0.25


def test_matched_widths_bring_both_scans_to_the_coarser_voxels_along_every_axis():
    """``voxel_variances`` is the variance of a voxel's box along a direction (against points
    drawn in an oblique, anisotropic voxel); ``matched_widths`` leaves a pair on one grid at sigma,
    and between a 1 x 1 x 2 mm scan and 0.8 x 0.8 x 3 mm slices (the second turned by 90 degrees
    about the slice axis, so its axes pair up the other way) smooths each only where it is the
    finer: the first along its slices, the second in plane."""
    from LungFERegLib.fit.image_mismatch import matched_widths, voxel_variances

    oblique = ImageGeometry((10, 10, 10), (0.7, 1.3, 2.6), (0.0, 0.0, 0.0), rotation((0.3, 1.0, -0.5), 0.8))
    rng = np.random.default_rng(0)
    box = rng.uniform(-0.5, 0.5, (400_000, 3)) * np.asarray(oblique.spacing)
    points = box @ oblique.direction_matrix.T  # LPS offsets inside one voxel
    directions = np.array([[1.0, 0.0, 0.0], [0.0, 0.6, 0.8], [0.48, -0.6, 0.64]])
    np.testing.assert_allclose(voxel_variances(oblique, directions), np.var(points @ directions.T, axis=0), rtol=0.01)

    sigma = 0.5
    np.testing.assert_allclose(matched_widths(sigma, oblique, oblique), [sigma] * 3, atol=1e-12)
    ee = ImageGeometry((10, 10, 10), (1.0, 1.0, 2.0), (0.0, 0.0, 0.0), np.eye(3))
    ei = ImageGeometry((10, 10, 10), (0.8, 0.8, 3.0), (0.0, 0.0, 0.0), np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]))
    np.testing.assert_allclose(matched_widths(sigma, ee, ei), [sigma, sigma, np.sqrt(sigma**2 + (9 - 4) / 12)])
    in_plane = np.sqrt(sigma**2 + (1 - 0.64) / 12)
    np.testing.assert_allclose(matched_widths(sigma, ei, ee), [in_plane, in_plane, sigma])


def test_an_ei_scan_of_thicker_slices_is_compared_at_its_own_resolution(affine_case, monkeypatch):
    """The EI CT on slices three times as thick (each the mean of three, as a thick-slice scan
    averages its slab) and its mask on that grid: the EE CT smoothed to those slices
    (``match_resolution``, the default) gives a better J and displacement than the two compared at
    their own resolutions (measured RMS(J) 0.024 against 0.030, 0.106 against 0.116 mm)."""
    import dataclasses

    geometry, ee_mask, ei_mask, fixed, ee_ct, ei_ct = affine_case
    n = 3
    kept = (geometry.size[2] // n) * n
    thick_ct = ei_ct[:kept].reshape(kept // n, n, *ei_ct.shape[1:]).mean(axis=1)
    thick_mask = ei_mask[:kept].reshape(kept // n, n, *ei_mask.shape[1:]).mean(axis=1) > 0.5
    origin = geometry.index_to_lps(np.array([[0.0, 0.0, (n - 1) / 2]]))[0]
    thick = ImageGeometry((geometry.size[0], geometry.size[1], kept // n),
                          (geometry.spacing[0], geometry.spacing[1], n * geometry.spacing[2]), tuple(origin),
                          geometry.direction)
    truth = strain_measures(AFFINE - np.eye(3))["J"]
    original = pipeline._fine_options
    errors = {}
    for match in (True, False):
        monkeypatch.setattr(pipeline, "_fine_options",
                            lambda options, m=match: dataclasses.replace(original(options), match_resolution=m))
        result = pipeline.register(ee_mask, geometry, thick_mask, thick, RegistrationOptions(mesh_size_mm=2.0, fine="image"),
                                   fixed_mask=fixed, fixed_geometry=geometry, ee_ct=ee_ct, ei_ct=thick_ct,
                                   ei_ct_geometry=thick)
        deep = _deep_lung(result, ee_mask, geometry)
        errors[match] = (float(np.sqrt(np.mean((result.grid_strain["J"][deep] - truth) ** 2))),
                         _displacement_error(result, geometry, deep))
        # the image term's margin from the wall follows the EI scan's thick slices (1.5 of them)
        assert result.summary["loads"]["fine_info"]["boundary_margin_mm"] == pytest.approx(1.5 * 3 * geometry.spacing[2])
    assert errors[True][0] < 0.9 * errors[False][0], errors
    assert errors[True][1] < errors[False][1], errors


def test_the_boundary_margin_grows_with_the_coarsest_slices_of_either_scan():
    """Within about a slice of the wall a CT voxel mixes lung with chest wall: the image term keeps
    1.5 mm on fine voxels and 1.5 of the coarsest voxel spacing of the two scans otherwise; the
    distance step (signed distances, no partial volume) keeps 1.5 mm."""
    def pair(ee_spacing, ei_spacing):
        ee = ImageGeometry((4, 4, 4), ee_spacing, (0.0, 0.0, 0.0), tuple(OBLIQUE.ravel()))
        ei = ImageGeometry((4, 4, 4), ei_spacing, (1.0, -2.0, 3.0), (1, 0, 0, 0, 1, 0, 0, 0, 1))
        volume = np.zeros((4, 4, 4), np.float32)
        return fit.ImagePair(volume, ee, volume, ei, volume > 0, ee)

    options = fit.ImageOptions()
    assert fit.image.boundary_margin(pair((0.6, 0.6, 0.6), (0.6, 0.6, 0.6)), options) == 1.5  # phantom voxels
    assert fit.image.boundary_margin(pair((0.98, 0.98, 2.0), (0.98, 0.98, 2.0)), options) == pytest.approx(3.0)
    assert fit.image.boundary_margin(pair((0.98, 2.0, 0.98), (0.7, 0.7, 0.7)), options) == pytest.approx(3.0)  # any axis
    assert fit.image.boundary_margin(pair((0.98, 0.98, 2.0), (0.8, 0.8, 3.0)), options) == pytest.approx(4.5)  # EI slices
    distance = pipeline._fine_options(RegistrationOptions(fine="distance"))
    assert fit.image.boundary_margin(pair((0.98, 0.98, 2.0), (0.8, 0.8, 3.0)), distance) == 1.5
    assert fit.DistanceHyperelasticOptions().distance.boundary_margin_voxels == 0.0
