"""Geometry, frames, image I/O and strain measures on known maps."""

from __future__ import annotations

import os

import numpy as np
import pytest
import SimpleITK as sitk

from LungFERegLib import geometry as geo
from LungFERegLib import io, strain
from LungFERegLib.geometry import ImageGeometry
from LungFERegLib.slicer_adapter import strain_to_ras


def test_index_to_lps_matches_simpleitk(any_geometry):
    image = io.array_to_image(np.zeros(any_geometry.array_shape, np.float32), any_geometry)
    ijk = np.array([[0, 0, 0], [3.5, 2.25, 7.0], [23, 19, 15]])
    expected = np.array([image.TransformContinuousIndexToPhysicalPoint(p.tolist()) for p in ijk])
    np.testing.assert_allclose(any_geometry.index_to_lps(ijk), expected, atol=1e-9)
    np.testing.assert_allclose(any_geometry.lps_to_index(expected), ijk, atol=1e-9)


def test_voxel_centres_use_kji_array_order(any_geometry):
    centres = any_geometry.voxel_centres_lps()
    assert centres.shape == (*any_geometry.array_shape, 3)
    k, j, i = 5, 3, 7
    np.testing.assert_allclose(centres[k, j, i], any_geometry.index_to_lps([[i, j, k]])[0])


def test_ras_matrix_round_trip(any_geometry):
    back = geo.ras_matrix_to_geometry(any_geometry.index_to_ras_matrix(), any_geometry.size)
    assert back.same_grid(any_geometry, tol=1e-9)
    # a voxel's RAS position is its LPS position with x and y negated
    ras = (any_geometry.index_to_ras_matrix() @ np.array([2.0, 3.0, 4.0, 1.0]))[:3]
    lps = any_geometry.index_to_lps([[2.0, 3.0, 4.0]])[0]
    np.testing.assert_allclose(ras, geo.lps_to_ras_points(lps))


def test_tensor_frame_change_flips_only_xz_and_yz():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(5, 3, 3))
    t = a + np.swapaxes(a, -1, -2)
    t_ras = geo.lps_to_ras_tensor(t)
    comps_lps = strain.tensor_components(t)
    comps_ras = strain_to_ras(comps_lps)  # the sign rule the Slicer adapter applies
    for name, value in strain.tensor_components(t_ras).items():
        np.testing.assert_allclose(value, comps_ras[name])
    np.testing.assert_allclose(strain.principal_strains(t_ras), strain.principal_strains(t))


def test_image_round_trip_keeps_geometry(tmp_path, any_geometry):
    rng = np.random.default_rng(1)
    scalar = rng.normal(size=any_geometry.array_shape).astype(np.float32)
    vector = rng.normal(size=(*any_geometry.array_shape, 3)).astype(np.float32)
    for suffix in (".nii.gz", ".nrrd", ".mha"):
        io.write_image(tmp_path / f"s{suffix}", scalar, any_geometry)
        io.write_image(tmp_path / f"v{suffix}", vector, any_geometry)
        back, g = io.read_image(tmp_path / f"s{suffix}")
        np.testing.assert_array_equal(back, scalar)
        assert g.same_grid(any_geometry, tol=1e-5)
        back_v, g_v = io.read_image(tmp_path / f"v{suffix}")
        np.testing.assert_array_equal(back_v, vector)
        assert g_v.same_grid(any_geometry, tol=1e-5)
    assert not list(tmp_path.glob(".tmp_*"))



@pytest.mark.parametrize("suffix", [".nii.gz", ".nrrd"])
def test_read_image_box_equals_that_box_of_the_whole_image(tmp_path, any_geometry, suffix):
    """The report reads the CT around the lung from its file: the box must be the slice of the
    (k, j, i) array that a full read gives, on any grid orientation, one voxel thick or whole."""
    rng = np.random.default_rng(3)
    values = rng.integers(-1000, 1000, size=any_geometry.array_shape).astype(np.int16)
    path = io.write_image(tmp_path / f"ct{suffix}", values, any_geometry)
    shape = values.shape
    for start, stop in (((0, 0, 0), shape), ((2, 3, 1), (shape[0] - 1, shape[1] - 4, shape[2] - 2)),
                        ((5, 0, 0), (6, shape[1], shape[2])), ((0, 0, 7), (shape[0], shape[1], 8))):
        box = io.read_image_box(path, start, stop)
        assert box.dtype == np.int16
        np.testing.assert_array_equal(box, values[tuple(slice(a, b) for a, b in zip(start, stop))])
    with pytest.raises(io.InputError, match="not inside its grid"):
        io.read_image_box(path, (0, 0, 0), (shape[0] + 1, shape[1], shape[2]))
    vector = io.write_image(tmp_path / f"u{suffix}", np.zeros(shape + (3,), np.float32), any_geometry)
    with pytest.raises(io.InputError, match="scalar"):
        io.read_image_box(vector, (0, 0, 0), (1, 1, 1))


