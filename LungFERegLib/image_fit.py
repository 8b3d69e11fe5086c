"""Image-informed fine step: the CT intensities inside the lung, regularised by the FE model.

Surfaces say where the lung boundary goes, not how the tissue slides along it or moves inside.
The EE and EI CT images carry that information (vessels, airways). This step finds nodal
displacements u (n, 3) of the EE mesh that minimise

    D(u) = 1/N sum_v [ J_v (I_EI(X_v + u(X_v)) + d + 1000) - (I_EE(X_v) + 1000) ]^2 / s^2  (image)
         + alpha / (E V) (u - u_c)' K (u - u_c)                                           (elasticity)
         + gamma u' P u                                                                   (smoothness)
         + beta  sum_s A_s / A (n_s . (x_s - q_s))^2 / h^2                                 (surface)

over the EE lung voxels X_v: the mass-preserving sum of squared differences (an expanded voxel holds
the same tissue spread over J times the volume, so HU + 1000 scales by 1 / J; d is 0, or, with
``fit_offset``, one global HU offset of the EI CT fitted with u: this term reads absolute HU, so a
calibration difference between the scans would otherwise pass for volume change), the elastic energy
of the departure from the coarse FE solution u_c (the physics as regulariser, in units of strain^2),
the jumps of the displacement gradient across interior faces (mechanics.gradient_jump_matrix, a
discrete H2 seminorm that is blind to affine motion), and the point-to-plane surface mismatch of the
other fine steps. s is the intensity spread of the EE lung, V the lung volume, h the mesh size.

Why the smoothness term: a 1 mm mesh has more nodes than the CT has voxels of information about
them (62 k tets in 26 k lung voxels on the phantom), so the image term alone leaves element-scale
noise in the gradient, which is all that J and the strain see. The elastic energy penalises that
noise no more than it penalises the smooth strain the lung really undergoes, the jump penalty does
(measured on five phantoms: RMS(J) 0.118 -> 0.042, r(eps_zz) 0.87 -> 0.99; fine_methods.md).

Gauss–Newton on u: each iteration linearises I_EI at the current positions (image gradient in world
LPS axes), keeps J_v and the surface correspondences fixed, and solves one sparse SPD system
(G'G + alpha K + gamma P + beta S) du = -g with the hilum nodes fixed, by the same solvers as the
mechanics: one factor per smoothing level (PARDISO's Cholesky, or a float32 SuperLU factor refined
in float64), reused by the later iterations of that level, which only rebuild the right-hand side;
successive nodal levels keep the matrix's sparsity, so PARDISO analyses it once.
Multi-resolution: the images are smoothed with Gaussians of decreasing width (mm), and every level
but the last solves for the displacements of control points on a regular grid 3 mesh sizes apart
(du = B dv, B trilinear: ``trilinear_basis``; the Gauss–Newton matrix becomes B'HB, about 1/20 of
the unknowns), as image registration refines a control-point grid. The blurred images of the
first level carry no detail a finer grid would resolve; the last level has every node. On five
phantoms this left r(eps_zz) and RMS(J) within 0.0001 and 0.001 of nodal unknowns at both levels
and cut the step by 1-2 s (one full factorisation fewer; fine_methods.md).
"""

from __future__ import annotations

import logging
from typing import Callable

import numpy as np
import scipy.sparse as sp
from scipy import ndimage

from . import mechanics
from .fitting import (FitResult, SurfaceNodes, TargetSurface, inverted_elements, surface_plane_rms,
                      surface_spring_system)
from .geometry import ImageGeometry
from .io import InputError
from .mesh import TetMesh, tet_signed_volumes
from .resample import locate_inside

log = logging.getLogger(__name__)
Progress = Callable[[float, str], None]
AIR_HU = -1000.0
#: Beyond this HU offset between the CTs, which mass preservation would read as volume change, the
#: step warns and suggests fitting it (a fitted offset beyond OFFSET_FIT_WARNING_HU also warns).
OFFSET_WARNING_HU = 10.0
OFFSET_FIT_WARNING_HU = 50.0


def smoothed(image: np.ndarray, geometry: ImageGeometry, sigma_mm: float) -> np.ndarray:
    """Gaussian smoothing of an image (k, j, i) with a width in mm (anisotropic voxels respected)."""
    if sigma_mm <= 0:
        return np.asarray(image, dtype=float)
    sigma_voxels = sigma_mm / np.asarray(geometry.spacing, dtype=float)[::-1]
    return ndimage.gaussian_filter(np.asarray(image, dtype=float), sigma_voxels, mode="nearest")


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


