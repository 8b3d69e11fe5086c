"""What every fit reads, and what every fit returns.

``FitProblem`` holds the fixed geometry and data of one registration: the EE mesh and its boundary
regions, the free surface nodes, the EI target surface, the stiffness and its factor, the moduli,
the CT images when present, and further data terms (``terms.LinearResiduals``). ``FitResult`` is
one fitted state. The coarse fit and every fine step are functions
``step(problem, previous, options, progress) -> FitResult`` (``steps.FIT_STEPS``).

All positions LPS mm, (n, 3); displacements mm; loads mN on interleaved dofs (3n,); moduli kPa.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from ..fem import LinearSolver, assemble_stiffness, make_solver, node_dofs
from ..field_of_view import UNCUT, FieldOfView
from ..geometry import ImageGeometry
from ..io import InputError
from ..mesh import TetMesh, facet_normals, tet_signed_volumes
from ..regions import BoundaryRegions
from ..surfaces import vertex_normals


def _all_true(values: np.ndarray | None, count: int, name: str) -> np.ndarray:
    """values as a (count,) bool array, all True for None; ValueError for another length."""
    if values is None:
        return np.ones(count, dtype=bool)
    values = np.asarray(values, dtype=bool)
    if values.shape != (count,):
        raise ValueError(f"{name} has shape {values.shape}, expected ({count},)")
    return values


@dataclass(frozen=True)
class TargetSurface:
    """The EI surface the deformed EE boundary must reach. points (p, 3) LPS mm, unit outward
    normals (p, 3), vertex areas (p,) mm^2. matchable (p,) bool: the vertices of the real lung
    surface, False on the cap that closes an EI lung cut by its grid (default: all); view: the EI
    lung's ``FieldOfView`` (EE nodes that move out of it are not pulled). ``field_of_view.forward_kept``
    and ``backward_kept`` say which correspondences count."""

    points: np.ndarray
    normals: np.ndarray
    areas: np.ndarray
    matchable: np.ndarray | None = None
    view: FieldOfView = UNCUT

    def __post_init__(self) -> None:
        object.__setattr__(self, "matchable", _all_true(self.matchable, len(self.points), "target matchable"))

    @property
    def tree(self) -> cKDTree:
        return cKDTree(self.points)

    @property
    def matchable_area_mm2(self) -> float:
        """The area of the real (matchable) EI surface, mm^2."""
        return float(self.areas[self.matchable].sum())


def vertex_areas(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """One third of the area of every triangle around each vertex, (p,) mm^2."""
    _, areas = facet_normals(points, triangles)
    return np.bincount(triangles.ravel(), np.repeat(areas / 3.0, 3), minlength=len(points))


def subdivide(points: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One level of midpoint subdivision: every triangle (t, 3) becomes four, same orientation."""
    edges = np.sort(triangles[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    unique, inverse = np.unique(edges, axis=0, return_inverse=True)
    mid = len(points) + inverse.reshape(-1, 3)  # midpoints of edges 01, 12, 20
    a, b, c = triangles.T
    ab, bc, ca = mid.T
    new_triangles = np.concatenate([np.stack(t, axis=1) for t in
                                    ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
    return np.vstack([points, points[unique].mean(axis=1)]), new_triangles


def target_surface(points: np.ndarray, triangles: np.ndarray, max_edge_mm: float | None = None,
                   view: FieldOfView = UNCUT) -> TargetSurface:
    """The target of the fit from a closed, outward triangle surface (LPS mm). With max_edge_mm the
    triangles are subdivided until no edge is longer, so that the nearest target vertex is close to
    the true closest surface point. view: the EI lung's ``FieldOfView``; its vertices outside it
    (the cap where the grid cuts the lung) are not matchable."""
    while max_edge_mm is not None:
        edge = np.linalg.norm(points[triangles] - points[np.roll(triangles, 1, axis=1)], axis=2).max()
        if edge <= max_edge_mm:
            break
        points, triangles = subdivide(points, triangles)
    return TargetSurface(points, vertex_normals(points, triangles), vertex_areas(points, triangles),
                         ~view.outside(points), view)


@dataclass(frozen=True)
class SurfaceNodes:
    """Boundary nodes of the EE mesh that take part in the mismatch: node indices (b,), reference
    positions (b, 3) LPS mm and area weights (b,) mm^2. Fixed nodes are excluded. matchable (b,)
    bool: the nodes of the real lung surface, False on the cap that closes an EE lung cut by its
    grid (default: all); the others are never pulled, but still stand between the EI surface and
    the real nodes (``field_of_view.backward_kept``)."""

    nodes: np.ndarray
    reference: np.ndarray
    areas: np.ndarray
    matchable: np.ndarray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "matchable", _all_true(self.matchable, len(self.nodes), "surface matchable"))

    @property
    def matchable_area_mm2(self) -> float:
        """The area of the real (matchable) EE surface around these nodes, mm^2."""
        return float(self.areas[self.matchable].sum())


def surface_nodes(mesh: TetMesh, regions: BoundaryRegions, view: FieldOfView = UNCUT) -> SurfaceNodes:
    """The boundary nodes that are not fixed, with their reference positions (b, 3) LPS mm and
    vertex areas (b,) mm^2: the nodes the surface fits move. view: the EE lung's
    ``FieldOfView``; the nodes outside it (the cap where the grid cuts the lung) are not matchable."""
    areas = vertex_areas(mesh.points, regions.facets)
    nodes = np.setdiff1d(np.unique(regions.facets), regions.fixed_nodes)
    return SurfaceNodes(nodes, mesh.points[nodes], areas[nodes], ~view.outside(mesh.points[nodes]))


@dataclass
class FitResult:
    """Fitted displacement (n, 3) LPS mm and the record of how it was found.

    rms_residual_mm is the fit's own surface measure at the returned state, and history that
    measure per iteration. The load fits (``fit_magnitudes``: the coarse fit and the pressure
    field) measure the symmetric point-to-plane mismatch, both directions area-weighted; the
    displacement, springs, hyperelastic and image steps measure the forward direction only
    (``surface_plane_rms``), from their starting state on. So the two are comparable within a
    step, not across; ``distance.surface_errors`` is the common yardstick."""

    displacement: np.ndarray
    magnitudes: dict[str, float]
    iterations: int
    rms_residual_mm: float
    history: list[float] = field(default_factory=list)
    info: dict = field(default_factory=dict)
    #: the external nodal load (3n,) mN that this state balances with the model (the coarse fit's
    #: fitted tractions, carried on by the steps that keep it); None where a step prescribes the
    #: motion instead (the displacement and image steps)
    load: np.ndarray | None = None


def inverted_elements(mesh: TetMesh, displacement: np.ndarray) -> int:
    """Number of tets with det F <= 0 after displacement (n, 3) mm: det F is the ratio of the
    deformed to the reference signed volume, which is positive (``TetMesh``), so no gradient and
    no reference volume is needed."""
    deformed = tet_signed_volumes(mesh.points + np.asarray(displacement, dtype=float).reshape(-1, 3), mesh.tets)
    return int(np.count_nonzero(deformed <= 0))


@dataclass(frozen=True)
class ImagePair:
    """The CT images of the image step. ee_ct (k, j, i) HU on ee_geometry (the reference grid of
    the outputs), ei_ct (k, j, i) HU on ei_geometry; ee_lung: the cleaned EE lung mask (k, j, i)
    on ee_lung_geometry (the grid the masks were meshed on), which picks the voxels of the image term.
    ee_voxels_in_mesh: ``resample.locate_inside`` of the problem's mesh on ee_geometry (flat voxel
    indices, tets, barycentric weights) when the caller has it (the pipeline locates the voxels
    once for the image step and the output volumes); None: the image step locates them."""

    ee_ct: np.ndarray
    ee_geometry: ImageGeometry
    ei_ct: np.ndarray
    ei_geometry: ImageGeometry
    ee_lung: np.ndarray
    ee_lung_geometry: ImageGeometry
    ee_voxels_in_mesh: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None


@dataclass(frozen=True)
class FitProblem:
    """The fixed geometry and data every fit reads (LPS mm, kPa).

    mesh: the EE mesh; regions: its boundary regions (``regions.fixed_nodes`` anchor the model);
    surface: the free boundary nodes that the surface terms move; target: the EI surface.
    stiffness: the linear-elastic K (3n, 3n) of youngs_modulus_kpa (scalar or (m,) per tet) and
    poisson_ratio; solver: K's factor (or AMG-CG) with the fixed dofs condensed, reused by every
    step that solves with K. solver_method: "auto", "direct" or "amg", asked for the new systems a
    step builds (K + springs, Newton tangents). mesh_size_mm: the target tet edge; lung_height_mm:
    the EE lung's superior-inferior extent. images: the CTs of the image step (None: masks only).
    terms: further data terms (``terms.LinearResiduals``: energy, gradient, Gauss-Newton matrix and
    least-squares rows in u), which every step that accepts them adds to its own. ee_view: the EE
    lung's ``FieldOfView`` (``surface.matchable`` comes from it; a step that rebuilds the surface
    nodes, the hyperelastic one with a released hilum, reads it)."""

    mesh: TetMesh
    regions: BoundaryRegions
    surface: SurfaceNodes
    target: TargetSurface
    stiffness: sp.csr_matrix
    solver: LinearSolver
    youngs_modulus_kpa: float | np.ndarray
    poisson_ratio: float
    mesh_size_mm: float
    lung_height_mm: float
    solver_method: str = "auto"
    images: ImagePair | None = None
    terms: tuple = ()
    ee_view: FieldOfView = UNCUT

    @cached_property
    def mean_modulus_kpa(self) -> float:
        """The volume-weighted mean of the tets' moduli (E itself when uniform): the modulus the
        data terms are weighed against, so that only the stiffness itself, not how it is split
        between --E and --regional-E, matters."""
        E = self.youngs_modulus_kpa
        if np.ndim(E) == 0:
            return float(E)
        return float(np.average(E, weights=tet_signed_volumes(self.mesh.points, self.mesh.tets)))

    @property
    def n_nodes(self) -> int:
        return self.mesh.n_nodes


def build_problem(mesh: TetMesh, regions: BoundaryRegions, target: TargetSurface,
                  youngs_modulus_kpa: float | np.ndarray, poisson_ratio: float, mesh_size_mm: float,
                  lung_height_mm: float | None = None, solver_method: str = "auto",
                  factor_method: str | None = None, images: ImagePair | None = None,
                  terms: tuple = (), progress=None, ee_view: FieldOfView = UNCUT) -> FitProblem:
    """Assemble K, factor it with the fixed nodes held and collect a ``FitProblem``.
    factor_method: the method of K's solver (default solver_method); lung_height_mm defaults to
    the mesh's z extent (LPS +z superior). progress: the assembly's callback. ee_view: the EE
    lung's ``FieldOfView``: its surface nodes outside it are not matched (the target carries the
    EI lung's, ``target_surface(view=...)``). InputError, before any assembly, when no matchable
    EE or EI surface is left."""
    surface = surface_nodes(mesh, regions, ee_view)
    if not (surface.matchable_area_mm2 > 0 and target.matchable_area_mm2 > 0):
        raise InputError("no lung surface is left to fit: the field of view cuts away all of the EE or of the EI "
                         "lung's free surface; check the masks' grids")
    stiffness = assemble_stiffness(mesh, youngs_modulus_kpa, poisson_ratio, progress=progress)
    solver = make_solver(stiffness, node_dofs(regions.fixed_nodes), points=mesh.points,
                         method=factor_method or solver_method)
    height = float(np.ptp(mesh.points[:, 2])) if lung_height_mm is None else float(lung_height_mm)
    return FitProblem(mesh, regions, surface, target, stiffness, solver,
                      youngs_modulus_kpa, float(poisson_ratio), float(mesh_size_mm), height, solver_method, images,
                      tuple(terms), ee_view)


def rest_state(problem: FitProblem) -> FitResult:
    """The undeformed EE state (u = 0, no load): the ``previous`` of a first fit."""
    n = problem.n_nodes
    return FitResult(np.zeros((n, 3)), {}, 0, float("nan"), load=np.zeros(3 * n))
