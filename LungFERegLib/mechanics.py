"""Finite-element mechanics of the EE lung: compressible linear elasticity on linear tetrahedra.

Everything is in LPS millimetres. Stiffness E is in kPa, so a traction is in kPa, a nodal force in
kPa*mm^2 = mN and an elastic energy in kPa*mm^3 = uJ. Vector P1 degrees of freedom are
interleaved per node: dof ``3 * i + c`` is component c (x, y, z) of node i, so a displacement
array u (n, 3) flattens row-major into the dof vector (3n,) and the stiffness matrix splits into
3x3 node blocks (the BSR layout pyamg wants).

The stiffness matrix is assembled with scikit-fem (``ElementVector(ElementTetP1())``, one-point
quadrature, which is exact for the piecewise-constant P1 strains). Linear solves go through
``LinearSolver``: Dirichlet conditions by condensation, then either a sparse factor (MKL PARDISO's
Cholesky where pypardiso is installed, else SuperLU's LU) that is reused for every load case or
conjugate gradients preconditioned by smoothed-aggregation AMG with the rigid-body modes as
near-null space. Because the model is linear in the loads, build the solver
once and solve one load pattern per column.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from functools import partial
from typing import Callable, Iterable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from threadpoolctl import threadpool_limits

from . import pardiso
from .geometry import ImageGeometry
from .io import InputError
from .mesh import TetMesh, interior_faces, tet_components, tet_signed_volumes
from .ordering import factor_with_order, order_free_dofs
from .strain import linear_strain, tensor_components
from .threads import thread_budget

logger = logging.getLogger(__name__)

Progress = Callable[[float, str], None] | None

#: Above this many free dofs ``method="auto"`` switches from SuperLU to AMG-CG. Measured on the
#: busy 2-core machine (benchmarks/results/solver.md): SuperLU (COLAMD) factors 3.6 k free dofs in
#: 0.3 s, 9.5 k in 2 s, 26 k in 7-35 s (then 0.01-0.06 s per solve); AMG-CG takes 0.2-0.6 s setup
#: and 0.1-0.3 s per load case there, so the factor only pays off below ~10 k dofs.
DIRECT_MAX_DOFS = 10_000

#: The same switch when the factor is PARDISO's Cholesky (``pardiso.py``): on a 1 mm box
#: (benchmarks/solver_benchmark.py) it factors 105 k free dofs in 3.6 s on an Intel Xeon, about
#: AMG-CG's setup plus one solve (4.2 s), and 517 k in 71 s at 9.2 GB peak, where AMG-CG takes
#: 22 s. MKL is 2-2.4x slower on an AMD EPYC (105 k dofs: 7.4 s against AMG-CG's 3 s), so there
#: a single solve near this limit would be faster with AMG; the fits' many load cases are not.
PARDISO_DIRECT_MAX_DOFS = 150_000

#: The AMG-CG preconditioners of ``LinearSolver`` (``amg_preconditioner``): "smoothed" where one
#: hierarchy serves many load cases, "plain" where it serves one solve (a Newton step).
AMG_KINDS = ("smoothed", "plain")

#: Elements per scikit-fem assembly chunk; bounds the peak memory of the COO triplets (144 per
#: tet). Small chunks also reuse their buffers: the phantom's 62 k-tet stiffness takes 0.7 s in
#: chunks of 32 k on its first call in a process, 1.1-1.3 s in one chunk (fresh pages for 200 MB).
ASSEMBLY_CHUNK = 32_000
#: Chunks are summed in groups of about this many tets, one group's triplets at a time: a 1 M-tet
#: stiffness then takes 19.7 s at 1.57 GB peak, where summing all chunks at once took 25 s, 3.55 GB.
ASSEMBLY_GROUP_TETS = 250_000
#: Most threads of scikit-fem's form kernels (its ``nthreads``: the local-matrix entries are split
#: between threads, and numpy releases the GIL inside them), within ``threads.thread_budget``.
#: Phantom stiffness, 62 k tets, 2 cores: 0.82 -> 0.65 s warm, 1.3 -> 0.7 s on the first call.
ASSEMBLY_THREADS = 4


# --------------------------------------------------------------------------------------------
# Material
# --------------------------------------------------------------------------------------------

def check_material(E: float | np.ndarray, nu: float | np.ndarray, n_tets: int | None = None) -> None:
    """Validate Young's modulus E (kPa, scalar or per element (m,)) and Poisson ratio nu.

    Raises ``InputError`` for E <= 0 or not finite, for nu outside (-1, 0.5), or for a per-element
    array whose length is not ``n_tets``.
    """
    E_arr = np.asarray(E, dtype=float)
    nu_arr = np.asarray(nu, dtype=float)
    if not np.all(np.isfinite(E_arr)) or np.any(E_arr <= 0):
        raise InputError(f"Young's modulus must be positive and finite (kPa); got min {np.min(E_arr)!r}. "
                         "Give E > 0, e.g. E = 1 kPa (results scale with 1/E for given pressures)")
    if not np.all(np.isfinite(nu_arr)) or np.any(nu_arr >= 0.5) or np.any(nu_arr <= -1.0):
        bad = nu_arr[~(np.isfinite(nu_arr) & (nu_arr < 0.5) & (nu_arr > -1.0))].ravel()[0]
        raise InputError(f"Poisson ratio nu = {bad} is not allowed: compressible linear elasticity needs "
                         "-1 < nu < 0.5 (nu = 0.5 is incompressible and locks); use nu between 0.3 and 0.45")
    for name, arr in (("E", E_arr), ("nu", nu_arr)):
        if arr.ndim > 1 or (arr.ndim == 1 and n_tets is not None and arr.shape[0] != n_tets):
            raise InputError(f"{name} must be a scalar or one value per tetrahedron ({n_tets},); "
                             f"got shape {arr.shape}")


def subtet_barycentres(levels: int = 2) -> np.ndarray:
    """Barycentric coordinates (8**levels, 4) of the centroids of the sub-tetrahedra that
    ``levels`` rounds of red refinement (Bey's: corners, edge midpoints, the octahedron cut along
    one diagonal) make of a tetrahedron. The sub-tets have equal volume, so equal weights give an
    exact rule for linear functions and the volume mean of anything else in the limit."""
    corners = np.eye(4)[None]  # (sub-tets, 4 corners, 4 barycentric coordinates)
    for _ in range(levels):
        x = [corners[:, a] for a in range(4)]
        m = {(a, b): 0.5 * (x[a] + x[b]) for a in range(4) for b in range(a + 1, 4)}
        children = ((x[0], m[0, 1], m[0, 2], m[0, 3]), (m[0, 1], x[1], m[1, 2], m[1, 3]),
                    (m[0, 2], m[1, 2], x[2], m[2, 3]), (m[0, 3], m[1, 3], m[2, 3], x[3]),
                    (m[0, 1], m[0, 2], m[0, 3], m[1, 3]), (m[0, 1], m[0, 2], m[1, 2], m[1, 3]),
                    (m[0, 2], m[0, 3], m[1, 3], m[2, 3]), (m[0, 2], m[1, 2], m[1, 3], m[2, 3]))
        corners = np.concatenate([np.stack(child, axis=1) for child in children])
    return corners.mean(axis=1)


@dataclass(frozen=True)
class RegionalModuli:
    """Young's modulus per tet from a label map (``regional_moduli``).

    youngs_modulus_kpa: (m,) kPa. fractions: {listed label: (m,) share of each tet's volume in
    that label}, from the same samples. labels_found: the sorted labels at the tets' centroids, -1
    for centroids off the map (for error messages)."""

    youngs_modulus_kpa: np.ndarray
    fractions: dict[int, np.ndarray]
    labels_found: np.ndarray


def regional_moduli(mesh: TetMesh, labels: np.ndarray, geometry: ImageGeometry,
                    moduli_kpa: dict[int, float], default_kpa: float, levels: int = 2,
                    chunk: int = 1 << 15) -> RegionalModuli:
    """Young's modulus per tetrahedron from a label image (regional stiffness, e.g. emphysema).

    labels: integer (k, j, i) image on ``geometry`` (any grid, spacing and direction; LPS mm).
    A point takes the modulus (kPa) that ``moduli_kpa`` lists for the label of its nearest voxel,
    and ``default_kpa`` where that label is not listed or the point is off the grid. Each tet
    takes the mean over the 8**levels sub-tet centroids of ``subtet_barycentres``: the volume mean
    of E over the tet, which is what exact integration of its stiffness gives (a linear tet's
    strain is constant and K scales with E). So a tet cut by a region boundary, or lying in a
    noisy voxel map, gets its volume-weighted modulus, not one voxel's. Only the samples' voxels
    are read (no copy of the image). Raises InputError for a modulus that is not positive and
    finite, or a negative label."""
    check_material(np.array([default_kpa, *moduli_kpa.values()], dtype=float), 0.0)
    if any(int(label) < 0 for label in moduli_kpa):
        raise InputError(f"labels must be non-negative (got {sorted(moduli_kpa)}); -1 marks tets off the map")
    labels = np.asarray(labels)
    if labels.shape != tuple(geometry.array_shape):
        raise InputError(f"the label map has shape {labels.shape} but its geometry expects (k, j, i) = "
                         f"{geometry.array_shape}")
    weights = subtet_barycentres(levels)
    E = np.empty(mesh.n_tets)
    fractions = {int(label): np.empty(mesh.n_tets) for label in moduli_kpa}
    for start in range(0, mesh.n_tets, chunk):  # (chunk, samples) points at a time, in index space
        stop = min(start + chunk, mesh.n_tets)
        corners = geometry.lps_to_index(mesh.points[mesh.tets[start:stop]].reshape(-1, 3)).reshape(-1, 4, 3)
        ijk = np.matmul(weights, corners)  # (t, s, 3): the map to indices is affine, so map the corners only
        sample = geometry.nearest_voxel_values_at_indices(labels, ijk.reshape(-1, 3)).reshape(len(ijk), -1)
        sample_E = np.full(sample.shape, float(default_kpa))
        for label, fraction in fractions.items():
            hit = sample == label
            sample_E[hit] = float(moduli_kpa[label])
            fraction[start:stop] = hit.mean(axis=1)
        E[start:stop] = sample_E.mean(axis=1)
    found = np.unique(geometry.nearest_voxel_values(labels, mesh.points[mesh.tets].mean(axis=1)))
    return RegionalModuli(E, fractions, found.astype(np.int64))


def lame_parameters(E: float | np.ndarray, nu: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lamé parameters (lambda, mu) in kPa from E (kPa) and nu; scalars or per-element arrays."""
    check_material(E, nu)
    E = np.asarray(E, dtype=float)
    nu = np.asarray(nu, dtype=float)
    return E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu)), E / (2.0 * (1.0 + nu))


