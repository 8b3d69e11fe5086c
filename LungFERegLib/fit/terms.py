"""Data terms the fits share, each as a small object or function with its energy, gradient and
Gauss-Newton contributions.

- Symmetric point-to-plane mismatch (``linearised_mismatch``), the least-squares residual rows of
  the load fits (coarse and pressure field), both directions:

    forward  (EE -> EI): r_s = n(q_s) . (x_s - q_s),  q_s the EI vertex nearest x_s = X_s + u_s
    backward (EI -> EE): r_t = n_t . (x_s(t) - y_t),   x_s(t) the deformed EE node nearest y_t

  each weighted by the square root of its share of the surface area.
- Which correspondences count, in every term below: ``field_of_view.forward_kept`` (an EE node on
  the EE cut, whose nearest EI vertex is on the EI cut, or that has moved out of the EI view pulls
  nothing) and ``backward_kept`` (an EI vertex on the EI cut, or nearest to an EE node on the EE
  cut, pulls nothing): the caps that close a lung cut by its grid are not lung surface. Weights are
  shares of the matchable area. With no cut every correspondence counts.
- Sliding surface springs (``SpringPlanes``, found by ``spring_planes`` at the current
  correspondences): the quadratic energy of the springs, displacement and hyperelastic steps and
  the surface term of the image step (``surface_spring_system``).
- ``LinearResiduals``: any term linear in the nodal displacement, r = A u - b with weights, e.g.
  matched points (landmarks) interpolated in their tets. ``FitProblem.terms`` holds such terms and
  every step adds them to its own objective (``extra_*`` below); their Hessians join the solvers
  as a ``fem.LowRank`` (``extra_low_rank``), not as sparse matrices: a point's mean over the nodes
  around it couples all of them, tens of millions of entries.
- The image mismatch lives with the image step (``image_mismatch.ImageMismatch``).

Positions LPS mm (n, 3); dofs interleaved per node (3n,); spring weights mN/mm, energies uJ.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from ..fem.solvers import LowRank, stacked_low_rank
from ..field_of_view import backward_kept, forward_kept
from .problem import SurfaceNodes, TargetSurface


def _sum_by_node(index: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """Sum rows of values (p, ...) into n bins by index (p,) (a vectorised scatter-add)."""
    flat = values.reshape(len(index), int(np.prod(values.shape[1:])))
    out = np.stack([np.bincount(index, flat[:, c], minlength=n) for c in range(flat.shape[1])], axis=1)
    return out.reshape(n, *values.shape[1:])


def linearised_mismatch(positions: np.ndarray, sensitivities: np.ndarray, surf: SurfaceNodes,
                        target: TargetSurface, target_tree: cKDTree) -> tuple[np.ndarray, np.ndarray, float]:
    """Point-to-plane residuals at the current surface positions (b, 3) LPS mm and their derivative
    with respect to the unknown magnitudes, sensitivities (b, 3, k) = d x_s / d a (mm per unit).

    Returns (jacobian (r, k), residual (r,), rms_mm). The forward terms are one row per EE node.
    The backward terms of all EI vertices whose nearest EE node is s form the quadratic
    x_s' A_s x_s - 2 b_s' x_s + c with A_s = sum w n n', which is written exactly (up to the
    constant) as three rows per node, Lambda^1/2 Q' x_s - Lambda^-1/2 Q' b_s (A_s = Q Lambda Q').
    Weights are sqrt(area share / 2) of the matchable area, 0 for the correspondences that do not
    count (``forward_kept``, ``backward_kept``), so rms_mm^2 is the area-weighted mean squared
    distance of both directions over those that do.
    """
    _, fwd = target_tree.query(positions)
    n_f = target.normals[fwd]
    kept_f = forward_kept(positions, surf.matchable, fwd, target.matchable, target.view)
    w_f = np.sqrt(0.5 * np.where(kept_f, surf.areas, 0.0) / surf.matchable_area_mm2)
    r_f = np.einsum("ij,ij->i", n_f, positions - target.points[fwd]) * w_f
    j_f = np.einsum("ij,ijk->ik", n_f, sensitivities) * w_f[:, None]

    _, bwd = cKDTree(positions).query(target.points)
    kept_b = backward_kept(target.matchable, bwd, surf.matchable)
    w2 = 0.5 * np.where(kept_b, target.areas, 0.0) / target.matchable_area_mm2
    n_b = target.normals
    plane_offset = np.einsum("ij,ij->i", n_b, target.points)
    distances = np.einsum("ij,ij->i", n_b, positions[bwd]) - plane_offset
    counted = 1.0 if kept_f.all() and kept_b.all() else float(np.sum(w_f**2) + np.sum(w2))
    rms = float(np.sqrt((np.sum(r_f**2) + np.sum(w2 * distances**2)) / max(counted, 1e-300)))
    b = len(positions)
    a_s = _sum_by_node(bwd, w2[:, None, None] * n_b[:, :, None] * n_b[:, None, :], b)
    b_s = _sum_by_node(bwd, (w2 * plane_offset)[:, None] * n_b, b)
    eigenvalues, q = np.linalg.eigh(a_s)
    keep = eigenvalues > 1e-12 * max(eigenvalues.max(), 1e-300)
    root = np.sqrt(np.where(keep, eigenvalues, 0.0))
    inv_root = np.where(keep, 1.0 / np.where(keep, root, 1.0), 0.0)
    qt_x = np.einsum("sji,sj->si", q, positions)
    qt_b = np.einsum("sji,sj->si", q, b_s)
    r_b = (root * qt_x - inv_root * qt_b)[keep]
    j_b = (root[:, :, None] * np.einsum("sji,sjk->sik", q, sensitivities))[keep]
    return np.vstack([j_f, j_b]), np.concatenate([r_f, r_b]), rms


def _closest_on_planes(positions: np.ndarray, surf: SurfaceNodes, target: TargetSurface,
                       tree: cKDTree) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Projection of each position (b, 3) of the nodes of ``surf`` onto the tangent plane of its
    nearest target vertex; returns (targets (b, 3), normals (b, 3), kept (b,) bool: the nodes whose
    correspondence counts, ``field_of_view.forward_kept``)."""
    _, idx = tree.query(positions)
    n = target.normals[idx]
    distance = np.einsum("ij,ij->i", n, positions - target.points[idx])
    kept = forward_kept(positions, surf.matchable, idx, target.matchable, target.view)
    return positions - distance[:, None] * n, n, kept


@dataclass(frozen=True)
class SpringPlanes:
    """Point-to-plane springs: spring c pulls mesh node ``nodes[c]`` towards the plane
    n_c . x = offset_c (unit normals (c, 3), offsets (c,) mm, LPS) with stiffness ``weights[c]``
    (mN/mm); energy sum_c weights_c / 2 (n_c . x - offset_c)^2 (uJ) at the deformed positions x."""

    nodes: np.ndarray
    normals: np.ndarray
    offsets: np.ndarray
    weights: np.ndarray

    def energy(self, points: np.ndarray) -> float:
        """Spring energy (uJ) at deformed node positions (n, 3) LPS mm."""
        gap = np.einsum("ij,ij->i", self.normals, points[self.nodes]) - self.offsets
        return float(0.5 * np.sum(self.weights * gap**2))

    def gradient(self, points: np.ndarray) -> np.ndarray:
        """d energy / d x (3n,) mN, interleaved, at deformed node positions (n, 3)."""
        gap = np.einsum("ij,ij->i", self.normals, points[self.nodes]) - self.offsets
        return _sum_by_node(self.nodes, (self.weights * gap)[:, None] * self.normals, len(points)).ravel()

    def hessian(self, n_nodes: int) -> sp.csr_matrix:
        """d^2 energy / d x^2 (3n, 3n) mN/mm: sum_c weights_c n_c n_c' on the node blocks."""
        blocks = self.weights[:, None, None] * self.normals[:, :, None] * self.normals[:, None, :]
        dofs = 3 * self.nodes[:, None] + np.arange(3)
        rows = np.repeat(dofs[:, :, None], 3, axis=2)
        return sp.csr_matrix((blocks.ravel(), (rows.ravel(), np.swapaxes(rows, 1, 2).ravel())),
                             shape=(3 * n_nodes, 3 * n_nodes))


def spring_planes(positions: np.ndarray, surf: SurfaceNodes, target: TargetSurface, tree: cKDTree,
                  forward_weights: np.ndarray, backward_weights: np.ndarray | None = None,
                  fixed_positions: np.ndarray | None = None, fixed_reach_mm: float = np.inf,
                  far_power: float = 0.0, far_scale_mm: float = 1.0,
                  plane_reach_mm: float | None = None, far_forward: bool = False) -> SpringPlanes:
    """The springs of the current correspondences, surface positions (b, 3) LPS mm of ``surf``:
    forward, each surface node to the tangent plane of its nearest EI vertex (weights (b,) mN/mm);
    with ``backward_weights`` (p,) also backward, each EI vertex's tangent plane pulling the surface
    node nearest to it. Forward springs alone let the EE surface slide along the EI surface but
    never reach into EI parts that no EE node is near (a recess the EE lung does not fill yet);
    backward springs pull a node into each of them. EI vertices nearer to one of the fixed
    boundary nodes (``fixed_positions`` (f, 3) LPS mm) than to any surface node, and within
    ``fixed_reach_mm`` of it, pull nothing: the hilum already matches them, and pulling its free
    neighbours onto it would only distort the lung around it. EI vertices farther away pull their
    nearest free node even when a fixed node is nearer: no fixed node can reach them.
    far_power p > 0: an EI vertex at distance d > ``far_scale_mm`` from the node it pulls pulls
    (d / far_scale_mm)^p times harder, so that the worst-fitted points (the Hausdorff distance),
    not only the mean, drive the fit (an iteratively reweighted step toward the energy d^(2 + p)).
    far_forward: the forward springs too, by the distance d from the node to its nearest EI vertex
    (a node left far off the EI surface, the other half of the Hausdorff distance).
    plane_reach_mm r: a tangent plane stands for the surface only near its vertex. Where the node
    lies more than r from the vertex along the plane, the node is past a rim of the surface (an EI
    fin or recess the predicted surface does not cover, or the reverse), where a plane spring
    pulls it nowhere; there the spring's normal turns toward the line from the node to the vertex,
    fully at 2r (linearly in between), so that it pulls the node to the vertex. None: planes only.
    Only the correspondences that count have springs (``field_of_view.forward_kept``,
    ``backward_kept``): none from or to the caps of a lung cut by its grid."""
    def far_stiffened(weights: np.ndarray, distance: np.ndarray) -> np.ndarray:  # far_power's rule, both ways
        return np.asarray(weights, dtype=float) * np.maximum(1.0, distance / far_scale_mm) ** far_power

    to_target, nearest = tree.query(positions)
    kept = forward_kept(positions, surf.matchable, nearest, target.matchable, target.view)
    nearest = nearest[kept]
    normals, points, nodes = target.normals[nearest], target.points[nearest], surf.nodes[kept]
    weights = (far_stiffened(forward_weights, to_target) if far_forward
               else np.asarray(forward_weights, dtype=float))[kept]
    pulled_from = positions[kept]
    if backward_weights is not None:
        fixed = np.empty((0, 3)) if fixed_positions is None else np.asarray(fixed_positions, dtype=float)
        to_free, pulled = cKDTree(positions).query(target.points)
        free = backward_kept(target.matchable, pulled, surf.matchable)
        if len(fixed):
            to_fixed, _ = cKDTree(fixed).query(target.points)
            free &= ~((to_fixed < to_free) & (to_fixed <= fixed_reach_mm))
        backward = far_stiffened(backward_weights, to_free)
        normals = np.vstack([normals, target.normals[free]])
        points = np.vstack([points, target.points[free]])
        nodes = np.concatenate([nodes, surf.nodes[pulled[free]]])
        weights = np.concatenate([weights, backward[free]])
        pulled_from = np.vstack([pulled_from, positions[pulled[free]]])
    if plane_reach_mm is not None:
        normals = _toward_sight(normals, points - pulled_from, plane_reach_mm)
    return SpringPlanes(nodes, normals, np.einsum("ij,ij->i", normals, points), np.asarray(weights, dtype=float))


def _toward_sight(normals: np.ndarray, offsets: np.ndarray, reach_mm: float) -> np.ndarray:
    """Unit spring directions (c, 3): the plane normals (c, 3) where the offsets (c, 3) mm from
    node to vertex run within ``reach_mm`` of the normal line, the line of sight (on the normal's
    side) where they run 2 reach_mm or more away from it along the plane, linearly blended between."""
    along = np.einsum("ij,ij->i", normals, offsets)
    tangential = np.linalg.norm(offsets - along[:, None] * normals, axis=1)
    blend = np.clip(tangential / reach_mm - 1.0, 0.0, 1.0)[:, None]
    length = np.linalg.norm(offsets, axis=1, keepdims=True)
    sight = np.divide(offsets, length, out=normals.copy(), where=length > 0)
    sight *= np.where(np.einsum("ij,ij->i", sight, normals) < 0, -1.0, 1.0)[:, None]
    direction = (1.0 - blend) * normals + blend * sight
    return direction / np.linalg.norm(direction, axis=1, keepdims=True)


def surface_spring_system(displacement: np.ndarray, surf: SurfaceNodes, target: TargetSurface, tree: cKDTree,
                          n_nodes: int, spring: np.ndarray | None = None) -> tuple[sp.csr_matrix, np.ndarray]:
    """Point-to-plane springs at the current displacement (n, 3) LPS mm: the quadratic
    sum_s k_s (n_s . (X_s + u_s - q_s))^2 / 2 = u' S u / 2 - r' u + const, with q_s, n_s the nearest
    EI tangent plane. spring: (b,) stiffness per surface node (default: area share A_s / A of the
    matchable area A); only the correspondences that count have springs (``spring_planes``).
    Returns (S (3n, 3n), r (3n,)) on dofs interleaved per node (x, y, z)."""
    k = surf.areas / surf.matchable_area_mm2 if spring is None else spring
    planes = spring_planes(surf.reference + displacement[surf.nodes], surf, target, tree, k)
    reference = np.zeros((n_nodes, 3))
    reference[surf.nodes] = surf.reference
    return planes.hessian(n_nodes), -planes.gradient(reference)


def surface_plane_rms(displacement: np.ndarray, surf: SurfaceNodes, target: TargetSurface, tree: cKDTree) -> float:
    """Area-weighted RMS distance (mm) from the displaced surface nodes (displacement (n, 3) LPS
    mm) to the tangent plane of their nearest EI vertex: the forward direction only, over the nodes
    whose correspondence counts (``field_of_view.forward_kept``; NaN when none does)."""
    x = surf.reference + displacement[surf.nodes]
    goal, _, kept = _closest_on_planes(x, surf, target, tree)
    if not kept.any():
        return float("nan")
    return float(np.sqrt(np.average(np.sum((goal - x)[kept] ** 2, axis=1), weights=surf.areas[kept])))


@dataclass(frozen=True)
class LinearResiduals:
    """A data term linear in the nodal displacement u (n, 3) mm: residuals r = A u - b (c,) mm
    (A (c, 3n) on interleaved dofs, b (c,) mm) with weights w (c,) mN/mm, energy
    sum_c w_c r_c^2 / 2 (uJ): exact in u, so its Gauss-Newton matrix A' W A is its Hessian.

    For matched points X_l -> Y_l (LPS mm) in tets with barycentric weights N: three rows per point,
    r = sum_a N_a u_a - (Y_l - X_l) per axis (``point_targets``). The load fits, which measure mm^2
    of area-weighted mismatch, add the rows sqrt(w scale) r (``rows``)."""

    name: str
    matrix: sp.csr_matrix
    values: np.ndarray
    weights: np.ndarray

    def residuals(self, displacement: np.ndarray) -> np.ndarray:
        """r = A u - b (c,) mm at displacement (n, 3) or (3n,) mm."""
        return self.matrix @ np.asarray(displacement, dtype=float).ravel() - self.values

    def energy(self, displacement: np.ndarray) -> float:
        """sum_c w_c r_c^2 / 2 (uJ)."""
        r = self.residuals(displacement)
        return float(0.5 * np.sum(self.weights * r**2))

    def gradient(self, displacement: np.ndarray) -> np.ndarray:
        """d energy / d u (3n,) mN: A' W r."""
        return self.matrix.T @ (self.weights * self.residuals(displacement))

    def hessian(self) -> LowRank:
        """d^2 energy / d u^2 (3n, 3n) mN/mm: A' W A, kept as its factors (``LowRank.matrix()``
        forms it)."""
        return LowRank(self.matrix, np.asarray(self.weights, dtype=float))

    def rows(self, base_displacement: np.ndarray, unit_displacements: np.ndarray,
             magnitudes: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
        """Least-squares rows for u = u0 + U a (u0 (n, 3), U (n, 3, k) mm per unit, a (k,)):
        (jacobian (c, k), residual (c,)) of sqrt(w scale) r, so that their squared sum is
        ``2 scale`` times the energy."""
        root = np.sqrt(self.weights * scale)
        units = unit_displacements.reshape(-1, unit_displacements.shape[2])
        jacobian = root[:, None] * (self.matrix @ units)
        residual = root * self.residuals(np.asarray(base_displacement).ravel() + units @ magnitudes)
        return jacobian, residual


def node_mean_targets(name: str, node_weights: sp.spmatrix, motion_mm: np.ndarray,
                      weights: np.ndarray) -> LinearResiduals:
    """The ``LinearResiduals`` asking weighted means of nodal displacements to move by given
    amounts: row l of node_weights (l, n) weighs the nodes whose mean displacement should be
    motion_mm[l] (3,) LPS mm; weights (l,) mN/mm, the same on its three axis rows (3 l + axis)."""
    matrix = sp.kron(sp.csr_matrix(node_weights), sp.identity(3), format="csr")  # interleaved dofs
    return LinearResiduals(name, matrix, np.asarray(motion_mm, dtype=float).ravel(),
                           np.repeat(np.asarray(weights, dtype=float), 3))


def point_targets(name: str, tets: np.ndarray, n_nodes: int, containing_tet: np.ndarray, barycentric: np.ndarray,
                  motion_mm: np.ndarray, weights: np.ndarray) -> LinearResiduals:
    """The ``LinearResiduals`` pulling points inside the mesh toward given displacements: point l in
    tet ``containing_tet[l]`` with barycentric weights (l, 4) should move by motion_mm[l] (3,) LPS mm;
    weights (l,) mN/mm per point (``node_mean_targets`` of its P1 interpolation)."""
    count = len(containing_tet)
    node_weights = sp.csr_matrix((np.asarray(barycentric).ravel(), (np.repeat(np.arange(count), 4),
                                                                     tets[containing_tet].ravel())),
                                 shape=(count, n_nodes))
    return node_mean_targets(name, node_weights, motion_mm, weights)


def extra_energy(terms: tuple, displacement: np.ndarray) -> float:
    """Sum of the terms' energies (uJ) at displacement (n, 3) mm; 0.0 without terms."""
    return float(sum(term.energy(displacement) for term in terms))


def extra_gradient(terms: tuple, displacement: np.ndarray) -> np.ndarray | float:
    """Sum of the terms' gradients (3n,) mN; 0.0 without terms."""
    return sum((term.gradient(displacement) for term in terms), 0.0)


def extra_low_rank(terms: tuple, scale: float = 1.0) -> LowRank | None:
    """The terms' Hessians (mN/mm) times scale as one ``fem.LowRank`` for the solvers; None without
    terms."""
    return stacked_low_rank([term.hessian().scaled(scale) for term in terms])