def trilinear_basis(points_lps: np.ndarray, spacing_mm: float, fixed_nodes: np.ndarray
                    ) -> tuple[sp.csr_matrix, np.ndarray]:
    """Sparse (3n, 3c) map B from the displacements of c control points on a regular grid (world
    LPS axes, ``spacing_mm`` apart, covering the points (n, 3) LPS mm) to nodal displacements
    (interleaved dofs) by trilinear interpolation, and the control points (c, 3) LPS mm. Rows of
    ``fixed_nodes`` are zero (they do not move); control points that reach no free node are left
    out."""
    points = np.asarray(points_lps, dtype=float)
    lo = points.min(axis=0)
    shape = np.maximum(np.ceil((points.max(axis=0) - lo) / spacing_mm).astype(int) + 1, 2)
    t = (points - lo) / spacing_mm
    base = np.minimum(np.floor(t).astype(int), shape - 2)
    frac = t - base
    corners = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)])  # (8, 3)
    weight = np.prod(np.where(corners[None], frac[:, None], 1.0 - frac[:, None]), axis=2)  # (n, 8)
    columns = np.ravel_multi_index(tuple((base[:, None, :] + corners[None]).transpose(2, 0, 1)), tuple(shape))
    weight[np.asarray(fixed_nodes, dtype=np.intp)] = 0.0
    n = len(points)
    nodal = sp.csr_matrix((weight.ravel(), (np.repeat(np.arange(n), 8), columns.ravel())),
                          shape=(n, int(np.prod(shape))))
    used = np.flatnonzero(np.asarray(abs(nodal).sum(axis=0)).ravel() > 0)
    controls = lo + spacing_mm * np.stack(np.unravel_index(used, tuple(shape)), axis=1)
    return sp.kron(nodal[:, used], sp.eye(3), format="csr"), controls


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


def _best_shift(state: tuple, threshold: float) -> float:
    """The HU shift of the EI CT that the image term would take at this state, u held: the
    Huber-weighted least-squares d of r_v + J_v d (state: ``image_residual``'s tuple)."""
    residual, volume_ratio = state[0], state[4]
    w = _huber_weights(residual, threshold) * volume_ratio
    return -float(np.sum(w * residual) / max(float(np.sum(w * volume_ratio)), 1e-300))


def _warn_about_calibration(offset_hu: float, fitted: bool) -> None:
    if fitted and abs(offset_hu) > OFFSET_FIT_WARNING_HU:
        log.warning("the EI CT reads %+.0f HU against the EE CT after the density change (fitted and corrected): "
                    "check that both CTs are calibrated HU of the same patient", -offset_hu)
    elif not fitted and abs(offset_hu) > OFFSET_WARNING_HU:
        log.warning("the EI CT reads %+.0f HU against the EE CT after the density change; mass preservation "
                    "reads absolute HU, so such an offset biases J. If the scans differ in scanner or protocol, "
                    "run again with --fit-hu-offset", -offset_hu)


def _residual_jacobian(mesh: TetMesh, tet_of_voxel: np.ndarray, weights: np.ndarray, value: np.ndarray,
                       gradient: np.ndarray, deformation: np.ndarray, shape_gradients: np.ndarray) -> sp.csr_matrix:
    """d r_v / d u (v, 3n) of r_v = J_e (I(X_v + u(X_v)) + 1000) - ref_v, voxel v in tet e:
    J_e N_a(X_v) dI/dx  (the image moves under the voxel)  +  (I + 1000) J_e F_e^-T grad N_a
    (the tet's volume change scales the density), for the four nodes a of e."""
    det = mechanics.determinant(deformation)
    volume_term = np.matmul(shape_gradients, np.swapaxes(mechanics.cofactor(deformation), 1, 2))  # J F^-T grad N
    data = (det[tet_of_voxel][:, None, None] * weights[:, :, None] * gradient[:, None, :]
            + (value - AIR_HU)[:, None, None] * volume_term[tet_of_voxel])  # (v, 4, 3)
    nodes = mesh.tets[tet_of_voxel]
    rows = np.repeat(np.arange(len(tet_of_voxel)), 12)
    cols = (3 * nodes[:, :, None] + np.arange(3)).ravel()
    return sp.csr_matrix((data.ravel(), (rows, cols)), shape=(len(tet_of_voxel), 3 * mesh.n_nodes))


class _ProjectedSolver:
    """Solves the Gauss–Newton system restricted to du = B dv (B: ``trilinear_basis``)."""

    def __init__(self, reduced, basis: sp.csr_matrix) -> None:
        self.reduced, self.basis = reduced, basis

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        return self.basis @ self.reduced.solve(self.basis.T @ rhs)


