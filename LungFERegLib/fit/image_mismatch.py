"""The image mismatch of the image step: the mass-preserving intensity difference between the EE
CT and the EI CT pulled back through the FE map, over the EE lung voxels,

    r_v = J_v (I_EI(X_v + u(X_v)) + d + 1000) - (I_EE(X_v) + 1000)

Huber-weighted (``ImageMismatch``), with the image sampling, cropping and smoothing it needs.
An expanded voxel holds the same tissue spread over J times the volume, so HU + 1000 scales by
1 / J; d is one global HU offset of the EI CT (0 unless fitted). With ``mass_preserving=False``
(images that are not densities: the distance step's signed distances of the masks) J is left out,
r_v = I_EI(X_v + u(X_v)) + d - I_EE(X_v).

Images are numpy (k, j, i) on ``ImageGeometry`` grids; points LPS mm (p, 3); gradients in world
LPS axes.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy import ndimage

from ..fem import cofactor, determinant, displacement_gradient
from ..geometry import ImageGeometry
from ..mesh import TetMesh

log = logging.getLogger(__name__)
AIR_HU = -1000.0
#: Beyond this HU offset between the CTs, which mass preservation would read as volume change, the
#: step warns and suggests fitting it (a fitted offset beyond OFFSET_FIT_WARNING_HU also warns).
OFFSET_WARNING_HU = 10.0
OFFSET_FIT_WARNING_HU = 50.0


def smoothed(image: np.ndarray, geometry: ImageGeometry, sigma_mm: float | np.ndarray) -> np.ndarray:
    """Gaussian smoothing of an image (k, j, i) with a width in mm (anisotropic voxels respected):
    one width, or one per index axis in (i, j, k) order."""
    sigma = np.broadcast_to(np.asarray(sigma_mm, dtype=float), (3,))
    if not np.any(sigma > 0):
        return np.asarray(image, dtype=float)
    sigma_voxels = (sigma / np.asarray(geometry.spacing, dtype=float))[::-1]
    return ndimage.gaussian_filter(np.asarray(image, dtype=float), sigma_voxels, mode="nearest")


def voxel_variances(geometry: ImageGeometry, directions_lps: np.ndarray) -> np.ndarray:
    """Variance (mm^2) along unit LPS directions (d, 3) of the box profile of one voxel of
    ``geometry`` (a CT voxel averages its box): sum over its axes b of (d . e_b)^2 s_b^2 / 12."""
    spacing = np.asarray(geometry.spacing, dtype=float)
    return ((np.asarray(directions_lps) @ geometry.direction_matrix) ** 2) @ (spacing**2 / 12.0)


def matched_widths(sigma_mm: float, geometry: ImageGeometry, other: ImageGeometry) -> np.ndarray:
    """Gaussian widths (mm, per index axis (i, j, k) of ``geometry``) that smooth its image by
    sigma_mm on top of the coarser of its own and ``other``'s voxels along each of its axes, so that
    two CTs of different slice thickness or pixel size are compared at one resolution (a 2 mm EE
    scan against 3 mm EI slices: sqrt(sigma^2 + (3^2 - 2^2) / 12) along the slices). 0 extra where
    ``geometry``'s voxels are the coarser."""
    own = np.asarray(geometry.spacing, dtype=float) ** 2 / 12.0
    theirs = voxel_variances(other, geometry.direction_matrix.T)
    return np.sqrt(sigma_mm**2 + np.maximum(theirs - own, 0.0))


