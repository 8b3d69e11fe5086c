"""Lung masks: clean-up, volume, height and the smoothed signed-distance level set.

Masks are boolean numpy arrays in SimpleITK order (k, j, i) on an ``ImageGeometry`` (LPS mm).
Every function here works with anisotropic spacing and any (orthonormal) direction matrix:
distances are measured in millimetres along the voxel axes, which are orthogonal in the world.
"""

from __future__ import annotations

import logging

import numpy as np
from scipy import ndimage

from .geometry import ImageGeometry
from .io import InputError

log = logging.getLogger(__name__)

#: 26-connectivity (faces, edges and corners touch) for foreground components.
CONNECTIVITY_26 = np.ones((3, 3, 3), dtype=bool)

#: Below this fraction of the EE lung inside the EI lung the masks are refused as not in one
#: patient frame, and below ``WARN_OVERLAP`` the run warns. Breathing keeps most of the EE lung
#: inside the larger EI lung: 97-98 % on N25, DIR-Lab COPD 1-3 and the phantom.
MIN_OVERLAP = 0.25
WARN_OVERLAP = 0.75


def checked_mask(mask: np.ndarray, geometry: ImageGeometry, what: str = "mask") -> np.ndarray:
    """The mask as a boolean (k, j, i) array; InputError when its shape does not match the
    geometry or when it is empty."""
    mask = np.asarray(mask)
    if mask.ndim != 3 or tuple(mask.shape) != tuple(geometry.array_shape):
        raise InputError(
            f"{what} has shape {mask.shape} but its geometry expects (k, j, i) = {geometry.array_shape}; "
            "pass the mask array with the geometry of the image it came from"
        )
    mask = mask.astype(bool, copy=False)
    if not mask.any():
        raise InputError(f"{what} is empty (no voxels set); check the segmentation or the label value")
    return mask