def test_read_mask_by_label_and_errors(tmp_path, any_geometry):
    labels = np.zeros(any_geometry.array_shape, np.uint8)
    labels[2:5, 3:6, 4:8] = 1
    labels[8:10, 3:6, 4:8] = 2
    io.write_image(tmp_path / "m.nii.gz", labels, any_geometry)
    mask, _ = io.read_mask(tmp_path / "m.nii.gz")
    assert mask.sum() == (labels > 0).sum()
    mask2, _ = io.read_mask(tmp_path / "m.nii.gz", label=2)
    assert mask2.sum() == (labels == 2).sum()
    with pytest.raises(io.InputError, match="label 7"):
        io.read_mask(tmp_path / "m.nii.gz", label=7)
    with pytest.raises(io.InputError, match="not found"):
        io.read_mask(tmp_path / "missing.nii.gz")
    (tmp_path / "x.txt").write_text("hello")
    with pytest.raises(io.InputError, match="not a supported image"):
        io.read_mask(tmp_path / "x.txt")
    # a CT in HU: every non-zero voxel would be "lung"; with a label, negative labels are fine
    io.write_image(tmp_path / "ct.nii.gz", np.where(labels > 0, -850, -1000).astype(np.int16), any_geometry)
    with pytest.raises(io.InputError, match=r"ct\.nii\.gz: holds negative values \(down to -1000\)"):
        io.read_mask(tmp_path / "ct.nii.gz")
    assert io.read_mask(tmp_path / "ct.nii.gz", label=-850)[0].sum() == (labels > 0).sum()
    # a probability map is refused; a float mask of whole numbers is read as one
    io.write_image(tmp_path / "p.nii.gz", 0.75 * labels.astype(np.float32), any_geometry)
    with pytest.raises(io.InputError, match=r"p\.nii\.gz: holds non-integer values \(0 to 1\.5\).*threshold"):
        io.read_mask(tmp_path / "p.nii.gz")
    io.write_image(tmp_path / "f.nii.gz", labels.astype(np.float32), any_geometry)
    np.testing.assert_array_equal(io.read_mask(tmp_path / "f.nii.gz")[0], labels > 0)
    sitk.WriteImage(sitk.Image([5, 6], sitk.sitkUInt8), str(tmp_path / "flat.nii.gz"))
    with pytest.raises(io.InputError, match=r"flat\.nii\.gz: expected a 3-D image, got 2-D"):
        io.read_mask(tmp_path / "flat.nii.gz")


def test_field_gradient_exact_for_affine_map(any_geometry):
    rng = np.random.default_rng(2)
    a = rng.normal(scale=0.1, size=(3, 3))  # non-symmetric
    x = any_geometry.voxel_centres_lps()
    u = x @ a.T + np.array([1.0, -2.0, 0.5])
    grad = strain.field_gradient(u, any_geometry)
    np.testing.assert_allclose(grad, np.broadcast_to(a, grad.shape), atol=1e-10)
    measures = strain.strain_measures(grad, green_lagrange=True)
    eps = 0.5 * (a + a.T)
    assert np.allclose(measures["xz"], eps[0, 2]) and np.allclose(measures["yz"], eps[1, 2])
    assert np.allclose(measures["J"], np.linalg.det(np.eye(3) + a))
    f = np.eye(3) + a
    assert np.allclose(measures["E_zz"], (0.5 * (f.T @ f - np.eye(3)))[2, 2])
    e = np.sort(np.linalg.eigvalsh(eps))[::-1]
    assert np.allclose(measures["e1"], e[0]) and np.allclose(measures["e3"], e[2])


@pytest.mark.parametrize("umask", [0o002, 0o022, 0o077])
def test_atomic_outputs_get_the_modes_of_the_umask(tmp_path, umask):
    """Files through atomic_file and the output folder from prepare/commit_output_folder get
    0666/0777 less the umask (tempfile alone would give 0600/0700), and current_umask reads it."""
    previous = os.umask(umask)
    try:
        assert io.current_umask() == umask
        tmp = io.prepare_output_folder(tmp_path / "out", overwrite=False, inputs=[])
        io.write_image(tmp / "a.nii.gz", np.zeros((2, 3, 4), np.float32), ImageGeometry((4, 3, 2), (1.0, 1.0, 2.0), (0.0, 0.0, 0.0), (1, 0, 0, 0, 1, 0, 0, 0, 1)))
        out = io.commit_output_folder(tmp, tmp_path / "out")
    finally:
        os.umask(previous)
    assert out.stat().st_mode & 0o777 == 0o777 & ~umask
    assert (out / "a.nii.gz").stat().st_mode & 0o777 == 0o666 & ~umask