def index_gradients(image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Central-difference derivatives (dI/di, dI/dj, dI/dk) of an image (k, j, i), per voxel step;
    computed once per smoothing level and passed to ``sample_with_gradient``."""
    d_dk, d_dj, d_di = np.gradient(image)
    return d_di, d_dj, d_dk


def sample_with_gradient(image: np.ndarray, geometry: ImageGeometry, points_lps: np.ndarray,
                         gradients: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Trilinear value (p,) and world-axis (LPS) gradient (p, 3) of an image (k, j, i) at points
    (p, 3) LPS mm. Points outside the grid take the nearest border value, so the derivative along
    each index axis on which a point lies beyond the grid is zero, as that value is constant there.
    gradients: ``index_gradients(image)``, computed here when not given."""
    ijk = geometry.lps_to_index(points_lps)
    coords = ijk[:, ::-1].T  # map_coordinates wants (k, j, i)
    value = ndimage.map_coordinates(image, coords, order=1, mode="nearest")
    d_index = np.stack([ndimage.map_coordinates(d, coords, order=1, mode="nearest")
                        for d in (gradients or index_gradients(image))], axis=1)
    beyond = (ijk < 0) | (ijk > np.asarray(geometry.size) - 1)  # (p, 3) in (i, j, k) order
    d_index[beyond] = 0.0
    a = geometry.direction_matrix @ np.diag(geometry.spacing)  # x = A ijk
    return value, d_index @ np.linalg.inv(a)  # dI/dx = dI/dijk  dijk/dx


def inside_grid(geometry: ImageGeometry, points_lps: np.ndarray) -> np.ndarray:
    """(p,) bool: LPS points (p, 3) mm within the voxel centres of ``geometry`` (where an image on
    it has a value to interpolate, not an extrapolated border one)."""
    ijk = geometry.lps_to_index(points_lps)
    return np.all((ijk >= 0.0) & (ijk <= np.asarray(geometry.size) - 1.0), axis=1)


def crop_box(index_points: np.ndarray, shape_kji: tuple[int, int, int], pad: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """Index box (lo, hi) in (k, j, i) order, hi exclusive, around continuous (k, j, i) points
    (p, 3), widened by ``pad`` (3,) voxels and clipped to the image."""
    lo = np.floor(index_points.min(axis=0)).astype(int) - pad
    hi = np.ceil(index_points.max(axis=0)).astype(int) + pad + 1
    return np.maximum(lo, 0), np.minimum(hi, np.asarray(shape_kji))


def cropped(image: np.ndarray, geometry: ImageGeometry, lo: np.ndarray, hi: np.ndarray
            ) -> tuple[np.ndarray, ImageGeometry]:
    """The (k, j, i) sub-array image[lo:hi] and its geometry (same spacing and direction, origin
    at voxel lo), so that world positions keep their meaning."""
    sub = image[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    origin = geometry.index_to_lps(np.asarray(lo[::-1], dtype=float)[None])[0]
    return sub, ImageGeometry(tuple(int(n) for n in (hi - lo)[::-1]), geometry.spacing, tuple(origin),
                              geometry.direction)


def _smoothing_pad(geometry: ImageGeometry, sigma_mm: float, extra_mm: float = 0.0) -> np.ndarray:
    """Voxels (k, j, i) that a crop needs beyond the points it serves so that Gaussian smoothing
    (scipy truncates at 4 sigma), central differences and trilinear lookups inside it equal those
    of the whole image, plus ``extra_mm`` of room for the points to move."""
    spacing = np.asarray(geometry.spacing, dtype=float)[::-1]
    return np.ceil((4.0 * sigma_mm + extra_mm) / spacing).astype(int) + 3


def interpolation_matrix(n_nodes: int, tets: np.ndarray, tet_of_voxel: np.ndarray, weights: np.ndarray) -> sp.csr_matrix:
    """Sparse (v, n) matrix of P1 shape functions: row v holds the barycentric weights of voxel v."""
    rows = np.repeat(np.arange(len(tet_of_voxel)), 4)
    return sp.csr_matrix((weights.ravel(), (rows, tets[tet_of_voxel].ravel())), shape=(len(tet_of_voxel), n_nodes))


def _lung_depth(lung: np.ndarray, lung_geometry: ImageGeometry, flat: np.ndarray,
                grid: ImageGeometry) -> np.ndarray:
    """Depth below the lung boundary (mm, 0 outside) at the voxels ``flat`` of ``grid``: the
    Euclidean distance transform of the lung mask (k, j, i) on its own grid, read at those voxels
    (directly on the same grid, else trilinearly at their centres)."""
    depth = ndimage.distance_transform_edt(np.asarray(lung, bool), sampling=lung_geometry.spacing[::-1])
    if lung_geometry.same_grid(grid):
        return depth.reshape(-1)[flat]
    k, j, i = np.unravel_index(flat, grid.array_shape)
    ijk = lung_geometry.lps_to_index(grid.index_to_lps(np.stack([i, j, k], axis=1)))
    return ndimage.map_coordinates(depth, ijk[:, ::-1].T, order=1, mode="constant", cval=0.0)


def _huber_weights(residual: np.ndarray, threshold: float) -> np.ndarray:
    """IRLS weights of the Huber loss: 1 inside |r| <= threshold, threshold / |r| outside, so that
    voxels mapped across the lung boundary (soft tissue at +40 HU) cannot dominate."""
    magnitude = np.abs(residual)
    return np.where(magnitude <= threshold, 1.0, threshold / np.maximum(magnitude, 1e-12))


def _huber(residual: np.ndarray, threshold: float) -> np.ndarray:
    magnitude = np.abs(residual)
    return np.where(magnitude <= threshold, 0.5 * residual**2, threshold * (magnitude - 0.5 * threshold))


def _residual_jacobian(mesh: TetMesh, tet_of_voxel: np.ndarray, weights: np.ndarray, value: np.ndarray,
                       gradient: np.ndarray, deformation: np.ndarray, shape_gradients: np.ndarray,
                       mass_preserving: bool = True) -> sp.csr_matrix:
    """d r_v / d u (v, 3n) of r_v = J_e (I(X_v + u(X_v)) + 1000) - ref_v, voxel v in tet e:
    J_e N_a(X_v) dI/dx  (the image moves under the voxel)  +  (I + 1000) J_e F_e^-T grad N_a
    (the tet's volume change scales the density), for the four nodes a of e; without
    ``mass_preserving`` (r_v = I(X_v + u(X_v)) - ref_v) the first term with J_e = 1."""
    if mass_preserving:
        det = determinant(deformation)
        volume_term = np.matmul(shape_gradients, np.swapaxes(cofactor(deformation), 1, 2))  # J F^-T grad N
        data = (det[tet_of_voxel][:, None, None] * weights[:, :, None] * gradient[:, None, :]
                + (value - AIR_HU)[:, None, None] * volume_term[tet_of_voxel])  # (v, 4, 3)
    else:  # r_v = I(X_v + u(X_v)) - I_EE(X_v): only the image moves
        data = weights[:, :, None] * gradient[:, None, :]
    nodes = mesh.tets[tet_of_voxel]
    rows = np.repeat(np.arange(len(tet_of_voxel)), 12)
    cols = (3 * nodes[:, :, None] + np.arange(3)).ravel()
    return sp.csr_matrix((data.ravel(), (rows, cols)), shape=(len(tet_of_voxel), 3 * mesh.n_nodes))


@dataclass(frozen=True)
class ImageState:
    """The image term at one displacement: residual (v,) HU, the EI value plus shift (v,) HU, its
    LPS gradient (v, 3) HU/mm, the deformation gradient F per tet (m, 3, 3) and J per voxel (v,)."""

    residual: np.ndarray
    value: np.ndarray
    gradient: np.ndarray
    deformation: np.ndarray
    volume_ratio: np.ndarray


@dataclass(frozen=True)
class ImageMismatch:
    """The image term at one smoothing level: sum_v huber(r_v) / (N s^2) over the sampled lung
    voxels (EE voxel centres ``voxels`` (v, 3) LPS mm in tets ``tet_of_voxel`` with barycentric
    ``weights`` (v, 4); ``shape_functions`` (v, n) their P1 interpolation), the EI CT ``moving``
    (k, j, i) on ``moving_geometry`` with its ``index_gradients``, ``reference`` = I_EE + 1000 at the
    voxels, spread s (HU) and Huber threshold (HU). ``shape_gradients``: the mesh's P1 gradients.
    ``view``: the whole EI scan's grid (``moving`` may be a crop of it); a voxel mapped beyond it
    has no EI intensity to compare with (the lung left the scan's field of view) and drops out of
    the term (residual, derivative and offset coupling 0) instead of reading the border's value.
    ``mass_preserving``: False compares the images as they are (no J factor; ``volume_ratio`` 1)."""

    mesh: TetMesh
    shape_gradients: np.ndarray
    voxels: np.ndarray
    tet_of_voxel: np.ndarray
    weights: np.ndarray
    shape_functions: sp.csr_matrix
    moving: np.ndarray
    moving_geometry: ImageGeometry
    moving_gradients: tuple
    reference: np.ndarray
    spread: float
    threshold: float
    view: ImageGeometry | None = None
    mass_preserving: bool = True

    @classmethod
    def at_level(cls, sigma_mm: float, ee_ct: np.ndarray, ee_geometry: ImageGeometry, ei_ct: np.ndarray,
                 ei_geometry: ImageGeometry, voxel_index_kji: tuple, match_resolution: bool = True,
                 **fields) -> "ImageMismatch":
        """Both CTs smoothed by sigma_mm (with ``match_resolution``, the finer one along each axis
        also to the coarser one's voxels: ``matched_widths``); the reference read at the voxels
        (k, j, i) of ee_ct themselves (no interpolation); the spread is the SD of the reference, the
        Huber threshold twice that."""
        k, j, i = voxel_index_kji
        ee_sigma = matched_widths(sigma_mm, ee_geometry, ei_geometry) if match_resolution else sigma_mm
        ei_sigma = matched_widths(sigma_mm, ei_geometry, ee_geometry) if match_resolution else sigma_mm
        fixed_image = smoothed(ee_ct, ee_geometry, ee_sigma)
        moving_image = smoothed(ei_ct, ei_geometry, ei_sigma)
        reference = fixed_image[k, j, i] - AIR_HU
        spread = max(float(np.std(reference)), 1.0)
        return cls(moving=moving_image, moving_geometry=ei_geometry, moving_gradients=index_gradients(moving_image),
                   reference=reference, spread=spread, threshold=2.0 * spread, **fields)

    def state(self, displacement: np.ndarray, shift: float) -> ImageState:
        """The term at nodal displacement (n, 3) mm, with the EI CT shifted by ``shift`` HU."""
        positions = self.voxels + self.shape_functions @ displacement
        value, gradient = sample_with_gradient(self.moving, self.moving_geometry, positions, self.moving_gradients)
        deformation = displacement_gradient(self.mesh, displacement, self.shape_gradients) + np.eye(3)
        volume_ratio = (determinant(deformation)[self.tet_of_voxel] if self.mass_preserving
                        else np.ones(len(positions)))
        value = value + shift
        residual = volume_ratio * (value - AIR_HU) - self.reference
        if self.view is not None:
            seen = inside_grid(self.view, positions)
            if not seen.all():
                residual, volume_ratio = np.where(seen, residual, 0.0), np.where(seen, volume_ratio, 0.0)
                value, gradient = np.where(seen, value, AIR_HU), np.where(seen[:, None], gradient, 0.0)
        return ImageState(residual, value, gradient, deformation, volume_ratio)

    def energy(self, state: ImageState) -> float:
        """sum_v huber(r_v) / (N s^2), dimensionless."""
        return np.mean(_huber(state.residual, self.threshold)) / self.spread**2

    def robust_weights(self, state: ImageState) -> np.ndarray:
        """IRLS weights (v,) of the Gauss-Newton step, 1 / (N s^2) inside the Huber threshold."""
        return _huber_weights(state.residual, self.threshold) / (self.spread**2 * len(state.residual))

    def jacobian(self, state: ImageState) -> sp.csr_matrix:
        """d r / d u (v, 3n) (``_residual_jacobian``)."""
        return _residual_jacobian(self.mesh, self.tet_of_voxel, self.weights, state.value, state.gradient,
                                  state.deformation, self.shape_gradients, self.mass_preserving)

    def best_shift(self, state: ImageState) -> float:
        """The HU shift of the EI CT that the image term would take at this state, u held: the
        Huber-weighted least-squares d of r_v + J_v d."""
        w = _huber_weights(state.residual, self.threshold) * state.volume_ratio
        return -float(np.sum(w * state.residual) / max(float(np.sum(w * state.volume_ratio)), 1e-300))


def warn_about_calibration(offset_hu: float, fitted: bool) -> None:
    """Warn of an HU offset between the CTs (fitted or not) beyond the thresholds above."""
    if fitted and abs(offset_hu) > OFFSET_FIT_WARNING_HU:
        log.warning("the EI CT reads %+.0f HU against the EE CT after the density change (fitted and corrected): "
                    "check that both CTs are calibrated HU of the same patient", -offset_hu)
    elif not fitted and abs(offset_hu) > OFFSET_WARNING_HU:
        log.warning("the EI CT reads %+.0f HU against the EE CT after the density change; mass preservation "
                    "reads absolute HU, so such an offset biases J. If the scans differ in scanner or protocol, "
                    "run again with the offset fitted (--fit-hu-offset, the default)", -offset_hu)