#: Names of the stress outputs (per tet, kPa): Cauchy stress components in world axes (LPS), the
#: mean stress tr(sigma)/3 (tension positive) and the von Mises stress.
STRESS_NAMES = ("stress_xx", "stress_yy", "stress_zz", "stress_xy", "stress_xz", "stress_yz",
                "stress_mean", "von_mises")


def linear_stress(grad_u: np.ndarray, E: float | np.ndarray, nu: float | np.ndarray) -> dict[str, np.ndarray]:
    """Stress of the linear-elastic model, sigma = lambda tr(eps) I + 2 mu eps, per element.

    grad_u: displacement gradients (m, 3, 3), du_a/dX_b in world axes (LPS); E (kPa) and nu scalar
    or per element (m,). Returns ``STRESS_NAMES`` -> (m,) kPa: the tensor components
    (tension positive), the mean stress tr(sigma)/3 (minus the pressure) and the von Mises stress
    sqrt(3/2 s:s), s the deviator. Stress scales with E: give the tissue's modulus for kPa that
    mean something (with the default E = 1 kPa they are in units of E)."""
    lam, mu = lame_parameters(E, nu)
    eps = linear_strain(grad_u)
    trace = np.trace(eps, axis1=-2, axis2=-1)
    return _stress_outputs((lam * trace)[..., None, None] * np.eye(3) + (2.0 * mu)[..., None, None] * eps)


def neo_hookean_stress(grad_u: np.ndarray, E: float | np.ndarray, nu: float | np.ndarray) -> dict[str, np.ndarray]:
    """Cauchy stress of the compressible neo-Hookean model of ``solve_neo_hookean``,
    sigma = (mu (B - I) + lambda ln J I) / J with B = F F^T, per element: the same outputs as
    ``linear_stress`` (kPa, world axes LPS, on the deformed configuration). Unlike the linear
    stress it is zero for any rigid rotation and stays meaningful at large strain (J of 1.5 and
    more between expiration and inspiration); it equals the linear stress to first order."""
    lam, mu = lame_parameters(E, nu)
    F = grad_u + np.eye(3)
    J = determinant(F)
    if np.any(J <= 0):
        raise InputError(f"{int(np.sum(J <= 0))} elements are inverted (J <= 0): no neo-Hookean stress there")
    B = F @ np.swapaxes(F, -1, -2)
    sigma = (mu[..., None, None] * (B - np.eye(3))
             + (lam * np.log(J))[..., None, None] * np.eye(3)) / J[..., None, None]
    return _stress_outputs(sigma)


def _stress_outputs(sigma: np.ndarray) -> dict[str, np.ndarray]:
    """``STRESS_NAMES`` of Cauchy stress tensors (..., 3, 3): components, tr/3, von Mises."""
    mean = np.trace(sigma, axis1=-2, axis2=-1) / 3.0
    deviator = sigma - mean[..., None, None] * np.eye(3)
    out = {f"stress_{name}": value for name, value in tensor_components(sigma).items()}
    out["stress_mean"] = mean
    out["von_mises"] = np.sqrt(1.5 * np.sum(deviator * deviator, axis=(-2, -1)))
    return out


# --------------------------------------------------------------------------------------------
# Stiffness (scikit-fem)
# --------------------------------------------------------------------------------------------

def _skfem_mesh(mesh: TetMesh):
    from skfem import MeshTet

    return MeshTet(np.ascontiguousarray(mesh.points.T, dtype=float),
                   np.ascontiguousarray(mesh.tets.T, dtype=np.int64), validate=False)


def _elasticity_form():
    from skfem import BilinearForm
    from skfem.helpers import ddot, div, sym_grad

    @partial(BilinearForm, nthreads=thread_budget(ASSEMBLY_THREADS))
    def stiffness(u, v, w):
        # sigma(u) : eps(v) = lam div u div v + 2 mu eps(u) : eps(v)
        return w.lam * div(u) * div(v) + 2.0 * w.mu * ddot(sym_grad(u), sym_grad(v))

    return stiffness


def assemble_stiffness(mesh: TetMesh, E: float | np.ndarray, nu: float | np.ndarray,
                       progress: Progress = None, chunk_size: int = ASSEMBLY_CHUNK) -> sp.csr_matrix:
    """Linear-elastic stiffness matrix K (3n, 3n) in kPa*mm = mN/mm, interleaved dofs.

    mesh: TetMesh (LPS mm). E: kPa, scalar or per tetrahedron (m,) (regional stiffness); nu scalar or
    (m,). Assembled with scikit-fem vector P1 and ``intorder=1`` (exact), in element chunks of
    ``chunk_size`` to bound memory.
    """
    m = mesh.n_tets
    check_material(E, nu, m)
    lam, mu = lame_parameters(E, nu)
    fields = {"lam": np.broadcast_to(lam, (m,)), "mu": np.broadcast_to(mu, (m,))}
    return _assemble(mesh, _elasticity_form(), fields, chunk_size, progress, "assembling stiffness")


def _assemble(mesh: TetMesh, form, fields: dict[str, np.ndarray], chunk_size: int = ASSEMBLY_CHUNK,
              progress: Progress = None, what: str = "assembling"):
    """Assemble a scikit-fem form over vector P1 with one quadrature point per tet, in element
    chunks. ``fields`` are per-element arrays with the element axis last, (..., m); each is passed
    to the form as a constant per element. Returns a csr_matrix (bilinear) or an array (linear).
    The chunks' matrices are summed in groups of about ``ASSEMBLY_GROUP_TETS`` tets (their triplets
    concatenated once per group), so that neither the cost nor the memory grows with the number of
    chunks."""
    from skfem import Basis, BilinearForm, ElementTetP1, ElementVector

    skmesh = _skfem_mesh(mesh)
    element = ElementVector(ElementTetP1())
    m = mesh.n_tets
    starts = range(0, m, chunk_size)

    def parts():
        for count, start in enumerate(starts):
            idx = np.arange(start, min(start + chunk_size, m))
            basis = Basis(skmesh, element, intorder=1, elements=idx, disable_doflocs=True)
            yield form.assemble(basis, **{name: value[..., idx, None] for name, value in fields.items()})
            if progress is not None:
                progress((count + 1) / len(starts), what)

    if isinstance(form, BilinearForm):
        return _sum_in_groups(parts(), chunk_size)
    return sum(parts())


