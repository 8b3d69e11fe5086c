"""Image grid geometry and the LPS/RAS frame conversions.

Every image-like array in LungFEReg is in SimpleITK order ``(k, j, i)`` (slowest axis first).
Voxel indices passed as point arrays are ``(n, 3)`` in ``(i, j, k)`` order, like SimpleITK's
``TransformIndexToPhysicalPoint``. World points are ``(n, 3)`` millimetres in LPS unless a name
says ``ras``.

Frame change LPS <-> RAS is ``diag(-1, -1, 1)``: it negates x and y of points and vectors; of a
symmetric tensor it flips the sign of the xz and yz components only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


#: Order of the six independent components of a symmetric tensor, used everywhere.
TENSOR_COMPONENTS = ("xx", "yy", "zz", "xy", "xz", "yz")


@dataclass(frozen=True)
class ImageGeometry:
    """Geometry of a 3-D image grid in LPS millimetres.

    size: (ni, nj, nk) voxels, in SimpleITK (i, j, k) order.
    spacing: (si, sj, sk) mm.
    origin: LPS position of voxel (0, 0, 0), mm.
    direction: 3x3 matrix whose columns are the LPS directions of the i, j, k axes.
    """

    size: tuple[int, int, int]
    spacing: tuple[float, float, float]
    origin: tuple[float, float, float]
    direction: tuple[float, ...]  # 9 values, row-major, as SimpleITK

    @property
    def direction_matrix(self) -> np.ndarray:
        return np.asarray(self.direction, dtype=float).reshape(3, 3)

    @property
    def array_shape(self) -> tuple[int, int, int]:
        """numpy shape (nk, nj, ni) of an array on this grid."""
        return (self.size[2], self.size[1], self.size[0])

    @property
    def voxel_volume_mm3(self) -> float:
        return float(np.prod(self.spacing))

    def index_to_lps_matrix(self) -> np.ndarray:
        """4x4 homogeneous matrix mapping continuous (i, j, k, 1) to LPS (x, y, z, 1) mm."""
        m = np.eye(4)
        m[:3, :3] = self.direction_matrix @ np.diag(self.spacing)
        m[:3, 3] = self.origin
        return m

    def index_to_ras_matrix(self) -> np.ndarray:
        """4x4 IJK-to-RAS matrix, as Slicer's ``GetIJKToRASMatrix``."""
        flip = np.diag([-1.0, -1.0, 1.0, 1.0])
        return flip @ self.index_to_lps_matrix()

    def index_to_lps(self, ijk: np.ndarray) -> np.ndarray:
        """Continuous indices (n, 3) in (i, j, k) order -> LPS points (n, 3) mm."""
        a = self.direction_matrix @ np.diag(self.spacing)
        return np.asarray(ijk, dtype=float) @ a.T + np.asarray(self.origin)

    def lps_to_index(self, points_lps: np.ndarray) -> np.ndarray:
        """LPS points (n, 3) mm -> continuous indices (n, 3) in (i, j, k) order."""
        a = self.direction_matrix @ np.diag(self.spacing)
        return (np.asarray(points_lps, dtype=float) - np.asarray(self.origin)) @ np.linalg.inv(a).T

    def nearest_voxel_values(self, values: np.ndarray, points_lps: np.ndarray, outside: int = -1) -> np.ndarray:
        """Value of the voxel nearest each LPS point (n, 3) mm in ``values`` (k, j, i) on this grid;
        ``outside`` for points beyond the grid. Returns (n,) int (a label lookup)."""
        return self.nearest_voxel_values_at_indices(values, self.lps_to_index(points_lps), outside)

    def nearest_voxel_values_at_indices(self, values: np.ndarray, ijk: np.ndarray, outside: int = -1) -> np.ndarray:
        """``nearest_voxel_values`` at continuous indices (n, 3) in (i, j, k) order, for callers
        that map a few points to index space and interpolate many there (cheaper than mapping each)."""
        i, j, k = np.rint(ijk).astype(np.int64).T
        ni, nj, nk = self.size
        inside = (i >= 0) & (i < ni) & (j >= 0) & (j < nj) & (k >= 0) & (k < nk)
        out = np.ravel(values)[np.where(inside, (k * nj + j) * ni + i, 0)].astype(int)  # flat gather
        out[~inside] = outside
        return out

    def voxel_centres_lps(self) -> np.ndarray:
        """LPS positions of all voxel centres, shape (nk, nj, ni, 3)."""
        k, j, i = np.meshgrid(*(np.arange(n) for n in self.array_shape), indexing="ij")
        ijk = np.stack([i, j, k], axis=-1).reshape(-1, 3)
        return self.index_to_lps(ijk).reshape(*self.array_shape, 3)

    def same_grid(self, other: "ImageGeometry", tol: float = 1e-4) -> bool:
        return (
            tuple(self.size) == tuple(other.size)
            and np.allclose(self.spacing, other.spacing, atol=tol)
            and np.allclose(self.origin, other.origin, atol=tol)
            and np.allclose(self.direction, other.direction, atol=tol)
        )


def lps_to_ras_points(points: np.ndarray) -> np.ndarray:
    """Points or vectors (..., 3) LPS -> RAS (negate x and y). Its own inverse: ``ras_to_lps_points``
    is the same function, named for the other direction."""
    out = np.array(points, dtype=float, copy=True)
    out[..., 0] *= -1.0
    out[..., 1] *= -1.0
    return out


ras_to_lps_points = lps_to_ras_points


def lps_to_ras_tensor(tensors: np.ndarray) -> np.ndarray:
    """Full tensors (..., 3, 3) from LPS to RAS axes: T' = P T P with P = diag(-1, -1, 1)."""
    p = np.diag([-1.0, -1.0, 1.0])
    return p @ np.asarray(tensors) @ p


def ras_matrix_to_geometry(ijk_to_ras: np.ndarray, size_ijk: tuple[int, int, int]) -> ImageGeometry:
    """A Slicer IJK-to-RAS 4x4 matrix and the (ni, nj, nk) size -> LPS ImageGeometry."""
    m = np.diag([-1.0, -1.0, 1.0, 1.0]) @ np.asarray(ijk_to_ras, dtype=float)
    a = m[:3, :3]
    spacing = np.linalg.norm(a, axis=0)
    direction = a / spacing
    return ImageGeometry(
        size=tuple(int(n) for n in size_ijk),
        spacing=tuple(float(s) for s in spacing),
        origin=tuple(float(o) for o in m[:3, 3]),
        direction=tuple(float(d) for d in direction.ravel()),
    )