def sampled_voxel_centres_lps(mask: np.ndarray, geometry: ImageGeometry, max_points: int = 200_000) -> np.ndarray:
    """LPS centres (n, 3) mm of the mask's voxels, every m-th voxel in array order so that at
    most about ``max_points`` are returned (all of them for smaller masks)."""
    flat = np.flatnonzero(mask)
    flat = flat[::max(1, -(-flat.size // max_points))]
    kji = np.stack(np.unravel_index(flat, mask.shape), axis=1)
    return geometry.index_to_lps(kji[:, ::-1])


def overlap_fraction(ee_mask: np.ndarray, ee_geometry: ImageGeometry, ei_mask: np.ndarray,
                     ei_geometry: ImageGeometry) -> float:
    """Fraction of the EE lung's voxel centres (world LPS, sampled) whose nearest EI voxel is in
    the EI mask. Masks are boolean (k, j, i) on their own grids, which need not match."""
    points = sampled_voxel_centres_lps(ee_mask, ee_geometry)
    return float(np.mean(ei_geometry.nearest_voxel_values(ei_mask, points, outside=0) > 0))


def check_lungs_overlap(ee_mask: np.ndarray, ee_geometry: ImageGeometry, ei_mask: np.ndarray,
                        ei_geometry: ImageGeometry) -> float:
    """The EE lung's overlap with the EI lung (``overlap_fraction``); InputError below
    ``MIN_OVERLAP``, a warning below ``WARN_OVERLAP``. Masks whose lungs hardly overlap are not
    in one patient frame (a wrong origin or direction in one file), and no breathing fit can
    bridge that: it would fold the mesh or report a motion the lungs never made."""
    fraction = overlap_fraction(ee_mask, ee_geometry, ei_mask, ei_geometry)
    if fraction < WARN_OVERLAP:
        shift = sampled_voxel_centres_lps(ei_mask, ei_geometry).mean(0) - sampled_voxel_centres_lps(
            ee_mask, ee_geometry).mean(0)
        rounded = np.round(shift) + 0.0  # no "-0"
        what = (f"only {100 * fraction:.0f} % of the EE lung lies inside the EI lung (the EI lung's centre is "
                f"{np.linalg.norm(shift):.0f} mm from the EE lung's, EI - EE = "
                f"({rounded[0]:+.0f}, {rounded[1]:+.0f}, {rounded[2]:+.0f}) mm LPS)")
        if fraction < MIN_OVERLAP:
            raise InputError(f"the EE and EI masks are not in one patient frame: {what}. Check the origin and "
                             "direction of each file (overlaid in a viewer the lungs should nearly coincide); "
                             "the fit models breathing, not the alignment of unrelated scans")
        log.warning("%s; check that both masks are in one patient frame", what)
    return fraction


def _spacing_kji(geometry: ImageGeometry) -> np.ndarray:
    """Voxel spacing (mm) in numpy array order (k, j, i)."""
    return np.asarray(geometry.spacing, dtype=float)[::-1]


def mask_volume_mm3(mask: np.ndarray, geometry: ImageGeometry) -> float:
    """Volume of a boolean mask (k, j, i) in mm^3 (voxel count times voxel volume)."""
    mask = checked_mask(mask, geometry)
    return float(np.count_nonzero(mask)) * geometry.voxel_volume_mm3


def superior_inferior_extent_mm(mask: np.ndarray, geometry: ImageGeometry) -> float:
    """Extent (mm) of the mask along world z (LPS +z is superior), from the lowest to the highest
    voxel face: the lung's characteristic length (the paper's 40 mm lung height).

    mask: boolean (k, j, i). Works for any direction matrix: each voxel spans
    sum_axis |dz/d index| mm in z around its centre.
    """
    mask = checked_mask(mask, geometry)
    a = geometry.direction_matrix @ np.diag(geometry.spacing)  # columns: LPS step per i, j, k
    dz = a[2]  # z change per unit i, j, k
    # z of a voxel centre is linear in (i, j, k) (the origin cancels in the extent).
    k_idx, j_idx, i_idx = np.nonzero(mask)
    z = i_idx * dz[0] + j_idx * dz[1] + k_idx * dz[2]
    return float(z.max() - z.min() + np.abs(dz).sum())


def block_factors(geometry: ImageGeometry, target_spacing_mm: float) -> tuple[int, int, int]:
    """Integer block sizes (fi, fj, fk) that make the voxels at most ``target_spacing_mm`` wide
    along each axis and never finer than they are: floor(target / spacing), at least 1."""
    return tuple(max(1, int(np.floor(target_spacing_mm / s + 1e-9))) for s in geometry.spacing)


def coarsened(mask: np.ndarray, geometry: ImageGeometry, factors: tuple[int, int, int]
              ) -> tuple[np.ndarray, ImageGeometry]:
    """A boolean mask (k, j, i) on a grid coarser by integer ``factors`` (fi, fj, fk): a coarse
    voxel is set when at least half of its block is (the block's occupancy, so the volume is kept
    on average). Blocks at the far border are padded with False. Returns (mask, geometry) with the
    same direction, spacing * factors, and the origin at the centre of the first block (LPS mm).
    factors (1, 1, 1) return the inputs themselves."""
    mask = checked_mask(mask, geometry)
    f = np.asarray(factors, dtype=int)
    if np.any(f < 1):
        raise InputError(f"block factors must be positive integers (got {tuple(factors)})")
    if np.all(f == 1):
        return mask, geometry
    f_kji = f[::-1]
    shape = -(-np.asarray(mask.shape) // f_kji)  # ceil
    padded = np.zeros(tuple(shape * f_kji), dtype=np.uint8)
    padded[tuple(slice(0, n) for n in mask.shape)] = mask
    blocks = padded.reshape(shape[0], f_kji[0], shape[1], f_kji[1], shape[2], f_kji[2])
    count = blocks.sum(axis=(1, 3, 5), dtype=np.int32)
    coarse = 2 * count >= int(np.prod(f))
    spacing = np.asarray(geometry.spacing, dtype=float)
    origin = geometry.index_to_lps(0.5 * (f[None, :] - 1.0))[0]
    coarse_geometry = ImageGeometry(tuple(int(n) for n in shape[::-1]), tuple(float(x) for x in spacing * f),
                                    tuple(float(x) for x in origin), geometry.direction)
    return coarse, coarse_geometry


def clean_lung_mask(mask: np.ndarray, geometry: ImageGeometry,
                    min_component_fraction: float = 0.01) -> tuple[np.ndarray, int]:
    """Keep the large connected components of a lung mask and fill its internal holes.

    mask: boolean (k, j, i) on ``geometry``. Components use 26-connectivity (voxels touching by a
    face, edge or corner belong together); those holding at least ``min_component_fraction`` of
    the mask volume are kept. Internal holes (airways and vessels enclosed by the lung) are filled
    with 3-D ``binary_fill_holes`` (background 6-connected). Returns (clean mask (k, j, i) bool,
    number of components kept). Raises InputError for an empty or mis-shaped mask.
    """
    mask = checked_mask(mask, geometry)
    if not 0.0 <= min_component_fraction < 1.0:
        raise InputError(f"min_component_fraction must be in [0, 1) (got {min_component_fraction})")
    labels, n = ndimage.label(mask, structure=CONNECTIVITY_26)
    sizes = np.bincount(labels.ravel())[1:]
    keep = np.flatnonzero(sizes >= min_component_fraction * sizes.sum()) + 1
    dropped = n - keep.size
    if dropped:
        log.info("dropped %d small mask component(s) (%d voxels)", dropped,
                 int(sizes.sum() - sizes[keep - 1].sum()))
    clean = np.isin(labels, keep)
    clean = ndimage.binary_fill_holes(clean)
    return clean, int(keep.size)


def _volume_matching_level(phi: np.ndarray, spacing_kji: np.ndarray, target_mm3: float,
                           band_mm: float, samples: int = 3) -> float:
    """The level c (mm) for which the trilinear interpolant of phi has volume {phi < c} equal to
    ``target_mm3``, for |c| < band_mm / 2.

    Voxels with phi < -band_mm count whole; voxels in the band |phi| <= band_mm are sampled at
    samples**3 jittered stratified sub-points (fixed seed) by trilinear interpolation, so V(c) is a
    sorted-array lookup. The jitter keeps grid-aligned (staircase) fields from producing ties.
    """
    voxel = float(np.prod(spacing_kji))
    core = np.count_nonzero(phi < -band_mm)
    band = np.argwhere(np.abs(phi) <= band_mm).astype(np.float32)
    rng = np.random.default_rng(12345)
    strata = np.arange(samples, dtype=np.float32) / samples - 0.5
    sub = np.stack(np.meshgrid(strata, strata, strata, indexing="ij"), axis=-1).reshape(-1, 3)
    values = np.empty((band.shape[0], sub.shape[0]), dtype=np.float32)
    for q, offset in enumerate(sub):  # samples**3 passes, each vectorised over the band voxels
        jitter = rng.random(band.shape, dtype=np.float32) / samples
        values[:, q] = ndimage.map_coordinates(phi, (band + offset + jitter).T, order=1, mode="nearest")
    values = np.sort(values.ravel())
    n_needed = (target_mm3 / voxel - core) * sub.shape[0]
    n_needed = int(np.clip(np.rint(n_needed), 1, values.size - 1))
    level = 0.5 * float(values[n_needed - 1] + values[n_needed])
    return float(np.clip(level, -0.5 * band_mm, 0.5 * band_mm))


def lung_level_set(mask: np.ndarray, geometry: ImageGeometry, smoothing_mm: float,
                   margin_mm: float | None = None) -> np.ndarray:
    """Smoothed signed distance (mm) to the mask boundary, negative inside.

    mask: boolean (k, j, i) on ``geometry``. smoothing_mm: standard deviation (mm, isotropic in
    the world, so sigma_axis = smoothing_mm / spacing_axis) of the Gaussian applied to the signed
    distance; 0 for none.

    Construction: Euclidean distance transforms with the voxel spacing give, for each inside voxel,
    the distance to the nearest outside voxel centre and vice versa; subtracting half the smallest
    spacing from both makes the field odd-symmetric about the voxel faces, so its trilinear zero
    level set passes through the faces between inside and outside voxels. After smoothing, phi is
    shifted by a constant so that the (sub-voxel) volume of {phi < 0} equals the mask volume: this
    undoes the shrinkage of convex parts that smoothing a distance field causes (about
    smoothing_mm**2 / radius). Voxels beyond the image border count as outside.

    Returns phi (k, j, i) float32, mm. Values are clamped above at ``margin_mm`` (default:
    4 * smoothing_mm + 4 voxels) because the field is only computed in the mask's bounding box
    plus that margin.
    """
    mask = checked_mask(mask, geometry)
    if not np.isfinite(smoothing_mm) or smoothing_mm < 0:
        raise InputError(f"smoothing_mm must be >= 0 (got {smoothing_mm})")
    spacing = _spacing_kji(geometry)
    if margin_mm is None:
        margin_mm = 4.0 * smoothing_mm + 4.0 * spacing.max()
    pad = np.ceil(margin_mm / spacing).astype(int) + 2

    # Crop to the mask's bounding box plus the margin; the crop may extend beyond the image
    # (those voxels are outside the lung).
    lo = np.array([np.flatnonzero(mask.any(axis=tuple(a for a in range(3) if a != ax))).min()
                   for ax in range(3)])
    hi = np.array([np.flatnonzero(mask.any(axis=tuple(a for a in range(3) if a != ax))).max()
                   for ax in range(3)]) + 1
    lo_c, hi_c = lo - pad, hi + pad
    shape = np.asarray(mask.shape)
    sub = np.zeros(tuple(hi_c - lo_c), dtype=bool)
    src_lo, src_hi = np.maximum(lo_c, 0), np.minimum(hi_c, shape)
    dst = tuple(slice(s - l, e - l) for s, e, l in zip(src_lo, src_hi, lo_c))
    src = tuple(slice(s, e) for s, e in zip(src_lo, src_hi))
    sub[dst] = mask[src]

    d_in = ndimage.distance_transform_edt(sub, sampling=spacing)
    d_out = ndimage.distance_transform_edt(~sub, sampling=spacing)
    half = 0.5 * spacing.min()
    phi = np.where(sub, half - d_in, d_out - half)
    del d_in, d_out
    if smoothing_mm > 0:
        phi = ndimage.gaussian_filter(phi, sigma=smoothing_mm / spacing, mode="nearest", truncate=3.0)

    target = float(np.count_nonzero(sub)) * float(np.prod(spacing))
    level = _volume_matching_level(phi, spacing, target, band_mm=2.0 * spacing.max() + smoothing_mm)
    log.debug("level-set volume correction %.4f mm (smoothing %.3g mm)", level, smoothing_mm)
    phi = np.minimum(phi - level, margin_mm)

    out = np.full(mask.shape, margin_mm, dtype=np.float32)
    out[src] = phi[dst]
    return out


#: The distance step's signed distances are clamped to +-this (mm): deeper than this the depth
#: carries no shape the fit could match, and the EI scan's far field none either.
DISTANCE_CLAMP_MM = 40.0


def signed_distance_image(mask: np.ndarray, geometry: ImageGeometry, scale: float = 1.0,
                          clamp_mm: float = DISTANCE_CLAMP_MM) -> np.ndarray:
    """The image of the distance step (``--fine distance``): the unsmoothed signed distance (mm,
    negative inside; ``lung_level_set``) of a mask (k, j, i) on ``geometry``, clamped to +-clamp_mm
    and divided by ``scale`` (the EI lung's: the cube root of its volume over the EE lung's, so
    that a uniformly expanded lung matches depth for depth). Where the mask touches a face of its
    grid (cut by the field of view) it is continued beyond it by its border slice, so the depth
    there is measured to the lung's surface, not to the scan's edge. Returns float32 (k, j, i), mm."""
    if not (np.isfinite(scale) and scale > 0):
        raise InputError(f"the distance image's scale must be positive (got {scale})")
    # a lung cut by a face of the grid goes on beyond it: the border slices are repeated outward by
    # the clamp, so the cut face, the scan's edge, is not taken for the lung's surface
    pad = np.ceil(clamp_mm / _spacing_kji(geometry)).astype(int) + 1
    padded = np.pad(checked_mask(mask, geometry), [(n, n) for n in pad], mode="edge")
    grid = ImageGeometry(tuple(int(n) for n in padded.shape[::-1]), geometry.spacing,
                         tuple(geometry.index_to_lps(-pad[::-1][None].astype(float))[0]), geometry.direction)
    phi = lung_level_set(padded, grid, 0.0, margin_mm=clamp_mm)
    phi = phi[pad[0]:pad[0] + mask.shape[0], pad[1]:pad[1] + mask.shape[1], pad[2]:pad[2] + mask.shape[2]]
    return (np.clip(phi, -clamp_mm, clamp_mm) / scale).astype(np.float32)