def fine_image(
    stiffness: sp.spmatrix,
    mesh: TetMesh,
    fixed_nodes: np.ndarray,
    surf: SurfaceNodes,
    target: TargetSurface,
    coarse: FitResult,
    ee_ct: np.ndarray,
    ee_geometry: ImageGeometry,
    ei_ct: np.ndarray,
    ei_geometry: ImageGeometry,
    ee_lung: np.ndarray,
    youngs_modulus_kpa: float,
    mesh_size_mm: float,
    levels_mm: tuple[float, ...] = (1.5, 0.5),
    iterations_per_level: int | tuple[int, ...] = (5, 4),
    alpha: float = 0.3,
    beta: float = 1.0,
    smoothness: float = 30.0,
    boundary_margin_mm: float = 1.5,
    max_voxels: int = 250_000,
    method: str = "auto",
    progress: Progress | None = None,
    ee_lung_geometry: ImageGeometry | None = None,
    motion_margin_mm: float = 10.0,
    fit_offset: bool = False,
    coarse_grid: float | None = 3.0,
) -> FitResult:
    """Gauss–Newton image registration of the EE mesh regularised by its FE stiffness (see module
    docstring), with Huber-weighted intensity residuals and a backtracking line search on the total
    objective. ee_ct / ei_ct: HU images (k, j, i) on their own LPS grids; ee_lung: EE lung mask
    (k, j, i) on ``ee_lung_geometry`` (default ee_geometry, the EE CT's grid; another grid, e.g.
    the coarser one the masks were meshed on, is sampled at the CT voxels) choosing the voxels of
    the image term. Both CTs are cropped to the part the fit reads (the lung voxels, and their
    mapped positions plus ``motion_margin_mm``) before smoothing, so a clinical CT costs what its
    lung costs; the crop changes no value the fit reads, as long as no voxel moves more than
    ``motion_margin_mm`` beyond the coarse solution. alpha, smoothness (gamma), beta:
    weights of the elastic, gradient-jump and surface terms relative to the image term, chosen on
    the seed-0 phantom (gamma 30 beat 0, 1, 3, 10, 100; alpha 0.3 beat 1, and 0.1 was only 0.002
    better in RMS(J) while leaning less on the physics); the other phantoms are the held-out check
    in benchmarks/fine_methods.py. Voxels closer than boundary_margin_mm to
    the lung boundary are left out of the image term: mapped slightly off the EI lung they would
    compare parenchyma with chest wall; the surface term holds the boundary.
    fit_offset: fit the EI CT's global HU offset d with u (one more unknown in each Gauss–Newton
    step, its row and column of the frozen matrix eliminated by their Schur complement: one more
    solve per level; reported as ``ei_offset_HU``). Off by default, as the field trusts calibrated
    HU: on five calibrated phantoms it finds +0.8 to +1.7 HU and costs 0.0003-0.0025 of RMS(J);
    an EI CT 30 HU brighter gives RMS(J) 0.118 without it and 0.044 with it (seed 0). Either way
    ``ei_offset_suggested_HU`` reports the offset the fit would take at the end (``_best_shift``),
    and a warning suggests the option beyond ``OFFSET_WARNING_HU``.
    coarse_grid: control-point spacing, in mesh sizes, of the unknowns of every level but the
    last (see the module docstring); None: the nodal displacements at every level.
    iterations_per_level: one count for every level, or one per level. (5, 4): on five phantoms
    (seeds 0-2, oblique and RAS grids) a fifth iteration at the finest level changed the
    intensity RMS by less than 0.1 HU and left RMS(J) equal or up to 0.0012 worse, so it is not run.
    max_voxels: above this many lung voxels the image term uses a fixed-seed random sample of
    them (as registration packages sample a percentage), so a clinical CT with millions of lung
    voxels costs no more memory and time per iteration than this many.
    Returns a FitResult: the fitted u (n, 3) LPS mm, and in ``info`` the HU offset, the levels'
    iterations and the intensity mismatch."""
    counts = ((iterations_per_level,) * len(levels_mm) if isinstance(iterations_per_level, int)
              else tuple(iterations_per_level))
    if len(counts) != len(levels_mm):
        raise ValueError(f"{len(counts)} iteration counts for {len(levels_mm)} smoothing levels {levels_mm}")
    if coarse_grid is not None and not coarse_grid > 0:
        raise ValueError(f"coarse_grid must be a positive number of mesh sizes or None (got {coarse_grid})")
    grid_mm = None if coarse_grid is None else coarse_grid * mesh_size_mm
    bases = (grid_mm,) * (len(levels_mm) - 1) + (None,)  # the last level: the nodes themselves
    flat, tet_of_voxel, weights = locate_inside(mesh, ee_geometry)
    keep = _lung_depth(ee_lung, ee_lung_geometry or ee_geometry, flat, ee_geometry) > boundary_margin_mm
    flat, tet_of_voxel, weights = flat[keep], tet_of_voxel[keep], weights[keep]
    n_lung_voxels = int(flat.size)
    if flat.size > max_voxels:
        chosen = np.sort(np.random.default_rng(0).choice(flat.size, size=max_voxels, replace=False))
        flat, tet_of_voxel, weights = flat[chosen], tet_of_voxel[chosen], weights[chosen]
    if flat.size < 100:
        raise InputError(f"only {flat.size} EE CT voxels fall inside the EE lung mesh: check that --ct covers "
                         "the EE lung and is on the same patient frame as the masks")
    n = mesh.n_nodes
    shape_functions = interpolation_matrix(n, mesh.tets, tet_of_voxel, weights)
    k, j, i = np.unravel_index(flat, ee_geometry.array_shape)
    voxels = ee_geometry.index_to_lps(np.stack([i, j, k], axis=1))
    # crop both CTs to what the fit reads: the lung voxels (EE) and where they map to (EI)
    widest = max(levels_mm)
    kji = np.stack([k, j, i], axis=1)
    lo, hi = crop_box(kji, ee_ct.shape, _smoothing_pad(ee_geometry, widest))
    ee_ct, ee_geometry = cropped(np.asarray(ee_ct), ee_geometry, lo, hi)
    k, j, i = (kji - lo).T
    mapped = ei_geometry.lps_to_index(voxels + shape_functions @ coarse.displacement)[:, ::-1]
    inside_ei = np.all((mapped > -0.5) & (mapped < np.asarray(ei_ct.shape) - 0.5), axis=1).mean()
    if inside_ei < 0.5:
        raise InputError(f"only {100 * inside_ei:.0f} % of the EE lung voxels map into the EI CT after the "
                         "coarse fit: check that --ct-ei covers the EI lung and is on the same patient frame "
                         "as the masks")
    lo, hi = crop_box(mapped, ei_ct.shape, _smoothing_pad(ei_geometry, widest, motion_margin_mm))
    ei_ct, ei_geometry = cropped(np.asarray(ei_ct), ei_geometry, lo, hi)
    fixed_dofs = mechanics.node_dofs(fixed_nodes)
    volume = float(tet_signed_volumes(mesh.points, mesh.tets).sum())
    elastic_weight = alpha / (youngs_modulus_kpa * volume)
    surface_weight = beta / mesh_size_mm**2
    tree = target.tree
    gradients = mechanics.element_gradient_operators(mesh)
    jumps = smoothness * mechanics.gradient_jump_matrix(mesh) if smoothness > 0 else sp.csr_matrix((3 * n, 3 * n))
    u_c = coarse.displacement.ravel()
    u = coarse.displacement.copy()
    history = [surface_plane_rms(u, surf, target, tree)]  # per level; the intensity RMS is in info
    image_rms: list[float] = []
    total = sum(counts)
    step = 0
    solver = None
    offset = 0.0
    level_unknowns = []
    for sigma, count, spacing in zip(levels_mm, counts, bases):
        basis, controls = (None, None) if spacing is None else trilinear_basis(mesh.points, spacing, fixed_nodes)
        level_unknowns.append(3 * n - len(fixed_dofs) if basis is None else basis.shape[1])
        fixed_image = smoothed(ee_ct, ee_geometry, sigma)
        moving_image = smoothed(ei_ct, ei_geometry, sigma)
        reference = fixed_image[k, j, i] - AIR_HU  # at the voxel centres themselves: no interpolation
        spread = max(float(np.std(reference)), 1.0)
        threshold = 2.0 * spread
        moving_gradients = index_gradients(moving_image)

        def image_residual(u_now, shift):
            """(residual (v,), I_EI value + shift (v,), its LPS gradient (v, 3), F per tet (m, 3, 3),
            J per voxel (v,)) at u_now, with the EI CT shifted by ``shift`` HU."""
            positions = voxels + shape_functions @ u_now
            value, gradient = sample_with_gradient(moving_image, ei_geometry, positions, moving_gradients)
            deformation = mechanics.displacement_gradient(mesh, u_now, gradients) + np.eye(3)
            volume_ratio = mechanics.determinant(deformation)[tet_of_voxel]
            value = value + shift
            return volume_ratio * (value - AIR_HU) - reference, value, gradient, deformation, volume_ratio

        def objective(u_now, residual, springs):
            d = u_now.ravel() - u_c
            spring_matrix, spring_rhs = springs
            x = u_now.ravel()
            surface = 0.5 * x @ (spring_matrix @ x) - spring_rhs @ x
            return (np.mean(_huber(residual, threshold)) / spread**2 + 0.5 * elastic_weight * d @ (stiffness @ d)
                    + 0.5 * x @ (jumps @ x) + surface_weight * surface)

        state = image_residual(u, offset)
        for iteration in range(count):
            step += 1
            residual, value, gradient, deformation, volume_ratio = state
            image_rms.append(float(np.sqrt(np.mean(residual**2))))
            robust = _huber_weights(residual, threshold) / (spread**2 * len(residual))
            g_matrix = _residual_jacobian(mesh, tet_of_voxel, weights, value, gradient, deformation, gradients)
            springs = surface_spring_system(u, surf, target, tree, n)
            spring_matrix, spring_rhs = springs
            weighted = g_matrix.multiply(robust[:, None]).tocsr()
            rhs = (-(weighted.T @ residual) - elastic_weight * (stiffness @ (u.ravel() - u_c)) - jumps @ u.ravel()
                   + surface_weight * (spring_rhs - spring_matrix @ u.ravel()))
            if iteration == 0:  # one factorisation per level; later iterations reuse it (modified GN)
                system = (g_matrix.T @ weighted + elastic_weight * stiffness + jumps
                          + surface_weight * spring_matrix).tocsr()
                if basis is not None:  # the level's unknowns: control points
                    projected = (basis.T @ system @ basis).tocsr()
                    # control-point combinations that move no node (sparsely filled boundary cells)
                    # are singular directions: a ridge of 1e-9 of the mean diagonal pins them at 0.
                    # That leaves the matrix too ill-conditioned for AMG-CG (hundreds of
                    # iterations), and it has 1/20 of the unknowns: always a direct factor.
                    projected = projected + sp.identity(projected.shape[0]) * (1e-9 * projected.diagonal().mean())
                    reduced = mechanics.make_solver(projected.tocsr(), np.zeros(0, dtype=int), method="direct",
                                                    points=controls)
                    level_solver = _ProjectedSolver(reduced, basis)
                else:
                    if solver is None:
                        solver = mechanics.make_solver(system, fixed_dofs, method=method, points=mesh.points,
                                                       single_precision=True)
                    else:  # same sparsity as the last nodal level's: PARDISO keeps its symbolic analysis
                        solver.refactor(system)
                    level_solver = solver
                if fit_offset:  # the offset's row and column of the Gauss-Newton matrix, frozen likewise
                    coupling = weighted.T @ volume_ratio  # d r / d offset = J per voxel
                    coupled = level_solver.solve(coupling)
                    schur = float(np.sum(robust * volume_ratio**2) - coupling @ coupled)
            du = level_solver.solve(rhs)
            shift = 0.0
            if fit_offset:  # the bordered system [[H, c], [c', e]] by its Schur complement
                shift = (-float(np.sum(robust * volume_ratio * residual)) - coupling @ du) / schur
                du = du - coupled * shift
            du = du.reshape(-1, 3)
            current = objective(u, residual, springs)
            for _ in range(8):  # backtracking: decrease the objective, invert nothing
                if inverted_elements(mesh, u + du) == 0:
                    trial = image_residual(u + du, offset + shift)  # kept for the next iteration when accepted
                    if objective(u + du, trial[0], springs) < current:
                        u, offset, state = u + du, offset + shift, trial
                        break
                du *= 0.5
                shift *= 0.5
            if progress is not None:
                progress(step / total, f"image level {sigma:g} mm: intensity rms {image_rms[-1]:.1f} HU")
        history.append(surface_plane_rms(u, surf, target, tree))
    info = {"levels_mm": list(levels_mm), "iterations_per_level": list(counts), "alpha": alpha,
            "beta": beta, "image_rms_HU": image_rms, "coarse_grid_mm": grid_mm, "level_unknowns": level_unknowns,
            "n_voxels": int(flat.size), "n_lung_voxels": n_lung_voxels, "ee_ct_crop_size": list(ee_geometry.size),
            "ei_ct_crop_size": list(ei_geometry.size), "ei_offset_HU": offset if fit_offset else None,
            "ei_offset_suggested_HU": offset + _best_shift(state, threshold)}
    _warn_about_calibration(info["ei_offset_suggested_HU"], fit_offset)
    return FitResult(u, {}, step, surface_plane_rms(u, surf, target, tree), history, info)
