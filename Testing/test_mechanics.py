"""Tests of LungFERegLib.fem: P1 linear elasticity, surface loads, Dirichlet solvers.

Every test compares with an analytic solution or an exact invariant: P1 reproduces affine fields
exactly (uniaxial bar, patch test), converges to the Lamé thick-sphere solution, has the rigid-body
modes as its kernel, and its consistent surface loads integrate linear tractions exactly.
"""

from __future__ import annotations

import itertools
import re
import subprocess
import sys

import numpy as np
import pytest
import scipy.sparse as sp

from LungFERegLib import fem
from LungFERegLib.fem import pardiso
from LungFERegLib.io import InputError
from LungFERegLib.mesh import TetMesh, boundary_facets, tet_signed_volumes


# ----------------------------------------------------------------------------- mesh builders

def rotation(axis: tuple[float, float, float], angle: float) -> np.ndarray:
    """Rotation matrix (3, 3) about ``axis`` by ``angle`` radians (Rodrigues)."""
    k = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


OBLIQUE = rotation((0.3, -0.5, 0.8), 0.7) @ np.diag([-1.0, -1.0, 1.0])


def positive(points: np.ndarray, tets: np.ndarray) -> TetMesh:
    tets = tets.copy()
    negative = tet_signed_volumes(points, tets) < 0
    tets[negative] = tets[negative][:, [0, 1, 3, 2]]
    return TetMesh(points, tets)


