"""Registration displacement fields (NiftyReg, ITK/ANTs/elastix) as LungFEReg displacements.

Every reader returns ``u`` on a grid: an array (k, j, i, 3) of LPS millimetre vectors with the
grid's LPS ``ImageGeometry``, Lagrangian on EE: a tissue point at X (EE) sits at X + u(X) at EI.

File conventions (NIFTYREG.md):

- NiftyReg files are 5-D NIfTI (nx, ny, nz, 1, 3), intent 1007, intent name "NREG_TRANS";
  ``intent_p1`` says what they hold (0 deformation = positions, 1 displacement, 2 cubic B-spline
  control-point grid, 3-5 velocity, 6 linear spline grid). Vectors and positions are RAS mm in the
  NIfTI world frame (sform if ``sform_code > 0``, else qform). ``-ref EE -flo EI`` gives our u.
- ITK-convention files (ANTs, elastix, SimpleITK, Slicer) hold LPS displacements; SimpleITK reads
  them as 3-component vector images and converts intent-1006 NIfTI files from RAS on read.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Callable

import nibabel as nib
import numpy as np
import SimpleITK as sitk

from .geometry import ImageGeometry, lps_to_ras_points, ras_matrix_to_geometry, ras_to_lps_points
from .io import InputError, atomic_file, geometry_of, write_image
from .resample import sample_field
from .strain import field_gradient, strain_measures

logger = logging.getLogger(__name__)

FIELD_FORMATS = ("niftyreg", "itk")

#: NiftyReg ``intent_p1`` codes (NREG_TRANS_TYPE in NiftyReg).
NIFTYREG_DEFORMATION = 0
NIFTYREG_DISPLACEMENT = 1
NIFTYREG_CUBIC_SPLINE_GRID = 2
_NIFTYREG_NAMES = {
    0: "deformation field",
    1: "displacement field",
    2: "cubic B-spline control-point grid",
    3: "deformation velocity field",
    4: "displacement velocity field",
    5: "B-spline velocity grid (reg_f3d -vel)",
    6: "linear spline grid",
}
NIFTI_INTENT_DISPVECT = 1006
NIFTI_INTENT_VECTOR = 1007
NIFTYREG_INTENT_NAME = "NREG_TRANS"

#: points_lps (n, 3) mm -> displacement (n, 3) LPS mm
PointSampler = Callable[[np.ndarray], np.ndarray]

# --------------------------------------------------------------------------------------------
# Sampling, B-spline evaluation, composition, inversion (pure array functions)
# --------------------------------------------------------------------------------------------

def _cubic_bspline_weights(t: np.ndarray) -> np.ndarray:
    """Centred cubic B-spline weights (n, 4) for the control points floor-1 .. floor+2 at the
    fractional offset t (n,) in [0, 1) (NiftyReg's get_BSplineBasisValues)."""
    t = np.asarray(t, dtype=float)
    mt = 1.0 - t
    return np.stack(
        [mt**3 / 6.0, (3.0 * t**3 - 6.0 * t**2 + 4.0) / 6.0,
         (-3.0 * t**3 + 3.0 * t**2 + 3.0 * t + 1.0) / 6.0, t**3 / 6.0],
        axis=-1,
    )


def evaluate_bspline_grid(control_points_ras: np.ndarray, grid_affine_ras: np.ndarray,
                          points_ras: np.ndarray) -> np.ndarray:
    """Evaluate a NiftyReg cubic B-spline control-point grid (``reg_f3d -cpp``) at world points.

    control_points_ras: (nx, ny, nz, 3) control-point positions, RAS mm, NIfTI (i, j, k) order.
    grid_affine_ras: 4x4 voxel-to-RAS matrix of the control-point grid.
    points_ras: (n, 3) RAS mm. Returns the mapped positions T(x) (n, 3), RAS mm.

    Each point is mapped into grid voxel units v; T(x) = sum_c B(v - c) P_c with the centred cubic
    B-spline B over the 4 x 4 x 4 neighbouring control points (affine maps are reproduced exactly
    where the support lies inside the grid). Beyond the grid a control point takes the
    displacement of the nearest grid point (NiftyReg's get_SlidedValues).
    """
    cp = np.asarray(control_points_ras, dtype=float)
    dims = np.array(cp.shape[:3])
    affine = np.asarray(grid_affine_ras, dtype=float)
    linear = affine[:3, :3]
    pts = np.asarray(points_ras, dtype=float).reshape(-1, 3)
    v = (pts - affine[:3, 3]) @ np.linalg.inv(linear).T
    floor = np.floor(v)
    t = np.clip(v - floor, 0.0, 1.0)
    first = floor.astype(np.int64) - 1  # index of the first of the 4 control points per axis
    wx, wy, wz = (_cubic_bspline_weights(t[:, a]) for a in range(3))
    out = np.zeros_like(pts)
    for c in range(4):
        for b in range(4):
            wyz = wy[:, b] * wz[:, c]
            for a in range(4):
                idx = first + np.array([a, b, c])
                clamped = np.clip(idx, 0, dims - 1)
                values = cp[clamped[:, 0], clamped[:, 1], clamped[:, 2]]
                values = values + (idx - clamped) @ linear.T  # slide beyond the grid
                out += (wx[:, a] * wyz)[:, None] * values
    return out


def _bspline_sampler(control_points_ras: np.ndarray, grid_affine_ras: np.ndarray) -> PointSampler:
    """LPS point sampler of the displacement of a B-spline control-point grid."""

    def sample(points_lps: np.ndarray) -> np.ndarray:
        x_ras = lps_to_ras_points(points_lps)
        u_ras = evaluate_bspline_grid(control_points_ras, grid_affine_ras, x_ras) - x_ras
        return ras_to_lps_points(u_ras)

    return sample


def _grid_sampler(u: np.ndarray, geometry: ImageGeometry) -> PointSampler:
    return lambda points_lps: sample_field(u, geometry, points_lps, outside="nearest")


def _points_outside(geometry: ImageGeometry, points_lps: np.ndarray) -> float:
    """Fraction of points more than half a voxel outside the grid."""
    ijk = geometry.lps_to_index(points_lps)
    size = np.asarray(geometry.size)
    outside = np.any((ijk < -0.5) | (ijk > size - 0.5), axis=1)
    return float(outside.mean()) if outside.size else 0.0


def compose_fields(fields: list[tuple[np.ndarray, ImageGeometry]],
                   output_geometry: ImageGeometry) -> np.ndarray:
    """Compose a sequence of displacement fields through the breathing cycle.

    fields: [(u_1, geometry_1), (u_2, geometry_2), ...], each u (k, j, i, 3) LPS mm on its own grid;
    u_1 maps EE to state 1, u_2 state 1 to state 2, and so on.
    Returns u_total (k, j, i, 3) LPS mm on ``output_geometry``:
    u_total(X) = u_1(X) + u_2(X + u_1(X)) + ..., every field sampled trilinearly (nearest border
    value outside its grid, with a log warning). A single field is simply resampled.
    """
    if not fields:
        raise InputError("compose_fields: no displacement fields given; pass at least one --field")
    x0 = output_geometry.voxel_centres_lps().reshape(-1, 3)
    x = x0.copy()
    for n, (u, geometry) in enumerate(fields):
        u = np.asarray(u)
        if u.shape != (*geometry.array_shape, 3):
            raise InputError(f"field {n + 1}: array shape {u.shape} does not match its grid "
                             f"{(*geometry.array_shape, 3)}")
        outside = _points_outside(geometry, x)
        if outside > 0:
            logger.warning("field %d: %.1f %% of the points fall outside its grid; the border "
                           "displacement is used there", n + 1, 100 * outside)
        x = x + sample_field(u, geometry, x, outside="nearest")
    return (x - x0).reshape(*output_geometry.array_shape, 3)


def _invert(sampler: PointSampler, geometry: ImageGeometry, max_iterations: int,
            tolerance_mm: float) -> np.ndarray:
    x = geometry.voxel_centres_lps().reshape(-1, 3)
    u = -sampler(x)
    change = np.inf
    for iteration in range(max_iterations):
        new = -sampler(x + u)
        change = float(np.max(np.abs(new - u))) if u.size else 0.0
        u = new
        if change < tolerance_mm:
            break
    residual = float(np.max(np.linalg.norm(u + sampler(x + u), axis=1))) if u.size else 0.0
    logger.warning("inverted a registration field computed with ref = EI (fixed point, %d "
                   "iterations, residual max |u(X) + v(X + u(X))| = %.2e mm); check the "
                   "direction: with ref = EE no inversion is needed", iteration + 1, residual)
    if change >= tolerance_mm:
        logger.warning("field inversion did not converge (last change %.2e mm): the field may "
                       "fold (|grad v| >= 1)", change)
    return u.reshape(*geometry.array_shape, 3)


def invert_field(v: np.ndarray, geometry: ImageGeometry,
                 output_geometry: ImageGeometry | None = None, max_iterations: int = 100,
                 tolerance_mm: float = 1e-5) -> np.ndarray:
    """Invert a displacement field on a grid.

    v: (k, j, i, 3) LPS mm on ``geometry``, the map y -> y + v(y) (e.g. EI -> EE).
    Returns u (k, j, i, 3) LPS mm on ``output_geometry`` (default ``geometry``) with
    X + u(X) + v(X + u(X)) = X, by the fixed-point iteration u <- -v(X + u) (converges where
    |grad v| < 1), v sampled trilinearly.
    """
    return _invert(_grid_sampler(v, geometry), output_geometry or geometry, max_iterations,
                   tolerance_mm)


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------

def _is_nifti(path: Path) -> bool:
    return path.name.lower().endswith((".nii", ".nii.gz"))


def _nifti_affine(header: nib.Nifti1Header) -> np.ndarray:
    """Voxel-to-RAS matrix as NiftyReg reads it: sform if sform_code > 0, else qform."""
    if int(header["sform_code"]) > 0:
        return np.asarray(header.get_sform(), dtype=float)
    if int(header["qform_code"]) > 0:
        return np.asarray(header.get_qform(), dtype=float)
    logger.warning("NIfTI file has neither sform nor qform; using the voxel sizes with origin 0")
    affine = np.eye(4)
    affine[:3, :3] = np.diag(header.get_zooms()[:3])
    return affine


def _geometry_from_affine(path: Path, affine_ras: np.ndarray, size_ijk: tuple[int, int, int]
                          ) -> ImageGeometry:
    geometry = ras_matrix_to_geometry(affine_ras, size_ijk)
    d = geometry.direction_matrix
    if not np.allclose(d.T @ d, np.eye(3), atol=1e-4):
        raise InputError(f"{path}: the NIfTI voxel-to-world matrix is sheared (its direction is not "
                         "orthonormal); resample the field onto a grid without shear first")
    return geometry


def _intent_name(header: nib.Nifti1Header) -> str:
    raw = header["intent_name"]
    raw = raw.item() if hasattr(raw, "item") else raw
    return raw.decode("latin-1", "replace").strip("\x00 ") if isinstance(raw, bytes) else str(raw)


def detect_field_format(path: str | os.PathLike) -> str:
    """"niftyreg" for a NIfTI file whose intent name is "NREG_TRANS", else "itk"."""
    path = Path(path)
    if _is_nifti(path):
        try:
            header = nib.load(str(path)).header
        except Exception as exc:  # nibabel raises several types for broken files
            raise InputError(f"{path}: cannot be read as NIfTI ({exc})") from exc
        if _intent_name(header) == NIFTYREG_INTENT_NAME:
            return "niftyreg"
    return "itk"


def _check_vector_shape(path: Path, shape: tuple[int, ...], where: str) -> None:
    expected = "a 3-D grid of 3-component displacement vectors (NIfTI shape (nx, ny, nz, 1, 3))"
    if len(shape) == 3:
        raise InputError(f"{path}: {where} is a scalar 3-D image of shape {shape} (an intensity or "
                         f"label image?); expected {expected}")
    if len(shape) == 4:
        raise InputError(f"{path}: {where} is a 4-D series of shape {shape}; expected {expected}. "
                         "If it is a vector field stored as 4-D, save it as a 5-D vector image")
    if len(shape) == 5 and shape[3] != 1:
        raise InputError(f"{path}: {where} has {shape[3]} time points (shape {shape}); expected "
                         f"{expected}; split the series and pass one --field per step")
    if len(shape) != 5 or shape[4] != 3:
        comps = shape[-1] if len(shape) == 5 else "?"
        raise InputError(f"{path}: {where} has shape {shape} ({comps} components); expected "
                         f"{expected}; 2-D fields are not supported")


def _read_niftyreg(path: Path, reference_geometry: ImageGeometry | None
                   ) -> tuple[PointSampler | None, np.ndarray | None, ImageGeometry]:
    """Returns (sampler or None, u (k, j, i, 3) LPS or None, geometry)."""
    try:
        img = nib.load(str(path))
    except Exception as exc:
        raise InputError(f"{path}: cannot be read as NIfTI ({exc})") from exc
    header = img.header
    if _intent_name(header) != NIFTYREG_INTENT_NAME:
        logger.warning("%s: intent name is not %r; reading it as NiftyReg because "
                       "--field-format niftyreg was given", path, NIFTYREG_INTENT_NAME)
    _check_vector_shape(path, tuple(img.shape), "the NiftyReg file")
    intent_code = int(header["intent_code"])
    kind = NIFTYREG_DISPLACEMENT if intent_code == NIFTI_INTENT_DISPVECT else int(round(float(header["intent_p1"])))
    if kind not in (NIFTYREG_DEFORMATION, NIFTYREG_DISPLACEMENT, NIFTYREG_CUBIC_SPLINE_GRID):
        what = _NIFTYREG_NAMES.get(kind, f"unknown NiftyReg transformation (intent_p1 = {kind})")
        raise InputError(f"{path}: holds a {what} (intent_p1 = {kind}); LungFEReg reads "
                         "deformation, displacement and cubic B-spline grids only. Convert it with "
                         f"`reg_transform -ref EE_IMAGE -disp {path.name} displacement.nii.gz` "
                         "(or -def) first")
    data = np.asarray(img.dataobj, dtype=float)[:, :, :, 0, :]  # (nx, ny, nz, 3) RAS
    if not np.all(np.isfinite(data)):
        raise InputError(f"{path}: contains {int(np.sum(~np.isfinite(data)))} non-finite values "
                         "(NaN/inf); a displacement field must be finite everywhere")
    affine = _nifti_affine(header)
    size = tuple(int(n) for n in data.shape[:3])
    if kind == NIFTYREG_CUBIC_SPLINE_GRID:
        if reference_geometry is None:
            raise InputError(f"{path}: is a B-spline control-point grid (reg_f3d -cpp); it needs the "
                             "reference (EE) image grid to be evaluated on: pass "
                             "reference_geometry (the CLI uses the FE output grid)")
        _geometry_from_affine(path, affine, size)  # rejects sheared grids
        return _bspline_sampler(data, affine), None, reference_geometry
    geometry = _geometry_from_affine(path, affine, size)
    if kind == NIFTYREG_DEFORMATION:
        ijk = np.stack(np.meshgrid(*(np.arange(n) for n in size), indexing="ij"), axis=-1)
        data = data - (ijk @ affine[:3, :3].T + affine[:3, 3])
    u_lps = ras_to_lps_points(np.transpose(data, (2, 1, 0, 3)))  # (k, j, i, 3)
    return None, np.ascontiguousarray(u_lps), geometry


def _read_itk(path: Path) -> tuple[np.ndarray, ImageGeometry]:
    if not path.exists():
        raise InputError(f"{path}: file not found")
    try:
        image = sitk.ReadImage(str(path))
    except RuntimeError as exc:
        raise InputError(f"{path}: cannot be read as an image ({exc.args[0].splitlines()[0]})") from exc
    ncomp = image.GetNumberOfComponentsPerPixel()
    dim = image.GetDimension()
    expected = "a 3-D image with 3-component displacement vectors (LPS mm)"
    if dim != 3:
        raise InputError(f"{path}: is a {dim}-D image with {ncomp} component(s) (size "
                         f"{image.GetSize()}); expected {expected}")
    if ncomp != 3:
        what = "a scalar image (an intensity or label image?)" if ncomp == 1 else f"{ncomp} components"
        raise InputError(f"{path}: has {what}; expected {expected}")
    if _is_nifti(path) and detect_field_format(path) == "niftyreg":
        logger.warning("%s: looks like a NiftyReg file (intent name NREG_TRANS) but is read with "
                       "the ITK convention because --field-format itk was given", path)
    u = sitk.GetArrayFromImage(image).astype(float)
    if not np.all(np.isfinite(u)):
        raise InputError(f"{path}: contains {int(np.sum(~np.isfinite(u)))} non-finite values "
                         "(NaN/inf); a displacement field must be finite everywhere")
    return u, geometry_of(image)


def read_displacement_field(path: str | os.PathLike, field_format: str | None = None,
                            inverse: bool = False,
                            reference_geometry: ImageGeometry | None = None
                            ) -> tuple[np.ndarray, ImageGeometry]:
    """Read a registration transformation as a displacement field u (EE -> EI).

    path: NiftyReg NIfTI (-def, -disp, -cpp) or an ITK/ANTs/elastix/Slicer displacement image.
    field_format: "niftyreg" (RAS vectors, kind from intent_p1), "itk" (LPS vectors) or None to
    detect (NIfTI with intent name "NREG_TRANS" -> niftyreg, else itk).
    inverse: the field was computed with ref = EI (maps EI points to EE); it is inverted on
    ``reference_geometry`` (default its own grid) and a warning is logged.
    reference_geometry: LPS grid to evaluate a B-spline control-point grid on (required for -cpp
    files); dense fields are returned on their own grid unless ``inverse`` is set.
    Returns (u (k, j, i, 3) LPS mm, its ImageGeometry).
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: field file not found")
    if field_format is not None and field_format not in FIELD_FORMATS:
        raise InputError(f"field format {field_format!r} is not known; use one of {FIELD_FORMATS}")
    fmt = field_format or detect_field_format(path)
    logger.info("reading %s as a %s field", path, fmt)
    if fmt == "niftyreg":
        if not _is_nifti(path):
            raise InputError(f"{path}: NiftyReg fields are NIfTI files (.nii, .nii.gz); use "
                             "--field-format itk for other formats")
        sampler, u, geometry = _read_niftyreg(path, reference_geometry)
    else:
        sampler = None
        u, geometry = _read_itk(path)
    if inverse:
        if sampler is None:
            sampler = _grid_sampler(u, geometry)
        out_geometry = reference_geometry or geometry
        return _invert(sampler, out_geometry, 100, 1e-5), out_geometry
    if sampler is not None:
        u = sampler(geometry.voxel_centres_lps().reshape(-1, 3)).reshape(*geometry.array_shape, 3)
    return u, geometry


# --------------------------------------------------------------------------------------------
# Strain
# --------------------------------------------------------------------------------------------

def field_strain(u: np.ndarray, geometry: ImageGeometry, mask: np.ndarray | None = None,
                 green_lagrange: bool = False) -> dict[str, np.ndarray]:
    """Strain of a displacement field by central differences in world (LPS) axes.

    u: (k, j, i, 3) LPS mm on ``geometry`` (any direction, anisotropic spacing).
    mask: optional (k, j, i) bool; every output is 0 outside it.
    Returns name -> (k, j, i): linear strain xx, yy, zz, xy, xz, yz (tensor components), J,
    principal strains e1 >= e2 >= e3, and with ``green_lagrange`` E_xx .. E_yz.
    """
    u = np.asarray(u, dtype=float)
    if u.shape != (*geometry.array_shape, 3):
        raise InputError(f"displacement shape {u.shape} does not match the grid "
                         f"{(*geometry.array_shape, 3)}")
    measures = strain_measures(field_gradient(u, geometry), green_lagrange=green_lagrange)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != geometry.array_shape:
            raise InputError(f"mask shape {mask.shape} does not match the field grid "
                             f"{geometry.array_shape}; resample the mask onto the field grid")
        measures = {name: np.where(mask, value, 0.0) for name, value in measures.items()}
    return measures


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------

def _check_nifti_out(path: Path) -> None:
    if not _is_nifti(path):
        raise InputError(f"{path}: NiftyReg/Slicer displacement files must be NIfTI (.nii or .nii.gz)")


def _write_nifti_vector(path: Path, u_lps: np.ndarray, geometry: ImageGeometry,
                        intent_code: int, intent_name: str, intent_p1: float | None) -> Path:
    u_lps = np.asarray(u_lps, dtype=float)
    if u_lps.shape != (*geometry.array_shape, 3):
        raise ValueError(f"displacement shape {u_lps.shape} does not match grid "
                         f"{(*geometry.array_shape, 3)}")
    data = np.transpose(lps_to_ras_points(u_lps), (2, 1, 0, 3))[:, :, :, None, :]
    affine = geometry.index_to_ras_matrix()
    img = nib.Nifti1Image(data.astype(np.float32), affine)
    header = img.header
    header.set_sform(affine, code=1)
    header.set_qform(affine, code=1)
    header.set_xyzt_units("mm")
    header["intent_code"] = intent_code
    header["intent_name"] = intent_name.encode()
    if intent_p1 is not None:
        header["intent_p1"] = intent_p1
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(path) as tmp:
        nib.save(img, tmp)
    return path


def write_niftyreg_displacement(path: str | os.PathLike, u_lps: np.ndarray,
                                geometry: ImageGeometry) -> Path:
    """Write u (k, j, i, 3) LPS mm as a NiftyReg displacement field (reg_resample -trans, etc.):
    5-D (nx, ny, nz, 1, 3) float32 NIfTI, RAS vectors, sform = qform = the grid's RAS affine,
    intent 1007 "NREG_TRANS", intent_p1 = 1. Atomic (temp file + rename)."""
    path = Path(path)
    _check_nifti_out(path)
    return _write_nifti_vector(path, u_lps, geometry, NIFTI_INTENT_VECTOR, NIFTYREG_INTENT_NAME,
                               float(NIFTYREG_DISPLACEMENT))


def write_slicer_displacement(path: str | os.PathLike, u_lps: np.ndarray,
                              geometry: ImageGeometry) -> Path:
    """Write u (k, j, i, 3) LPS mm as a NIfTI displacement field that 3D Slicer loads as a
    transform: 5-D float32, intent 1006 (NIFTI_INTENT_DISPVECT), RAS vectors (ITK converts them to
    LPS on read), sform = qform = the grid's RAS affine. Atomic (temp file + rename)."""
    path = Path(path)
    _check_nifti_out(path)
    return _write_nifti_vector(path, u_lps, geometry, NIFTI_INTENT_DISPVECT, "", None)


def write_itk_displacement(path: str | os.PathLike, u_lps: np.ndarray,
                           geometry: ImageGeometry) -> Path:
    """Write u (k, j, i, 3) LPS mm as an ITK-convention displacement image (SimpleITK 3-component
    vector image, LPS vectors, float32); any SimpleITK format (.nii.gz, .mha, .nrrd). Atomic."""
    u_lps = np.asarray(u_lps)
    if u_lps.shape != (*geometry.array_shape, 3):
        raise ValueError(f"displacement shape {u_lps.shape} does not match grid "
                         f"{(*geometry.array_shape, 3)}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_image(path, u_lps.astype(np.float32), geometry, is_vector=True)
