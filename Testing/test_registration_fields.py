"""Registration fields: NiftyReg / ITK readers, B-spline grids, composition, inversion, strain.

Synthetic fields of known strain are written in each file convention by hand (nibabel for
NiftyReg with RAS vectors, SimpleITK for ITK with LPS vectors) on LPS-, RAS-oriented and oblique
grids with anisotropic spacing; after reading, u (LPS) and the strain must be the same.
"""

from __future__ import annotations

import glob
import os
import shutil
import subprocess
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
import SimpleITK as sitk
from scipy.interpolate import BSpline
from scipy.spatial.transform import Rotation

from LungFERegLib.geometry import ImageGeometry
from LungFERegLib.io import InputError
from LungFERegLib.registration_fields import (
    compose_fields,
    detect_field_format,
    evaluate_bspline_grid,
    field_strain,
    invert_field,
    read_displacement_field,
    write_itk_displacement,
    write_niftyreg_displacement,
    write_slicer_displacement,
)
from LungFERegLib.resample import sample_field

OBLIQUE = Rotation.from_euler("xyz", [25.0, -20.0, 35.0], degrees=True).as_matrix()
GEOMETRIES = {
    "lps": ImageGeometry((14, 12, 10), (1.2, 0.9, 1.7), (-8.0, 5.0, -3.0), tuple(np.eye(3).ravel())),
    "ras": ImageGeometry((14, 12, 10), (1.2, 0.9, 1.7), (8.0, -5.0, -3.0),
                         tuple(np.diag([-1.0, -1.0, 1.0]).ravel())),
    "oblique": ImageGeometry((14, 12, 10), (1.2, 0.9, 1.7), (2.0, -4.0, 6.0), tuple(OBLIQUE.ravel())),
}
# non-symmetric displacement gradient, so rotation and strain parts both matter
A = np.array([[0.03, 0.02, -0.01], [-0.015, -0.02, 0.025], [0.01, -0.03, 0.05]])
B = np.array([0.7, -1.1, 2.3])


def ras_affine(g: ImageGeometry) -> np.ndarray:
    """Voxel-to-RAS matrix, written out independently of the library."""
    m = np.eye(4)
    m[:3, :3] = np.asarray(g.direction).reshape(3, 3) * np.asarray(g.spacing)[None, :]
    m[:3, 3] = g.origin
    return np.diag([-1.0, -1.0, 1.0, 1.0]) @ m


def centres_lps(g: ImageGeometry) -> np.ndarray:
    """(k, j, i, 3) LPS voxel centres, independently of the library."""
    k, j, i = np.meshgrid(*(np.arange(n) for n in (g.size[2], g.size[1], g.size[0])), indexing="ij")
    ijk = np.stack([i, j, k], -1).astype(float)
    m = np.asarray(g.direction).reshape(3, 3) * np.asarray(g.spacing)[None, :]
    return ijk @ m.T + np.asarray(g.origin)


def affine_u(x: np.ndarray) -> np.ndarray:
    return x @ A.T + B


L = 9.0  # mm, wavelength scale of the smooth field


def smooth_u(x: np.ndarray) -> np.ndarray:
    X, Y, Z = x[..., 0], x[..., 1], x[..., 2]
    return np.stack([0.8 * np.sin(X / L) * np.cos(Z / L), 0.6 * np.sin(Y / L + 0.3) + 0.2 * np.sin(X / L),
                     0.9 * np.cos(Z / L) * np.sin(Y / L)], -1)


def smooth_grad(x: np.ndarray) -> np.ndarray:
    X, Y, Z = x[..., 0], x[..., 1], x[..., 2]
    g = np.zeros(x.shape[:-1] + (3, 3))
    g[..., 0, 0] = 0.8 / L * np.cos(X / L) * np.cos(Z / L)
    g[..., 0, 2] = -0.8 / L * np.sin(X / L) * np.sin(Z / L)
    g[..., 1, 1] = 0.6 / L * np.cos(Y / L + 0.3)
    g[..., 1, 0] = 0.2 / L * np.cos(X / L)
    g[..., 2, 2] = -0.9 / L * np.sin(Z / L) * np.sin(Y / L)
    g[..., 2, 1] = 0.9 / L * np.cos(Z / L) * np.cos(Y / L)
    return g


