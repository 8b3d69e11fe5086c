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
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import nibabel as nib
import numpy as np
import SimpleITK as sitk

from .geometry import ImageGeometry, lps_to_ras_points, ras_matrix_to_geometry, ras_to_lps_points
from .io import InputError, atomic_file, geometry_of, write_image
from .resample import sample_field
from .strain import field_gradient, jacobian, linear_strain, strain_measures, tensor_components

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
    value outside its grid, with a log warning). A single field is simply resampled. Evaluated in
    k-slabs of ``output_geometry`` (working memory set by the slab, not the grid).
    """
    if not fields:
        raise InputError("compose_fields: no displacement fields given; pass at least one --field")
    lazy = [dense_field(u, g, f"field {n + 1}") for n, (u, g) in enumerate(fields)]
    out = np.empty((*output_geometry.array_shape, 3))
    for box in slabs(full_box(output_geometry)):
        out[box] = compose_on_box(lazy, output_geometry, box)
    for f in lazy:
        f.finish()
    return out


@dataclass
class _InversionRecord:
    """What the fixed-point inversions of one field met, over every batch of points."""

    iterations: int = 0
    change: float = 0.0
    residual: float = 0.0
    tolerance_mm: float = 1e-5

    def log(self) -> None:
        logger.warning("inverted a registration field computed with ref = EI (fixed point, %d "
                       "iterations, residual max |u(X) + v(X + u(X))| = %.2e mm); check the "
                       "direction: with ref = EE no inversion is needed", self.iterations, self.residual)
        if self.change >= self.tolerance_mm:
            logger.warning("field inversion did not converge (last change %.2e mm): the field may "
                           "fold (|grad v| >= 1)", self.change)


def _invert_points(sampler: PointSampler, x: np.ndarray, record: _InversionRecord,
                   max_iterations: int = 100) -> np.ndarray:
    """u (n, 3) with x + u + v(x + u) = x at points x (n, 3) LPS mm, by u <- -v(x + u)."""
    u = -sampler(x)
    change = np.inf
    iteration = 0
    for iteration in range(max_iterations):
        new = -sampler(x + u)
        change = float(np.max(np.abs(new - u))) if u.size else 0.0
        u = new
        if change < record.tolerance_mm:
            break
    residual = float(np.max(np.linalg.norm(u + sampler(x + u), axis=1))) if u.size else 0.0
    record.iterations = max(record.iterations, iteration + 1)
    record.change = max(record.change, change)
    record.residual = max(record.residual, residual)
    return u


def _inverse_field(forward: PointSampler, geometry: ImageGeometry, name: str,
                   tolerance_mm: float = 1e-5) -> RegistrationField:
    """The inverse of the map y -> y + v(y) as a RegistrationField given on ``geometry``."""
    record = _InversionRecord(tolerance_mm=tolerance_mm)
    return RegistrationField(name, geometry, lambda x: _invert_points(forward, x, record), inversion=record)


def invert_field(v: np.ndarray, geometry: ImageGeometry,
                 output_geometry: ImageGeometry | None = None, max_iterations: int = 100,
                 tolerance_mm: float = 1e-5) -> np.ndarray:
    """Invert a displacement field on a grid.

    v: (k, j, i, 3) LPS mm on ``geometry``, the map y -> y + v(y) (e.g. EI -> EE).
    Returns u (k, j, i, 3) LPS mm on ``output_geometry`` (default ``geometry``) with
    X + u(X) + v(X + u(X)) = X, by the fixed-point iteration u <- -v(X + u) (converges where
    |grad v| < 1), v sampled trilinearly; point by point, in k-slabs of the output grid.
    """
    out_geometry = output_geometry or geometry
    record = _InversionRecord(tolerance_mm=tolerance_mm)
    sampler = _dense_sampler(np.asarray(v), geometry)
    out = np.empty((*out_geometry.array_shape, 3))
    for box in slabs(full_box(out_geometry)):
        x = box_centres_lps(out_geometry, box).reshape(-1, 3)
        out[box] = _invert_points(sampler, x, record, max_iterations).reshape(*box_shape(box), 3)
    record.log()
    return out


# --------------------------------------------------------------------------------------------
# Fields evaluated where they are needed (boxes and slabs of a grid, never a whole grid at once)
# --------------------------------------------------------------------------------------------

#: A box of an image grid: (k, j, i) slices with explicit start and stop, in array order.
Box = tuple[slice, slice, slice]

#: Voxels per slab when a whole grid is evaluated in slabs (about 0.2 GB of working memory).
SLAB_VOXELS = 1 << 21


def full_box(geometry: ImageGeometry) -> Box:
    """The box of every voxel of ``geometry``."""
    return tuple(slice(0, n) for n in geometry.array_shape)


def box_shape(box: Box) -> tuple[int, int, int]:
    """(nk, nj, ni) of a box."""
    return tuple(s.stop - s.start for s in box)


def box_centres_lps(geometry: ImageGeometry, box: Box) -> np.ndarray:
    """LPS positions (mm) of the voxel centres of a box of ``geometry``, shape (nk, nj, ni, 3)."""
    a = geometry.direction_matrix @ np.diag(geometry.spacing)
    k, j, i = (np.arange(s.start, s.stop, dtype=float) for s in box)
    return (np.asarray(geometry.origin) + i[None, None, :, None] * a[:, 0] + j[None, :, None, None] * a[:, 1]
            + k[:, None, None, None] * a[:, 2])


def slabs(box: Box, slab_voxels: int = SLAB_VOXELS) -> Iterator[Box]:
    """Split a box into consecutive k-slabs of at most ``slab_voxels`` voxels (at least one slice)."""
    nk, nj, ni = box_shape(box)
    thickness = max(1, int(slab_voxels) // max(1, nj * ni))
    for k0 in range(box[0].start, box[0].stop, thickness):
        yield (slice(k0, min(k0 + thickness, box[0].stop)), box[1], box[2])


def _axis_bspline(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First of the 4 control points (n,) and their cubic B-spline weights (n, 4) at grid
    coordinates v (n,)."""
    floor = np.floor(v)
    return floor.astype(np.int64) - 1, _cubic_bspline_weights(np.clip(v - floor, 0.0, 1.0))


