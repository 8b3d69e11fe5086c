"""Strain measures from displacement gradients (frames: README *Conventions*; the paper's eq. 1-2).

All tensors are in world axes (LPS unless stated). A displacement gradient array ``grad_u`` has
shape (..., 3, 3) with ``grad_u[..., a, b] = d u_a / d X_b``.
"""

from __future__ import annotations

import numpy as np

from .geometry import TENSOR_COMPONENTS, ImageGeometry

_INDEX = {"xx": (0, 0), "yy": (1, 1), "zz": (2, 2), "xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}


def linear_strain(grad_u: np.ndarray) -> np.ndarray:
    """Small strain eps = 1/2 (F^T + F) - I = sym(grad u), shape (..., 3, 3)."""
    return 0.5 * (grad_u + np.swapaxes(grad_u, -1, -2))


def green_lagrange_strain(grad_u: np.ndarray) -> np.ndarray:
    """Green-Lagrange E = 1/2 (F^T F - I), shape (..., 3, 3)."""
    f = grad_u + np.eye(3)
    return 0.5 * (np.swapaxes(f, -1, -2) @ f - np.eye(3))


def jacobian(grad_u: np.ndarray) -> np.ndarray:
    """J = det(I + grad u), shape (...)."""
    return np.linalg.det(grad_u + np.eye(3))


def principal_strains(tensor: np.ndarray) -> np.ndarray:
    """Eigenvalues (..., 3) of symmetric tensors (..., 3, 3), sorted descending."""
    return np.linalg.eigvalsh(tensor)[..., ::-1]


def tensor_components(tensor: np.ndarray) -> dict[str, np.ndarray]:
    """Symmetric tensor (..., 3, 3) -> {"xx": ..., ..., "yz": ...} (tensor components, not
    engineering shear)."""
    return {name: tensor[(..., *_INDEX[name])] for name in TENSOR_COMPONENTS}


def strain_measures(grad_u: np.ndarray, green_lagrange: bool = False) -> dict[str, np.ndarray]:
    """All strain outputs of one displacement gradient array (..., 3, 3):
    linear strain components xx..yz, J, principal strains e1 >= e2 >= e3 (of the linear strain),
    and with ``green_lagrange`` the components E_xx..E_yz."""
    eps = linear_strain(grad_u)
    out = tensor_components(eps)
    out["J"] = jacobian(grad_u)
    principal = principal_strains(eps)
    for n in range(3):
        out[f"e{n + 1}"] = principal[..., n]
    if green_lagrange:
        for name, value in tensor_components(green_lagrange_strain(grad_u)).items():
            out[f"E_{name}"] = value
    return out


def field_gradient(displacement: np.ndarray, geometry: ImageGeometry) -> np.ndarray:
    """World-axis gradient of a displacement field on an image grid by central differences
    (one-sided at the border).

    displacement: (k, j, i, 3) LPS mm vectors. Returns grad_u (k, j, i, 3, 3), d u_a / d x_b in LPS.
    The index-space derivatives d u / d(i, j, k) are mapped to world axes with the inverse of the
    grid's (direction @ diag(spacing)) matrix, so any direction and anisotropic spacing are exact
    for affine fields.
    """
    u = np.asarray(displacement, dtype=float)
    # np.gradient over array axes (k, j, i) gives d/dk, d/dj, d/di; reorder to (i, j, k).
    d_dk, d_dj, d_di = np.gradient(u, axis=(0, 1, 2))
    d_index = np.stack([d_di, d_dj, d_dk], axis=-1)  # (..., 3 components, 3 index axes)
    a = geometry.direction_matrix @ np.diag(geometry.spacing)  # x = A @ ijk
    return d_index @ np.linalg.inv(a)  # du/dx = du/dijk @ dijk/dx