def write_nifti_field(path: Path, data_kji3: np.ndarray, g: ImageGeometry, p1: float,
                      intent_code: int = 1007, name: bytes = b"NREG_TRANS") -> Path:
    """A NiftyReg-style 5-D NIfTI of (k, j, i, 3) RAS vectors/positions."""
    data = np.transpose(data_kji3, (2, 1, 0, 3))[:, :, :, None, :].astype(np.float32)
    img = nib.Nifti1Image(data, ras_affine(g))
    img.header.set_sform(ras_affine(g), code=1)
    img.header.set_qform(ras_affine(g), code=1)
    img.header["intent_code"] = intent_code
    img.header["intent_name"] = name
    img.header["intent_p1"] = p1
    nib.save(img, str(path))
    return path


def to_ras(v: np.ndarray) -> np.ndarray:
    return v * np.array([-1.0, -1.0, 1.0])


def write_in_format(tmp_path: Path, fmt: str, u_lps: np.ndarray, g: ImageGeometry) -> Path:
    if fmt == "niftyreg-disp":
        return write_nifti_field(tmp_path / "disp.nii.gz", to_ras(u_lps), g, 1.0)
    if fmt == "niftyreg-def":
        return write_nifti_field(tmp_path / "def.nii.gz", to_ras(centres_lps(g) + u_lps), g, 0.0)
    image = sitk.GetImageFromArray(u_lps.astype(np.float32), isVector=True)
    image.SetSpacing(g.spacing)
    image.SetOrigin(g.origin)
    image.SetDirection(g.direction)
    path = tmp_path / ("itk.nii.gz" if fmt == "itk" else "itk.mha")
    sitk.WriteImage(image, str(path))
    return path


FORMATS = ("niftyreg-disp", "niftyreg-def", "itk", "itk-mha")


@pytest.mark.parametrize("grid", sorted(GEOMETRIES))
@pytest.mark.parametrize("fmt", FORMATS)
def test_affine_field_reads_same_u_and_exact_strain(tmp_path, grid, fmt):
    g = GEOMETRIES[grid]
    x = centres_lps(g)
    path = write_in_format(tmp_path, fmt, affine_u(x), g)
    u, g_read = read_displacement_field(path)
    assert g_read.same_grid(g)
    np.testing.assert_allclose(u, affine_u(x), atol=2e-5)
    s = field_strain(u, g_read, green_lagrange=True)
    eps = 0.5 * (A + A.T)
    for name, (a, b) in {"xx": (0, 0), "yy": (1, 1), "zz": (2, 2), "xy": (0, 1), "xz": (0, 2),
                         "yz": (1, 2)}.items():
        np.testing.assert_allclose(s[name], eps[a, b], atol=2e-5)
    np.testing.assert_allclose(s["J"], np.linalg.det(np.eye(3) + A), atol=2e-5)
    f = np.eye(3) + A
    np.testing.assert_allclose(s["E_xy"], 0.5 * (f.T @ f - np.eye(3))[0, 1], atol=2e-5)


@pytest.mark.parametrize("grid", sorted(GEOMETRIES))
@pytest.mark.parametrize("fmt", ("niftyreg-disp", "niftyreg-def", "itk"))
def test_smooth_field_strain_to_fd_accuracy(tmp_path, grid, fmt):
    g = GEOMETRIES[grid]
    x = centres_lps(g)
    path = write_in_format(tmp_path, fmt, smooth_u(x), g)
    u, g_read = read_displacement_field(path)
    np.testing.assert_allclose(u, smooth_u(x), atol=2e-5)
    s = field_strain(u, g_read)
    grad = smooth_grad(x)
    eps = 0.5 * (grad + np.swapaxes(grad, -1, -2))
    inner = (slice(1, -1),) * 3  # central differences away from the one-sided border
    h = max(g.spacing)
    # central differences: error <= sqrt(3) h^2 / 6 |u'''|, |u'''| <= 0.9 (sqrt(2) / L)^3 here
    tol = 1.5 * np.sqrt(3) * h**2 / 6 * 0.9 * (np.sqrt(2) / L) ** 3
    for name, (a, b) in {"xx": (0, 0), "yy": (1, 1), "zz": (2, 2), "xy": (0, 1), "xz": (0, 2),
                         "yz": (1, 2)}.items():
        err = np.abs(s[name][inner] - eps[inner][..., a, b]).max()
        assert err < tol, (name, err, tol)
    # a frame error (RAS read as LPS) flips xz and yz, an error of 2|xz|: the test would see it
    assert np.abs(eps[inner][..., 0, 2]).max() > tol


