"""Tetrahedral meshes of lung masks by isosurface stuffing (Labelle & Shewchuk 2007).

The level set phi (mm, negative inside, (k, j, i) on an ``ImageGeometry``) is sampled by trilinear
interpolation at the vertices of a body-centred cubic (BCC) lattice of spacing h (= ``size_mm``),
axis-aligned with the LPS world axes. The lattice has cube corners and cube centres as vertices;
long edges (length h) join neighbouring corners or neighbouring centres, short edges (sqrt(3)/2 h)
join a centre to the 8 corners of its cube. Every lattice tet joins two neighbouring centres and the
two ends of an edge of the square face they share: 12 tets per cube, each with one centre-centre
and one corner-corner long edge.

1. Cut points: where phi changes sign along a lattice edge, the zero crossing of the interpolated
   phi, refined by Illinois (safeguarded secant) steps, so cut points sit on the isosurface.
2. Warp: a vertex is violated by a cut point on one of its edges that lies within alpha * length
   of it (alpha_long = 0.24999, alpha_short = 0.41189); a violated vertex moves to its nearest
   violating cut point and becomes phi = 0, and the cut points on its edges disappear. Vertices are
   warped in four rounds of an independent-set colouring (centre/corner x parity of i+j+k), which
   is one valid sequential order of the paper's rule, vectorised.
3. Stencils: each lattice tet is replaced by its inside part (phi < 0 side): the whole tet, one
   tet, a pyramid split in 2, or a prism (2-2 cut or truncated 3-1 cut) split in 3. Quadrilaterals
   on lattice faces are split consistently between the two tets sharing the face: when the quad's
   two inside vertices span the face's long edge, by the paper's parity rule; otherwise by the
   diagonal that ends at the cut point on the long edge. The table (12 lattice-tet shapes x 81 sign
   codes) is built once from these rules; the mesh is assembled by table look-up, vectorised over
   all lattice tets.

Conventions: points (n, 3) LPS mm; tets (m, 4) node indices, positively oriented.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass
from functools import lru_cache
from typing import Callable

import numpy as np
from scipy import ndimage

from . import masks
from .geometry import ImageGeometry
from .io import InputError
from .mesh import TetMesh, boundary_facets, node_components, tet_signed_volumes

log = logging.getLogger(__name__)

ProgressCallback = Callable[[float, str], None]

ALPHA_LONG = 0.24999
ALPHA_SHORT = 0.41189

#: Lattice tets per unit volume are 12 / h^3; boundary stencils add some. Measured on spheres and
#: the N25 / COPD lungs (benchmarks/meshing_benchmark.py): tets ~ TETS_PER_CELL * volume / h^3.
TETS_PER_CELL = 12.5

#: Local edges of a lattice tet (vertex order: centre A, centre B, corner K1, corner K2).
LOCAL_EDGES = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
_EDGE_SLOT = {frozenset(e): 4 + n for n, e in enumerate(LOCAL_EDGES)}
_LONG_EDGES = (frozenset((0, 1)), frozenset((2, 3)))

MAX_LATTICE_VERTICES = 60_000_000

#: mesh_mask's backends: "stuffing" (this module, the default) and "gmsh" (graded, optional).
MESHERS = ("stuffing", "gmsh")
#: The graded mesher's default boundary size, as a fraction of the interior size h.
GRADED_SURFACE_FRACTION = 1.0 / 3.0


# ---------------------------------------------------------------------------------------------
# Sampling phi


def sample_level_set(phi: np.ndarray, geometry: ImageGeometry, points_lps: np.ndarray) -> np.ndarray:
    """Trilinear interpolation of phi (k, j, i) at LPS points (n, 3) mm. Returns (n,) mm.

    Outside the grid phi continues as (nearest border value + distance to the grid), so the
    outside of the image counts as outside the lung.
    """
    ijk = geometry.lps_to_index(np.asarray(points_lps, dtype=float).reshape(-1, 3))
    values = ndimage.map_coordinates(phi, ijk[:, ::-1].T, order=1, mode="nearest", output=np.float64)
    upper = np.asarray(geometry.size, dtype=float) - 1.0
    over = (np.maximum(-ijk, 0.0) + np.maximum(ijk - upper, 0.0)) * np.asarray(geometry.spacing)
    return values + np.linalg.norm(over, axis=1)


# ---------------------------------------------------------------------------------------------
# Stencil table


def _parity_uses(x: np.ndarray, y: np.ndarray, r: np.ndarray, x_is_corner: bool) -> bool:
    """Paper's parity rule for a quad on a lattice face (x, y, r) with x, y inside spanning the
    face's long edge and r outside: True if the diagonal x -- cut(y, r) is used.

    The diagonal direction x - cut(y, r) has a sign pattern that does not depend on where the cut
    lies on (y, r); its parity (number of positive components mod 2) is compared with the colour
    of the long edge (corner-corner or centre-centre). Coordinates are doubled lattice units.
    """
    direction = 2 * x - y - r  # 2 * (x - midpoint(y, r)); no component is zero
    odd = int(np.count_nonzero(direction > 0)) % 2 == 1
    return odd == x_is_corner


def _quad_diagonal(geom: np.ndarray, x: int, y: int, r: int) -> tuple[int, int]:
    """Diagonal (lattice vertex, cut slot) splitting the quad (x, y, cut(y, r), cut(x, r)) on the
    lattice face (x, y, r), with x, y inside and r outside."""
    if frozenset((x, y)) in _LONG_EDGES:
        if _parity_uses(geom[x], geom[y], geom[r], x_is_corner=x >= 2):
            return x, _EDGE_SLOT[frozenset((y, r))]
        return y, _EDGE_SLOT[frozenset((x, r))]
    # x-y is short: exactly one of x-r, y-r is long; end the diagonal at the cut on the long edge.
    if frozenset((x, r)) in _LONG_EDGES:
        return y, _EDGE_SLOT[frozenset((x, r))]
    return x, _EDGE_SLOT[frozenset((y, r))]


def _pyramid(apex: int, quad: tuple[int, int, int, int], diagonal: frozenset) -> list[tuple]:
    """Two tets of a pyramid with base quad (q0, q1, q2, q3) (cyclic) split along ``diagonal``."""
    q0, q1, q2, q3 = quad
    if diagonal == frozenset((q0, q2)):
        return [(apex, q0, q1, q2), (apex, q0, q2, q3)]
    if diagonal == frozenset((q1, q3)):
        return [(apex, q0, q1, q3), (apex, q1, q2, q3)]
    raise AssertionError("diagonal is not one of the quad's")


def _prism(a: tuple[int, int, int], b: tuple[int, int, int], diagonals: dict) -> list[tuple]:
    """Three tets of a prism with triangles a, b and lateral edges a[i]-b[i].

    diagonals: {(i, j): frozenset of the two refs} for the quads (a_i, a_j, b_j, b_i) whose
    diagonal is prescribed; at most one quad may be free (its diagonal is then forced to keep the
    triangulation acyclic).
    """
    pairs = ((0, 1), (0, 2), (1, 2))
    free = [p for p in pairs if p not in diagonals]
    options = [dict(diagonals)]
    if free:
        (i, j), = free
        options = [{**diagonals, (i, j): frozenset((a[i], b[j]))},
                   {**diagonals, (i, j): frozenset((a[j], b[i]))}]
    for chosen in options:
        count = {v: 0 for v in a + b}
        for d in chosen.values():
            for v in d:
                count[v] += 1
        hubs = [v for v in a + b if count[v] == 2]
        if not hubs:
            continue  # cyclic diagonals: no triangulation without a Steiner point
        hub = hubs[0]
        side, other = (a, b) if hub in a else (b, a)
        i = side.index(hub)
        j, k = (n for n in range(3) if n != i)
        tets = [(hub,) + tuple(other)]
        quad = (side[j], side[k], other[k], other[j])
        key = (min(j, k), max(j, k))
        return tets + _pyramid(hub, quad, chosen[key])
    raise AssertionError("no acyclic prism triangulation")


def _stencil(geom: np.ndarray, signs: tuple[int, int, int, int]) -> list[tuple]:
    """Output tets (as refs: 0-3 lattice vertex, 4-9 cut point on LOCAL_EDGES) of one lattice tet
    with vertex positions ``geom`` (4, 3) (doubled lattice units) and signs (-1 in, 0, +1 out).
    An all-zero tet returns [(0, 1, 2, 3)] (the caller decides)."""
    ins = [v for v in range(4) if signs[v] < 0]
    outs = [v for v in range(4) if signs[v] > 0]
    zeros = [v for v in range(4) if signs[v] == 0]
    cut = lambda p, q: _EDGE_SLOT[frozenset((p, q))]  # noqa: E731
    if not ins:
        return [(0, 1, 2, 3)] if len(zeros) == 4 else []
    if not outs:
        return [(0, 1, 2, 3)]
    if len(ins) == 1:
        (i,) = ins
        return [tuple(cut(i, v) if v in outs else v for v in range(4))]
    if len(ins) == 2 and len(outs) == 1:
        (x, y), (r,), (z,) = ins, outs, zeros
        v, slot = _quad_diagonal(geom, x, y, r)
        return _pyramid(z, (x, y, cut(y, r), cut(x, r)), frozenset((v, slot)))
    if len(ins) == 2:
        (x, y), (r, s) = ins, outs
        a = (x, cut(x, r), cut(x, s))
        b = (y, cut(y, r), cut(y, s))
        diagonals = {(0, 1): frozenset(_quad_diagonal(geom, x, y, r)),
                     (0, 2): frozenset(_quad_diagonal(geom, x, y, s))}
        return _prism(a, b, diagonals)
    (x, y, w), (r,) = ins, outs
    a = (x, y, w)
    b = (cut(x, r), cut(y, r), cut(w, r))
    diagonals = {(0, 1): frozenset(_quad_diagonal(geom, x, y, r)),
                 (0, 2): frozenset(_quad_diagonal(geom, x, w, r)),
                 (1, 2): frozenset(_quad_diagonal(geom, y, w, r))}
    return _prism(a, b, diagonals)


def _lattice_tet_types() -> list[tuple[int, int, int]]:
    """The 12 lattice-tet shapes as (centre-edge axis d, square-edge axis e, offset o along the
    third axis f)."""
    types = []
    for d in range(3):
        for e in ((d + 1) % 3, (d + 2) % 3):
            for o in (0, 1):
                types.append((d, e, o))
    return types


def _type_geometry(d: int, e: int, o: int) -> np.ndarray:
    """Doubled-unit positions (4, 3) of (A, B, K1, K2) for centre A in cube (0, 0, 0)."""
    f = 3 - d - e
    unit = np.eye(3, dtype=int)
    a = np.array([1, 1, 1])
    b = a + 2 * unit[d]
    k1 = 2 * (unit[d] + o * unit[f])
    k2 = k1 + 2 * unit[e]
    return np.stack([a, b, k1, k2])


@lru_cache(maxsize=1)
def stencil_table() -> tuple[np.ndarray, np.ndarray]:
    """Template table: (refs (12, 81, 3, 4) int8 with -1 padding, counts (12, 81) int8).

    Sign code of a lattice tet: sum_v (sign_v + 1) * 3**v with signs -1 (in), 0, +1 (out).
    The all-zero tet (all four vertices warped onto the surface) counts 0: it is dropped, as in the
    paper.
    """
    types = _lattice_tet_types()
    refs = -np.ones((len(types), 81, 3, 4), dtype=np.int8)
    counts = np.zeros((len(types), 81), dtype=np.int8)
    for t, (d, e, o) in enumerate(types):
        geom = _type_geometry(d, e, o)
        for code in range(81):
            signs = tuple(((code // 3 ** v) % 3) - 1 for v in range(4))
            tets = _stencil(geom, signs)
            counts[t, code] = 0 if all(s == 0 for s in signs) else len(tets)
            for n, tet in enumerate(tets):
                refs[t, code, n] = tet
    return refs, counts


# ---------------------------------------------------------------------------------------------
# The lattice


@dataclass(frozen=True)
class _Lattice:
    origin: np.ndarray  # LPS of corner (0, 0, 0), mm
    h: float
    cells: tuple[int, int, int]  # cubes along x, y, z

    @property
    def n_corners(self) -> int:
        nx, ny, nz = self.cells
        return (nx + 1) * (ny + 1) * (nz + 1)

    @property
    def n_vertices(self) -> int:
        return self.n_corners + int(np.prod(self.cells))

    def corner_id(self, a, b, c):
        nx, ny, nz = self.cells
        return (a * (ny + 1) + b) * (nz + 1) + c

    def centre_id(self, a, b, c):
        nx, ny, nz = self.cells
        return self.n_corners + (a * ny + b) * nz + c

    def vertex_coords(self) -> tuple[np.ndarray, np.ndarray]:
        """Doubled integer coordinates (n_vertices, 3) and is_centre (n_vertices,) of all vertices."""
        nx, ny, nz = self.cells
        corners = np.stack(np.meshgrid(np.arange(nx + 1), np.arange(ny + 1), np.arange(nz + 1),
                                       indexing="ij"), axis=-1).reshape(-1, 3) * 2
        centres = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz),
                                       indexing="ij"), axis=-1).reshape(-1, 3) * 2 + 1
        coords = np.concatenate([corners, centres]).astype(np.int32)
        is_centre = np.zeros(coords.shape[0], dtype=bool)
        is_centre[corners.shape[0]:] = True
        return coords, is_centre


def _lattice_edges(lat: _Lattice) -> tuple[np.ndarray, np.ndarray]:
    """All lattice edges: (E, 2) vertex ids (first < second) and is_long (E,)."""
    nx, ny, nz = lat.cells
    out, is_long = [], []
    ka, kb, kc = np.meshgrid(np.arange(nx + 1), np.arange(ny + 1), np.arange(nz + 1), indexing="ij")
    ca, cb, cc = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    for axis in range(3):
        step = np.eye(3, dtype=int)[axis]
        for (ga, gb, gc), ident, limit in (((ka, kb, kc), lat.corner_id, (nx, ny, nz)),
                                           ((ca, cb, cc), lat.centre_id, (nx - 1, ny - 1, nz - 1))):
            keep = (ga + step[0] <= limit[0]) & (gb + step[1] <= limit[1]) & (gc + step[2] <= limit[2])
            a, b, c = ga[keep], gb[keep], gc[keep]
            out.append(np.stack([ident(a, b, c), ident(a + step[0], b + step[1], c + step[2])], axis=1))
            is_long.append(np.ones(a.size, dtype=bool))
    centre = lat.centre_id(ca, cb, cc).ravel()
    for delta in np.ndindex(2, 2, 2):
        corner = lat.corner_id(ca + delta[0], cb + delta[1], cc + delta[2]).ravel()
        out.append(np.stack([corner, centre], axis=1))  # corner ids are always below centre ids
        is_long.append(np.zeros(centre.size, dtype=bool))
    return np.concatenate(out).astype(np.int64), np.concatenate(is_long)


def _refine_cuts(phi: np.ndarray, geometry: ImageGeometry, p0: np.ndarray, p1: np.ndarray,
                 f0: np.ndarray, f1: np.ndarray, tol_mm: float, max_iterations: int = 60) -> np.ndarray:
    """Parameter t in (0, 1) of a zero of phi on segments p0 -> p1 (opposite-sign ends, (c, 3)),
    by the Illinois method (regula falsi that halves the stale end's value; always bracketed),
    iterated on the unconverged segments until |phi| < tol_mm or the bracket is below 1e-9."""
    a = np.zeros_like(f0)
    b = np.ones_like(f0)
    fa, fb = f0.astype(float), f1.astype(float)
    todo = np.arange(f0.size)
    for _ in range(max_iterations):
        if todo.size == 0:
            break
        aa, bb, faa, fbb = a[todo], b[todo], fa[todo], fb[todo]
        t = bb - fbb * (bb - aa) / (fbb - faa)
        t = np.clip(t, np.minimum(aa, bb), np.maximum(aa, bb))
        ft = sample_level_set(phi, geometry, p0[todo] + t[:, None] * (p1[todo] - p0[todo]))
        flip = ft * fbb < 0
        a[todo] = np.where(flip, bb, aa)
        fa[todo] = np.where(flip, fbb, 0.5 * faa)
        b[todo], fb[todo] = t, ft
        todo = todo[(np.abs(ft) > tol_mm) & (np.abs(t - a[todo]) > 1e-9)]
    return b


def _lattice_for(phi: np.ndarray, geometry: ImageGeometry, h: float) -> _Lattice:
    inside = phi < 0
    lo_idx, hi_idx = [], []
    for ax in range(3):
        occupied = np.flatnonzero(inside.any(axis=tuple(a for a in range(3) if a != ax)))
        lo_idx.append(occupied.min() - 1)
        hi_idx.append(occupied.max() + 1)
    # (k, j, i) -> (i, j, k) box corners -> world AABB
    lo_ijk, hi_ijk = np.array(lo_idx[::-1], float), np.array(hi_idx[::-1], float)
    box = np.array([[hi_ijk[n] if (m >> n) & 1 else lo_ijk[n] for n in range(3)] for m in range(8)])
    world = geometry.index_to_lps(box)
    lo, hi = world.min(axis=0) - h, world.max(axis=0) + h
    cells = tuple(int(c) for c in np.maximum(np.ceil((hi - lo) / h), 1))
    return _Lattice(origin=lo, h=float(h), cells=cells)


def mesh_level_set(phi: np.ndarray, geometry: ImageGeometry, size_mm: float,
                   progress: ProgressCallback | None = None) -> TetMesh:
    """Isosurface-stuffing tet mesh of {phi < 0}.

    phi: (k, j, i) level set in mm on ``geometry`` (negative inside, ~signed distance).
    size_mm: BCC lattice spacing h (mm): interior tets have edges h and sqrt(3)/2 h.
    Returns a TetMesh (points (n, 3) LPS mm, tets (m, 4) positively oriented), only used nodes.
    """
    started = time.perf_counter()
    report = progress or (lambda fraction, message: None)
    phi = np.asarray(phi)
    if phi.shape != tuple(geometry.array_shape):
        raise InputError(f"level set has shape {phi.shape}, geometry expects (k, j, i) {geometry.array_shape}")
    if not np.isfinite(size_mm) or size_mm <= 0:
        raise InputError(f"mesh size must be a positive length in mm (got {size_mm})")
    if not (phi < 0).any():
        raise InputError("level set has no inside (phi < 0 nowhere): the mask is empty")
    h = float(size_mm)
    lat = _lattice_for(phi, geometry, h)
    if lat.n_vertices > MAX_LATTICE_VERTICES:
        raise InputError(f"mesh size {h:g} mm needs {lat.n_vertices:,} lattice vertices; "
                         "use a larger size_mm")

    report(0.0, "sampling the level set on the BCC lattice")
    coords, is_centre = lat.vertex_coords()
    points = lat.origin + 0.5 * h * coords
    values = sample_level_set(phi, geometry, points)
    sign = np.sign(values).astype(np.int8)

    report(0.2, "cut points")
    edges, is_long = _lattice_edges(lat)
    cutting = sign[edges[:, 0]] * sign[edges[:, 1]] < 0
    edges, is_long = edges[cutting], is_long[cutting]
    t = _refine_cuts(phi, geometry, points[edges[:, 0]], points[edges[:, 1]],
                     values[edges[:, 0]], values[edges[:, 1]], tol_mm=1e-6 * h)
    cut_points = points[edges[:, 0]] + t[:, None] * (points[edges[:, 1]] - points[edges[:, 0]])
    length = np.where(is_long, h, 0.5 * np.sqrt(3.0) * h)
    alpha = np.where(is_long, ALPHA_LONG, ALPHA_SHORT)

    report(0.4, "warping violated lattice vertices")
    colour = 2 * is_centre.astype(np.int8) + ((coords // 2).sum(axis=1) % 2).astype(np.int8)
    n_warped = 0
    for c in range(4):
        active = sign[edges[:, 0]] * sign[edges[:, 1]] < 0
        cand_v, cand_d, cand_e = [], [], []
        for end, frac in ((0, t), (1, 1.0 - t)):
            v = edges[:, end]
            hit = active & (colour[v] == c) & (frac < alpha)
            cand_v.append(v[hit])
            cand_d.append(frac[hit] * length[hit])
            cand_e.append(np.flatnonzero(hit))
        cand_v, cand_d, cand_e = map(np.concatenate, (cand_v, cand_d, cand_e))
        if cand_v.size == 0:
            continue
        order = np.lexsort((cand_d, cand_v))  # by vertex, nearest cut point first
        first = np.ones(order.size, dtype=bool)
        first[1:] = cand_v[order[1:]] != cand_v[order[:-1]]
        chosen = order[first]
        points[cand_v[chosen]] = cut_points[cand_e[chosen]]
        sign[cand_v[chosen]] = 0
        n_warped += chosen.size
    active = sign[edges[:, 0]] * sign[edges[:, 1]] < 0
    edges, cut_points = edges[active], cut_points[active]
    n_vertices = lat.n_vertices
    edge_keys = edges[:, 0] * n_vertices + edges[:, 1]  # edges[:, 0] < edges[:, 1]
    order = np.argsort(edge_keys)
    edge_keys, cut_points = edge_keys[order], cut_points[order]

    report(0.6, "stencils")
    refs, counts = stencil_table()
    keep_code = counts > 0
    nx, ny, nz = lat.cells
    sign_k = sign[:lat.n_corners].reshape(nx + 1, ny + 1, nz + 1)
    sign_c = sign[lat.n_corners:].reshape(nx, ny, nz)
    all_ids, all_type, all_code = [], [], []
    for ttype, (d, e, o) in enumerate(_lattice_tet_types()):
        f = 3 - d - e
        unit = np.eye(3, dtype=int)
        lim = np.array([nx, ny, nz]) - unit[d]  # centre A ranges: A_d < n_d - 1
        a_sl = tuple(slice(0, lim[q]) for q in range(3))
        b_sl = tuple(slice(unit[d][q], unit[d][q] + lim[q]) for q in range(3))
        k1_off = unit[d] + o * unit[f]
        k2_off = k1_off + unit[e]
        k1_sl = tuple(slice(k1_off[q], k1_off[q] + lim[q]) for q in range(3))
        k2_sl = tuple(slice(k2_off[q], k2_off[q] + lim[q]) for q in range(3))
        code = ((sign_c[a_sl] + 1) + 3 * (sign_c[b_sl] + 1)
                + 9 * (sign_k[k1_sl] + 1) + 27 * (sign_k[k2_sl] + 1)).astype(np.int16)
        wanted = keep_code[ttype][code]
        a, b, c = np.nonzero(wanted)
        ids = np.stack([lat.centre_id(a, b, c),
                        lat.centre_id(a + unit[d][0], b + unit[d][1], c + unit[d][2]),
                        lat.corner_id(a + k1_off[0], b + k1_off[1], c + k1_off[2]),
                        lat.corner_id(a + k2_off[0], b + k2_off[1], c + k2_off[2])], axis=1)
        all_ids.append(ids)
        all_type.append(np.full(a.size, ttype, dtype=np.int8))
        all_code.append(code[a, b, c])
    ids = np.concatenate(all_ids).astype(np.int64)
    ttype = np.concatenate(all_type)
    code = np.concatenate(all_code)

    # Node ids: lattice vertices 0..n_vertices-1, cut point q -> n_vertices + q.
    slots = np.empty((ids.shape[0], 10), dtype=np.int64)
    slots[:, :4] = ids
    for n, (p, q) in enumerate(LOCAL_EDGES):
        lo = np.minimum(ids[:, p], ids[:, q])
        hi = np.maximum(ids[:, p], ids[:, q])
        key = lo * n_vertices + hi
        if edge_keys.size:
            pos = np.minimum(np.searchsorted(edge_keys, key), edge_keys.size - 1)
            found = edge_keys[pos] == key
        else:
            pos, found = np.zeros(key.size, dtype=np.int64), np.zeros(key.size, dtype=bool)
        slots[:, 4 + n] = np.where(found, n_vertices + pos, -1)
    n_out = counts[ttype, code].astype(np.int64)
    pieces = []
    for k in range(3):
        sel = np.flatnonzero(n_out > k)
        pieces.append(np.take_along_axis(slots[sel], refs[ttype[sel], code[sel], k].astype(np.int64), axis=1))
    tets = np.concatenate(pieces)
    if (tets < 0).any():
        raise AssertionError("stencil referenced a missing cut point")

    report(0.85, "orienting and compacting")
    all_points = np.concatenate([points, cut_points])
    used, tets = np.unique(tets, return_inverse=True)
    tets = tets.reshape(-1, 4)
    mesh_points = all_points[used]
    vol = tet_signed_volumes(mesh_points, tets)
    flip = vol < 0
    tets[flip] = tets[flip][:, [1, 0, 2, 3]]
    degenerate = np.abs(vol) <= 1e-9 * h ** 3
    if degenerate.any():
        log.warning("dropping %d degenerate tets", int(degenerate.sum()))
        tets = tets[~degenerate]
        used, tets = np.unique(tets, return_inverse=True)
        tets = tets.reshape(-1, 4)
        mesh_points = mesh_points[used]
    log.info("isosurface stuffing: h %.3g mm, %d lattice vertices, %d warped, %d nodes, %d tets, %.2f s",
             h, n_vertices, n_warped, mesh_points.shape[0], tets.shape[0], time.perf_counter() - started)
    report(1.0, "mesh done")
    return TetMesh(points=mesh_points, tets=tets.astype(np.int64))


# ---------------------------------------------------------------------------------------------
# From a mask


def default_mesh_size(mask: np.ndarray, geometry: ImageGeometry, target_tets: int = 60_000) -> float:
    """Lattice spacing h (mm) giving roughly ``target_tets`` tets for this mask.

    h = (TETS_PER_CELL * V / target_tets) ** (1/3) with V the mask volume (mm^3): a BCC lattice has
    12 tets per h^3 cube inside; cut boundary cells add a little (TETS_PER_CELL = 12.5, measured).
    Never below the smallest voxel spacing.
    """
    if target_tets < 1:
        raise InputError(f"target_tets must be positive (got {target_tets})")
    volume = masks.mask_volume_mm3(mask, geometry)
    h = (TETS_PER_CELL * volume / target_tets) ** (1.0 / 3.0)
    return float(max(h, min(geometry.spacing)))


def check_mesher(mesher: str, surface_size_mm: float | None = None) -> None:
    """Raise InputError for an unknown mesher or a surface mesh size without the graded mesher."""
    if mesher not in MESHERS:
        raise InputError(f"unknown mesher {mesher!r}; choose {' or '.join(MESHERS)}")
    if surface_size_mm is not None and mesher != "gmsh":
        raise InputError("a surface mesh size (--surface-mesh-size) needs the graded mesher: choose the gmsh "
                         "mesher (--mesher gmsh) or leave the surface size unset")


def mesher_sizes(mesher: str, size_mm: float, surface_size_mm: float | None = None,
                 smoothing_mm: float | None = None) -> tuple[float | None, float]:
    """The sizes ``mesh_mask`` uses for mesh size h = ``size_mm`` (mm): (boundary triangle size,
    None with stuffing; Gaussian sigma of the level set). Defaults: stuffing sigma = h / 2; gmsh
    boundary GRADED_SURFACE_FRACTION * h and sigma = that boundary size. Raises InputError as
    ``check_mesher`` does."""
    check_mesher(mesher, surface_size_mm)
    if mesher != "gmsh":
        return None, (0.5 * float(size_mm) if smoothing_mm is None else float(smoothing_mm))
    surface = GRADED_SURFACE_FRACTION * float(size_mm) if surface_size_mm is None else float(surface_size_mm)
    return surface, (surface if smoothing_mm is None else float(smoothing_mm))


def mesh_mask(mask: np.ndarray, geometry: ImageGeometry, size_mm: float | None = None,
              smoothing_mm: float | None = None, progress: ProgressCallback | None = None,
              mesher: str = "stuffing", surface_size_mm: float | None = None) -> TetMesh:
    """Tet mesh of a lung mask: clean (components, holes) -> smoothed level set -> stuffing.

    Each connected component of the cleaned mask (each lung, when they do not touch) is meshed on
    its own level set and the meshes are concatenated, so a lattice coarser than the gap between
    the lungs never bridges them.
    mask: boolean (k, j, i) on ``geometry``. size_mm: lattice spacing h (default
    ``default_mesh_size``). smoothing_mm: Gaussian sigma of the level set (default h / 2; with
    gmsh, of the level set whose zero set is the boundary, default the surface size).
    mesher: one of ``MESHERS``: "stuffing" (uniform lattice, this module) or "gmsh" (graded:
    boundary triangles of ``surface_size_mm``, default h / 3, growing to h inside;
    ``gmsh_meshing``, needs the optional gmsh package; its tets below 10 degrees are improved by
    ``relax_slivers`` and, where that is not enough, gmsh's optimiser).
    Returns a TetMesh in LPS mm.
    """
    report = progress or (lambda fraction, message: None)
    report(0.0, "cleaning the mask")
    clean, _ = masks.clean_lung_mask(mask, geometry)
    h = default_mesh_size(clean, geometry) if size_mm is None else float(size_mm)
    if not np.isfinite(h) or h <= 0:
        raise InputError(f"mesh size must be a positive length in mm (got {size_mm})")
    surface, sigma = mesher_sizes(mesher, h, surface_size_mm, smoothing_mm)
    labels, n_parts = ndimage.label(clean, structure=masks.CONNECTIVITY_26)
    if mesher == "gmsh":
        from .gmsh_meshing import graded_mesh

        return graded_mesh([labels == part for part in range(1, n_parts + 1)], geometry, h, surface,
                           smoothing_mm=sigma, progress=progress)  # its slivers relaxed there
    points, tets, offset = [], [], 0
    for part in range(1, n_parts + 1):
        start = (part - 1) / n_parts
        report(start, f"level set of component {part}/{n_parts}")
        phi = masks.lung_level_set(labels == part, geometry, sigma)
        sub = (lambda f, m, start=start: report(start + (0.2 + 0.8 * f) / n_parts, m)) if progress else None
        piece = mesh_level_set(phi, geometry, h, progress=sub)
        points.append(piece.points)
        tets.append(piece.tets + offset)
        offset += piece.n_nodes
    return TetMesh(np.vstack(points), np.vstack(tets))


# ---------------------------------------------------------------------------------------------
# Quality


@dataclass(frozen=True)
class MeshQuality:
    """Quality summary of a tet mesh. Angles in degrees, volumes in mm^3."""

    n_nodes: int
    n_tets: int
    min_dihedral_deg: float
    max_dihedral_deg: float
    n_below_10_deg: int
    inverted_elements: int  # tets with volume <= 0
    min_volume_mm3: float
    volume_mm3: float
    n_components: int

    def as_dict(self) -> dict:
        """JSON-ready dict (plain int and float)."""
        return {k: (int(v) if isinstance(v, (int, np.integer)) else float(v)) for k, v in asdict(self).items()}


def dihedral_angles_deg(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """The six dihedral angles (m, 6) in degrees of tets (m, 4) over points (n, 3).

    The angle at the edge shared by faces a and b is pi minus the angle between their normals.
    """
    p = points[tets]
    faces = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])
    normals = np.cross(p[:, faces[:, 1]] - p[:, faces[:, 0]], p[:, faces[:, 2]] - p[:, faces[:, 0]])
    # orient every face normal away from the opposite vertex
    to_opposite = p[:, [0, 1, 2, 3]] - p[:, faces[:, 0]]
    s = np.sign(np.einsum("mfi,mfi->mf", normals, to_opposite))
    normals = -normals * np.where(s == 0, 1.0, s)[..., None]
    normals /= np.maximum(np.linalg.norm(normals, axis=2, keepdims=True), 1e-300)
    pairs = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])
    cosines = np.einsum("mpi,mpi->mp", normals[:, pairs[:, 0]], normals[:, pairs[:, 1]])
    return np.degrees(np.pi - np.arccos(np.clip(cosines, -1.0, 1.0)))


def mesh_quality(mesh: TetMesh) -> MeshQuality:
    """Element quality and size of ``mesh``: dihedral angle range, inverted tets, volume,
    connected components (nodes joined through tets)."""
    vol = tet_signed_volumes(mesh.points, mesh.tets)
    angles = dihedral_angles_deg(mesh.points, mesh.tets)
    n_comp, _ = node_components(mesh.n_nodes, mesh.tets)
    used = np.unique(mesh.tets)
    n_comp -= mesh.n_nodes - used.size  # isolated nodes are not components
    return MeshQuality(
        n_nodes=mesh.n_nodes,
        n_tets=mesh.n_tets,
        min_dihedral_deg=float(angles.min()) if angles.size else float("nan"),
        max_dihedral_deg=float(angles.max()) if angles.size else float("nan"),
        n_below_10_deg=int(np.count_nonzero(angles.min(axis=1) < 10.0)) if angles.size else 0,
        inverted_elements=int(np.count_nonzero(vol <= 0)),
        min_volume_mm3=float(vol.min()) if vol.size else float("nan"),
        volume_mm3=float(vol.sum()),
        n_components=int(n_comp),
    )


def boundary_isosurface_error(mesh: TetMesh, phi: np.ndarray, geometry: ImageGeometry) -> float:
    """Largest |phi| (mm) at the mesh's boundary nodes: their distance from the isosurface.

    phi: the level set (k, j, i) the mesh was made from, on ``geometry``.
    """
    facets, _ = boundary_facets(mesh.tets)
    nodes = np.unique(facets)
    return float(np.abs(sample_level_set(phi, geometry, mesh.points[nodes])).max())


#: ``relax_slivers``' trial moves: the 26 directions to the neighbours of a cube's centre, unit length.
_COMPASS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)],
                    dtype=float)
_COMPASS /= np.linalg.norm(_COMPASS, axis=1, keepdims=True)


def _star_min_angle(points: np.ndarray, star: np.ndarray, node: int, trials: np.ndarray) -> np.ndarray:
    """Smallest dihedral angle (deg) of the tets ``star`` (s, 4) around ``node`` with the node at
    each trial position (c, 3) LPS mm; -1 where a trial inverts a tet. Returns (c,)."""
    corners = np.broadcast_to(points[star], (len(trials),) + star.shape + (3,)).copy()
    corners[:, star == node] = trials[:, None, :]
    flat = corners.reshape(-1, 4, 3)
    local = np.arange(flat.shape[0] * 4).reshape(-1, 4)
    angles = dihedral_angles_deg(flat.reshape(-1, 3), local).min(axis=1).reshape(len(trials), -1)
    volumes = tet_signed_volumes(flat.reshape(-1, 3), local).reshape(len(trials), -1)
    return np.where(volumes.min(axis=1) > 0, angles.min(axis=1), -1.0)


def relax_slivers(mesh: TetMesh, min_angle_deg: float = 10.0, rounds: int = 3) -> TetMesh:
    """Move the interior nodes of tets with a dihedral angle below ``min_angle_deg`` so that the
    smallest angle of the tets around each (its star) grows: a compass search (26 directions,
    step from a quarter of the star's median edge down to 1/64 of it) that accepts a move only if
    the star's smallest angle increases and no tet inverts. Boundary nodes never move, so the
    boundary surface and the volume are unchanged, and no tet gets worse than the star's worst.
    For meshers without an angle guarantee (gmsh's optimiser leaves a few tets of 8-10 degrees at
    surface creases). A handful of flagged nodes, each a small vectorised search. Points LPS mm.
    Returns a new TetMesh (same tets), or ``mesh`` itself when no tet is below the bar."""
    tets = mesh.tets
    worst = dihedral_angles_deg(mesh.points, tets).min(axis=1)
    if not np.any(worst < min_angle_deg):  # the common case: nothing to relax, no node index to build
        return mesh
    points = mesh.points.copy()
    facets, _ = boundary_facets(tets)
    on_boundary = np.zeros(len(points), bool)
    on_boundary[facets.ravel()] = True
    order = np.argsort(tets.ravel(), kind="stable")
    starts = np.searchsorted(tets.ravel()[order], np.arange(len(points) + 1))
    pairs = np.array(LOCAL_EDGES)
    before = float(worst.min())
    for _ in range(rounds):
        movable = [node for node in np.unique(tets[worst < min_angle_deg]) if not on_boundary[node]]
        if not movable:
            break
        for node in movable:
            around = order[starts[node]:starts[node + 1]] // 4
            star = tets[around]
            edge = np.median(np.linalg.norm(points[star[:, pairs[:, 0]]] - points[star[:, pairs[:, 1]]], axis=2))
            best = _star_min_angle(points, star, node, points[node][None])[0]
            step, tries = 0.25 * edge, 0
            while step > edge / 64 and tries < 100:  # at most 100 rounds of 26 trials per node
                tries += 1
                trials = points[node] + step * _COMPASS
                scores = _star_min_angle(points, star, node, trials)
                if scores.max() > best:
                    best, points[node] = scores.max(), trials[scores.argmax()]
                else:
                    step *= 0.5
            worst[around] = dihedral_angles_deg(points, star).min(axis=1)
    moved = int(np.count_nonzero(np.any(points != mesh.points, axis=1)))
    if moved:
        log.info("relaxed %d interior nodes of tets below %g degrees: smallest angle %.2f -> %.2f", moved,
                 min_angle_deg, before, worst.min())
    return TetMesh(points, tets)
