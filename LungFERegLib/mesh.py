"""The tetrahedral mesh value object and its topology helpers.

A ``TetMesh`` holds node positions (n, 3) in LPS millimetres and tetrahedra (m, 4) as node
indices, positively oriented: det[p1 - p0, p2 - p0, p3 - p0] > 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

# Faces of a tet opposite to local node 0, 1, 2, 3, ordered so that the normal points outward
# for a positively oriented tet.
TET_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])


@dataclass(frozen=True)
class TetMesh:
    """Linear tetrahedral mesh. points: (n, 3) float LPS mm; tets: (m, 4) int, positive volume."""

    points: np.ndarray
    tets: np.ndarray

    @property
    def n_nodes(self) -> int:
        return int(self.points.shape[0])

    @property
    def n_tets(self) -> int:
        return int(self.tets.shape[0])


def tet_signed_volumes(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volumes (m,) in mm^3 of tets (m, 4) over points (n, 3)."""
    p = points[tets]
    return np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0]) / 6.0


def face_neighbours(tets: np.ndarray) -> np.ndarray:
    """(m, 4) index of the tet across the face opposite each local node of tets (m, 4), -1 where
    that face is on the boundary. Faces are matched by one int64 key per sorted face (a fast 1-D
    sort; meshes of 2 M nodes or more fall back to numpy's row-wise unique)."""
    faces = np.sort(tets[:, TET_FACES].reshape(-1, 3), axis=1).astype(np.int64)
    n = int(faces.max()) + 1 if faces.size else 1
    if n < 2_000_000:  # n^3 < 2^63
        key = (faces[:, 0] * n + faces[:, 1]) * n + faces[:, 2]
    else:
        key = np.unique(faces, axis=0, return_inverse=True)[1].ravel()
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    pair = np.flatnonzero(sorted_key[1:] == sorted_key[:-1])  # faces shared by two tets
    first, second = order[pair], order[pair + 1]
    neighbours = np.full(faces.shape[0], -1, dtype=np.int64)
    neighbours[first] = second // 4
    neighbours[second] = first // 4
    return neighbours.reshape(-1, 4)


def boundary_facets(tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Boundary triangles of a tet mesh.

    Returns (facets (f, 3) node indices, outward-oriented for positive tets; owner (f,) index of
    the tet each facet belongs to), in tet order and, within a tet, in local face order.
    """
    owner, local = np.nonzero(face_neighbours(tets) < 0)
    return tets[owner[:, None], TET_FACES[local]], owner


def node_components(n_nodes: int, tets: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of the mesh graph: nodes joined through cells (tets (m, 4), or any
    (m, k) cells, e.g. triangles). Returns (count, label per node (n,))."""
    k = tets.shape[1]
    rows = np.repeat(tets, k, axis=1).ravel()
    cols = np.tile(tets, (1, k)).ravel()
    graph = sp.coo_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(n_nodes, n_nodes))
    return connected_components(graph, directed=False)


def interior_faces(tets: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Faces shared by two tets of tets (m, 4): sorted node indices (f, 3) and the tets on either
    side, (f,) and (f,)."""
    faces = np.sort(tets[:, TET_FACES].reshape(-1, 3), axis=1)
    order = np.lexsort(faces.T[::-1])
    sorted_faces = faces[order]
    first = np.flatnonzero(np.all(sorted_faces[1:] == sorted_faces[:-1], axis=1))
    return sorted_faces[first], order[first] // 4, order[first + 1] // 4


def tet_components(tets: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of tets joined through shared faces (two lungs touching at a node or an
    edge are two bodies). Returns (count, label per tet (m,))."""
    _, a, b = interior_faces(tets)
    m = tets.shape[0]
    graph = sp.coo_matrix((np.ones(a.size, dtype=np.int8), (a, b)), shape=(m, m))
    return connected_components(graph, directed=False)


def facet_normals(points: np.ndarray, facets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (f, 3) and areas (f,) mm^2 of triangles (f, 3) over points (n, 3) mm, in the
    points' frame (LPS in the library); a normal follows the right-hand rule of its triangle's
    node order."""
    p = points[facets]
    cross = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    double_area = np.linalg.norm(cross, axis=1)
    return cross / np.maximum(double_area, 1e-300)[:, None], 0.5 * double_area