def test_format_detection(tmp_path):
    g = GEOMETRIES["oblique"]
    x = centres_lps(g)
    assert detect_field_format(write_in_format(tmp_path, "niftyreg-disp", affine_u(x), g)) == "niftyreg"
    assert detect_field_format(write_in_format(tmp_path, "itk", affine_u(x), g)) == "itk"
    # an ITK file (intent 1007, intent_p1 0) forced through the NiftyReg reader is taken for RAS
    # positions: the stated convention matters, and detection keeps it from happening by default
    u_wrong, _ = read_displacement_field(tmp_path / "itk.nii.gz", field_format="niftyreg")
    np.testing.assert_allclose(u_wrong, to_ras(affine_u(x)) - x, atol=2e-5)
    u_right, _ = read_displacement_field(tmp_path / "itk.nii.gz")
    np.testing.assert_allclose(u_right, affine_u(x), atol=2e-5)


# ---------------------------------------------------------------------------- B-spline grids

def cpp_grid_affine(g: ImageGeometry, spacing_mm: float) -> tuple[np.ndarray, tuple[int, int, int]]:
    """A control-point grid placed as reg_f3d does: orientation of the reference, spacing
    ``spacing_mm``, origin one control point before the reference origin."""
    d = np.asarray(g.direction).reshape(3, 3)
    m = np.eye(4)
    m[:3, :3] = d * spacing_mm
    m[:3, 3] = np.asarray(g.origin) - d @ np.full(3, spacing_mm)
    extent = np.asarray(g.size) * np.asarray(g.spacing)
    dims = tuple(int(n) for n in np.floor(extent / spacing_mm) + 4)
    return np.diag([-1.0, -1.0, 1.0, 1.0]) @ m, dims


def grid_positions(affine: np.ndarray, dims: tuple[int, int, int]) -> np.ndarray:
    ijk = np.stack(np.meshgrid(*(np.arange(n) for n in dims), indexing="ij"), -1).astype(float)
    return ijk @ affine[:3, :3].T + affine[:3, 3]


def test_bspline_grid_reproduces_affine_map(tmp_path):
    g = GEOMETRIES["oblique"]
    affine, dims = cpp_grid_affine(g, 4.0)
    m_ras = np.diag([-1.0, -1.0, 1.0])
    a_ras, b_ras = m_ras @ A @ m_ras, m_ras @ B
    p = grid_positions(affine, dims)
    cp = p + p @ a_ras.T + b_ras  # control points of the affine map (RAS positions)
    data = cp[:, :, :, None, :].astype(np.float32)
    img = nib.Nifti1Image(data, affine)
    img.header.set_sform(affine, code=1)
    img.header.set_qform(affine, code=1)
    img.header["intent_code"] = 1007
    img.header["intent_name"] = b"NREG_TRANS"
    img.header["intent_p1"] = 2.0
    path = tmp_path / "cpp.nii.gz"
    nib.save(img, str(path))
    with pytest.raises(InputError, match="reference"):
        read_displacement_field(path)
    u, g_read = read_displacement_field(path, reference_geometry=g)
    assert g_read.same_grid(g)
    np.testing.assert_allclose(u, affine_u(centres_lps(g)), atol=1e-4)
    s = field_strain(u, g)
    np.testing.assert_allclose(s["xz"], 0.5 * (A[0, 2] + A[2, 0]), atol=1e-4)


def test_bspline_random_grid_matches_independent_evaluation():
    rng = np.random.default_rng(3)
    dims = (9, 8, 7)
    affine = np.eye(4)
    affine[:3, :3] = Rotation.from_euler("zyx", [10, 40, -25], degrees=True).as_matrix() * [3.0, 2.5, 4.0]
    affine[:3, 3] = [5.0, -2.0, 7.0]
    cp = rng.normal(size=(*dims, 3)) * 2.0
    # points whose 4x4x4 support lies inside the grid: grid coordinates in [1, n - 2)
    v = np.stack([rng.uniform(1.0, n - 2.0 - 1e-9, 400) for n in dims], -1)
    pts = v @ affine[:3, :3].T + affine[:3, 3]
    got = evaluate_bspline_grid(cp, affine, pts)
    # independent: the centred cubic B-spline of scipy over every control point
    b3 = BSpline.basis_element([-2.0, -1.0, 0.0, 1.0, 2.0], extrapolate=False)

    def weights(coord, n):
        w = b3(coord[:, None] - np.arange(n)[None, :])
        return np.nan_to_num(w)

    wx, wy, wz = (weights(v[:, a], dims[a]) for a in range(3))
    expected = np.einsum("pa,pb,pc,abcd->pd", wx, wy, wz, cp)
    np.testing.assert_allclose(got, expected, atol=1e-10)