def box_mesh(shape, lengths=(1.0, 1.0, 1.0), origin=(0.0, 0.0, 0.0), jitter=0.0, seed=0) -> TetMesh:
    """Structured box, each hex split into 6 Kuhn tets; interior nodes jittered by jitter * h."""
    axes = [np.linspace(0.0, length, n + 1) for length, n in zip(lengths, shape)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    index = np.arange(grid.shape[0]).reshape(tuple(n + 1 for n in shape))
    cell = np.stack(np.meshgrid(*(np.arange(n) for n in shape), indexing="ij"), axis=-1).reshape(-1, 3)
    tets = []
    for order in itertools.permutations(range(3)):
        corner = np.zeros(3, dtype=int)
        chain = [index[tuple((cell + corner).T)]]
        for axis in order:
            corner = corner.copy()
            corner[axis] = 1
            chain.append(index[tuple((cell + corner).T)])
        tets.append(np.stack(chain, axis=1))
    mesh = positive(grid, np.concatenate(tets))
    if jitter:
        h = np.asarray(lengths) / np.asarray(shape)
        inside = np.all((grid > 1e-9) & (grid < np.asarray(lengths) - 1e-9), axis=1)
        grid[inside] += jitter * h * np.random.default_rng(seed).uniform(-1, 1, (inside.sum(), 3))
        assert tet_signed_volumes(grid, mesh.tets).min() > 0, "jitter inverted a tet"
    return TetMesh(grid + np.asarray(origin), mesh.tets)


def transformed(mesh: TetMesh, matrix: np.ndarray, shift=(0.0, 0.0, 0.0)) -> TetMesh:
    return positive(mesh.points @ matrix.T + np.asarray(shift), mesh.tets)


def shell_octant_mesh(n: int, a: float, b: float) -> TetMesh:
    """Octant (x, y, z >= 0) of the thick sphere shell a <= r <= b: the cube-shell octant
    [0, 2n]^3 minus [0, n)^3 of a structured grid, mapped radially (max-norm -> radius)."""
    N = 2 * n
    box = box_mesh((N, N, N), (1.0, 1.0, 1.0))
    cells = box.tets.reshape(6, N, N, N, 4)
    cell = np.stack(np.meshgrid(*(np.arange(N),) * 3, indexing="ij"), axis=-1)
    tets = cells[:, cell.max(axis=-1) >= n].reshape(-1, 4)
    used, tets = np.unique(tets, return_inverse=True)
    x = box.points[used]
    radius = a + (2.0 * x.max(axis=1) - 1.0) * (b - a)
    return positive(x / np.linalg.norm(x, axis=1, keepdims=True) * radius[:, None], tets.reshape(-1, 4))


def outward_facets(mesh: TetMesh) -> np.ndarray:
    """Boundary triangles (f, 3) oriented so the right-hand normal points out of the owning tet
    (independent of the orientation convention of mesh.boundary_facets)."""
    facets, owner = boundary_facets(mesh.tets)
    p = mesh.points
    normal = np.cross(p[facets[:, 1]] - p[facets[:, 0]], p[facets[:, 2]] - p[facets[:, 0]])
    fourth = p[mesh.tets[owner]].sum(axis=1) - p[facets].sum(axis=1)
    inward = np.einsum("ij,ij->i", normal, fourth - p[facets[:, 0]]) > 0
    facets = facets.copy()
    facets[inward] = facets[inward][:, ::-1]
    return facets


def facets_where(mesh: TetMesh, facets: np.ndarray, on_node: np.ndarray) -> np.ndarray:
    return facets[np.all(on_node[facets], axis=1)]


def roller_dofs(points: np.ndarray) -> np.ndarray:
    """u_x = 0 on x = 0, u_y = 0 on y = 0, u_z = 0 on z = 0 (symmetry planes)."""
    return np.concatenate([fem.node_dofs(np.isclose(points[:, c], 0.0), (c,)) for c in range(3)])


def volume_weights(mesh: TetMesh) -> np.ndarray:
    w = np.zeros(mesh.n_nodes)
    np.add.at(w, mesh.tets.ravel(), np.repeat(tet_signed_volumes(mesh.points, mesh.tets) / 4.0, 4))
    return w


# ----------------------------------------------------------------------------- material

def test_material_validation():
    lam, mu = fem.lame_parameters(3.0, 0.25)
    assert lam == pytest.approx(1.2) and mu == pytest.approx(1.2)
    with pytest.raises(InputError, match=re.escape("needs -1 < nu < 0.5")):
        fem.check_material(1.0, 0.5)
    with pytest.raises(InputError, match="0.3 and 0.45"):
        fem.lame_parameters(1.0, 0.6)
    with pytest.raises(InputError):
        fem.check_material(1.0, -1.0)
    with pytest.raises(InputError, match="positive"):
        fem.check_material(np.array([1.0, 0.0]), 0.3)
    mesh = box_mesh((1, 1, 1))
    with pytest.raises(InputError, match="per tetrahedron"):
        fem.assemble_stiffness(mesh, np.ones(5), 0.3)
    with pytest.raises(InputError):
        fem.assemble_stiffness(mesh, 1.0, 0.5)


# ----------------------------------------------------------------------------- stiffness

def test_dof_order_is_interleaved():
    from skfem import Basis, ElementTetP1, ElementVector

    mesh = box_mesh((2, 2, 3), (1.0, 2.0, 1.5), jitter=0.2)
    basis = Basis(fem.elasticity._skfem_mesh(mesh), ElementVector(ElementTetP1()), intorder=1)
    assert np.array_equal(basis.nodal_dofs, 3 * np.arange(mesh.n_nodes)[None, :] + np.arange(3)[:, None])
    K = fem.assemble_stiffness(mesh, 2.0, 0.3)
    shift = np.zeros(3 * mesh.n_nodes)
    shift[0::3] = 1.0
    assert np.abs(K @ shift).max() < 1e-12 * abs(K).max()
    # a stretch along x only (u_x = x) is not in the kernel: component order matters
    stretch = np.zeros(3 * mesh.n_nodes)
    stretch[0::3] = mesh.points[:, 0]
    stretch_y = np.zeros(3 * mesh.n_nodes)
    stretch_y[1::3] = mesh.points[:, 0]  # shear u_y = x: energy mu/2 * V, not (lam/2 + mu) * V
    lam, mu = fem.lame_parameters(2.0, 0.3)
    volume = 1.0 * 2.0 * 1.5
    assert fem.elastic_energy(K, stretch) == pytest.approx((lam / 2 + mu) * volume, rel=1e-12)
    assert fem.elastic_energy(K, stretch_y) == pytest.approx(mu / 2 * volume, rel=1e-12)


def test_rigid_body_modes_span_kernel_and_K_is_psd():
    mesh = transformed(box_mesh((2, 2, 2), (1.0, 1.5, 2.0), jitter=0.25), OBLIQUE, (10.0, -5.0, 3.0))
    K = fem.assemble_stiffness(mesh, 1.5, 0.4)
    modes = fem.rigid_body_modes(mesh.points)
    assert modes.shape == (3 * mesh.n_nodes, 6)
    assert np.abs(K @ modes).max() < 1e-12 * abs(K).max() * np.abs(modes).max()
    assert np.linalg.matrix_rank(modes) == 6
    dense = K.toarray()
    assert np.abs(dense - dense.T).max() < 1e-14 * np.abs(dense).max()
    eig = np.linalg.eigvalsh(dense)
    assert eig[0] > -1e-12 * eig[-1]
    assert np.sum(eig < 1e-10 * eig[-1]) == 6  # exactly the six rigid modes


def test_energy_of_affine_field_with_regional_stiffness():
    mesh = transformed(box_mesh((3, 2, 2), (2.0, 1.0, 1.0), jitter=0.3), OBLIQUE)
    rng = np.random.default_rng(3)
    E = rng.uniform(0.5, 5.0, mesh.n_tets)
    nu = rng.uniform(0.1, 0.45, mesh.n_tets)
    K = fem.assemble_stiffness(mesh, E, nu, chunk_size=17)  # several chunks
    grad = rng.normal(size=(3, 3))
    u = mesh.points @ grad.T + rng.normal(size=3)
    eps = 0.5 * (grad + grad.T)
    lam, mu = fem.lame_parameters(E, nu)
    density = 0.5 * lam * np.trace(eps) ** 2 + mu * np.sum(eps * eps)
    expected = np.sum(density * tet_signed_volumes(mesh.points, mesh.tets))
    assert fem.elastic_energy(K, u) == pytest.approx(expected, rel=1e-12)


def test_chunked_assembly_in_several_groups_equals_one_chunk(monkeypatch):
    """Chunks summed group by group (full groups of 2 chunks and a remainder group of 1) give the
    single chunk's stiffness entry for entry, and the single chunk's vector for a linear form
    (the neo-Hookean residual of an affine deformation)."""
    mesh = transformed(box_mesh((3, 3, 2), (2.0, 1.5, 1.0), jitter=0.3), OBLIQUE)
    m = mesh.n_tets
    rng = np.random.default_rng(5)
    E = rng.uniform(0.5, 5.0, m)
    whole = fem.assemble_stiffness(mesh, E, 0.3, chunk_size=m)
    lam, mu = fem.lame_parameters(E, 0.3)
    F = np.broadcast_to(np.eye(3) + 0.05 * rng.normal(size=(3, 3)), (m, 3, 3))
    fields = {"lam": lam, "mu": mu, "F": np.moveaxis(F, 0, -1), "Finv": np.moveaxis(np.linalg.inv(F), 0, -1),
              "lnJ": np.log(np.linalg.det(F))}
    residual_form = _skfem_neo_hookean_residual_form()
    whole_vector = fem.elasticity._assemble(mesh, residual_form, fields, chunk_size=m)
    chunk = next(c for c in range(max(1, m // 9), m) if (-(-m // c)) % 2 == 1 and -(-m // c) >= 5)
    monkeypatch.setattr(fem.elasticity, "ASSEMBLY_GROUP_TETS", 2 * chunk)  # two chunks per group, and a remainder
    grouped = fem.assemble_stiffness(mesh, E, 0.3, chunk_size=chunk)
    assert abs(grouped - whole).max() <= 1e-12 * abs(whole).max()
    assert grouped.nnz == whole.nnz
    grouped_vector = fem.elasticity._assemble(mesh, residual_form, fields, chunk_size=chunk)
    np.testing.assert_allclose(grouped_vector, whole_vector, rtol=0, atol=1e-12 * np.abs(whole_vector).max())
    assert np.abs(whole_vector).max() > 0


def test_uniaxial_bar_is_exact():
    E, nu, sigma = 3.0, 0.35, 0.7
    length = np.array([2.0, 3.0, 5.0])
    mesh = box_mesh((3, 4, 6), tuple(length), jitter=0.25)
    p = mesh.points
    top = facets_where(mesh, outward_facets(mesh), np.isclose(p[:, 2], length[2]))
    load = fem.normal_traction_operator(p, top) @ np.full(mesh.n_nodes, sigma)
    K = fem.assemble_stiffness(mesh, E, nu)
    for method in ("direct", "amg"):
        solver = fem.make_solver(K, roller_dofs(p), method=method, points=p)
        u = solver.solve(load).reshape(-1, 3)
        exact = np.stack([-nu * sigma * p[:, 0] / E, -nu * sigma * p[:, 1] / E, sigma * p[:, 2] / E], axis=1)
        assert np.abs(u - exact).max() < 1e-8
        strain = 0.5 * (lambda g: g + np.swapaxes(g, 1, 2))(fem.displacement_gradient(mesh, u))
        assert np.allclose(strain, np.diag([-nu * sigma / E, -nu * sigma / E, sigma / E]), atol=1e-8, rtol=0)


LAYERED = dict(E_low=1.0, E_high=4.0, sigma=0.3)  # a 1 x 1 x 4 bar, the lower half soft


def layered_bar(mesh: TetMesh, E: np.ndarray) -> tuple[float, float, np.ndarray]:
    """Uniaxial traction sigma on the top of the layered bar with per-tet moduli E, rollers
    below; nu = 0 decouples the lateral directions, so in series the strain is sigma / E_layer.
    Returns the largest axial and lateral displacement errors (mm) and u (3n,)."""
    E_low, E_high, sigma = LAYERED["E_low"], LAYERED["E_high"], LAYERED["sigma"]
    p = mesh.points
    top = facets_where(mesh, outward_facets(mesh), np.isclose(p[:, 2], 4.0))
    K = fem.assemble_stiffness(mesh, E, 0.0)
    u = fem.make_solver(K, roller_dofs(p)).solve(fem.normal_traction_operator(p, top) @ np.full(mesh.n_nodes, sigma))
    z = p[:, 2]
    exact_z = np.where(z < 2.0, sigma * z / E_low, sigma * 2.0 / E_low + sigma * (z - 2.0) / E_high)
    return float(np.abs(u[2::3] - exact_z).max()), float(max(np.abs(u[0::3]).max(), np.abs(u[1::3]).max())), u


def test_layered_bar_regional_stiffness():
    mesh = box_mesh((2, 2, 8), (1.0, 1.0, 4.0))
    E = np.where(mesh.points[mesh.tets].mean(axis=1)[:, 2] < 2.0, LAYERED["E_low"], LAYERED["E_high"])
    axial, lateral, u = layered_bar(mesh, E)
    assert axial < 1e-10 and lateral < 1e-10
    # in series the stress is the applied traction in both layers, whatever their moduli
    stress = fem.linear_stress(fem.displacement_gradient(mesh, u), E, 0.0)
    sigma = LAYERED["sigma"]
    assert np.allclose(stress["stress_zz"], sigma, atol=1e-9) and np.allclose(stress["von_mises"], sigma, atol=1e-9)
    assert np.allclose(stress["stress_mean"], sigma / 3.0, atol=1e-9)
    for name in ("stress_xx", "stress_yy", "stress_xy", "stress_xz", "stress_yz"):
        assert np.abs(stress[name]).max() < 1e-9, name


@pytest.mark.parametrize("direction", ["identity", "oblique"])
def test_layered_bar_with_moduli_from_a_label_map(direction):
    """regional_moduli reads the labels on a label map of its own grid (anisotropic voxels,
    oblique axes, LPS): the layered bar built from it is exact again (its layers meet at element
    faces), tets off the map keep the default modulus and tets partly on it get one in between."""
    from conftest import grid_around, rotation

    mesh = box_mesh((2, 2, 8), (1.0, 1.0, 4.0))
    axes = np.eye(3) if direction == "identity" else rotation([1, 2, 3], 25.0)
    grid = grid_around((0.5, 0.5, 2.0), 3.0, (0.03, 0.05, 0.04), axes.ravel())
    labels = np.where(grid.voxel_centres_lps()[..., 2] < 2.0, 7, 3)
    regional = fem.regional_moduli(mesh, labels, grid, {7: LAYERED["E_low"], 3: LAYERED["E_high"]}, default_kpa=50.0)
    assert regional.labels_found.tolist() == [3, 7]
    np.testing.assert_array_equal(regional.fractions[7] + regional.fractions[3], 1.0)
    assert layered_bar(mesh, regional.youngs_modulus_kpa)[0] < 1e-10
    small = grid_around((0.5, 0.5, 1.0), 0.6, (0.03, 0.05, 0.04), axes.ravel())  # covers part of the bar only
    regional = fem.regional_moduli(mesh, np.full(small.array_shape, 7), small, {7: 1.0}, default_kpa=50.0)
    E, fraction = regional.youngs_modulus_kpa, regional.fractions[7]
    corners = small.lps_to_index(mesh.points[mesh.tets].reshape(-1, 3)).reshape(-1, 4, 3)
    size = np.asarray(small.size)
    on_map = np.all((corners > 0) & (corners < size - 1), axis=(1, 2))
    off_map = np.any(np.all(corners < -0.5, axis=1) | np.all(corners > size - 0.5, axis=1), axis=1)
    assert on_map.any() and off_map.any()
    assert np.all(E[on_map] == 1.0) and np.all(E[off_map] == 50.0) and regional.labels_found.tolist() == [-1, 7]
    np.testing.assert_allclose(E, 50.0 - 49.0 * fraction)  # the share on the map takes 1 kPa
    assert np.all((E >= 1.0) & (E <= 50.0)) and 0 < np.count_nonzero(fraction) < mesh.n_tets
    with pytest.raises(InputError, match="Young's modulus"):
        fem.regional_moduli(mesh, labels, grid, {7: -1.0}, default_kpa=1.0)
    with pytest.raises(InputError, match="non-negative"):
        fem.regional_moduli(mesh, labels, grid, {-1: 2.0}, default_kpa=1.0)


def test_subtet_rule_is_exact_for_linear_and_converges_for_quadratic_functions():
    """The sub-tet centroids of subtet_barycentres, equally weighted: exact means of the
    barycentric coordinates (1/4), and second moments that approach the exact 1/10 and 1/20
    (uniform density on a tet) four times closer per level, as equal-volume cells must."""
    errors = []
    for levels in range(4):
        b = fem.subtet_barycentres(levels)
        assert b.shape == (8 ** levels, 4) and np.allclose(b.sum(axis=1), 1.0) and b.min() > 0
        np.testing.assert_allclose(b.mean(axis=0), 0.25, atol=1e-15)
        errors.append([np.mean(b[:, 3] ** 2) - 0.1, np.mean(b[:, 0] * b[:, 1]) - 0.05])
    ratios = np.abs(np.array(errors[:-1]) / np.array(errors[1:]))[1:]  # asymptotic from level 1 on
    assert np.all((ratios > 3.5) & (ratios < 4.5)), ratios


def test_a_label_that_misses_every_centroid_still_counts():
    """A small region near one corner of the bar's tets (no centroid in it) still stiffens the
    tets it reaches, by their share of it, and the fractions record that share."""
    from conftest import grid_around

    mesh = box_mesh((1, 1, 1), (1.0, 1.0, 1.0))
    grid = grid_around((0.5, 0.5, 0.5), 0.7, (0.02, 0.02, 0.02), np.eye(3).ravel())
    x = grid.voxel_centres_lps()
    labels = np.where(np.all(x < 0.3, axis=-1), 5, 0)  # the cube [0, 0.3)^3 at corner (0, 0, 0)
    regional = fem.regional_moduli(mesh, labels, grid, {5: 9.0}, default_kpa=1.0)
    centroids = mesh.points[mesh.tets].mean(axis=1)
    assert not np.any(grid.nearest_voxel_values(labels, centroids) == 5)
    fraction = regional.fractions[5]
    assert fraction.max() > 0 and np.allclose(regional.youngs_modulus_kpa, 1.0 + 8.0 * fraction)
    assert regional.labels_found.tolist() == [0]  # at the centroids


def test_regional_moduli_are_volume_means_over_each_tet():
    """A noisy label map (voxels ~10x smaller than the tets, E 1 or 3 at random): each tet gets
    about the mean modulus of the voxels it covers, as a 4000-point Monte Carlo integral over the
    tet gives it, not the one voxel at its centroid, so the tet-to-tet scatter drops."""
    from conftest import grid_around, rotation

    mesh = box_mesh((3, 3, 3), (1.5, 1.5, 1.5))
    grid = grid_around((0.75, 0.75, 0.75), 1.5, (0.05, 0.06, 0.04), rotation([1, 1, 0], 30.0).ravel())
    labels = np.random.default_rng(4).integers(1, 3, grid.array_shape)
    E = fem.regional_moduli(mesh, labels, grid, {1: 1.0, 2: 3.0}, default_kpa=100.0).youngs_modulus_kpa
    codes = grid.nearest_voxel_values(labels, mesh.points[mesh.tets].mean(axis=1))
    # Monte Carlo reference: uniform points in each tet (Dirichlet(1, 1, 1, 1) barycentres)
    bary = np.random.default_rng(5).dirichlet(np.ones(4), 4000)
    points = np.einsum("sc,tcx->tsx", bary, mesh.points[mesh.tets]).reshape(-1, 3)
    reference = 1.0 + 2.0 * (grid.nearest_voxel_values(labels, points) == 2).reshape(mesh.n_tets, -1).mean(axis=1)
    assert np.max(np.abs(E - reference)) < 0.5 and np.mean(np.abs(E - reference)) < 0.15
    centroid = np.where(codes == 2, 3.0, 1.0)
    assert np.std(E) < 0.3 * np.std(centroid)


def test_stress_of_known_strains_and_its_invariants_under_rotation():
    """linear_stress against closed forms: simple shear u = g y e_x gives sigma_xy = mu g, zero
    mean stress and von Mises sqrt(3) mu g; a uniform dilation e gives mean stress K tr(eps) =
    3 K e and no von Mises stress. Rotating the frame (sigma -> R sigma R^T, grad u likewise)
    leaves the mean and von Mises stresses unchanged."""
    E, nu, g, e = 2.0, 0.3, 0.04, 0.01
    lam, mu = fem.lame_parameters(E, nu)
    bulk = lam + 2.0 * mu / 3.0
    grads = np.zeros((3, 3, 3))
    grads[0, 0, 1] = g  # simple shear
    grads[1] = e * np.eye(3)  # dilation
    grads[2] = np.random.default_rng(1).normal(scale=0.02, size=(3, 3))
    out = fem.linear_stress(grads, E, nu)
    assert np.isclose(out["stress_xy"][0], mu * g) and np.isclose(out["von_mises"][0], np.sqrt(3) * mu * g)
    assert np.isclose(out["stress_mean"][0], 0.0) and np.isclose(out["stress_xx"][0], 0.0)
    assert np.isclose(out["stress_mean"][1], 3 * bulk * e) and np.isclose(out["von_mises"][1], 0.0, atol=1e-12)
    rotation = np.linalg.qr(np.random.default_rng(2).normal(size=(3, 3)))[0]
    rotated = fem.linear_stress(rotation @ grads @ rotation.T, E, nu)
    for name in ("stress_mean", "von_mises"):
        np.testing.assert_allclose(rotated[name], out[name], atol=1e-12)


def test_neo_hookean_stress_is_objective_and_reduces_to_the_linear_stress():
    """A rigid rotation carries no neo-Hookean stress (the linear stress of its gradient is not
    zero); a homogeneous stretch F = diag(a, b, c) matches (mu (B - I) + lambda ln J I) / J; a
    small strain gives the linear stress to second order."""
    E, nu = 2.0, 0.3
    lam, mu = fem.lame_parameters(E, nu)
    R = np.linalg.qr(np.random.default_rng(3).normal(size=(3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    grads = np.stack([R - np.eye(3), np.diag([0.3, -0.1, 0.5])])
    nh, lin = fem.neo_hookean_stress(grads, E, nu), fem.linear_stress(grads, E, nu)
    assert max(abs(nh[name][0]) for name in fem.STRESS_NAMES) < 1e-12
    assert max(abs(lin[name][0]) for name in fem.STRESS_NAMES) > 0.1
    stretch = np.array([1.3, 0.9, 1.5])
    J = stretch.prod()
    expected = (mu * (stretch**2 - 1) + lam * np.log(J)) / J
    assert np.allclose([nh["stress_xx"][1], nh["stress_yy"][1], nh["stress_zz"][1]], expected)
    gaps = []
    for scale in (1e-3, 1e-2):
        small = scale * np.random.default_rng(4).normal(size=(1, 3, 3))
        nh_small, lin_small = fem.neo_hookean_stress(small, E, nu), fem.linear_stress(small, E, nu)
        gaps.append(max(abs(nh_small[n][0] - lin_small[n][0]) for n in fem.STRESS_NAMES[:6]) / lin_small["von_mises"][0])
    assert gaps[0] < 0.05 and 5 < gaps[1] / gaps[0] < 20  # the relative difference grows with the strain
    with pytest.raises(InputError, match="inverted"):
        fem.neo_hookean_stress(np.diag([-1.5, 0.0, 0.0])[None], E, nu)


def test_neo_hookean_from_an_initial_state_relaxes_only_the_free_dofs():
    """initial = prescribed on the fixed dofs and one step: Newton starts from the given state
    (here the linear solution of a pressurised shell) and keeps the boundary where it is."""
    mesh = shell_octant_mesh(2, 1.0, 2.0)
    p = mesh.points
    boundary = np.unique(outward_facets(mesh))
    inner = np.isclose(np.linalg.norm(p, axis=1), 1.0)
    prescribed = np.zeros((mesh.n_nodes, 3))
    prescribed[inner] = 0.2 * p[inner]  # inner radius 1 -> 1.2, the rest of the boundary still
    dofs = fem.node_dofs(boundary)
    K = fem.assemble_stiffness(mesh, 1.0, 0.3)
    linear = fem.make_solver(K, dofs).solve(np.zeros(3 * mesh.n_nodes), prescribed=prescribed.ravel())
    relaxed = fem.solve_neo_hookean(mesh, 1.0, 0.3, dofs, np.zeros(3 * mesh.n_nodes), prescribed=linear,
                                  n_steps=1, initial=linear)
    from_zero = fem.solve_neo_hookean(mesh, 1.0, 0.3, dofs, np.zeros(3 * mesh.n_nodes), prescribed=linear, n_steps=3)
    assert np.array_equal(relaxed[dofs], linear[dofs])
    np.testing.assert_allclose(relaxed, from_zero, atol=1e-7)  # the same equilibrium, found from either start
    assert np.abs(relaxed - linear).max() > 1e-4  # and not the linear one


def _skfem_neo_hookean_residual_form():
    """The neo-Hookean residual in scikit-fem's form language, the oracle of the closed-form
    forces: P = mu F + (lam ln J - mu) F^-T tested with grad v, F, F^-1 and ln J given per element."""
    from skfem import LinearForm
    from skfem.helpers import ddot, grad, transpose

    @LinearForm
    def residual(v, w):
        return ddot(w.mu * w.F + (w.lam * w.lnJ - w.mu) * transpose(w.Finv), grad(v))

    return residual


def _skfem_neo_hookean_tangent(mesh: TetMesh, fields: dict) -> sp.csr_matrix:
    """The neo-Hookean tangent written in scikit-fem's form language: an independent oracle."""
    from skfem import BilinearForm
    from skfem.helpers import ddot, grad, trace, transpose

    def matmul(a, b):  # 3x3 products over scikit-fem's trailing (element, point) axes
        return np.einsum("ij...,jk...->ik...", a, b)

    @BilinearForm
    def tangent(u, v, w):
        DF, dF = grad(u), grad(v)
        dFiF, DFiF = matmul(dF, w.Finv), matmul(DF, w.Finv)
        return (w.mu * ddot(DF, dF) - (w.lam * w.lnJ - w.mu) * ddot(transpose(dFiF), DFiF)
                + w.lam * trace(dFiF) * trace(DFiF))

    return fem.elasticity._assemble(mesh, tangent, fields)


def test_closed_form_neo_hookean_tangent_matches_the_form_and_the_residual_derivative(monkeypatch):
    """The closed-form tangent equals the same tangent assembled by scikit-fem from its weak form,
    chunked in groups or not, and is the derivative of the residual (central differences), on an
    oblique jittered mesh with a random deformation and per-tet moduli."""
    mesh = transformed(box_mesh((3, 3, 2), (2.0, 1.5, 1.0), jitter=0.3), OBLIQUE)
    m, n = mesh.n_tets, 3 * mesh.n_nodes
    rng = np.random.default_rng(11)
    lam, mu = fem.lame_parameters(rng.uniform(0.5, 5.0, m), 0.3)
    gradients = fem.element_gradient_operators(mesh)
    u = 0.08 * rng.normal(size=n)

    def fields_at(u):
        F = fem.displacement_gradient(mesh, u, gradients) + np.eye(3)
        return {"lam": lam, "mu": mu, "F": np.moveaxis(F, 0, -1), "Finv": np.moveaxis(np.linalg.inv(F), 0, -1),
                "lnJ": np.log(np.linalg.det(F))}

    fields = fields_at(u)
    assert np.all(np.isfinite(fields["lnJ"]))  # no tet inverted by the random field
    K = fem.neo_hookean_tangent(mesh, gradients, np.moveaxis(fields["Finv"], -1, 0), fields["lnJ"], lam, mu)
    oracle = _skfem_neo_hookean_tangent(mesh, fields)
    assert K.shape == (n, n) and abs(K - K.T).max() <= 1e-12 * abs(K).max()
    assert abs(K - oracle).max() <= 1e-12 * abs(oracle).max()
    chunk = max(1, m // 7)
    monkeypatch.setattr(fem.elasticity, "ASSEMBLY_GROUP_TETS", 2 * chunk)
    grouped = fem.neo_hookean_tangent(mesh, gradients, np.moveaxis(fields["Finv"], -1, 0), fields["lnJ"], lam, mu,
                                    chunk_size=chunk)
    assert abs(grouped - K).max() <= 1e-12 * abs(K).max()
    residual = _skfem_neo_hookean_residual_form()
    direction, h = rng.normal(size=n), 1e-6
    difference = (fem.elasticity._assemble(mesh, residual, fields_at(u + h * direction))
                  - fem.elasticity._assemble(mesh, residual, fields_at(u - h * direction))) / (2 * h)
    np.testing.assert_allclose(K @ direction, difference, rtol=0, atol=1e-6 * np.abs(difference).max())


def test_neo_hookean_forces_are_the_energy_gradient_and_the_residual_form():
    """The closed-form internal forces equal scikit-fem's residual form and the central-difference
    gradient of the stored energy, on an oblique jittered mesh with a random deformation and
    per-tet moduli; the energy is zero undeformed and infinite once an element inverts."""
    mesh = transformed(box_mesh((3, 3, 2), (2.0, 1.5, 1.0), jitter=0.3), OBLIQUE)
    m, n = mesh.n_tets, 3 * mesh.n_nodes
    rng = np.random.default_rng(5)
    lam, mu = fem.lame_parameters(rng.uniform(0.5, 5.0, m), 0.3)
    gradients = fem.element_gradient_operators(mesh)
    volumes = tet_signed_volumes(mesh.points, mesh.tets)
    u = 0.08 * rng.normal(size=n)

    def energy(v):
        return fem.neo_hookean_energy(fem.displacement_gradient(mesh, v, gradients) + np.eye(3), lam, mu, volumes)

    F = fem.displacement_gradient(mesh, u, gradients) + np.eye(3)
    F_inv, ln_J = np.linalg.inv(F), np.log(fem.determinant(F))
    forces = fem.neo_hookean_forces(mesh, gradients, F, F_inv, ln_J, lam, mu, volumes)
    fields = {"lam": lam, "mu": mu, "F": np.moveaxis(F, 0, -1), "Finv": np.moveaxis(F_inv, 0, -1), "lnJ": ln_J}
    oracle = fem.elasticity._assemble(mesh, _skfem_neo_hookean_residual_form(), fields)
    np.testing.assert_allclose(forces, oracle, rtol=0, atol=1e-12 * np.abs(oracle).max())
    direction, h = rng.normal(size=n), 1e-6
    slope = (energy(u + h * direction) - energy(u - h * direction)) / (2 * h)
    assert abs(slope - forces @ direction) <= 1e-6 * abs(slope)
    assert energy(np.zeros(n)) == 0.0
    flip = np.zeros((mesh.n_nodes, 3))
    flip[:, 0] = -2.0 * mesh.points[:, 0]  # x -> -x: every element inside out
    assert energy(flip.ravel()) == np.inf


def test_projected_neo_hookean_tangent_is_positive_semidefinite_and_exact_where_convex():
    """Compressed to J = 1/8 the neo-Hookean tangent is indefinite (the energy is not convex far
    from the reference state); the projected one is positive semi-definite there and differs from it by a positive semi-definite part (each
    element's negative eigenvalues removed, exactly as a 12 x 12 eigendecomposition per element
    would), and it equals the exact tangent in the reference state, where every element's matrix is
    the linear stiffness."""
    mesh = transformed(box_mesh((2, 2, 2), (1.0, 1.2, 0.9), jitter=0.2), OBLIQUE)
    m = mesh.n_tets
    lam, mu = (np.full(m, value) for value in fem.lame_parameters(1.0, 0.3))
    gradients = fem.element_gradient_operators(mesh)

    def tangents(u, project):
        F = fem.displacement_gradient(mesh, u, gradients) + np.eye(3)
        return fem.neo_hookean_tangent(mesh, gradients, np.linalg.inv(F), np.log(fem.determinant(F)), lam, mu,
                                     project=project).toarray()

    compressed = (-0.5 * mesh.points).ravel()  # F = I / 2
    exact, projected = tangents(compressed, False), tangents(compressed, True)
    scale = np.abs(exact).max()
    assert np.linalg.eigvalsh(exact).min() < -1e-3 * scale
    assert np.linalg.eigvalsh(projected).min() >= -1e-10 * scale
    np.testing.assert_allclose(projected, projected.T, atol=1e-12 * scale)
    assert np.linalg.eigvalsh(projected - exact).min() >= -1e-10 * scale  # only negative parts removed
    brute = np.zeros_like(exact)  # each element's 12 x 12 matrix projected by its own eigendecomposition
    F = fem.displacement_gradient(mesh, compressed, gradients) + np.eye(3)
    F_inv, ln_J = np.linalg.inv(F), np.log(fem.determinant(F))
    for e, tet in enumerate(mesh.tets):
        single = TetMesh(mesh.points[tet], np.arange(4)[None])
        block = fem.neo_hookean_tangent(single, gradients[e:e + 1], F_inv[e:e + 1], ln_J[e:e + 1], lam[e:e + 1],
                                      mu[e:e + 1]).toarray()
        w, v = np.linalg.eigh(block)
        dofs = (3 * tet[:, None] + np.arange(3)).ravel()
        brute[np.ix_(dofs, dofs)] += (v * np.maximum(w, 0.0)) @ v.T
    np.testing.assert_allclose(projected, brute, atol=1e-10 * scale)
    undeformed = np.zeros(3 * mesh.n_nodes)
    np.testing.assert_allclose(tangents(undeformed, True), tangents(undeformed, False), atol=1e-12 * scale)


def _summed_triplets(mesh: TetMesh, blocks: np.ndarray) -> sp.csr_matrix:
    """Element blocks (m, 12, 12) on the interleaved dofs, summed by scipy from COO triplets."""
    dofs = fem.neo_hookean._tet_dofs(mesh.tets)
    shape = blocks.shape
    rows, cols = np.broadcast_to(dofs[:, :, None], shape).ravel(), np.broadcast_to(dofs[:, None, :], shape).ravel()
    n = 3 * mesh.n_nodes
    summed = sp.coo_matrix((blocks.ravel(), (rows, cols)), shape=(n, n)).tocsr()
    summed.sum_duplicates()
    return summed


def test_tet_block_pattern_assembles_what_summing_triplets_gives():
    """Random 12 x 12 blocks on a jittered oblique mesh with an unused node, given in uneven
    chunks, sum into the pattern exactly as scipy sums the same COO triplets; the CSR structure
    is valid (sorted, every node pair of a tet present and nothing else)."""
    mesh = transformed(box_mesh((3, 2, 2), (2.0, 1.5, 1.0), jitter=0.3), OBLIQUE)
    mesh = TetMesh(np.vstack([mesh.points, [[9.0, 9.0, 9.0]]]), mesh.tets)  # a node in no tet
    m, n = mesh.n_tets, 3 * mesh.n_nodes
    blocks = np.random.default_rng(3).normal(size=(m, 12, 12))
    expected = _summed_triplets(mesh, blocks)
    pattern = fem.tet_block_pattern(mesh.tets, mesh.n_nodes)
    cuts = [0, 1, 7, m // 2, m]
    assembled = pattern.assemble((a, blocks[a:b]) for a, b in zip(cuts[:-1], cuts[1:]))
    assert assembled.shape == (n, n) and assembled.nnz == expected.nnz
    assert abs(assembled - expected).max() <= 1e-13 * abs(expected).max()
    check = assembled.copy()
    check.has_sorted_indices = False
    check.sort_indices()
    assert np.array_equal(check.indices, assembled.indices)
    assert np.all(np.diff(assembled.indptr)[-3:] == 0)  # the unused node's rows are empty
    coupled = _summed_triplets(mesh, np.ones((m, 12, 12)))
    assert np.array_equal(assembled.indptr, coupled.indptr) and np.array_equal(assembled.indices, coupled.indices)


def test_closed_form_symmetric_eigenvalues_match_lapack():
    """The trigonometric eigenvalues of symmetric 3 x 3 matrices equal LAPACK's, ascending, for
    random ones and for the degenerate cases (a multiple of I, a double eigenvalue, a zero matrix)."""
    rng = np.random.default_rng(8)
    A = rng.normal(size=(500, 3, 3))
    A = np.concatenate([A @ np.swapaxes(A, 1, 2), A + np.swapaxes(A, 1, 2),
                        [2.0 * np.eye(3), np.diag([1.0, 1.0, 3.0]), np.diag([4.0, -1.0, -1.0]), np.zeros((3, 3))]])
    rotation = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    A[-3] = rotation @ A[-3] @ rotation.T
    expected = np.linalg.eigvalsh(A)
    scale = np.abs(expected).max(axis=1, keepdims=True) + 1e-300
    assert np.all(np.abs(fem.neo_hookean._symmetric_eigenvalues_3x3(A) - expected) <= 1e-7 * scale)


def test_convexity_test_agrees_with_each_elements_eigenvalues_and_skipping_changes_nothing():
    """With each tet stretched by its own F (singular values 0.4-2.5, random rotations, random
    moduli and nu) some tets have a convex neo-Hookean energy and some do not. ``_convex_elements`` marks a tet exactly
    when its 12 x 12 tangent has no negative eigenvalue, and the projected tangent,
    which projects only the other tets, equals every element projected by its own 12 x 12
    eigendecomposition."""
    mesh = transformed(box_mesh((3, 3, 2), (2.0, 1.5, 1.0), jitter=0.3), OBLIQUE)
    m = mesh.n_tets
    rng = np.random.default_rng(21)
    lam, mu = fem.lame_parameters(rng.uniform(0.5, 5.0, m), rng.uniform(0.05, 0.45, m))
    gradients = fem.element_gradient_operators(mesh)
    # each tet its own F = R1 diag(sigma) R2 (the tangent is per element: F need not be compatible)
    rotations = np.linalg.qr(rng.normal(size=(2, m, 3, 3)))[0]
    rotations *= np.sign(np.linalg.det(rotations))[..., None, None]
    sigma = np.exp(rng.uniform(np.log(0.4), np.log(2.5), size=(m, 3)))
    F = rotations[0] @ (sigma[:, :, None] * rotations[1])
    J = fem.determinant(F)
    assert J.min() > 0 and J.max() / J.min() > 20
    F_inv, ln_J = np.linalg.inv(F), np.log(J)
    convex = fem.neo_hookean._convex_elements(F_inv, lam, mu, ln_J)
    volumes = np.abs(tet_signed_volumes(mesh.points, mesh.tets))
    element = fem.neo_hookean._tangent_blocks(gradients, F_inv, volumes, lam, mu, ln_J).reshape(m, 12, 12)
    w, v = np.linalg.eigh(element)
    # the smallest eigenvalue besides the three translations (exact zeros), relative to the largest
    lowest = np.sort(w, axis=1)
    spread = np.abs(lowest).max(axis=1)
    nonzero = np.where(np.abs(lowest) > 1e-9 * spread[:, None], lowest, np.inf)
    smallest = nonzero.min(axis=1) / spread
    assert 0.2 < convex.mean() < 0.95  # both kinds present
    assert np.all(smallest[convex] > 0)
    assert np.all(smallest[~convex] < 0)  # (none of these tets lies within the margin of the bound)
    brute = _summed_triplets(mesh, (v * np.maximum(w, 0.0)[:, None, :]) @ np.swapaxes(v, 1, 2))
    projected = fem.neo_hookean_tangent(mesh, gradients, F_inv, ln_J, lam, mu, project=True, chunk_size=17)
    assert abs(projected - brute).max() <= 1e-10 * abs(brute).max()


def test_neo_hookean_ramps_the_fixed_dofs_from_the_initial_state(monkeypatch):
    """With initial != prescribed and three steps, the fixed dofs go from the initial values to
    the prescribed ones in equal thirds (not from zero), and end on the prescribed values."""
    mesh = shell_octant_mesh(2, 1.0, 2.0)
    p = mesh.points
    inner = np.flatnonzero(np.isclose(np.linalg.norm(p, axis=1), 1.0))
    dofs = fem.node_dofs(np.unique(outward_facets(mesh)))
    start, target = np.zeros(3 * mesh.n_nodes), np.zeros(3 * mesh.n_nodes)
    start.reshape(-1, 3)[inner] = 0.1 * p[inner]
    target.reshape(-1, 3)[inner] = 0.25 * p[inner]
    visited, real_make_solver = [], fem.make_solver

    def recording(*args, **kwargs):
        solver = real_make_solver(*args, **kwargs)
        solve = solver.solve

        def solve_and_record(b, prescribed=None):
            visited.append(prescribed[dofs].copy())  # the increment of the fixed dofs
            return solve(b, prescribed=prescribed)

        solver.solve = solve_and_record
        return solver

    monkeypatch.setattr(fem.solvers, "make_solver", recording)
    u = fem.solve_neo_hookean(mesh, 1.0, 0.3, dofs, np.zeros(3 * mesh.n_nodes), prescribed=target, n_steps=3,
                            initial=start)
    positions = start[dofs] + np.cumsum(visited, axis=0)
    reached = [k for k in (1, 2, 3) if np.any(np.all(np.isclose(positions, start[dofs] + k / 3 * (target[dofs] - start[dofs]),
                                                              atol=1e-12), axis=1))]
    assert reached == [1, 2, 3] and np.allclose(u[dofs], target[dofs], atol=1e-12)


def test_thick_sphere_converges_to_lame_solution():
    a, b, E, nu, pressure = 1.0, 2.0, 1.0, 0.3, 0.1
    errors, sizes = [], []
    for n in (2, 4, 8):
        mesh = shell_octant_mesh(n, a, b)
        p = mesh.points
        r = np.linalg.norm(p, axis=1)
        inner = facets_where(mesh, outward_facets(mesh), np.isclose(r, a))
        load = fem.normal_traction_operator(p, inner) @ np.full(mesh.n_nodes, -pressure)  # pushes outward
        K = fem.assemble_stiffness(mesh, E, nu)
        u = fem.make_solver(K, roller_dofs(p), points=p).solve(load).reshape(-1, 3)
        u_r = pressure * a**3 / (E * (b**3 - a**3)) * ((1 - 2 * nu) * r + (1 + nu) * b**3 / (2 * r**2))
        exact = p / r[:, None] * u_r[:, None]
        w = volume_weights(mesh)
        errors.append(np.sqrt(np.sum(w * np.sum((u - exact) ** 2, axis=1)) / np.sum(w * np.sum(exact**2, axis=1))))
        sizes.append(1.0 / n)
    orders = np.diff(np.log(errors)) / np.diff(np.log(sizes))
    assert errors[0] > errors[1] > errors[2]
    assert orders[-1] > 1.7  # P1 in L2: second order
    assert errors[-1] < 0.03


# ----------------------------------------------------------------------------- surface loads

def test_closed_surface_uniform_traction():
    mesh = transformed(box_mesh((3, 2, 4), (1.0, 2.0, 1.5), jitter=0.25), OBLIQUE, (5.0, 1.0, -2.0))
    facets = outward_facets(mesh)
    q = 0.8
    f = (fem.normal_traction_operator(mesh.points, facets) @ np.full(mesh.n_nodes, q)).reshape(-1, 3)
    assert np.abs(f.sum(axis=0)).max() < 1e-12  # no net force
    assert np.abs(np.cross(mesh.points, f).sum(axis=0)).max() < 1e-11  # no net moment
    # virtual work of the field x: integral q n.x dA = 3 q V (divergence theorem, exact for P1)
    volume = tet_signed_volumes(mesh.points, mesh.tets).sum()
    assert np.sum(f * mesh.points) == pytest.approx(3 * q * volume, rel=1e-12)
    f_const = fem.facet_traction_load(mesh.points, facets, np.full(facets.shape[0], q))
    assert np.allclose(f_const, f.ravel(), atol=1e-14)


def test_flat_patch_linear_traction_is_integrated_exactly():
    lx, ly = 2.0, 3.0
    mesh = box_mesh((4, 3, 1), (lx, ly, 1.0), jitter=0.0)
    p = mesh.points
    top = facets_where(mesh, outward_facets(mesh), np.isclose(p[:, 2], 1.0))
    B = fem.normal_traction_operator(p, top)
    assert B.shape == (3 * mesh.n_nodes, mesh.n_nodes)
    pressure = 0.25
    f = (B @ np.full(mesh.n_nodes, pressure)).reshape(-1, 3)
    assert f[:, 2].sum() == pytest.approx(pressure * lx * ly, rel=1e-13)
    assert np.abs(f[:, :2]).max() < 1e-15
    # q = c0 + c1 x + c2 y tested against v = d0 + d1 x + d2 y: integral of a quadratic, exact
    c, d = np.array([0.3, -0.7, 0.4]), np.array([1.1, 0.5, -0.2])
    q = c[0] + c[1] * p[:, 0] + c[2] * p[:, 1]
    v = d[0] + d[1] * p[:, 0] + d[2] * p[:, 1]
    work = np.sum((B @ q)[2::3] * v)
    mom = {(0, 0): lx * ly, (1, 0): lx**2 * ly / 2, (0, 1): lx * ly**2 / 2,
           (2, 0): lx**3 * ly / 3, (0, 2): lx * ly**3 / 3, (1, 1): lx**2 * ly**2 / 4}
    powers = [(0, 0), (1, 0), (0, 1)]
    exact = sum(c[i] * d[j] * mom[tuple(np.add(powers[i], powers[j]))] for i in range(3) for j in range(3))
    assert work == pytest.approx(exact, rel=1e-13)


def test_facet_traction_vector_load():
    mesh = box_mesh((2, 2, 2), (1.0, 2.0, 1.0), jitter=0.2)
    top = facets_where(mesh, outward_facets(mesh), np.isclose(mesh.points[:, 2], 1.0))
    shear = np.array([0.4, -0.1, 0.0])
    f = fem.facet_traction_load(mesh.points, top, np.tile(shear, (top.shape[0], 1))).reshape(-1, 3)
    assert np.allclose(f.sum(axis=0), shear * 2.0, rtol=1e-13, atol=1e-15)
    with pytest.raises(InputError):
        fem.facet_traction_load(mesh.points, top, np.ones(3))


# ----------------------------------------------------------------------------- solvers

@pytest.fixture(scope="module")
def mid_problem():
    mesh = transformed(box_mesh((12, 10, 14), (30.0, 25.0, 35.0), jitter=0.25, seed=1), OBLIQUE, (-20.0, 40.0, 100.0))
    K = fem.assemble_stiffness(mesh, 2.0, 0.4)
    p = mesh.points
    local_z = (p - (-20.0, 40.0, 100.0)) @ OBLIQUE[:, 2]
    fixed_nodes = np.isclose(local_z, 0.0, atol=1e-9)
    facets = outward_facets(mesh)
    rng = np.random.default_rng(5)
    loads = np.stack([
        fem.normal_traction_operator(p, facets) @ rng.uniform(-0.1, 0.1, mesh.n_nodes),
        fem.facet_traction_load(p, facets, np.full(facets.shape[0], -0.05)),
        rng.normal(size=3 * mesh.n_nodes),
    ], axis=1)
    return mesh, K, fixed_nodes, loads


def test_direct_and_amg_agree_and_multi_rhs(mid_problem):
    mesh, K, fixed_nodes, loads = mid_problem
    fixed = fem.node_dofs(fixed_nodes)
    fem.check_anchored(mesh, fixed_nodes)
    direct = fem.make_solver(K, fixed, method="direct")
    amg = fem.make_solver(K, fixed, method="amg", points=mesh.points, rtol=1e-10)
    assert (direct.method, amg.method) == ("direct", "amg")
    u_direct = direct.solve(loads)
    u_amg = amg.solve(loads)
    assert len(amg.last_iterations) == 3 and max(amg.last_iterations) < 60
    assert np.linalg.norm(u_amg - u_direct) < 1e-6 * np.linalg.norm(u_direct)
    for col in range(loads.shape[1]):
        assert np.allclose(direct.solve(loads[:, col]), u_direct[:, col], rtol=0, atol=1e-12 * np.abs(u_direct).max())
        single = amg.solve(loads[:, col])
        assert np.linalg.norm(single - u_amg[:, col]) < 1e-8 * np.linalg.norm(u_amg[:, col])
    assert np.all(u_direct[fixed] == 0.0)
    # the solution satisfies the free equations
    free = np.setdiff1d(np.arange(K.shape[0]), fixed)
    residual = (K @ u_direct - loads)[free]
    assert np.linalg.norm(residual) < 1e-9 * np.linalg.norm(loads[free])


def test_ordered_and_single_precision_factors_match_colamd(mid_problem):
    """The nested-dissection factor (points given) and its float32 variant with float64
    refinement solve the same system as SuperLU's own COLAMD order."""
    mesh, K, fixed_nodes, loads = mid_problem
    fixed = fem.node_dofs(fixed_nodes)
    colamd = fem.make_solver(K, fixed, method="direct", direct_backend="superlu")
    assert colamd.backend == "superlu-colamd"
    reference = colamd.solve(loads)
    ordered = fem.make_solver(K, fixed, method="direct", points=mesh.points, direct_backend="superlu")
    single = fem.make_solver(K, fixed, method="direct", points=mesh.points, single_precision=True,
                           direct_backend="superlu")
    assert ordered.backend == single.backend == "superlu-nd"
    assert single.single_precision and not ordered.single_precision
    scale = np.linalg.norm(reference)
    assert np.linalg.norm(ordered.solve(loads) - reference) < 1e-10 * scale
    u_single = single.solve(loads)
    assert 0 < len(single.last_iterations) <= 6  # float32 alone is not accurate enough: refined
    assert np.linalg.norm(u_single - reference) < 1e-8 * scale


@pytest.mark.skipif(not pardiso.available(), reason="pypardiso (MKL) is not installed on this platform")
def test_pardiso_cholesky_matches_superlu(mid_problem):
    """The PARDISO factor, the default where MKL is installed, solves the same systems as SuperLU:
    several load columns at once, one column, and prescribed (non-zero) fixed dofs."""
    mesh, K, fixed_nodes, loads = mid_problem
    fixed = fem.node_dofs(fixed_nodes)
    reference = fem.make_solver(K, fixed, method="direct", direct_backend="superlu")
    chol = fem.make_solver(K, fixed, method="direct", points=mesh.points)
    assert chol.backend == "pardiso" and not chol.single_precision
    prescribed = np.zeros(K.shape[0])
    prescribed[fixed] = np.random.default_rng(3).uniform(-0.1, 0.1, fixed.size)
    expected = reference.solve(loads, prescribed=prescribed)
    scale = np.linalg.norm(expected)
    assert np.linalg.norm(chol.solve(loads, prescribed=prescribed) - expected) < 1e-10 * scale
    assert np.linalg.norm(chol.solve(loads[:, 1], prescribed=prescribed) - expected[:, 1]) < 1e-10 * scale
    assert chol._lu.refinement_steps == 0  # PARDISO's default two refinement steps are not needed
    with pytest.raises(InputError, match="backend"):
        fem.make_solver(K, fixed, method="direct", direct_backend="cholmod")


@pytest.mark.parametrize("backend", ["pardiso", "superlu"])
def test_refactor_solves_the_new_matrix(mid_problem, backend):
    """refactor() swaps in a new matrix: the same pattern with other values (PARDISO keeps its
    analysis), then a wider pattern (analysed afresh); each time the answers are the new system's."""
    if backend == "pardiso" and not pardiso.available():
        pytest.skip("pypardiso (MKL) is not installed on this platform")
    mesh, K, fixed_nodes, loads = mid_problem
    fixed = fem.node_dofs(fixed_nodes)
    solver = fem.make_solver(K, fixed, method="direct", points=mesh.points, direct_backend=backend)
    stiffer = fem.assemble_stiffness(mesh, 2.5, 0.4)  # same pattern, other values
    n = K.shape[0]
    far = np.arange(0, 30, 3)  # a few dofs i with dof i + n/2: nodes of distant elements
    coupled = sp.csr_matrix((np.full(far.size, 1e-3), (far, far + n // 2)), shape=(n, n))
    wider = stiffer + coupled + coupled.T  # entries K does not have
    assert (wider != 0).sum() > (K != 0).sum()
    for matrix, same_pattern in ((stiffer, True), (wider, False)):
        solver.refactor(matrix)
        if backend == "pardiso":
            assert solver.reused_analysis == same_pattern
        expected = fem.make_solver(matrix, fixed, method="direct", direct_backend="superlu").solve(loads)
        assert np.linalg.norm(solver.solve(loads) - expected) < 1e-10 * np.linalg.norm(expected)
    with pytest.raises(InputError, match="refactor"):
        solver.refactor(sp.eye(n + 3, format="csr"))


@pytest.mark.skipif(not pardiso.available(), reason="pypardiso (MKL) is not installed on this platform")
def test_pardiso_refactor_without_the_internals_it_relies_on_factors_afresh(mid_problem, monkeypatch):
    from pypardiso import PyPardisoSolver

    mesh, K, fixed_nodes, loads = mid_problem
    fixed = fem.node_dofs(fixed_nodes)
    solver = fem.make_solver(K, fixed, method="direct", points=mesh.points)
    monkeypatch.delattr(PyPardisoSolver, "_hash_csr_matrix")  # as if another pypardiso version
    stiffer = fem.assemble_stiffness(mesh, 2.5, 0.4)
    solver.refactor(stiffer)
    assert not solver.reused_analysis
    expected = fem.make_solver(stiffer, fixed, method="direct", direct_backend="superlu").solve(loads)
    assert np.linalg.norm(solver.solve(loads) - expected) < 1e-10 * np.linalg.norm(expected)


@pytest.mark.skipif(not pardiso._wheel_locations(), reason="no MKL wheel library in this environment's lib/")
def test_mkl_is_found_without_pypardisos_recursive_search():
    """With the MKL wheel in the environment, PYPARDISO_MKL_RT is set before pypardiso is imported,
    so pypardiso never walks the environment tree (0.15-0.3 s per solver made without it)."""
    script = (
        "import glob, os\n"
        "os.environ.pop('PYPARDISO_MKL_RT', None)\n"
        "plain = glob.glob\n"
        "def guarded(pattern, *args, recursive=False, **kwargs):\n"
        "    assert not recursive, 'recursive search for ' + pattern\n"
        "    return plain(pattern, *args, recursive=recursive, **kwargs)\n"
        "glob.glob = guarded\n"
        "from LungFERegLib.fem import pardiso\n"
        "path = pardiso._mkl_library()\n"
        "assert path and os.environ['PYPARDISO_MKL_RT'] == path, path\n"
        "print(path)\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() in pardiso._wheel_locations()


def test_superlu_can_be_forced_by_environment(mid_problem, monkeypatch):
    mesh, K, fixed_nodes, _ = mid_problem
    monkeypatch.setenv(pardiso.BACKEND_VARIABLE, "superlu")
    assert not pardiso.available()
    solver = fem.make_solver(K, fem.node_dofs(fixed_nodes), method="direct", points=mesh.points)
    assert solver.backend == "superlu-nd"
    with pytest.raises(InputError, match="pypardiso"):
        fem.make_solver(K, fem.node_dofs(fixed_nodes), method="direct", direct_backend="pardiso")


def test_plain_amg_solves_the_same_system(mid_problem):
    """The Newton steps' AMG (plain aggregation, forward/backward sweeps, W-cycle) converges to
    the direct solution too, in at most twice the smoothed hierarchy's CG iterations, and its
    prolongators are the tentative ones: each fine node's 3 rows touch one aggregate's 6 columns."""
    mesh, K, fixed_nodes, loads = mid_problem
    fixed = fem.node_dofs(fixed_nodes)
    direct = fem.make_solver(K, fixed, method="direct").solve(loads)
    default = fem.make_solver(K, fixed, method="amg", points=mesh.points, rtol=1e-10)
    plain = fem.make_solver(K, fixed, method="amg", points=mesh.points, rtol=1e-10, amg_kind="plain")
    assert (plain.amg_kind, default.amg_kind) == ("plain", "smoothed")
    assert len(plain._amg.levels) > 1
    for level in plain._amg.levels[:-1]:
        assert level.P.blocksize == (3, 6) and np.diff(level.P.indptr).max() == 1
    assert max(np.diff(level.P.indptr).max() for level in default._amg.levels[:-1]) > 1
    u_plain = plain.solve(loads)
    default.solve(loads)
    assert np.linalg.norm(u_plain - direct) < 1e-6 * np.linalg.norm(direct)
    assert max(plain.last_iterations) <= 2 * max(default.last_iterations)
    with pytest.raises(InputError, match="AMG kind"):
        fem.make_solver(K, fixed, method="amg", points=mesh.points, amg_kind="smoothed-modes")


def test_amg_with_partly_fixed_nodes_matches_direct():
    mesh = box_mesh((6, 5, 8), (2.0, 2.0, 3.0), jitter=0.2)
    p = mesh.points
    K = fem.assemble_stiffness(mesh, 1.0, 0.45)
    top = facets_where(mesh, outward_facets(mesh), np.isclose(p[:, 2], 3.0))
    rng = np.random.default_rng(2)
    load = fem.normal_traction_operator(p, top) @ rng.uniform(0.0, 0.2, mesh.n_nodes)
    u_direct = fem.make_solver(K, roller_dofs(p), method="direct").solve(load)
    for kind in ("smoothed", "plain"):
        amg = fem.make_solver(K, roller_dofs(p), method="amg", points=p, rtol=1e-10, amg_kind=kind)
        assert np.linalg.norm(amg.solve(load) - u_direct) < 1e-6 * np.linalg.norm(u_direct)


@pytest.mark.parametrize("method", ["direct", "amg"])
def test_prescribed_affine_boundary_gives_affine_interior(method):
    mesh = transformed(box_mesh((6, 6, 6), (3.0, 4.0, 5.0), jitter=0.2, seed=4), OBLIQUE, (1.0, 2.0, 3.0))
    boundary = np.unique(outward_facets(mesh))
    rng = np.random.default_rng(7)
    grad, shift = 0.05 * rng.normal(size=(3, 3)), rng.normal(size=3)
    affine = (mesh.points @ grad.T + shift).ravel()
    K = fem.assemble_stiffness(mesh, 2.5, 0.3)  # uniform: an affine field is then in equilibrium
    solver = fem.make_solver(K, fem.node_dofs(boundary), method=method, points=mesh.points, rtol=1e-12)
    # prescribed values only matter at the fixed dofs: garbage elsewhere must be ignored
    prescribed = np.where(np.isin(np.arange(affine.size), fem.node_dofs(boundary)), affine, 1e3)
    u = solver.solve(np.zeros(affine.size), prescribed=prescribed)
    tol = 1e-10 if method == "direct" else 1e-8
    assert np.abs(u - affine).max() < tol * np.abs(affine).max()
    # multi-column prescribed values, second column scaled
    both = solver.solve(np.zeros((affine.size, 2)), prescribed=np.stack([prescribed, 2 * prescribed], axis=1))
    assert np.abs(both[:, 1] - 2 * affine).max() < 2 * tol * np.abs(affine).max()


def test_solver_failures_are_reported():
    mesh = box_mesh((10, 10, 10), jitter=0.2)  # big enough for a multilevel hierarchy
    K = fem.assemble_stiffness(mesh, 1.0, 0.3)
    load = np.random.default_rng(0).normal(size=K.shape[0])
    bottom = fem.node_dofs(np.isclose(mesh.points[:, 2], 0.0))
    with pytest.raises(RuntimeError, match="iterations"):
        fem.make_solver(K, bottom, method="amg", points=mesh.points, rtol=1e-14, maxiter=2).solve(load)
    with pytest.raises(InputError, match="points"):
        fem.make_solver(K, bottom, method="amg")
    with pytest.raises(InputError, match="method"):
        fem.make_solver(K, bottom, method="cholesky")
    for backend in ("superlu", "auto"):  # "auto" is PARDISO where MKL is installed
        with pytest.raises(RuntimeError, match="anchored|singular"):
            fem.make_solver(K, fem.node_dofs(np.array([0])), method="direct", direct_backend=backend).solve(load)


def test_check_anchored():
    left = box_mesh((2, 2, 2))
    right = box_mesh((2, 2, 2), origin=(5.0, 0.0, 0.0))
    mesh = TetMesh(np.vstack([left.points, right.points]), np.vstack([left.tets, right.tets + left.n_nodes]))
    on_base = np.isclose(mesh.points[:, 2], 0.0)
    fem.check_anchored(mesh, on_base)  # both components held
    with pytest.raises(InputError, match=r"27 nodes.*centroid LPS \(5\.5, 0\.5, 0\.5\)"):
        fem.check_anchored(mesh, np.flatnonzero(on_base & (mesh.points[:, 0] < 2.0)))
    with pytest.raises(InputError, match="no fixed nodes"):
        fem.check_anchored(mesh, np.zeros(mesh.n_nodes, dtype=bool))
    line = np.flatnonzero(on_base & np.isclose(mesh.points[:, 1], 0.0))  # collinear in each box
    with pytest.raises(InputError, match="collinear"):
        fem.check_anchored(mesh, line)


# ----------------------------------------------------------------------------- kinematics

def test_displacement_gradient_of_affine_field():
    mesh = transformed(box_mesh((3, 3, 2), (1.0, 2.0, 3.0), jitter=0.3), OBLIQUE, (3.0, 0.0, 0.0))
    rng = np.random.default_rng(11)
    grad = rng.normal(size=(3, 3))
    u = mesh.points @ grad.T + rng.normal(size=3)
    g = fem.element_gradient_operators(mesh)
    assert g.shape == (mesh.n_tets, 4, 3)
    assert np.abs(g.sum(axis=1)).max() < 1e-12  # partition of unity
    assert np.allclose(fem.displacement_gradient(mesh, u), grad, atol=1e-12)
    assert np.allclose(fem.displacement_gradient(mesh, u.ravel(), gradients=g), grad, atol=1e-12)


# ----------------------------------------------------------------------------- neo-Hookean

def test_neo_hookean_uniaxial_dead_load_matches_analytic_stretch():
    from scipy.optimize import fsolve

    E, nu, traction = 2.0, 0.35, 0.4  # nominal (first Piola) traction, about 17 % stretch
    mesh = box_mesh((2, 2, 3), (1.0, 1.0, 1.5), jitter=0.2)
    p = mesh.points
    top = facets_where(mesh, outward_facets(mesh), np.isclose(p[:, 2], 1.5))
    load = fem.normal_traction_operator(p, top) @ np.full(mesh.n_nodes, traction)
    u = fem.solve_neo_hookean(mesh, E, nu, roller_dofs(p), load, n_steps=2).reshape(-1, 3)
    lam, mu = fem.lame_parameters(E, nu)

    def piola(stretches):  # P_zz - traction, P_xx for the homogeneous state diag(l2, l2, l1)
        l1, l2 = stretches
        g = lam * np.log(l1 * l2**2) - mu
        return [mu * l1 + g / l1 - traction, mu * l2 + g / l2]

    l1, l2 = fsolve(piola, [1.1, 0.97], xtol=1e-14)
    assert l1 > 1.15
    assert np.abs(u[:, 2] - (l1 - 1) * p[:, 2]).max() < 1e-9
    assert np.abs(u[:, :2] - (l2 - 1) * p[:, :2]).max() < 1e-9
    # and the linear model, for comparison, is off by the nonlinearity (not exact)
    u_lin = fem.make_solver(fem.assemble_stiffness(mesh, E, nu), roller_dofs(p)).solve(load).reshape(-1, 3)
    assert np.abs(u_lin[:, 2] - (l1 - 1) * p[:, 2]).max() > 1e-3
    # the Cauchy stress of the solution is the true stress of the dead load: sigma = P F^T / J
    stress = fem.neo_hookean_stress(fem.displacement_gradient(mesh, u), E, nu)
    assert np.allclose(stress["stress_zz"], traction / l2**2, atol=1e-8)
    assert np.abs(stress["stress_xx"]).max() < 1e-8 and np.abs(stress["stress_xz"]).max() < 1e-8


def test_neo_hookean_with_plain_amg_reaches_the_direct_state(monkeypatch):
    """solve_neo_hookean with AMG-CG: every Newton step gets a plain-aggregation hierarchy of its
    own tangent, and the Newton iteration ends where the direct solves end."""
    mesh = box_mesh((8, 7, 9), (2.0, 2.0, 3.0), jitter=0.2, seed=3)
    p = mesh.points
    top = facets_where(mesh, outward_facets(mesh), np.isclose(p[:, 2], 3.0))
    load = fem.normal_traction_operator(p, top) @ np.full(mesh.n_nodes, 0.3)
    direct = fem.solve_neo_hookean(mesh, 2.0, 0.35, roller_dofs(p), load, n_steps=2, method="direct")
    kinds = []
    real_preconditioner = fem.amg_preconditioner
    monkeypatch.setattr(fem.solvers, "amg_preconditioner", lambda *a, **k: kinds.append(k["kind"]) or real_preconditioner(*a, **k))
    amg = fem.solve_neo_hookean(mesh, 2.0, 0.35, roller_dofs(p), load, n_steps=2, method="amg")
    assert len(kinds) >= 4 and set(kinds) == {"plain"}  # two load steps, at least two Newton steps each
    assert np.abs(amg - direct).max() < 1e-6 * np.abs(direct).max()
    assert np.abs(direct).max() > 0.4  # a large deformation: 17 % stretch of the 3 mm box


def test_neo_hookean_small_load_agrees_with_linear():
    mesh = shell_octant_mesh(2, 1.0, 2.0)
    p = mesh.points
    inner = facets_where(mesh, outward_facets(mesh), np.isclose(np.linalg.norm(p, axis=1), 1.0))
    B = fem.normal_traction_operator(p, inner)
    K = fem.assemble_stiffness(mesh, 1.0, 0.4)
    linear = fem.make_solver(K, roller_dofs(p))
    gaps = []
    for pressure in (1e-4, 1e-3):
        load = B @ np.full(mesh.n_nodes, -pressure)
        u_lin = linear.solve(load)
        u_nh = fem.solve_neo_hookean(mesh, 1.0, 0.4, roller_dofs(p), load, n_steps=1)
        gaps.append(np.linalg.norm(u_nh - u_lin) / np.linalg.norm(u_lin))
    assert gaps[0] < 1e-3
    assert 5 < gaps[1] / gaps[0] < 20  # the difference is second order: relative gap ~ load


def test_neo_hookean_prescribed_rotation_is_stress_free():
    # a large rigid rotation prescribed on the whole boundary: the interior follows exactly
    mesh = box_mesh((3, 3, 3), jitter=0.2)
    boundary = np.unique(outward_facets(mesh))
    R = rotation((1.0, 2.0, 2.0), 0.6)
    rigid = (mesh.points @ R.T - mesh.points).ravel()
    u = fem.solve_neo_hookean(mesh, 1.0, 0.3, fem.node_dofs(boundary), np.zeros_like(rigid), rigid, n_steps=3)
    assert np.abs(u - rigid).max() < 1e-9


def test_check_anchored_separates_bodies_that_touch_at_a_single_node():
    """Two tets sharing only one node are two bodies: fixing one of them is not enough."""
    from LungFERegLib.mesh import TetMesh, tet_components

    points = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1],
                       [-1, 0, 0], [0, -1, 0], [0, 0, -1]], dtype=float)
    tets = np.array([[0, 1, 2, 3], [0, 4, 6, 5]])
    mesh = TetMesh(points, tets)
    assert tet_components(tets)[0] == 2
    with pytest.raises(InputError, match="no fixed nodes|collinear"):
        fem.check_anchored(mesh, np.array([0, 1, 2, 3]))
    fem.check_anchored(mesh, np.arange(7))


def test_determinant_and_cofactor_match_numpy_and_survive_singular_matrices():
    rng = np.random.default_rng(7)
    F = np.eye(3) + 0.4 * rng.normal(size=(500, 3, 3))
    F[0] = [[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.5, -1.0, 2.0]]  # rank 2: no inverse
    det = fem.determinant(F)
    cof = fem.cofactor(F)
    assert np.allclose(det, np.linalg.det(F), rtol=1e-12, atol=1e-12)
    regular = np.abs(det) > 1e-3
    expected = det[regular, None, None] * np.swapaxes(np.linalg.inv(F[regular]), 1, 2)
    assert np.allclose(cof[regular], expected, rtol=1e-10, atol=1e-12)
    # F cof(F)^T = det(F) I for every F, singular ones included
    assert np.allclose(F @ np.swapaxes(cof, 1, 2), det[:, None, None] * np.eye(3), atol=1e-12)
    assert det[0] == pytest.approx(0.0, abs=1e-12) and np.abs(cof[0]).max() > 1.0
    # the closed-form inverse of the invertible ones: F F^-1 = I and numpy's LU inverse
    inv = fem.inverse(F[regular])
    assert np.allclose(F[regular] @ inv, np.eye(3), atol=1e-10)
    assert np.allclose(inv, np.linalg.inv(F[regular]), rtol=1e-10, atol=1e-10)


def test_inverted_elements_counts_tets_turned_inside_out():
    from LungFERegLib.fit import inverted_elements

    mesh = box_mesh((3, 3, 3), jitter=0.1)
    X = mesh.points
    assert inverted_elements(mesh, np.zeros_like(X)) == 0
    assert inverted_elements(mesh, -0.5 * X) == 0  # uniform compression keeps orientation
    mirrored = X * [-1.0, 1.0, 1.0] - X  # x -> -x turns every tet inside out
    assert inverted_elements(mesh, mirrored) == mesh.n_tets
    # push one node through the opposite face of its first tet
    tet = mesh.tets[0]
    u = np.zeros_like(X)
    centroid = X[tet[1:]].mean(axis=0)
    u[tet[0]] = 2.0 * (centroid - X[tet[0]])
    assert 1 <= inverted_elements(mesh, u) < mesh.n_tets


def gaussian_means(points: np.ndarray, centres: np.ndarray, radius: float) -> sp.csr_matrix:
    """Rows (3 per centre, interleaved dofs) of the Gaussian-weighted mean displacement of the
    nodes within 2 radius of each centre: the landmark term's factor, dense where rows overlap."""
    d = np.linalg.norm(points[None] - centres[:, None], axis=2)
    kernel = np.where(d < 2 * radius, np.exp(-0.5 * (d / radius) ** 2), 0.0)
    return sp.kron(sp.csr_matrix(kernel / kernel.sum(axis=1, keepdims=True)), sp.identity(3), format="csr")


@pytest.mark.parametrize("backend", ["superlu", "pardiso", "amg", "amg-rollers", "amg-formed"])
def test_low_rank_term_solves_the_system_with_it_formed(mid_problem, backend, monkeypatch):
    """A LowRank term V' W V beside K gives what the formed sum K + V' W V gives: several load
    columns with prescribed (non-zero) fixed dofs, through every backend (AMG keeping it beside
    or forming it), after a refactor too."""
    if backend == "pardiso" and not pardiso.available():
        pytest.skip("pypardiso (MKL) is not installed on this platform")
    formed = backend == "amg-formed"
    monkeypatch.setattr(fem.solvers, "AMG_FORMED_LOW_RANK", 1e9 if formed else 0.0)
    mesh, K, fixed_nodes, loads = mid_problem
    rng = np.random.default_rng(11)
    fixed = fem.node_dofs(fixed_nodes)
    if backend == "amg-rollers":  # nodes fixed in one direction only: AMG keeps the full size
        local_z = (mesh.points - (-20.0, 40.0, 100.0)) @ OBLIQUE[:, 2]
        fixed = np.concatenate([fixed, fem.node_dofs(np.isclose(local_z, local_z.max()), (0,))])
    centres = mesh.points[rng.choice(mesh.n_nodes, 6, replace=False)]
    factor = gaussian_means(mesh.points, centres, 0.12 * np.ptp(mesh.points, axis=0).max())
    low_rank = fem.LowRank(factor, rng.uniform(1e2, 1e4, factor.shape[0]))  # strong pulls, far beyond K's scale
    prescribed = np.zeros(K.shape[0])
    prescribed[fixed] = rng.uniform(-0.1, 0.1, len(fixed))
    kwargs = ({"method": "amg", "points": mesh.points, "rtol": 1e-10} if backend.startswith("amg")
              else {"method": "direct", "points": mesh.points, "direct_backend": backend})
    solver = fem.make_solver(K, fixed, low_rank=low_rank, **kwargs)
    assert solver.low_rank_formed == formed
    summed = K + low_rank.matrix()
    assert (summed != 0).sum() > 3 * (K != 0).sum()  # the term is dense where the means overlap
    for matrix in (summed, summed + sp.identity(K.shape[0]) * 0.05):
        expected = fem.make_solver(matrix, fixed, method="direct", direct_backend="superlu").solve(
            loads, prescribed=prescribed)
        got = solver.solve(loads, prescribed=prescribed)
        tolerance = 1e-7 if backend.startswith("amg") else 1e-10
        assert np.linalg.norm(got - expected) < tolerance * np.linalg.norm(expected)
        assert np.all(got[fixed] == prescribed[fixed][:, None])
        solver.refactor(matrix - low_rank.matrix() + sp.identity(K.shape[0]) * 0.05)  # the next test matrix
    with pytest.raises(InputError, match="low-rank"):
        fem.make_solver(K, fixed, low_rank=fem.LowRank(factor[:, :-3], low_rank.weights), **kwargs)