def _spline_along(values: np.ndarray, axis: int, first: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """sum_a weights[:, a] * values[first + a] along ``axis``: one axis of a tensor-product spline."""
    shape = [1] * values.ndim
    shape[axis] = -1
    out = None
    for a in range(4):
        term = weights[:, a].reshape(shape) * np.take(values, first + a, axis=axis)
        out = term if out is None else out + term
    return out


@dataclass(frozen=True)
class BSplineGrid:
    """A NiftyReg cubic B-spline control-point grid (``reg_f3d -cpp``) as a displacement u (LPS mm).

    control_points_ras: (nx, ny, nz, 3) RAS mm positions, NIfTI (i, j, k) order; affine_ras: its
    4x4 voxel-to-RAS matrix. ``sample`` evaluates at any LPS points (``evaluate_bspline_grid``);
    ``on_box`` evaluates on a box of an image grid, as a separable tensor product (three 1-D passes,
    as NiftyReg does) when the image axes are the control grid's axes (a ``reg_f3d -ref`` grid),
    else point by point.
    """

    control_points_ras: np.ndarray
    affine_ras: np.ndarray

    def sample(self, points_lps: np.ndarray) -> np.ndarray:
        """u (n, 3) LPS mm at points (n, 3) LPS mm."""
        x_ras = lps_to_ras_points(points_lps)
        return ras_to_lps_points(evaluate_bspline_grid(self.control_points_ras, self.affine_ras, x_ras) - x_ras)

    def _index_map(self, geometry: ImageGeometry) -> tuple[np.ndarray, np.ndarray]:
        """(M, t) with control-grid coordinates v = M @ (i, j, k) + t of the voxels of ``geometry``."""
        inv = np.linalg.inv(self.affine_ras[:3, :3])
        flip = np.diag([-1.0, -1.0, 1.0])
        m = inv @ flip @ geometry.direction_matrix @ np.diag(geometry.spacing)
        t = inv @ (flip @ np.asarray(geometry.origin) - self.affine_ras[:3, 3])
        return m, t

    def separable_on(self, geometry: ImageGeometry) -> bool:
        """Whether each image axis maps to one control-grid axis (the cross terms move no voxel
        by more than 1e-7 control-point spacings)."""
        m, _ = self._index_map(geometry)
        off = np.abs(m - np.diag(np.diag(m)))
        return bool(np.all(off @ (np.asarray(geometry.size, dtype=float) - 1.0) <= 1e-7))

    def on_box(self, geometry: ImageGeometry, box: Box) -> np.ndarray:
        """u (nk, nj, ni, 3) LPS mm at the voxel centres of a box of ``geometry``."""
        if not self.separable_on(geometry):
            return self.sample(box_centres_lps(geometry, box).reshape(-1, 3)).reshape(*box_shape(box), 3)
        m, t = self._index_map(geometry)
        cp = self.control_points_ras
        dims = np.array(cp.shape[:3])
        linear = self.affine_ras[:3, :3]
        firsts, weights, ranges = [], [], []
        for a, s in enumerate(reversed(box)):  # control-grid axis a <- image axis i, j, k
            first, w = _axis_bspline(m[a, a] * np.arange(s.start, s.stop, dtype=float) + t[a])
            lo = int(first.min()) if first.size else 0
            firsts.append(first - lo)
            weights.append(w)
            ranges.append(np.arange(lo, (int(first.max()) if first.size else 0) + 4))
        clamped = [np.clip(r, 0, n - 1) for r, n in zip(ranges, dims)]
        block = cp[np.ix_(*clamped)]
        for a in range(3):  # beyond the grid a control point slides with the grid (get_SlidedValues)
            shape = [1, 1, 1, 1]
            shape[a] = -1
            block = block + (ranges[a] - clamped[a]).reshape(shape) * linear[:, a]
        values = np.transpose(block, (2, 1, 0, 3))  # (z, y, x, 3) = image (k, j, i) order
        for axis, a in ((0, 2), (1, 1), (2, 0)):
            values = _spline_along(values, axis, firsts[a], weights[a])
        return ras_to_lps_points(values) - box_centres_lps(geometry, box)


@dataclass
class RegistrationField:
    """A registration field u (EE -> EI, LPS mm) evaluated where it is asked for.

    geometry: the grid it is given on (a dense field's own grid; the reference grid of a B-spline
    grid or an inverted field). ``at_points`` evaluates at LPS points (n, 3) mm, ``at_box`` at the
    voxel centres of a box of any grid, (nk, nj, ni, 3). ``finish`` logs what the evaluations
    met (points outside a dense field's grid, the inversion's residual), once.
    """

    name: str
    geometry: ImageGeometry
    sample: PointSampler
    box_sampler: Callable[[ImageGeometry, Box], np.ndarray] | None = None
    dense: np.ndarray | None = None  # (k, j, i, 3) LPS mm on ``geometry`` for a dense field
    inversion: "_InversionRecord | None" = None
    n_points: int = 0
    n_outside: int = 0

    def at_points(self, points_lps: np.ndarray) -> np.ndarray:
        points_lps = np.asarray(points_lps, dtype=float).reshape(-1, 3)
        if self.dense is not None and points_lps.size:
            self.n_points += len(points_lps)
            self.n_outside += int(round(_points_outside(self.geometry, points_lps) * len(points_lps)))
        return self.sample(points_lps)

    def at_box(self, geometry: ImageGeometry, box: Box) -> np.ndarray:
        if self.dense is not None and _same_grid_exactly(self.geometry, geometry):
            self.n_points += int(np.prod(box_shape(box)))
            return np.asarray(self.dense[box], dtype=float)
        if self.box_sampler is not None:
            return self.box_sampler(geometry, box)
        return self.at_points(box_centres_lps(geometry, box).reshape(-1, 3)).reshape(*box_shape(box), 3)

    def finish(self) -> None:
        if self.n_outside:
            logger.warning("%s: %.1f %% of the points fall outside its grid; the border displacement "
                           "is used there", self.name, 100 * self.n_outside / max(self.n_points, 1))
        if self.inversion is not None:
            self.inversion.log()
        self.n_points = self.n_outside = 0


def _same_grid_exactly(a: ImageGeometry, b: ImageGeometry) -> bool:
    """Same grid to 1e-9 mm: voxel centres coincide, so a dense field is read, not interpolated."""
    return a.same_grid(b, tol=1e-9)


def _dense_sampler(u: np.ndarray, geometry: ImageGeometry) -> PointSampler:
    """Trilinear sampler of a dense field (k, j, i, 3), nearest border value outside its grid
    (``sample_field(..., outside="nearest")``, which reads only the block the points fall in)."""

    def sample(points_lps: np.ndarray) -> np.ndarray:
        points_lps = np.asarray(points_lps, dtype=float).reshape(-1, 3)
        if not points_lps.size:
            return np.zeros((0, 3))
        return sample_field(u, geometry, points_lps, order=1, outside="nearest")

    return sample


def dense_field(u: np.ndarray, geometry: ImageGeometry, name: str = "field") -> RegistrationField:
    """A dense displacement field u (k, j, i, 3) LPS mm on ``geometry`` as a RegistrationField
    (sampled trilinearly; the border value outside its grid, with a warning from ``finish``)."""
    u = np.asarray(u)
    if u.shape != (*geometry.array_shape, 3):
        raise InputError(f"{name}: array shape {u.shape} does not match its grid "
                         f"{(*geometry.array_shape, 3)}")
    return RegistrationField(name, geometry, _dense_sampler(u, geometry), dense=u)


def compose_on_box(fields: list[RegistrationField], geometry: ImageGeometry, box: Box) -> np.ndarray:
    """u_total (nk, nj, ni, 3) LPS mm at the voxel centres of a box of ``geometry``:
    u_1(X) + u_2(X + u_1(X)) + ... (see ``compose_fields``)."""
    u = fields[0].at_box(geometry, box)
    if len(fields) == 1:
        return u
    x0 = box_centres_lps(geometry, box)
    x = (x0 + u).reshape(-1, 3)
    for f in fields[1:]:
        x = x + f.at_points(x)
    return x.reshape(x0.shape) - x0


def voxel_strain(u: np.ndarray, geometry: ImageGeometry, where: np.ndarray,
                 rows: slice = slice(None)) -> dict[str, np.ndarray]:
    """Linear strain components xx..yz (LPS tensor components) and J at some voxels of a block.

    u: (nk, nj, ni, 3) LPS mm on a box of ``geometry``, one voxel wider than the voxels wanted on
    every side that is not the grid's border (central differences as ``field_gradient``, which are
    one-sided at the block's faces). rows: the k rows of u the voxels lie in; where: (rows, nj, ni)
    bool. Returns name -> (n,) in the order of ``where``'s true voxels (C order).
    """
    g = field_gradient(u, geometry)[rows][where]
    out = tensor_components(linear_strain(g))
    out["J"] = jacobian(g)
    return out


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


def _flip_to_lps_kji(data_ijk3: np.ndarray) -> np.ndarray:
    """NIfTI-order RAS vectors (nx, ny, nz, 3) -> (k, j, i, 3) LPS, contiguous, in their dtype."""
    u = np.ascontiguousarray(np.transpose(data_ijk3, (2, 1, 0, 3)))
    u[..., :2] *= -1
    return u


def _read_niftyreg(path: Path, reference_geometry: ImageGeometry | None, name: str) -> RegistrationField:
    """A NiftyReg -def, -disp or -cpp file as a RegistrationField (a -cpp grid on
    ``reference_geometry``; dense fields on their own grid, float32 as stored, deformations in
    float64)."""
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
    data = np.asanyarray(img.dataobj)[:, :, :, 0, :]  # (nx, ny, nz, 3) RAS, as stored
    if data.dtype.kind != "f" or data.dtype.itemsize < 4:
        data = data.astype(float)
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
        grid = BSplineGrid(np.asarray(data, dtype=float), affine)
        return RegistrationField(name, reference_geometry, grid.sample, box_sampler=grid.on_box)
    geometry = _geometry_from_affine(path, affine, size)
    if kind == NIFTYREG_DEFORMATION:
        ijk = np.stack(np.meshgrid(*(np.arange(n) for n in size), indexing="ij"), axis=-1)
        data = data - (ijk @ affine[:3, :3].T + affine[:3, 3])
    return dense_field(_flip_to_lps_kji(data), geometry, name)


def _read_itk(path: Path, name: str) -> RegistrationField:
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
    u = sitk.GetArrayFromImage(image)
    if u.dtype.kind != "f" or u.dtype.itemsize < 4:
        u = u.astype(float)
    if not np.all(np.isfinite(u)):
        raise InputError(f"{path}: contains {int(np.sum(~np.isfinite(u)))} non-finite values "
                         "(NaN/inf); a displacement field must be finite everywhere")
    return dense_field(u, geometry_of(image), name)


def open_displacement_field(path: str | os.PathLike, field_format: str | None = None,
                            inverse: bool = False,
                            reference_geometry: ImageGeometry | None = None) -> RegistrationField:
    """Open a registration transformation as a RegistrationField u (EE -> EI, LPS mm), evaluated
    only where it is asked for (arguments as ``read_displacement_field``).

    A NiftyReg -cpp grid keeps its control points only; a dense field keeps its array on its own
    grid (float32 when stored so); with ``inverse`` the field is inverted point by point where it
    is evaluated, and its grid is ``reference_geometry`` (default its own).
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
        field = _read_niftyreg(path, reference_geometry, path.name)
    else:
        field = _read_itk(path, path.name)
    if inverse:
        return _inverse_field(field.sample, reference_geometry or field.geometry, path.name)
    return field


def field_on_grid(field: RegistrationField, geometry: ImageGeometry | None = None,
                  slab_voxels: int = SLAB_VOXELS) -> np.ndarray:
    """u (k, j, i, 3) LPS mm (float64) of a RegistrationField on a whole grid (default its own),
    evaluated in k-slabs."""
    geometry = geometry or field.geometry
    out = np.empty((*geometry.array_shape, 3))
    for box in slabs(full_box(geometry), slab_voxels):
        out[box] = field.at_box(geometry, box)
    field.finish()
    return out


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
    Returns (u (k, j, i, 3) LPS mm, float64, its ImageGeometry). ``open_displacement_field`` gives
    the same field without evaluating it on a whole grid.
    """
    field = open_displacement_field(path, field_format, inverse, reference_geometry)
    if field.dense is not None:
        return np.asarray(field.dense, dtype=float), field.geometry
    return field_on_grid(field), field.geometry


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


def nifti_header(geometry: ImageGeometry, components: int = 1, intent_code: int = 0,
                 intent_name: str = "", intent_p1: float | None = None) -> nib.Nifti1Header:
    """NIfTI-1 header of a float32 volume on ``geometry``: shape (ni, nj, nk) for a scalar, the
    5-D (ni, nj, nk, 1, c) of a vector image otherwise; sform = qform = the grid's RAS affine
    (code 1), millimetres, the given intent."""
    affine = geometry.index_to_ras_matrix()
    shape = tuple(geometry.size) if components == 1 else (*geometry.size, 1, components)
    header = nib.Nifti1Header()
    header.set_data_shape(shape)
    header.set_data_dtype(np.float32)
    header.set_sform(affine, code=1)
    header.set_qform(affine, code=1)
    header.set_xyzt_units("mm")
    header["intent_code"] = intent_code
    header["intent_name"] = intent_name.encode()
    if intent_p1 is not None:
        header["intent_p1"] = intent_p1
    return header


def _write_nifti_vector(path: Path, u_lps: np.ndarray, geometry: ImageGeometry,
                        intent_code: int, intent_name: str, intent_p1: float | None) -> Path:
    u_lps = np.asarray(u_lps, dtype=float)
    if u_lps.shape != (*geometry.array_shape, 3):
        raise ValueError(f"displacement shape {u_lps.shape} does not match grid "
                         f"{(*geometry.array_shape, 3)}")
    data = np.transpose(lps_to_ras_points(u_lps), (2, 1, 0, 3))[:, :, :, None, :]
    header = nifti_header(geometry, 3, intent_code, intent_name, intent_p1)
    img = nib.Nifti1Image(data.astype(np.float32), header.get_best_affine(), header)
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