def niftyreg_bin() -> Path | None:
    """NiftyReg binaries: $NIFTYREG_BIN, PATH, an importable ``niftyreg`` package, or the
    benchmark's own environment next to the repository (../niftyreg-venv)."""
    candidates = []
    if os.environ.get("NIFTYREG_BIN"):
        candidates.append(Path(os.environ["NIFTYREG_BIN"]))
    found = shutil.which("reg_transform")
    if found:
        candidates.append(Path(found).parent)
    try:
        import niftyreg  # type: ignore

        candidates.append(Path(niftyreg.bin_path))
    except Exception:
        pass
    repo = Path(__file__).resolve().parents[1]
    candidates += [Path(p) for p in glob.glob(str(repo.parent / "niftyreg-venv/lib/python*/site-packages/niftyreg/bin"))]
    candidates.append(repo.parent / "niftyreg-venv" / "bin")  # where other builds of the package put the tools
    for c in candidates:
        if (c / "reg_transform").exists() and (c / "reg_f3d").exists():
            return c
    return None


def write_reference_image(path: Path, g: ImageGeometry) -> None:
    x = centres_lps(g)
    c = x.reshape(-1, 3).mean(0)
    values = 100 * np.exp(-np.sum((x - c) ** 2, -1) / 80) + 20 * np.sin(x[..., 0] / 2) * np.cos(x[..., 1] / 3)
    image = sitk.GetImageFromArray(values.astype(np.float32))
    image.SetSpacing(g.spacing)
    image.SetOrigin(g.origin)
    image.SetDirection(g.direction)
    sitk.WriteImage(image, str(path))


def test_bspline_matches_reg_transform(tmp_path):
    bindir = niftyreg_bin()
    if bindir is None:
        pytest.skip("NiftyReg (reg_transform, reg_f3d) not found: set NIFTYREG_BIN or build it "
                    "with benchmarks/niftyreg_benchmark.py")
    g = GEOMETRIES["oblique"]
    ref, flo = tmp_path / "ref.nii.gz", tmp_path / "flo.nii.gz"
    write_reference_image(ref, g)
    write_reference_image(flo, g)
    # reg_f3d makes a control-point grid with NiftyReg's own header; then randomise it
    subprocess.run([str(bindir / "reg_f3d"), "-ref", str(ref), "-flo", str(flo), "-cpp",
                    str(tmp_path / "cpp0.nii.gz"), "-res", str(tmp_path / "res.nii.gz"), "-sx", "4",
                    "-ln", "1", "-maxit", "1", "-omp", "1"],
                   check=True, capture_output=True, timeout=120, cwd=tmp_path)
    cpp0 = nib.load(str(tmp_path / "cpp0.nii.gz"))
    data = np.asarray(cpp0.dataobj, dtype=np.float32)
    data = data + np.random.default_rng(0).normal(scale=0.8, size=data.shape).astype(np.float32)
    cpp = nib.Nifti1Image(data, cpp0.affine, cpp0.header)
    nib.save(cpp, str(tmp_path / "cpp.nii.gz"))
    for kind in ("-disp", "-def"):
        out = tmp_path / f"nr{kind}.nii.gz"
        subprocess.run([str(bindir / "reg_transform"), "-ref", str(ref), kind, str(tmp_path / "cpp.nii.gz"),
                        str(out)], check=True, capture_output=True, timeout=120, cwd=tmp_path)
        u_nr, g_nr = read_displacement_field(out)
        u_ours, g_ours = read_displacement_field(tmp_path / "cpp.nii.gz", reference_geometry=g_nr)
        assert g_nr.same_grid(g)
        assert np.abs(u_nr).max() > 0.5  # the random grid really deforms
        np.testing.assert_allclose(u_ours, u_nr, atol=1e-4)
    # NiftyReg reads LungFEReg's displacement file: converting it to a deformation gives X + u
    write_niftyreg_displacement(tmp_path / "ours_disp.nii.gz", u_ours, g)
    subprocess.run([str(bindir / "reg_transform"), "-ref", str(ref), "-def",
                    str(tmp_path / "ours_disp.nii.gz"), str(tmp_path / "ours_def.nii.gz")],
                   check=True, capture_output=True, timeout=120, cwd=tmp_path)
    u_back, _ = read_displacement_field(tmp_path / "ours_def.nii.gz")
    np.testing.assert_allclose(u_back, u_ours, atol=1e-4)


