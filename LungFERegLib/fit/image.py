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
the jumps of the displacement gradient across interior faces (fem.gradient_jump_matrix, a
discrete H2 seminorm that is blind to affine motion), and the point-to-plane surface mismatch of the
other fine steps. s is the intensity spread of the EE lung, V the lung volume, h the mesh size.

Why the smoothness term: a 1 mm mesh has more nodes than the CT has voxels of information about
them (62 k tets in 26 k lung voxels on the phantom), so the image term alone leaves element-scale
noise in the gradient, which is all that J and the strain see. The elastic energy penalises that
noise no more than it penalises the smooth strain the lung really undergoes, the jump penalty does
(measured on five phantoms: RMS(J) 0.118 -> 0.042, r(eps_zz) 0.87 -> 0.99; fine_methods.md).

Gauss–Newton on u: each iteration linearises I_EI at the current positions (image gradient in world
LPS axes), keeps J_v and the surface correspondences fixed, and solves one sparse SPD system
(G'G + alpha K + gamma P + beta S) du = -g with the hilum nodes fixed (or, ``hilum_translation``,
moved by a translation per lung fitted with du: ``_Bordered``; or, ``release_hilum``, the pipeline's
default, no node held: then only G'G and the surface springs S pin the rigid motions that K and P
leave free, which a CT's vessels and airways do), by the same solvers as the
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
from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp

from ..fem import (
    element_gradient_operators,
    gradient_jump_matrix,
    make_solver,
    node_dofs,
)
from ..io import InputError
from ..mesh import TetMesh, node_components, tet_signed_volumes
from ..progress import Progress
from ..resample import locate_inside
from .coarse import added_shifts
from .hyperelastic import admissible_start
from .image_mismatch import (
    ImageMismatch,
    _lung_depth,
    _smoothing_pad,
    crop_box,
    cropped,
    interpolation_matrix,
    warn_about_calibration,
)
from .problem import FitProblem, FitResult, ImagePair, inverted_elements
from .terms import extra_low_rank, surface_plane_rms, surface_spring_system

log = logging.getLogger(__name__)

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


class _ProjectedSolver:
    """Solves the Gauss–Newton system restricted to du = B dv (B: ``trilinear_basis``)."""

    def __init__(self, reduced, basis: sp.csr_matrix) -> None:
        self.reduced, self.basis = reduced, basis

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        return self.basis @ self.reduced.solve(self.basis.T @ rhs)


@dataclass(frozen=True)
class ImageOptions:
    """The image step's choices.

    levels_mm: Gaussian widths of the smoothing levels, coarse to fine; iterations_per_level: one
    count for every level, or one per level. (5, 4): on five phantoms (seeds 0-2, oblique and RAS
    grids) a fifth iteration at the finest level changed the intensity RMS by less than 0.1 HU and
    left RMS(J) equal or up to 0.0012 worse, so it is not run.
    alpha, smoothness (gamma), beta: weights of the elastic, gradient-jump and surface terms
    relative to the image term, chosen on the seed-0 phantom (gamma 30 beat 0, 1, 3, 10, 100; alpha
    0.3 beat 1, and 0.1 was only 0.002 better in RMS(J) while leaning less on the physics); the
    other phantoms are the held-out check in benchmarks/fine_methods.py.
    boundary_margin_mm: voxels closer than this to the lung boundary are left out of the image
    term: mapped slightly off the EI lung they would compare parenchyma with chest wall; the
    surface term holds the boundary. boundary_margin_voxels: and closer than this many of the
    coarsest voxel spacing of the two CTs (``boundary_margin``): within about a slice of the
    wall a CT voxel mixes lung with chest wall, which the mass-preserving term would scale by 1 / J
    as if it were lung, so the fit under-expands the outer lung to dilute it. On the real-CT pairs
    (2 mm slices, so 3 mm instead of 1.5) this removed most of the J bias of the outer 15 mm
    (`rib-cage`: mean J error -0.0087 -> -0.0018, RMS(J) 0.0129 -> 0.0094); 5 mm lost too much
    of the wall. Phantoms on 0.6 mm voxels keep 1.5 mm.
    max_voxels: above this many lung voxels the image term uses a fixed-seed random sample of them
    (as registration packages sample a percentage), so a clinical CT with millions of lung voxels
    costs no more memory and time per iteration than this many.
    motion_margin_mm: the EI CT is cropped to where the voxels map after the previous fit plus this
    margin; the crop changes no value the fit reads as long as no voxel moves further.
    fit_offset: fit the EI CT's global HU offset d with u (one more unknown in each Gauss-Newton
    step, its row and column of the frozen matrix eliminated by their Schur complement: one more
    solve per level; reported as ``ei_offset_HU``). Off by default here (the distance step's
    signed distances have no calibration); ``pipeline.RegistrationOptions.fit_hu_offset`` turns it
    on for the image step by default: on five calibrated phantoms it finds +0.8 to +1.7 HU and costs
    0.0003-0.0025 of RMS(J), on three calibrated real-CT pairs it finds under 1 HU and changes
    nothing measurable; an EI CT 30 HU brighter gives RMS(J) 0.118 without it and 0.044 with it
    (seed 0), the real pair 40 HU off 0.044 and 0.017. Either way
    ``ei_offset_suggested_HU`` reports the offset the fit would take at the end
    (``ImageMismatch.best_shift``), and without the fit a warning suggests it beyond ``OFFSET_WARNING_HU``.
    coarse_grid: control-point spacing, in mesh sizes, of the unknowns of every level but the last
    (see the module docstring); None: the nodal displacements at every level.
    hilum_translation: the hilum (fixed) nodes of each lung move by a translation fitted with u
    (three more unknowns per lung, eliminated like the offset: ``_Bordered``), for scans whose
    carina moves between the phases (not in one scanner frame, or a patient who moved); reported
    as ``hilum_translation_mm`` ({lung: [x, y, z]}), and with the previous fit's shift as
    ``hilum_shift_mm``. Off: the hilum keeps the previous fit's position. ``--hilum translate``.
    release_hilum: no node is held: the hilum nodes move with the CTs like the rest of the lung
    (the image and surface terms fix the rigid motions the elastic and smoothness terms leave
    free); reported as ``hilum_motion_mm`` (mean, max of how far they left the previous fit's
    position) and ``hilum_shift_mm`` (each lung's mean hilum displacement). ``--hilum deform``.
    It wins over the translation wherever the lung turns or stretches about its hilum (README,
    *A real clinical CT*). With both set, release_hilum wins.
    mass_preserving: the EI intensity scales by 1 / J (CT densities); False for images that are no
    densities (the distance step's signed distances), which are compared as they are."""

    levels_mm: tuple[float, ...] = (1.5, 0.5)
    iterations_per_level: int | tuple[int, ...] = (5, 4)
    alpha: float = 0.3
    beta: float = 1.0
    smoothness: float = 30.0
    boundary_margin_mm: float = 1.5
    boundary_margin_voxels: float = 1.5
    max_voxels: int = 250_000
    motion_margin_mm: float = 10.0
    fit_offset: bool = False
    coarse_grid: float | None = 3.0
    hilum_translation: bool = False
    release_hilum: bool = False
    mass_preserving: bool = True
    match_resolution: bool = True

    def counts(self) -> tuple[int, ...]:
        """The iterations of each level; ValueError for a count per level that does not match or a
        coarse grid that is not a positive number of mesh sizes."""
        counts = ((self.iterations_per_level,) * len(self.levels_mm) if isinstance(self.iterations_per_level, int)
                  else tuple(self.iterations_per_level))
        if len(counts) != len(self.levels_mm):
            raise ValueError(f"{len(counts)} iteration counts for {len(self.levels_mm)} smoothing levels "
                             f"{self.levels_mm}")
        if self.coarse_grid is not None and not self.coarse_grid > 0:
            raise ValueError(f"coarse_grid must be a positive number of mesh sizes or None (got {self.coarse_grid})")
        return counts


@dataclass(frozen=True)
class _LungVoxels:
    """The EE CT voxels of the image term: flat indices (v,) into the EE CT grid, their tets (v,)
    and barycentric weights (v, 4); n_lung_voxels: how many there were before sampling."""

    flat: np.ndarray
    tet_of_voxel: np.ndarray
    weights: np.ndarray
    n_lung_voxels: int


def boundary_margin(images: ImagePair, options: ImageOptions) -> float:
    """The image term's margin (mm) from the EE lung boundary: ``boundary_margin_mm``, or
    ``boundary_margin_voxels`` times the largest voxel spacing of the two CTs when that is wider."""
    coarsest = max(max(images.ee_geometry.spacing), max(images.ei_geometry.spacing))
    return max(options.boundary_margin_mm, options.boundary_margin_voxels * coarsest)


def _lung_voxels(mesh: TetMesh, images: ImagePair, options: ImageOptions) -> _LungVoxels:
    """The EE CT voxels inside the mesh deeper than the boundary margin in the EE lung mask, a
    fixed-seed random sample of ``max_voxels`` of them when there are more."""
    located = images.ee_voxels_in_mesh
    flat, tet_of_voxel, weights = locate_inside(mesh, images.ee_geometry) if located is None else located
    if flat.size and (tet_of_voxel.max() >= mesh.n_tets or flat.max() >= np.prod(images.ee_geometry.array_shape)):
        raise ValueError("ImagePair.ee_voxels_in_mesh was located on another mesh or grid than this problem's")
    depth = _lung_depth(images.ee_lung, images.ee_lung_geometry, flat, images.ee_geometry)
    keep = depth > boundary_margin(images, options)
    flat, tet_of_voxel, weights = flat[keep], tet_of_voxel[keep], weights[keep]
    n_lung_voxels = int(flat.size)
    if flat.size > options.max_voxels:
        chosen = np.sort(np.random.default_rng(0).choice(flat.size, size=options.max_voxels, replace=False))
        flat, tet_of_voxel, weights = flat[chosen], tet_of_voxel[chosen], weights[chosen]
    if flat.size < 100:
        raise InputError(f"only {flat.size} EE CT voxels fall inside the EE lung mesh: check that --ct covers "
                         "the EE lung and is on the same patient frame as the masks")
    return _LungVoxels(flat, tet_of_voxel, weights, n_lung_voxels)


def _cropped_images(images: ImagePair, kji: np.ndarray, voxels: np.ndarray, start: np.ndarray,
                    shape_functions: sp.csr_matrix, options: ImageOptions):
    """Both CTs cropped to what the fit reads: the lung voxels (EE, at integer (k, j, i) ``kji``
    (v, 3), LPS ``voxels`` (v, 3)) and where the start displacement (n, 3) mm maps them (EI), with
    room for the widest smoothing and ``motion_margin_mm``. Returns (ee_ct, ee_geometry, ei_ct,
    ei_geometry, kji in the EE crop). InputError when under half the voxels map into the EI CT."""
    widest = max(options.levels_mm)
    lo, hi = crop_box(kji, images.ee_ct.shape, _smoothing_pad(images.ee_geometry, widest))
    ee_ct, ee_geometry = cropped(np.asarray(images.ee_ct), images.ee_geometry, lo, hi)
    ei_ct, ei_geometry = images.ei_ct, images.ei_geometry
    mapped = ei_geometry.lps_to_index(voxels + shape_functions @ start)[:, ::-1]
    inside_ei = np.all((mapped > -0.5) & (mapped < np.asarray(ei_ct.shape) - 0.5), axis=1).mean()
    if inside_ei < 0.5:
        raise InputError(f"only {100 * inside_ei:.0f} % of the EE lung voxels map into the EI CT after the "
                         "coarse fit: check that --ct-ei covers the EI lung and is on the same patient frame "
                         "as the masks")
    ei_lo, ei_hi = crop_box(mapped, ei_ct.shape, _smoothing_pad(ei_geometry, widest, options.motion_margin_mm))
    ei_ct, ei_geometry = cropped(np.asarray(ei_ct), ei_geometry, ei_lo, ei_hi)
    return ee_ct, ee_geometry, ei_ct, ei_geometry, kji - lo


@dataclass(frozen=True)
class _Regularisers:
    """The image step's terms besides the image: alpha / (E V) (u - u_c)' K (u - u_c) / 2 (the
    elastic energy of the departure from the previous state u_c), u' P u / 2 (gradient jumps,
    gamma included), beta / h^2 times the surface springs' quadratic, and the problem's further
    terms times ``term_scale`` (energy weights mN/mm to this objective's units)."""

    stiffness: sp.spmatrix
    start: np.ndarray
    elastic_weight: float
    jumps: sp.spmatrix
    surface_weight: float
    terms: tuple
    term_scale: float

    def objective(self, image_energy: float, u: np.ndarray, springs: tuple) -> float:
        d = u.ravel() - self.start
        spring_matrix, spring_rhs = springs
        x = u.ravel()
        surface = 0.5 * x @ (spring_matrix @ x) - spring_rhs @ x
        value = (image_energy + 0.5 * self.elastic_weight * d @ (self.stiffness @ d) + 0.5 * x @ (self.jumps @ x)
                 + self.surface_weight * surface)
        return value + self.term_scale * sum(term.energy(u) for term in self.terms) if self.terms else value

    def rhs(self, image_rhs: np.ndarray, u: np.ndarray, springs: tuple) -> np.ndarray:
        """Minus the objective's gradient (3n,), given minus the image term's."""
        spring_matrix, spring_rhs = springs
        rhs = (image_rhs - self.elastic_weight * (self.stiffness @ (u.ravel() - self.start)) - self.jumps @ u.ravel()
               + self.surface_weight * (spring_rhs - spring_matrix @ u.ravel()))
        return rhs - self.term_scale * sum(term.gradient(u) for term in self.terms) if self.terms else rhs

    def matrix(self, image_matrix: sp.spmatrix, springs: tuple) -> sp.csr_matrix:
        """The Gauss-Newton matrix (3n, 3n), given the image term's, without the further terms'
        part (``low_rank``)."""
        return (image_matrix + self.elastic_weight * self.stiffness + self.jumps
                + self.surface_weight * springs[0]).tocsr()

    @property
    def low_rank(self):
        """The further terms' part of the Gauss-Newton matrix (``fem.LowRank``), or None."""
        return extra_low_rank(self.terms, self.term_scale)


def _level_solver(system: sp.csr_matrix, basis: sp.csr_matrix | None, controls: np.ndarray | None,
                  nodal_solver, fixed_dofs: np.ndarray, method: str, points: np.ndarray, low_rank=None):
    """The solver of one level's frozen Gauss-Newton matrix (3n, 3n) plus low_rank (the further
    terms', ``fem.LowRank`` or None): projected onto the control points du = B dv (always a direct
    factor), or on the nodes, reusing the last nodal level's factor (same sparsity: PARDISO keeps
    its symbolic analysis). Returns (level solver, nodal solver)."""
    if basis is not None:  # the level's unknowns: control points
        projected = (basis.T @ system @ basis).tocsr()
        # control-point combinations that move no node (sparsely filled boundary cells) are singular
        # directions: a ridge of 1e-9 of the mean diagonal pins them at 0. That leaves the matrix too
        # ill-conditioned for AMG-CG (hundreds of iterations), and it has 1/20 of the unknowns: always
        # a direct factor.
        projected = projected + sp.identity(projected.shape[0]) * (1e-9 * projected.diagonal().mean())
        reduced = make_solver(projected.tocsr(), np.zeros(0, dtype=int), method="direct", points=controls,
                              low_rank=None if low_rank is None else low_rank.projected(basis))
        return _ProjectedSolver(reduced, basis), nodal_solver
    if nodal_solver is None:
        nodal_solver = make_solver(system, fixed_dofs, method=method, points=points, single_precision=True,
                                   low_rank=low_rank)
    else:
        nodal_solver.refactor(system)
    return nodal_solver, nodal_solver


def hilum_translations(mesh: TetMesh, fixed_nodes: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    """T (3n, 3L) on interleaved dofs: the displacement of the fixed (hilum) nodes when the hilum of
    each of the L lungs that has fixed nodes moves by a translation t_l (LPS mm, columns 3l..3l+2),
    and those lungs' component labels (L,) (``mesh.node_components``)."""
    fixed = np.asarray(fixed_nodes, dtype=np.intp)
    lung = node_components(mesh.n_nodes, mesh.tets)[1][fixed]
    labels = np.unique(lung)
    column = np.searchsorted(labels, lung)
    rows = (3 * fixed[:, None] + np.arange(3)).ravel()
    columns = (3 * column[:, None] + np.arange(3)).ravel()
    return sp.csr_matrix((np.ones(rows.size), (rows, columns)), shape=(3 * mesh.n_nodes, 3 * len(labels))), labels


def hilum_means(translations: sp.csr_matrix, lungs: np.ndarray, u: np.ndarray) -> dict[str, np.ndarray]:
    """{"lung<label>": (3,)}: the mean of u (n, 3) LPS mm over each lung's hilum nodes, from the
    ``hilum_translations`` T (3n, 3L) and labels (L,) of those nodes."""
    means = (translations.T @ u.ravel() / translations.sum(axis=0).A1).reshape(-1, 3)
    return {f"lung{label}": mean for label, mean in zip(lungs, means)}


@dataclass(frozen=True)
class _Bordered:
    """The Gauss-Newton system of the level's unknowns du (the level solver's: nodes or control
    points, hilum held) bordered by m further unknowns z (the hilum translations t, the HU offset):

        [[H, F], [F', D]] [du; z] = [r; r_z]   by its Schur complement C = D - F' X, X = S F,

    with S the level solver (H restricted to the level's unknowns) and F (3n, m) the coupling
    columns; m more solves per level. ``translations`` T (3n, 3L) or None: z starts with t, and the
    returned du includes T t on the hilum nodes."""

    solver: object
    coupling: np.ndarray
    coupled: np.ndarray
    schur: np.ndarray
    translations: sp.csr_matrix | None

    @staticmethod
    def of(solver, system: sp.spmatrix, low_rank, translations: sp.csr_matrix | None,
           offset_column: np.ndarray | None, offset_diagonal: float) -> _Bordered | None:
        """The border of a level's frozen matrix system (3n, 3n) plus low_rank (``fem.LowRank`` or
        None): the translations T (3n, 3L) and/or the offset's column c (3n,) and diagonal e."""
        columns, corner = [], None
        if translations is not None and translations.shape[1]:
            T = translations.toarray()
            HT = system @ T + (0.0 if low_rank is None else low_rank.times(T))
            columns.append(HT)
            corner = T.T @ HT
        else:
            translations = None
        if offset_column is not None:
            columns.append(offset_column[:, None])
        if not columns:
            return None
        coupling = np.hstack(columns)
        D = np.zeros((coupling.shape[1], coupling.shape[1]))
        if translations is not None:
            m = translations.shape[1]
            D[:m, :m] = corner
            if offset_column is not None:
                D[:m, m] = D[m, :m] = translations.T @ offset_column
        if offset_column is not None:
            D[-1, -1] = offset_diagonal
        coupled = solver.solve(coupling)
        return _Bordered(solver, coupling, coupled, D - coupling.T @ coupled, translations)

    def solve(self, rhs: np.ndarray, border_rhs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(du (3n,), z (m,)) for the right-hand sides rhs (3n,) of u (all dofs: the hilum's rows
        give the translations' own) and border_rhs (the offset's, if fitted)."""
        y = self.solver.solve(rhs)
        own = np.concatenate([([] if self.translations is None else self.translations.T @ rhs), border_rhs])
        z = np.linalg.solve(self.schur, own - self.coupling.T @ y)
        du = y - self.coupled @ z
        if self.translations is not None:
            du = du + self.translations @ z[:self.translations.shape[1]]
        return du, z


def _gauss_newton_level(mismatch: ImageMismatch, regularisers: _Regularisers, problem: FitProblem,
                        u: np.ndarray, offset: float, count: int, basis, controls, nodal_solver,
                        fit_offset: bool, report, translations: sp.csr_matrix | None,
                        fixed_nodes: np.ndarray) -> tuple:
    """``count`` modified Gauss-Newton iterations of one level from u (n, 3) mm and the EI CT's
    HU offset: the matrix (and the border of the offset and hilum translations T (3n, 3L), if
    fitted: ``_Bordered``) frozen at the first iteration, a backtracking line search that lowers
    the objective and inverts nothing. report(rms HU) is called after each iteration. Returns (u,
    offset, the last accepted ImageState, nodal solver)."""
    mesh, surf, target = problem.mesh, problem.surface, problem.target
    tree = target.tree
    fixed_dofs = node_dofs(fixed_nodes)
    state = mismatch.state(u, offset)
    border = None
    for iteration in range(count):
        robust = mismatch.robust_weights(state)
        g_matrix = mismatch.jacobian(state)
        springs = surface_spring_system(u, surf, target, tree, mesh.n_nodes)
        weighted = g_matrix.multiply(robust[:, None]).tocsr()
        rhs = regularisers.rhs(-(weighted.T @ state.residual), u, springs)
        if iteration == 0:  # one factorisation per level; later iterations reuse it (modified GN)
            system, low_rank = regularisers.matrix(g_matrix.T @ weighted, springs), regularisers.low_rank
            level_solver, nodal_solver = _level_solver(system, basis, controls, nodal_solver, fixed_dofs,
                                                       problem.solver.method, mesh.points, low_rank)
            # the offset's row and column of the Gauss-Newton matrix (d r / d offset = J per voxel), frozen likewise
            border = _Bordered.of(level_solver, system, low_rank, translations,
                                  weighted.T @ state.volume_ratio if fit_offset else None,
                                  float(np.sum(robust * state.volume_ratio**2)) if fit_offset else 0.0)
        shift = 0.0
        if border is None:
            du = level_solver.solve(rhs)
        else:
            offset_rhs = [-float(np.sum(robust * state.volume_ratio * state.residual))] if fit_offset else []
            du, z = border.solve(rhs, np.asarray(offset_rhs))
            shift = float(z[-1]) if fit_offset else 0.0
        du = du.reshape(-1, 3)
        current = regularisers.objective(mismatch.energy(state), u, springs)
        image_rms = float(np.sqrt(np.mean(state.residual**2)))
        for _ in range(8):  # backtracking: decrease the objective, invert nothing
            if inverted_elements(mesh, u + du) == 0:
                trial = mismatch.state(u + du, offset + shift)  # kept for the next iteration when accepted
                if regularisers.objective(mismatch.energy(trial), u + du, springs) < current:
                    u, offset, state = u + du, offset + shift, trial
                    break
            du *= 0.5
            shift *= 0.5
        report(image_rms)
    return u, offset, state, nodal_solver


def fine_image(problem: FitProblem, previous: FitResult, options: ImageOptions = ImageOptions(),
               progress: Progress = None) -> FitResult:
    """Gauss-Newton image registration of the EE mesh regularised by its FE stiffness (see the
    module docstring), with Huber-weighted intensity residuals and a backtracking line search on
    the total objective, from ``previous`` (the coarse fit). ``problem.images``: the EE CT on the
    reference grid, the EI CT on its own, and the EE lung mask on the meshing grid (sampled at the
    CT voxels) choosing the voxels of the image term. Both CTs are cropped to the part the fit reads
    (the lung voxels, and their mapped positions plus ``motion_margin_mm``) before smoothing, so a
    clinical CT costs what its lung costs. The problem's further terms join the objective, their
    energy weights scaled as the surface springs are here (beta / h^2 per unit area share against
    E / h per unit area elsewhere). A previous fit that inverts elements is first relaxed around
    the fold (``hyperelastic.admissible_start``; ``info["start_scale"]``, ``info["start_radius_mm"]``),
    since no step from it could invert nothing. Returns a FitResult: the fitted u (n, 3) LPS mm, and
    in ``info`` the HU offset, the levels' iterations and the intensity mismatch."""
    counts = options.counts()  # bad options fail before any work
    if problem.images is None:
        raise InputError("the image fine step needs both CT images: give --ct EE_CT and --ct-ei EI_CT")
    mesh, surf, target, images = problem.mesh, problem.surface, problem.target, problem.images
    # a previous fit that folds elements (the linear coarse fit can, on fine surfaces) admits no step
    # that inverts nothing: start from it relaxed around the fold, as the hyperelastic step does
    start, start_scale, start_radius = admissible_start(mesh, problem.regions, previous.displacement)
    if start_scale < 1.0:
        previous = replace(previous, displacement=start)
    grid_mm = None if options.coarse_grid is None else options.coarse_grid * problem.mesh_size_mm
    bases = (grid_mm,) * (len(options.levels_mm) - 1) + (None,)  # the last level: the nodes themselves
    lung = _lung_voxels(mesh, images, options)
    n = mesh.n_nodes
    shape_functions = interpolation_matrix(n, mesh.tets, lung.tet_of_voxel, lung.weights)
    k, j, i = np.unravel_index(lung.flat, images.ee_geometry.array_shape)
    voxels = images.ee_geometry.index_to_lps(np.stack([i, j, k], axis=1))
    ee_ct, ee_geometry, ei_ct, ei_geometry, kji = _cropped_images(
        images, np.stack([k, j, i], axis=1), voxels, previous.displacement, shape_functions, options)
    volume = float(tet_signed_volumes(mesh.points, mesh.tets).sum())
    surface_weight = options.beta / problem.mesh_size_mm**2
    jumps = (options.smoothness * gradient_jump_matrix(mesh) if options.smoothness > 0
             else sp.csr_matrix((3 * n, 3 * n)))
    springs_per_area = problem.mean_modulus_kpa / problem.mesh_size_mm
    regularisers = _Regularisers(problem.stiffness, previous.displacement.ravel(),
                                 options.alpha / (problem.mean_modulus_kpa * volume), jumps, surface_weight,
                                 problem.terms, surface_weight / (springs_per_area * surf.matchable_area_mm2))
    gradients = element_gradient_operators(mesh)
    tree = target.tree
    u = previous.displacement.copy()
    history = [surface_plane_rms(u, surf, target, tree)]  # per level; the intensity RMS is in info
    image_rms: list[float] = []
    total = sum(counts)
    nodal_solver, offset, level_unknowns = None, 0.0, []
    fixed = np.zeros(0, dtype=np.intp) if options.release_hilum else problem.regions.fixed_nodes
    translations, lungs = (hilum_translations(mesh, fixed) if options.hilum_translation and not options.release_hilum
                           else (None, None))
    fixed_free = 3 * n - len(node_dofs(fixed))
    for sigma, count, spacing in zip(options.levels_mm, counts, bases):
        basis, controls = ((None, None) if spacing is None
                           else trilinear_basis(mesh.points, spacing, fixed))
        level_unknowns.append(fixed_free if basis is None else basis.shape[1])
        mismatch = ImageMismatch.at_level(sigma, ee_ct, ee_geometry, ei_ct, ei_geometry, tuple(kji.T), mesh=mesh,
                                          shape_gradients=gradients, voxels=voxels, tet_of_voxel=lung.tet_of_voxel,
                                          weights=lung.weights, shape_functions=shape_functions,
                                          view=images.ei_geometry, mass_preserving=options.mass_preserving,
                                          match_resolution=options.match_resolution)

        def report(rms_hu: float, sigma: float = sigma) -> None:
            image_rms.append(rms_hu)
            if progress is not None:
                progress(len(image_rms) / total, f"image level {sigma:g} mm: intensity rms {rms_hu:.1f} HU")

        u, offset, state, nodal_solver = _gauss_newton_level(mismatch, regularisers, problem, u, offset, count, basis,
                                                             controls, nodal_solver, options.fit_offset, report,
                                                             translations, fixed)
        history.append(surface_plane_rms(u, surf, target, tree))
    info = {"levels_mm": list(options.levels_mm), "iterations_per_level": list(counts), "alpha": options.alpha,
            "beta": options.beta, "boundary_margin_mm": boundary_margin(images, options),
            "image_rms_HU": image_rms, "coarse_grid_mm": grid_mm,
            "level_unknowns": level_unknowns, "n_voxels": int(lung.flat.size), "n_lung_voxels": lung.n_lung_voxels,
            "ee_ct_crop_size": list(ee_geometry.size), "ei_ct_crop_size": list(ei_geometry.size),
            "ei_offset_HU": offset if options.fit_offset else None,
            "ei_offset_suggested_HU": offset + mismatch.best_shift(state), "start_scale": start_scale,
            "start_radius_mm": start_radius, "hilum_released": bool(options.release_hilum)}
    if options.release_hilum:  # how far the released hilum left its previous position, and where it went
        hilum = problem.regions.fixed_nodes
        moved = np.linalg.norm(u[hilum] - previous.displacement[hilum], axis=1)
        info["hilum_motion_mm"] = {"mean": float(moved.mean()), "max": float(moved.max())}
        means = hilum_means(*hilum_translations(mesh, hilum), u)
        info["hilum_shift_mm"] = {lung: mean.tolist() for lung, mean in means.items()}
    if translations is not None:  # each lung's hilum translation (LPS mm): this step's, and with the previous fit's
        moved = hilum_means(translations, lungs, u - previous.displacement)
        info["hilum_translation_mm"] = {lung: t.tolist() for lung, t in moved.items()}
        info["hilum_shift_mm"] = added_shifts(previous.info.get("hilum_shift_mm"), moved)
    if options.mass_preserving:  # an offset between signed distances is no calibration
        warn_about_calibration(info["ei_offset_suggested_HU"], options.fit_offset)
    return FitResult(u, {}, total, surface_plane_rms(u, surf, target, tree), history, info)