def _sum_in_groups(parts: Iterable[sp.spmatrix], chunk_size: int) -> sp.csr_matrix:
    """The CSR sum of per-chunk sparse matrices (chunks of ``chunk_size`` tets), their triplets
    concatenated once per group of about ``ASSEMBLY_GROUP_TETS`` tets."""
    group_chunks = max(1, ASSEMBLY_GROUP_TETS // chunk_size)
    total, group = None, []
    for part in parts:
        group.append(part.tocoo())
        if len(group) == group_chunks:
            total = _sum_triplets(group) if total is None else total + _sum_triplets(group)
            group = []
    if group:
        total = _sum_triplets(group) if total is None else total + _sum_triplets(group)
    total = total.tocsr()
    total.sum_duplicates()
    return total


def _sum_triplets(parts: list[sp.coo_matrix]) -> sp.csr_matrix:
    """The sum of COO matrices of one shape, as CSR: their triplets concatenated, summed once."""
    if len(parts) == 1:
        return parts[0].tocsr()
    return sp.coo_matrix((np.concatenate([p.data for p in parts]),
                          (np.concatenate([p.row for p in parts]), np.concatenate([p.col for p in parts]))),
                         shape=parts[0].shape).tocsr()


def elastic_energy(K: sp.spmatrix, u: np.ndarray) -> float:
    """Strain energy 1/2 u^T K u (kPa*mm^3 = uJ) of a displacement u, (3n,) or (n, 3) mm."""
    u = np.asarray(u, dtype=float).reshape(-1)
    return 0.5 * float(u @ (K @ u))


def rigid_body_modes(points: np.ndarray) -> np.ndarray:
    """The six rigid-body modes (3n, 6) of nodes (n, 3) LPS mm: translations x, y, z (mm), then
    infinitesimal rotations about x, y, z through the centroid (mm per radian), interleaved dofs."""
    points = np.asarray(points, dtype=float)
    n = points.shape[0]
    r = points - points.mean(axis=0)
    modes = np.zeros((n, 3, 6))
    modes[:, 0, 0] = modes[:, 1, 1] = modes[:, 2, 2] = 1.0
    # rotation about axis a: u = e_a x r
    for axis in range(3):
        modes[:, :, 3 + axis] = np.cross(np.eye(3)[axis], r)
    return modes.reshape(3 * n, 6)


# --------------------------------------------------------------------------------------------
# Surface loads
# --------------------------------------------------------------------------------------------

def normal_traction_operator(points: np.ndarray, facets: np.ndarray) -> sp.csr_matrix:
    """Consistent load operator B (3n, n) of a nodal normal traction field on triangles.

    points: (n, 3) LPS mm; facets: (f, 3) outward-oriented triangles (``mesh.boundary_facets``).
    For a P1 traction q (n,) in kPa, positive pulling along the outward normal (a pressure p
    pushing on the surface is q = -p), ``B @ q`` is the nodal force vector (3n,) in mN with
    f_(3a+c) = sum over facets of n_c * integral(q * phi_a) dA, integrated exactly
    (triangle mass matrix A/12 * (1 + delta_ab)).
    """
    points = np.asarray(points, dtype=float)
    facets = np.asarray(facets, dtype=np.int64)
    n = points.shape[0]
    p = points[facets]
    area_normal = 0.5 * np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])  # (f, 3) = area * n
    local = (np.ones((3, 3)) + np.eye(3)) / 12.0  # mass matrix / area
    # entries (facet, a, b, c): row 3*facets[a] + c, column facets[b], value local[a, b] * An_c
    values = local[None, :, :, None] * area_normal[:, None, None, :]
    rows = 3 * facets[:, :, None, None] + np.arange(3)[None, None, None, :]
    cols = np.broadcast_to(facets[:, None, :, None], values.shape)
    rows = np.broadcast_to(rows, values.shape)
    return sp.csr_matrix((values.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * n, n))


def facet_traction_load(points: np.ndarray, facets: np.ndarray, traction_per_facet: np.ndarray) -> np.ndarray:
    """Nodal force vector (3n,) in mN of a piecewise-constant traction on triangles (f, 3).

    traction_per_facet: (f,) normal traction in kPa (positive along the outward normal; a pressure
    p is -p), or (f, 3) traction vectors in LPS kPa. Each node of a facet gets a third of
    traction * area.
    """
    points = np.asarray(points, dtype=float)
    facets = np.asarray(facets, dtype=np.int64)
    t = np.asarray(traction_per_facet, dtype=float)
    p = points[facets]
    area_normal = 0.5 * np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    if t.shape == (facets.shape[0],):
        force = t[:, None] * area_normal
    elif t.shape == (facets.shape[0], 3):
        force = t * np.linalg.norm(area_normal, axis=1)[:, None]
    else:
        raise InputError(f"traction_per_facet must have shape ({facets.shape[0]},) or ({facets.shape[0]}, 3); "
                         f"got {t.shape}")
    out = np.zeros((points.shape[0], 3))
    np.add.at(out, facets.ravel(), np.repeat(force / 3.0, 3, axis=0))
    return out.reshape(-1)


# --------------------------------------------------------------------------------------------
# Dirichlet support
# --------------------------------------------------------------------------------------------

def _as_node_mask(fixed_nodes: np.ndarray, n: int) -> np.ndarray:
    fixed_nodes = np.asarray(fixed_nodes)
    if fixed_nodes.dtype == bool:
        if fixed_nodes.shape != (n,):
            raise InputError(f"fixed node mask must have shape ({n},), got {fixed_nodes.shape}")
        return fixed_nodes
    mask = np.zeros(n, dtype=bool)
    mask[fixed_nodes.astype(np.int64).ravel()] = True
    return mask


def check_anchored(mesh: TetMesh, fixed_nodes: np.ndarray) -> None:
    """Check that every connected component of the mesh (tets joined through shared faces) is held
    against rigid motion.

    fixed_nodes: node indices or a boolean mask (n,) of nodes with all three components fixed.
    Each component needs at least three non-collinear fixed nodes; otherwise raise ``InputError``
    naming the component (node count, centroid in LPS mm) and the fix.
    """
    n = mesh.n_nodes
    fixed = _as_node_mask(fixed_nodes, n)
    count, tet_labels = tet_components(mesh.tets)  # bodies touching only at a node or edge are separate
    for comp in range(count):
        in_comp = np.zeros(n, dtype=bool)
        in_comp[mesh.tets[tet_labels == comp].ravel()] = True
        pts = mesh.points[in_comp & fixed]
        span = float(np.ptp(mesh.points[in_comp], axis=0).max())
        ok = pts.shape[0] >= 3
        if ok:
            sv = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
            ok = sv[1] > 1e-6 * max(span, 1e-12) * np.sqrt(pts.shape[0])
        if not ok:
            centroid = mesh.points[in_comp].mean(axis=0)
            what = "no fixed nodes" if pts.shape[0] == 0 else f"only {pts.shape[0]} fixed nodes, all collinear"
            raise InputError(
                f"mesh component {int(comp)} of {count} ({int(in_comp.sum())} nodes, centroid LPS "
                f"({centroid[0]:.1f}, {centroid[1]:.1f}, {centroid[2]:.1f}) mm) has {what}: it can move "
                "rigidly and the FE problem is singular. Provide a fixed-region mask that covers the "
                "airways/hilum of every lung, or enlarge it so each lung holds at least three "
                "non-collinear fixed nodes")


# --------------------------------------------------------------------------------------------
# Linear solvers
# --------------------------------------------------------------------------------------------