# ---------------------------------------------------------------------------- composition, inverse

def test_two_translations_add():
    g1 = GEOMETRIES["oblique"]
    g2 = ImageGeometry((20, 20, 20), (1.5, 1.5, 1.5), (-20.0, -25.0, -15.0), tuple(np.eye(3).ravel()))
    t1, t2 = np.array([1.0, -2.0, 0.5]), np.array([-0.3, 0.7, 2.0])
    u1 = np.broadcast_to(t1, (*g1.array_shape, 3)).copy()
    u2 = np.broadcast_to(t2, (*g2.array_shape, 3)).copy()
    out = GEOMETRIES["ras"]
    total = compose_fields([(u1, g1), (u2, g2)], out)
    np.testing.assert_allclose(total, np.broadcast_to(t1 + t2, total.shape), atol=1e-12)


def test_affine_composed_with_affine_is_product_map():
    out = GEOMETRIES["oblique"]
    x_out = centres_lps(out)
    lo, hi = x_out.reshape(-1, 3).min(0) - 6, x_out.reshape(-1, 3).max(0) + 6
    big = ImageGeometry((30, 30, 30), tuple((hi - lo) / 29), tuple(lo), tuple(np.eye(3).ravel()))
    a2 = np.array([[-0.02, 0.01, 0.03], [0.02, 0.04, -0.01], [-0.01, 0.02, -0.03]])
    b2 = np.array([-0.4, 0.2, 0.9])
    xb = centres_lps(big)
    u1, u2 = affine_u(xb), xb @ a2.T + b2
    total = compose_fields([(u1, big), (u2, big)], out)
    product = (np.eye(3) + a2) @ (np.eye(3) + A)
    expected = x_out @ (product - np.eye(3)).T + ((np.eye(3) + a2) @ B + b2)
    np.testing.assert_allclose(total, expected, atol=1e-10)
    # single field: resampling onto another grid is exact for an affine field
    np.testing.assert_allclose(compose_fields([(u1, big)], out), affine_u(x_out), atol=1e-10)
    np.testing.assert_allclose(sample_field(u1, big, x_out.reshape(-1, 3), outside="nearest"),
                               affine_u(x_out).reshape(-1, 3), atol=1e-10)


def test_inverse_recovers_forward_map(tmp_path):
    out = GEOMETRIES["oblique"]
    x_out = centres_lps(out)
    lo, hi = x_out.reshape(-1, 3).min(0) - 8, x_out.reshape(-1, 3).max(0) + 8
    ei = ImageGeometry((34, 32, 30), tuple((hi - lo) / np.array([33, 31, 29])), tuple(lo),
                       tuple(np.diag([1.0, 1.0, 1.0]).ravel()))
    # forward map (EE -> EI): affine u; the field from ref = EI is its inverse v(y) = M^-1 (y - B) - y
    m = np.eye(3) + A
    y = centres_lps(ei)
    v = (y - B) @ np.linalg.inv(m).T - y
    path = write_in_format(tmp_path, "itk", v, ei)
    u, g = read_displacement_field(path, inverse=True, reference_geometry=out)
    assert g.same_grid(out)
    np.testing.assert_allclose(u, affine_u(x_out), atol=1e-4)
    # a smooth, non-affine map: the inverse satisfies X + u + v(X + u) = X to interpolation accuracy
    v_smooth = 0.5 * smooth_u(y)
    u_s = invert_field(v_smooth, ei, out)
    xr = x_out.reshape(-1, 3)
    residual = u_s.reshape(-1, 3) + 0.5 * smooth_u(xr + u_s.reshape(-1, 3))
    assert np.abs(residual).max() < 5e-3
    assert np.abs(u_s).max() > 0.3


# ---------------------------------------------------------------------------- bad inputs

def test_bad_inputs_raise_helpful_errors(tmp_path):
    g = GEOMETRIES["lps"]
    scalar = sitk.GetImageFromArray(np.zeros(g.array_shape, np.float32))
    sitk.WriteImage(scalar, str(tmp_path / "scalar.nii.gz"))
    with pytest.raises(InputError, match=r"scalar\.nii\.gz.*scalar image.*3-component"):
        read_displacement_field(tmp_path / "scalar.nii.gz")
    two = sitk.GetImageFromArray(np.zeros((*g.array_shape, 2), np.float32), isVector=True)
    sitk.WriteImage(two, str(tmp_path / "two.nii.gz"))
    with pytest.raises(InputError, match=r"two\.nii\.gz.*2 components"):
        read_displacement_field(tmp_path / "two.nii.gz")
    vel = write_nifti_field(tmp_path / "vel.nii.gz", np.zeros((*g.array_shape, 3)), g, 5.0)
    with pytest.raises(InputError, match=r"velocity.*intent_p1 = 5.*reg_transform"):
        read_displacement_field(vel)
    two_nr = nib.Nifti1Image(np.zeros((6, 5, 4, 1, 2), np.float32), np.eye(4))
    two_nr.header["intent_code"] = 1007
    two_nr.header["intent_name"] = b"NREG_TRANS"
    nib.save(two_nr, str(tmp_path / "two_nr.nii.gz"))
    with pytest.raises(InputError, match="2 components"):
        read_displacement_field(tmp_path / "two_nr.nii.gz")
    series = nib.Nifti1Image(np.zeros((6, 5, 4, 3), np.float32), np.eye(4))
    nib.save(series, str(tmp_path / "series.nii.gz"))
    with pytest.raises(InputError, match="4-D"):
        read_displacement_field(tmp_path / "series.nii.gz")
    with pytest.raises(InputError, match="not found"):
        read_displacement_field(tmp_path / "missing.nii.gz")
    with pytest.raises(InputError, match="field format"):
        read_displacement_field(vel, field_format="ants")


# ---------------------------------------------------------------------------- writers, strain mask

@pytest.mark.parametrize("writer", ["niftyreg", "slicer", "itk"])
def test_written_files_read_back(tmp_path, writer):
    g = GEOMETRIES["oblique"]
    u = smooth_u(centres_lps(g))
    path = tmp_path / f"{writer}.nii.gz"
    {"niftyreg": write_niftyreg_displacement, "slicer": write_slicer_displacement,
     "itk": write_itk_displacement}[writer](path, u, g)
    img = nib.load(str(path))
    assert img.shape == (14, 12, 10, 1, 3)
    np.testing.assert_allclose(img.affine, ras_affine(g), atol=1e-5)
    stored = np.asarray(img.dataobj)[:, :, :, 0, :].transpose(2, 1, 0, 3)
    if writer == "niftyreg":
        assert int(img.header["intent_code"]) == 1007 and float(img.header["intent_p1"]) == 1.0
        assert detect_field_format(path) == "niftyreg"
    if writer == "slicer":
        assert int(img.header["intent_code"]) == 1006
    np.testing.assert_allclose(stored, u if writer == "itk" else to_ras(u), atol=1e-5)
    u_back, g_back = read_displacement_field(path)
    assert g_back.same_grid(g)
    np.testing.assert_allclose(u_back, u, atol=1e-5)
    assert not list(tmp_path.glob(".tmp_*"))


def test_field_strain_mask_and_shapes():
    g = GEOMETRIES["ras"]
    u = affine_u(centres_lps(g))
    mask = np.zeros(g.array_shape, bool)
    mask[2:5, 3:8, 4:9] = True
    s = field_strain(u, g, mask)
    assert set(s) >= {"xx", "yy", "zz", "xy", "xz", "yz", "J", "e1", "e2", "e3"}
    assert np.all(s["J"][~mask] == 0) and np.allclose(s["J"][mask], np.linalg.det(np.eye(3) + A))
    assert np.all(s["e1"][mask] >= s["e2"][mask]) and np.all(s["e2"][mask] >= s["e3"][mask])
    with pytest.raises(InputError, match="mask shape"):
        field_strain(u, g, mask[:-1])