def _direct_backend(requested: str, have_points: bool) -> str:
    """The factor a direct LinearSolver uses: "pardiso", "superlu-nd" or "superlu-colamd"."""
    if requested not in ("auto", "pardiso", "superlu"):
        raise InputError(f"unknown direct backend {requested!r}; use 'auto', 'pardiso' or 'superlu'")
    if requested == "pardiso" and not pardiso.available():
        raise InputError("the PARDISO backend needs pypardiso (pip install pypardiso; x86_64 only) and "
                         f"{pardiso.BACKEND_VARIABLE} not set to superlu")
    if requested != "superlu" and pardiso.available():
        return "pardiso"
    return "superlu-nd" if have_points else "superlu-colamd"


class LinearSolver:
    """Solver for A u = rhs with Dirichlet dofs, built once and reused for many load cases.

    A: (3n, 3n) symmetric positive definite on the free dofs (e.g. K or K + springs), interleaved
    dofs. fixed_dofs: indices (or boolean mask (3n,)) of the prescribed dofs. method: "direct"
    (a factor of A_ff: the MKL PARDISO Cholesky factor where pypardiso is installed, see
    ``pardiso.py``; else SuperLU, in a nested-dissection order from ``ordering.py`` when ``points``
    are given, else COLAMD), "amg" (CG preconditioned by smoothed-aggregation AMG with rigid-body
    modes; needs ``points``) or "auto" (direct up to ``direct_max_dofs`` free dofs; default
    ``PARDISO_DIRECT_MAX_DOFS`` with PARDISO, ``DIRECT_MAX_DOFS`` with SuperLU).
    direct_backend: "auto" (PARDISO where available), "pardiso" or "superlu".
    rtol, maxiter: AMG-CG stops at a relative residual of rtol (default 1e-6: on the 1 M-tet phantom
    mesh the displacement then differs from a 1e-8 solve by under 1e-7 of its maximum, with 17
    instead of 22 iterations; benchmarks/solver_benchmark.py --amg-rtol compares tolerances).
    single_precision (SuperLU with points only; PARDISO is fast enough in float64): factor in
    float32, 1.6x faster, and refine every solve in float64 until the relative residual is below
    1e-10; worth it when a factor serves few solves (the image step), not for hundreds of load cases.
    amg_kind: the AMG preconditioner (``amg_preconditioner``): "smoothed" (smoothed aggregation,
    for a solver that serves many load cases) or "plain" (plain aggregation in a W-cycle, a sixth
    of the setup: for a solver that serves one solve, a Newton step).
    Attributes: ``method`` (resolved), ``backend`` (which factor or "amg"), ``setup_seconds``,
    ``last_iterations`` (CG iterations per column of the last AMG solve, empty for direct;
    refinement steps of a single-precision solve), ``reused_analysis`` (whether the last
    ``refactor`` kept PARDISO's symbolic analysis).
    """

    def __init__(self, A: sp.spmatrix, fixed_dofs: np.ndarray, method: str = "auto",
                 points: np.ndarray | None = None, rtol: float = 1e-6, maxiter: int = 500,
                 direct_max_dofs: int | None = None, progress: Progress = None,
                 single_precision: bool = False, direct_backend: str = "auto", amg_kind: str = "smoothed") -> None:
        A = sp.csr_matrix(A)
        n_dofs = A.shape[0]
        if A.shape != (n_dofs, n_dofs) or n_dofs % 3:
            raise InputError(f"system matrix must be square with 3 dofs per node; got shape {A.shape}")
        fixed = np.zeros(n_dofs, dtype=bool)
        fd = np.asarray(fixed_dofs)
        if fd.dtype == bool:
            if fd.shape != (n_dofs,):
                raise InputError(f"fixed dof mask must have shape ({n_dofs},), got {fd.shape}")
            fixed = fd.copy()
        else:
            fixed[fd.astype(np.int64).ravel()] = True
        self.n_dofs = n_dofs
        self.fixed_dofs = np.flatnonzero(fixed)
        self.free_dofs = np.flatnonzero(~fixed)
        n_free = self.free_dofs.size
        direct = None if method == "amg" else _direct_backend(direct_backend, points is not None)
        if method == "auto":
            if direct_max_dofs is None:
                direct_max_dofs = PARDISO_DIRECT_MAX_DOFS if direct == "pardiso" else DIRECT_MAX_DOFS
            method = "direct" if n_free <= direct_max_dofs or points is None else "amg"
            if n_free > direct_max_dofs and points is None:
                logger.warning("%d free dofs but no points given: using the slow direct solver; pass "
                               "points=mesh.points to allow AMG", n_free)
        if method not in ("direct", "amg"):
            raise InputError(f"unknown solver method {method!r}; use 'auto', 'direct' or 'amg'")
        if method == "amg" and points is None:
            raise InputError("the AMG solver needs the node coordinates (points=...) for its rigid-body modes")
        self.method = method
        #: "pardiso" (MKL Cholesky, when pypardiso is installed), "superlu-nd" (SuperLU in a
        #: nested-dissection order), "superlu-colamd" (no points given) or "amg".
        self.backend = "amg" if method == "amg" else direct
        self.single_precision = bool(single_precision) and self.backend == "superlu-nd"
        self.amg_kind = _checked_amg_kind(amg_kind)
        self.rtol = float(rtol)
        self.maxiter = int(maxiter)
        self.last_iterations: list[int] = []
        self.reused_analysis = False  # set by refactor() with PARDISO
        self._lu = None
        self._points = points
        self._set_up(A, fixed, progress)

    def _set_up(self, A: sp.csr_matrix, fixed: np.ndarray, progress: Progress = None) -> None:
        self._A_ff = A[self.free_dofs][:, self.free_dofs].tocsr()
        self._A_fc = A[self.free_dofs][:, self.fixed_dofs].tocsr()
        start = time.perf_counter()
        if progress is not None:
            progress(0.0, f"setting up {self.backend} solver ({self.n_free} free dofs)")
        if self.backend == "pardiso":  # all cores: no thread limit
            if self._lu is not None:
                self.reused_analysis = self._lu.refactor(self._A_ff)
            else:
                self._lu = pardiso.CholeskyFactor(self._A_ff)
        else:
            self._setup_one_thread(A, fixed, self._points)
        self.setup_seconds = time.perf_counter() - start
        logger.info("%s solver (%s): %d free dofs, setup %.2f s", self.method, self.backend, self.n_free,
                    self.setup_seconds)

    def refactor(self, A: sp.spmatrix) -> None:
        """Replace the matrix by A (same size and fixed dofs, e.g. the next Gauss–Newton matrix) and
        set the solver up for it. With PARDISO, a matrix of the same sparsity pattern keeps the
        ordering and symbolic analysis (``pardiso.CholeskyFactor.refactor``; ``reused_analysis``
        says whether it did); the other backends are set up anew."""
        A = sp.csr_matrix(A)
        if A.shape != (self.n_dofs, self.n_dofs):
            raise InputError(f"refactor needs a ({self.n_dofs}, {self.n_dofs}) matrix, got {A.shape}")
        fixed = np.zeros(self.n_dofs, dtype=bool)
        fixed[self.fixed_dofs] = True
        self._set_up(A, fixed)

    def _setup_one_thread(self, A: sp.csr_matrix, fixed: np.ndarray, points: np.ndarray | None) -> None:
        """SuperLU or AMG setup with one BLAS thread (faster for their many small dense blocks)."""
        with threadpool_limits(limits=1):
            if self.backend == "superlu-nd":  # nested dissection: ~1.7x faster than COLAMD
                perm = order_free_dofs(A, self.free_dofs, np.asarray(points, dtype=float))
                self._lu = factor_with_order(self._A_ff.astype(np.float32) if self.single_precision else self._A_ff,
                                             perm)
            elif self.backend == "superlu-colamd":
                self._lu = spla.splu(self._A_ff.tocsc(), permc_spec="COLAMD")
            else:
                self._setup_amg(A, fixed, np.asarray(points, dtype=float))

    def _setup_amg(self, A: sp.csr_matrix, fixed: np.ndarray, points: np.ndarray) -> None:
        if points.shape != (self.n_dofs // 3, 3):
            raise InputError(f"points must have shape ({self.n_dofs // 3}, 3), got {points.shape}")
        modes = rigid_body_modes(points)
        whole_nodes = np.all(fixed.reshape(-1, 3) == fixed.reshape(-1, 3)[:, :1])
        if whole_nodes:
            # condensed system keeps complete nodes: 3x3 blocks, B = rigid modes of the free nodes
            system = self._A_ff.tobsr(blocksize=(3, 3))
            B = modes[self.free_dofs]
            self._padded = False
        else:
            # some nodes are only partly fixed (rollers): keep the full size, zero the fixed rows and
            # columns and put a scaled identity on their diagonal so the 3x3 block layout survives
            scale = float(np.median(A.diagonal()[~fixed])) if (~fixed).any() else 1.0
            keep = sp.diags((~fixed).astype(float))
            system = (keep @ A @ keep + sp.diags(scale * fixed.astype(float))).tocsr().tobsr(blocksize=(3, 3))
            B = modes
            self._padded = True
        self._amg, self._preconditioner = amg_preconditioner(system, B, kind=self.amg_kind)
        self._amg_system = system.tocsr()

    @property
    def n_free(self) -> int:
        return int(self.free_dofs.size)

    def solve(self, rhs: np.ndarray, prescribed: np.ndarray | None = None) -> np.ndarray:
        """Solve for the full displacement.

        rhs: (3n,) or (3n, k) load vectors (mN); prescribed: same shape (or (3n,) for all columns),
        Dirichlet values in mm, only the fixed dofs are read (default 0). Returns u (3n,) / (3n, k)
        in mm with the fixed dofs equal to their prescribed values.
        """
        rhs = np.asarray(rhs, dtype=float)
        single = rhs.ndim == 1
        if rhs.shape[0] != self.n_dofs or rhs.ndim > 2:
            raise InputError(f"rhs must have shape ({self.n_dofs},) or ({self.n_dofs}, k); got {rhs.shape}")
        R = rhs.reshape(self.n_dofs, -1)
        k = R.shape[1]
        U = np.zeros((self.n_dofs, k))
        if prescribed is not None:
            P = np.asarray(prescribed, dtype=float)
            P = np.broadcast_to(P.reshape(self.n_dofs, -1), (self.n_dofs, k))
            U[self.fixed_dofs] = P[self.fixed_dofs]
        b = R[self.free_dofs] - self._A_fc @ U[self.fixed_dofs]
        if self.backend == "pardiso":
            U[self.free_dofs] = self._solve_direct(b)
        else:
            with threadpool_limits(limits=1):
                U[self.free_dofs] = self._solve_direct(b) if self.method == "direct" else self._solve_amg(b)
        return U[:, 0] if single else U

    def _solve_direct(self, b: np.ndarray) -> np.ndarray:
        x = self._lu.solve(b)
        scale = np.maximum(np.linalg.norm(b, axis=0), 1e-300)
        residual = b - self._A_ff @ x
        self.last_iterations = []
        while self.single_precision and len(self.last_iterations) < 6 and b.size and np.all(np.isfinite(x)):
            if np.max(np.linalg.norm(residual, axis=0) / scale) <= 1e-10:
                break
            x = x + self._lu.solve(residual)  # iterative refinement in float64
            residual = b - self._A_ff @ x
            self.last_iterations.append(1)
        worst = float(np.max(np.linalg.norm(residual, axis=0) / scale)) if b.size else 0.0
        if not np.all(np.isfinite(x)) or worst > 1e-6:
            raise RuntimeError(f"direct solve failed (relative residual {worst:.2e}): the system is singular "
                               "or ill-conditioned; check that every mesh component is anchored "
                               "(mechanics.check_anchored) and that E and nu are sensible")
        return x

    def _solve_amg(self, b: np.ndarray) -> np.ndarray:
        self.last_iterations = []
        out = np.zeros_like(b)
        for col in range(b.shape[1]):
            rhs = b[:, col]
            if self._padded:
                full = np.zeros(self.n_dofs)
                full[self.free_dofs] = rhs
                rhs = full
            norm_b = np.linalg.norm(rhs)
            if norm_b == 0.0:
                self.last_iterations.append(0)
                continue
            iterations = [0]

            def count(_x: np.ndarray) -> None:
                iterations[0] += 1

            x, info = spla.cg(self._amg_system, rhs, rtol=self.rtol, atol=0.0, maxiter=self.maxiter,
                              M=self._preconditioner, callback=count)
            rel = np.linalg.norm(self._amg_system @ x - rhs) / norm_b
            self.last_iterations.append(iterations[0])
            if info != 0 or not np.isfinite(rel) or rel > 10 * self.rtol:
                raise RuntimeError(f"AMG-CG did not converge: {iterations[0]} iterations, relative residual "
                                   f"{rel:.2e} (target {self.rtol:.0e}); check that every mesh component is "
                                   "anchored (mechanics.check_anchored), or use method='direct'")
            out[:, col] = x[self.free_dofs] if self._padded else x
        logger.debug("AMG-CG iterations %s", self.last_iterations)
        return out


def _checked_amg_kind(kind: str) -> str:
    if kind not in AMG_KINDS:
        raise InputError(f"unknown AMG kind {kind!r}; use one of {', '.join(AMG_KINDS)}")
    return kind


def amg_preconditioner(system: sp.bsr_matrix, modes: np.ndarray, kind: str = "smoothed"):
    """pyamg aggregation hierarchy and CG preconditioner (a ``LinearOperator``) for an SPD
    elasticity system (BSR 3 x 3) with its rigid-body modes (k, 6) as near-null space: symmetric
    strength, block Gauss-Seidel, a direct solve below 300 unknowns. Returns (hierarchy, M).

    kind "smoothed": smoothed aggregation with pyamg's defaults (the modes improved by four
    Gauss-Seidel sweeps, Jacobi-smoothed prolongation), symmetric sweeps before and after the coarse
    correction, a V-cycle. The fewest CG iterations, for the fits whose hierarchy serves many
    load cases.
    kind "plain": plain aggregation of the modes as they are (tentative prolongation, not
    smoothed), one forward sweep before and one backward sweep after the coarse correction (still
    a symmetric preconditioner), a W-cycle. The setup is a sixth of the other's and each CG
    iteration cheaper (sparser coarse levels, half the sweeps), for a few more iterations: for a
    hierarchy that serves one solve (a Newton step). COPD 3's projected neo-Hookean Hessians
    with springs (``fine_hyperelastic``, 249 k dofs), setup + solve to 1e-6: 13.8 -> 5.3 s (11 ->
    15 CG iterations) at the first Newton step, 8.9 -> 3.8 s (6 -> 9) at the sixth; more in
    ``benchmarks/results/amg.md``."""
    import pyamg

    _checked_amg_kind(kind)
    common = {"B": modes, "symmetry": "hermitian", "strength": "symmetric", "max_coarse": 300, "coarse_solver": "splu"}
    if kind == "smoothed":
        sweeps = ("block_gauss_seidel", {"sweep": "symmetric"})
        hierarchy = pyamg.smoothed_aggregation_solver(system, presmoother=sweeps, postsmoother=sweeps, **common)
        return hierarchy, hierarchy.aspreconditioner(cycle="V")
    hierarchy = pyamg.smoothed_aggregation_solver(system, smooth=None, improve_candidates=None,
                                                  presmoother=("block_gauss_seidel", {"sweep": "forward"}),
                                                  postsmoother=("block_gauss_seidel", {"sweep": "backward"}), **common)
    return hierarchy, hierarchy.aspreconditioner(cycle="W")


def make_solver(A: sp.spmatrix, fixed_dofs: np.ndarray, method: str = "auto",
                points: np.ndarray | None = None, **kwargs) -> LinearSolver:
    """Build a ``LinearSolver`` for A (3n, 3n) with the given fixed dofs (indices or mask).

    method: "auto" (direct up to ``PARDISO_DIRECT_MAX_DOFS`` free dofs with PARDISO,
    ``DIRECT_MAX_DOFS`` with SuperLU, AMG-CG above), "direct" or "amg".
    points (n, 3) LPS mm are needed for AMG (rigid-body modes) and for "auto" to choose AMG.
    Extra keyword arguments (rtol, maxiter, direct_max_dofs, progress, single_precision,
    direct_backend, amg_kind) go to ``LinearSolver``.
    """
    return LinearSolver(A, fixed_dofs, method=method, points=points, **kwargs)


def newton_step_solver(solver: LinearSolver | None, A: sp.spmatrix, fixed_dofs: np.ndarray, method: str = "auto",
                       points: np.ndarray | None = None) -> LinearSolver:
    """The solver for a Newton step's matrix A (3n, 3n), given the last step's solver (None at the
    first step; same mesh, so the same sparsity, and the same fixed dofs). PARDISO refactors A in
    the symbolic analysis it kept; the other backends are set up anew, AMG with plain aggregation
    (``amg_preconditioner``: its hierarchy serves one solve). points (n, 3) LPS mm: AMG's
    rigid-body modes."""
    if solver is not None and solver.backend == "pardiso":
        solver.refactor(A)
        return solver
    return make_solver(A, fixed_dofs, method=method, points=points, amg_kind="plain")


def node_dofs(nodes: np.ndarray, components: tuple[int, ...] = (0, 1, 2)) -> np.ndarray:
    """Dof indices (sorted) of the given components (0=x, 1=y, 2=z) of nodes (indices or mask)."""
    nodes = np.asarray(nodes)
    if nodes.dtype == bool:
        nodes = np.flatnonzero(nodes)
    return np.sort((3 * nodes.astype(np.int64)[:, None] + np.asarray(components)[None, :]).ravel())


# --------------------------------------------------------------------------------------------
# Kinematics per element
# --------------------------------------------------------------------------------------------

def element_gradient_operators(mesh: TetMesh) -> np.ndarray:
    """Gradients (m, 4, 3) in 1/mm, world (LPS) axes, of the four P1 shape functions of each tet."""
    p = mesh.points[mesh.tets]  # (m, 4, 3)
    jac = np.swapaxes(p[:, 1:] - p[:, :1], 1, 2)  # columns p_i - p_0, (m, 3, 3)
    inv = np.linalg.inv(jac)  # rows: gradients of barycentric coordinates 1..3
    return np.concatenate([-inv.sum(axis=1, keepdims=True), inv], axis=1)


def displacement_gradient(mesh: TetMesh, u: np.ndarray, gradients: np.ndarray | None = None) -> np.ndarray:
    """Displacement gradient (m, 3, 3), du_a/dX_b per element, of nodal u (n, 3) or (3n,) mm, in
    the mesh's axes (LPS: a, b = x, y, z).

    ``gradients`` (m, 4, 3) from ``element_gradient_operators`` may be passed to avoid recomputing.
    """
    u = np.asarray(u, dtype=float).reshape(-1, 3)
    g = element_gradient_operators(mesh) if gradients is None else gradients
    return np.matmul(np.swapaxes(u[mesh.tets], 1, 2), g)  # sum_i u_ia g_ib; 2.6x einsum's speed


def determinant(F: np.ndarray) -> np.ndarray:
    """det F (m,) of 3x3 matrices F (m, 3, 3), expanded along the first row (5x faster than
    ``np.linalg.det``'s batched LU for many small matrices)."""
    a, b, c = F[:, 0, 0], F[:, 0, 1], F[:, 0, 2]
    d, e, f = F[:, 1, 0], F[:, 1, 1], F[:, 1, 2]
    g, h, i = F[:, 2, 0], F[:, 2, 1], F[:, 2, 2]
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


def inverse(F: np.ndarray) -> np.ndarray:
    """F^-1 (m, 3, 3) of invertible 3x3 matrices F (m, 3, 3), as cof(F)' / det F: 2.5-3x faster than
    ``np.linalg.inv``'s batched LU on many small matrices, as accurate for the well-conditioned
    deformation gradients of a mesh whose tets are not inverted."""
    return np.swapaxes(cofactor(F), 1, 2) / determinant(F)[:, None, None]


def cofactor(F: np.ndarray) -> np.ndarray:
    """Cofactor matrices cof F = det(F) F^-T (m, 3, 3) of F (m, 3, 3): defined, and cheap, also
    where F is singular (d det F / d F = cof F)."""
    r0, r1, r2 = F[:, 0], F[:, 1], F[:, 2]
    return np.stack([np.cross(r1, r2), np.cross(r2, r0), np.cross(r0, r1)], axis=1)


def gradient_jump_matrix(mesh: TetMesh) -> sp.csr_matrix:
    """The penalty P (3n, 3n) of the jumps of the displacement gradient across interior faces,

        u' P u = sum_f A_f h_f |[grad u]_f|^2 / V,

    with A_f the face area, h_f the distance between the two tet centroids and V the mesh volume:
    a discrete H2 seminorm (continuous interior penalty) in units of strain^2, which is zero for
    any affine u, about mean |grad u|^2 for element-scale noise and O(h^2 |D^2 u|^2) for smooth u.
    For continuous P1 fields only the normal derivative jumps, so each face gives one row per
    displacement component, (grad_a u - grad_b u) n_f, over the five nodes of its two tets; the
    components do not mix, so P is the scalar penalty times the 3x3 identity per node pair."""
    faces, left, right = interior_faces(mesh.tets)
    p = mesh.points
    normal = np.cross(p[faces[:, 1]] - p[faces[:, 0]], p[faces[:, 2]] - p[faces[:, 0]])
    area = 0.5 * np.linalg.norm(normal, axis=1)
    normal /= 2.0 * area[:, None]
    centroid = p[mesh.tets].mean(axis=1)
    distance = np.linalg.norm(centroid[left] - centroid[right], axis=1)
    volume = float(tet_signed_volumes(p, mesh.tets).sum())
    g = element_gradient_operators(mesh)
    coef = np.concatenate([np.einsum("fid,fd->fi", g[left], normal),
                           -np.einsum("fid,fd->fi", g[right], normal)], axis=1)  # (f, 8)
    nodes = np.concatenate([mesh.tets[left], mesh.tets[right]], axis=1)  # (f, 8)
    rows = np.repeat(np.arange(len(faces)), 8)
    jump = sp.csr_matrix((coef.ravel(), (rows, nodes.ravel())), shape=(len(faces), mesh.n_nodes))
    scalar = jump.T @ jump.multiply((area * distance / volume)[:, None])  # (n, n), one component
    return sp.kron(scalar, sp.identity(3), format="csr")  # interleaved dofs: 3 a + component


# --------------------------------------------------------------------------------------------
# Large deformation: compressible neo-Hookean (scikit-fem example 43)
# --------------------------------------------------------------------------------------------

def _tet_dofs(tets: np.ndarray) -> np.ndarray:
    """(m, 12) interleaved dofs of each tet's nodes: local dof 3 a + i is 3 * tets[:, a] + i."""
    return (3 * tets[:, :, None] + np.arange(3)).reshape(-1, 12)


def neo_hookean_energy(F: np.ndarray, lam: np.ndarray, mu: np.ndarray, volumes: np.ndarray) -> float:
    """Stored energy sum_e V_e psi(F_e) (kPa mm^3 = uJ) of the compressible neo-Hookean material
    psi = mu/2 (tr F'F - 3) - mu ln J + lam/2 ln^2 J; F (m, 3, 3), lam, mu (kPa) and reference
    volumes (mm^3) (m,). Infinite when any element is inverted (J <= 0), which is what a line
    search needs to keep every element the right way out."""
    J = determinant(F)
    if np.any(J <= 0):
        return np.inf
    ln_J = np.log(J)
    psi = 0.5 * mu * (np.einsum("mij,mij->m", F, F) - 3.0) - mu * ln_J + 0.5 * lam * ln_J**2
    return float(np.sum(volumes * psi))


def neo_hookean_forces(mesh: TetMesh, gradients: np.ndarray, F: np.ndarray, F_inv: np.ndarray, ln_J: np.ndarray,
                       lam: np.ndarray, mu: np.ndarray, volumes: np.ndarray) -> np.ndarray:
    """Internal nodal forces (3n,) mN, interleaved: the derivative of ``neo_hookean_energy`` with
    respect to the nodal displacements, f[a i] = V P_ij G_a,j with the first Piola-Kirchhoff
    stress P = mu F + (lam ln J - mu) F^-T, in closed form for P1 tets (the tests check it
    against the same residual in scikit-fem's form language). gradients (m, 4, 3) 1/mm;
    F, F_inv (m, 3, 3); ln_J, lam, mu, reference volumes (m,)."""
    P = mu[:, None, None] * F + (lam * ln_J - mu)[:, None, None] * np.swapaxes(F_inv, 1, 2)
    local = volumes[:, None, None] * np.einsum("mij,maj->mai", P, gradients)  # (m, 4, 3)
    return np.bincount(_tet_dofs(mesh.tets).ravel(), local.ravel(), minlength=3 * mesh.n_nodes)


@dataclass(frozen=True)
class TetBlockPattern:
    """Where the 12 x 12 blocks of P1 tets land in a (3n, 3n) CSR matrix with interleaved dofs.

    ``indptr`` and ``indices`` (sorted in each row) are the matrix's CSR structure; ``positions``
    (m * 144,) int32 holds, at e * 144 + 12 (3 a + i) + 3 b + k, the data index of entry
    (3 tets[e, a] + i, 3 tets[e, b] + k). Built once per mesh by ``tet_block_pattern``; each
    assembly is then one bincount per chunk, with none of the sorting a COO-to-CSR sum repeats
    (a Newton loop assembles one tangent per iteration on the same mesh).
    """

    indptr: np.ndarray
    indices: np.ndarray
    positions: np.ndarray
    n_dofs: int

    def assemble(self, chunks: Iterable[tuple[int, np.ndarray]]) -> sp.csr_matrix:
        """The sum of element blocks given in chunks (index of the chunk's first tet, blocks
        (k, 12, 12)), as a CSR matrix of this pattern (entries that sum to zero are kept)."""
        data = np.zeros(len(self.indices))
        for start, blocks in chunks:
            where = self.positions[144 * start: 144 * (start + len(blocks))]
            data += np.bincount(where, blocks.ravel(), minlength=len(data))
        matrix = sp.csr_matrix((data, self.indices, self.indptr), shape=(self.n_dofs, self.n_dofs))
        matrix.has_sorted_indices = True
        return matrix


def tet_block_pattern(tets: np.ndarray, n_nodes: int) -> TetBlockPattern:
    """The ``TetBlockPattern`` of tets (m, 4) on n_nodes nodes: every pair of nodes that share a
    tet couples all three components of both (the node blocks of ``_tet_dofs``)."""
    tets = np.asarray(tets, dtype=np.int64)
    m = len(tets)
    first = np.repeat(tets, 4, axis=1).ravel()  # node pair (a, b) of tet e at e * 16 + 4 a + b
    second = np.tile(tets, (1, 4)).ravel()
    pairs, pair_of = np.unique(first * n_nodes + second, return_inverse=True)
    degree = np.bincount(pairs // n_nodes, minlength=n_nodes)  # neighbours of each node, itself included
    node_start = np.concatenate([[0], np.cumsum(degree)])
    row_length = np.repeat(3 * degree, 3)  # dof row 3 a + i: all three components of a's neighbours
    indptr = np.concatenate([[0], np.cumsum(row_length)])
    index = np.int32 if indptr[-1] < np.iinfo(np.int32).max else np.int64  # scipy's own choice
    indptr = indptr.astype(index)
    rank = (pair_of.ravel() - node_start[first]).astype(index).reshape(m, 4, 1, 4, 1)  # b among a's neighbours
    neighbour_dofs = (3 * (pairs % n_nodes)[:, None] + np.arange(3)).ravel()
    segment = np.repeat(np.repeat(3 * node_start[:-1], 3), row_length)
    indices = neighbour_dofs[segment + np.arange(indptr[-1]) - np.repeat(indptr[:-1], row_length)]
    row_start = indptr[3 * tets[:, :, None] + np.arange(3)][:, :, :, None, None]
    positions = row_start + 3 * rank + np.arange(3, dtype=index)  # (m, 4, 3, 4, 3)
    return TetBlockPattern(indptr, indices.astype(index), positions.ravel(), 3 * n_nodes)


def _psd_part(blocks: np.ndarray) -> np.ndarray:
    """The nearest positive semi-definite matrices (k, d, d) of symmetric blocks: negative
    eigenvalues set to zero."""
    eigenvalues, vectors = np.linalg.eigh(blocks)
    return np.einsum("mij,mj,mkj->mik", vectors, np.maximum(eigenvalues, 0.0), vectors)


def _symmetric_eigenvalues_3x3(A: np.ndarray) -> np.ndarray:
    """Eigenvalues (m, 3), ascending, of symmetric 3 x 3 matrices A (m, 3, 3), in closed form
    (the trigonometric solution of the characteristic cubic): about ten times faster than
    ``np.linalg.eigvalsh`` on many small matrices, to about 1e-8 of the largest eigenvalue where
    two of them nearly coincide (1e-15 elsewhere)."""
    q = np.trace(A, axis1=1, axis2=2) / 3.0
    B = A - q[:, None, None] * np.eye(3)
    p = np.sqrt(np.einsum("mij,mij->m", B, B) / 6.0)
    safe = np.where(p > 0, p, 1.0)
    r = np.clip(determinant(B / safe[:, None, None]) / 2.0, -1.0, 1.0)
    phi = np.arccos(r) / 3.0
    largest = q + 2.0 * p * np.cos(phi)
    smallest = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    return np.stack([smallest, 3.0 * q - largest - smallest, largest], axis=1)


#: Relative margin by which ``_convex_elements`` wants an element's smallest eigenvalue of dP/dF
#: clear of zero before it skips the projection (covers the closed-form eigenvalues' rounding).
CONVEXITY_MARGIN = 1e-3


def _convex_elements(F_inv: np.ndarray, lam: np.ndarray, mu: np.ndarray, ln_J: np.ndarray) -> np.ndarray:
    """True (m,) where the neo-Hookean stress derivative dP/dF (9 x 9) of the tet is positive
    definite. The element tangent is V B' (dP/dF) B with B (9 x 12) onto all of F's space, so it
    is positive semi-definite exactly then, and projecting it would change nothing. In the
    principal frame of F (singular values sigma_i, s_i = 1 / sigma_i those of F^-1) dP/dF splits
    into the pairs (ij, ji), i < j, with eigenvalues mu +- c s_i s_j, c = mu - lam ln J, and the
    block mu I + c diag(s_i^2) + lam s s' (Smith, de Goes & Kim 2019, "Analytic eigensystems for
    isotropic distortion energies"): the pairs are positive when mu > |c| s_2 s_3 (the two largest
    s), the block when its smallest eigenvalue is. Within ``CONVEXITY_MARGIN`` of either bound the
    tet counts as not convex."""
    e = np.maximum(_symmetric_eigenvalues_3x3(np.einsum("mij,mkj->mik", F_inv, F_inv)), 0.0)  # s_i^2
    s = np.sqrt(e)
    c = mu - lam * ln_J
    pairs = mu > (1.0 + CONVEXITY_MARGIN) * np.abs(c) * s[:, 1] * s[:, 2]
    block = lam[:, None, None] * s[:, :, None] * s[:, None, :] + np.einsum("mi,ij->mij", mu[:, None] + c[:, None] * e,
                                                                             np.eye(3))
    spectrum = _symmetric_eigenvalues_3x3(block)
    return pairs & (spectrum[:, 0] > CONVEXITY_MARGIN * spectrum[:, 2])


def _tangent_blocks(G: np.ndarray, F_inv: np.ndarray, volumes: np.ndarray, lam: np.ndarray, mu: np.ndarray,
                    ln_J: np.ndarray) -> np.ndarray:
    """Element tangents (m, k, 3, k, 3) of ``neo_hookean_tangent``'s formula for gradients G
    (m, k, 3) of k shape functions (k = 4 for the tet's nodes). The two outer products of g are
    broadcast products into one array and the mu G.G term is added on its i = k diagonal: 1.7x
    the speed of the same sums as einsums (the same values to round-off)."""
    g = np.matmul(G, F_inv)  # g_a = G_a F^-1, (m, k, 3)
    shear = (volumes * (mu - lam * ln_J))[:, None, None] * g
    ke = np.multiply(shear[:, :, None, None, :], np.swapaxes(g, 1, 2)[:, None, :, :, None])  # g_a,k g_b,i
    ke += np.multiply(((volumes * lam)[:, None, None] * g)[:, :, :, None, None], g[:, None, None, :, :])  # g_a,i g_b,k
    dots = (volumes * mu)[:, None, None] * np.matmul(G, np.swapaxes(G, 1, 2))  # V mu G_a . G_b, (m, k, k)
    for i in range(3):
        ke[:, :, i, :, i] += dots
    return ke


def _projected_blocks(G: np.ndarray, F_inv: np.ndarray, volumes: np.ndarray, lam: np.ndarray, mu: np.ndarray,
                      ln_J: np.ndarray) -> np.ndarray:
    """The positive semi-definite parts (m, 4, 3, 4, 3) of the element tangents of tets with
    gradients G (m, 4, 3). G = Q R with orthonormal Q (4 x 3): the element matrix is Q (x) I times
    the 9 x 9 matrix of the same form with R's rows as gradients, so its positive part is that of
    the 9 x 9 one, mapped back (the translations stay its null space): the same result as the
    12 x 12 eigendecomposition, in half the time."""
    q, r = np.linalg.qr(G)
    reduced = _psd_part(_tangent_blocks(r, F_inv, volumes, lam, mu, ln_J).reshape(-1, 9, 9))
    return np.einsum("map,mpiqk,mbq->maibk", q, reduced.reshape(-1, 3, 3, 3, 3), q, optimize=True)


def neo_hookean_tangent(mesh: TetMesh, gradients: np.ndarray, F_inv: np.ndarray, ln_J: np.ndarray,
                        lam: np.ndarray, mu: np.ndarray, chunk_size: int = ASSEMBLY_CHUNK,
                        project: bool = False, pattern: TetBlockPattern | None = None) -> sp.csr_matrix:
    """Consistent tangent (3n, 3n) of the neo-Hookean residual, in closed form for P1 tets.

    With one integration point per tet (F constant), the derivative of P : grad v in the direction
    of grad du gives, for nodes a, b and components i, k, with G_a the shape-function gradient
    (``gradients`` (m, 4, 3), 1/mm) and g_a = G_a F^-1:
    K[a i, b k] = V (mu delta_ik G_a . G_b + (mu - lam ln J) g_a,k g_b,i + lam g_a,i g_b,k).
    F_inv (m, 3, 3), ln_J, lam, mu (m,) per tet. Evaluated in chunks of ``chunk_size`` tets and
    summed into the mesh's ``TetBlockPattern`` (``pattern``: pass the one of ``tet_block_pattern``
    when assembling repeatedly on one mesh; built here otherwise). 4x faster than the same form
    evaluated by scikit-fem's form language (48 k tets: 0.50 instead of 2.15 s per assembly), which
    the tests use as the oracle.
    project: replace each element's 12 x 12 matrix by its positive semi-definite part (projected
    Newton, Teran et al. 2005): far from the reference the neo-Hookean energy is not convex and its
    tangent can be indefinite, where a Cholesky factor fails and a Newton step need not descend.
    Only the tets whose dP/dF is not positive definite (``_convex_elements``; 3 % of them on a
    fitted COPD lung) are projected, by ``_projected_blocks``; the others' matrices are already
    positive semi-definite, so the result is the same as projecting every element.
    """
    volumes = np.abs(tet_signed_volumes(mesh.points, mesh.tets))
    pattern = tet_block_pattern(mesh.tets, mesh.n_nodes) if pattern is None else pattern

    def chunks():
        for start in range(0, mesh.n_tets, chunk_size):
            idx = slice(start, start + chunk_size)
            material = (volumes[idx], lam[idx], mu[idx], ln_J[idx])
            ke = _tangent_blocks(gradients[idx], F_inv[idx], *material)
            if project:
                bent = np.flatnonzero(~_convex_elements(F_inv[idx], *material[1:]))
                if len(bent):
                    ke[bent] = _projected_blocks(gradients[idx][bent], F_inv[idx][bent],
                                                 *(value[bent] for value in material))
            yield start, ke.reshape(-1, 12, 12)

    return pattern.assemble(chunks())


def solve_neo_hookean(mesh: TetMesh, E: float | np.ndarray, nu: float | np.ndarray, fixed_dofs: np.ndarray,
                      load: np.ndarray, prescribed: np.ndarray | None = None, n_steps: int = 4,
                      tol: float = 1e-8, max_newton: int = 25, method: str = "auto",
                      progress: Progress = None, initial: np.ndarray | None = None) -> np.ndarray:
    """Large-deformation static solve with a compressible neo-Hookean material.

    psi = mu/2 (tr C - 3) - mu ln J + lam/2 (ln J)^2 with the Lamé parameters of (E kPa, nu), which
    coincides with linear elasticity for small strains. load: (3n,) nodal forces in mN applied as
    dead loads on the reference (EE) configuration (e.g. ``B @ q`` of a reference pressure);
    prescribed: (3n,) Dirichlet values in mm (only fixed dofs are read; default 0). Both are ramped
    in ``n_steps`` equal increments; inside each step Newton iterations (Dirichlet increments by
    condensation) run until ||du|| <= tol * ||u||. initial: (3n,) starting state (default 0, the
    undeformed mesh); the fixed dofs then ramp from its values to ``prescribed`` (so initial =
    prescribed on them and ``n_steps=1`` relaxes only the free dofs, e.g. from a linear solution);
    the load still ramps from zero, so give an initial state that carries no load.
    Returns u (3n,) mm, interleaved.
    Raises RuntimeError if an element inverts (J <= 0) or Newton does not converge: use more steps.
    """
    m = mesh.n_tets
    check_material(E, nu, m)
    lam, mu = lame_parameters(E, nu)
    lam, mu = np.broadcast_to(lam, (m,)), np.broadcast_to(mu, (m,))
    gradients = element_gradient_operators(mesh)
    volumes = np.abs(tet_signed_volumes(mesh.points, mesh.tets))
    pattern = tet_block_pattern(mesh.tets, mesh.n_nodes)
    n_dofs = 3 * mesh.n_nodes
    load = np.asarray(load, dtype=float).reshape(n_dofs)
    target = np.zeros(n_dofs) if prescribed is None else np.asarray(prescribed, dtype=float).reshape(n_dofs)
    u = np.zeros(n_dofs) if initial is None else np.array(initial, dtype=float).reshape(n_dofs)
    start = u.copy()

    def kinematics(u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """F, F^-1 (m, 3, 3) and ln J (m,) at the displacement u."""
        F = displacement_gradient(mesh, u, gradients) + np.eye(3)
        J = determinant(F)
        if np.any(J <= 0):
            raise RuntimeError(f"neo-Hookean solve: {int(np.sum(J <= 0))} elements inverted (J <= 0); "
                               f"increase n_steps (now {n_steps}) or reduce the load")
        return F, inverse(F), np.log(J)

    F, F_inv, ln_J = kinematics(u)
    solver = None
    for step in range(1, n_steps + 1):
        c = step / n_steps
        for iteration in range(1, max_newton + 1):
            internal = neo_hookean_forces(mesh, gradients, F, F_inv, ln_J, lam, mu, volumes)
            tangent = neo_hookean_tangent(mesh, gradients, F_inv, ln_J, lam, mu, pattern=pattern)
            solver = newton_step_solver(solver, tangent, fixed_dofs, method=method,
                                        points=mesh.points + u.reshape(-1, 3))
            du = solver.solve(c * load - internal, prescribed=start + c * (target - start) - u)
            u = u + du
            F, F_inv, ln_J = kinematics(u)
            norm_du, norm_u = np.linalg.norm(du), np.linalg.norm(u)
            logger.debug("neo-Hookean step %d/%d, Newton %d: |du| = %.3e", step, n_steps, iteration, norm_du)
            if norm_du <= tol * max(norm_u, 1e-300):
                break
        else:
            raise RuntimeError(f"neo-Hookean Newton did not converge in load step {step}/{n_steps} after "
                               f"{max_newton} iterations (|du|/|u| = {norm_du / max(norm_u, 1e-300):.1e}); "
                               "increase n_steps")
        if progress is not None:
            progress(step / n_steps, f"neo-Hookean load step {step}/{n_steps} ({iteration} Newton iterations)")
    return u
