"""The fit steps' common shape: the step table, the fit problem, the shared data terms, and the
deprecated module names that still resolve."""

from __future__ import annotations

import importlib
import sys
import warnings
from dataclasses import replace

import numpy as np
import pytest
import scipy.sparse as sp

from LungFERegLib import fem, fit, pipeline, regions
from LungFERegLib.fit.image import _Regularisers
from LungFERegLib.mesh import boundary_facets
from LungFERegLib.resample import locate_points
from test_regions_fitting import ellipsoid_mesh, problem_for


@pytest.fixture(scope="module")
def inflated():
    """The ellipsoid lung, its regions and the problem of reaching its 10 %-inflated boundary."""
    mesh = ellipsoid_mesh()
    facets, _ = boundary_facets(mesh.tets)
    labelled = regions.label_boundary(mesh, facets, 3.0)
    nodes = np.unique(facets)
    target = fit.target_surface(1.1 * mesh.points[nodes], np.searchsorted(nodes, facets), max_edge_mm=1.5)
    return problem_for(mesh, labelled, target)


def landmark_term(problem, points, motion, weight):
    """``point_targets`` for points (l, 3) LPS mm inside the mesh moving by motion (l, 3) mm."""
    tets, barycentric = locate_points(problem.mesh, points)
    assert np.all(tets >= 0)
    return fit.point_targets("landmarks", problem.mesh.tets, problem.n_nodes, tets, barycentric, motion,
                             np.full(len(points), weight))


def test_every_fine_method_is_a_step_of_the_table():
    assert set(pipeline.FINE_METHODS) - {"auto"} <= set(fit.FIT_STEPS)
    for name, step in fit.FIT_STEPS.items():
        assert step.options().__class__ is step.options  # every step has default options
    with pytest.raises(ValueError, match="unknown fit step 'splines'"):
        fit.run_step("splines", None, None)
    with pytest.raises(ValueError, match="takes SpringsOptions, not ImageOptions"):
        fit.run_step("springs", None, None, fit.ImageOptions())


def test_linear_residuals_energy_gradient_hessian_and_rows_agree(inflated):
    """Against central differences of the energy, the exact Hessian of a quadratic, and the load
    fits' rows, whose squared sum is 2 scale times the energy."""
    rng = np.random.default_rng(3)
    points = inflated.mesh.points[inflated.mesh.tets[rng.choice(inflated.mesh.n_tets, 6)]].mean(axis=1)
    term = landmark_term(inflated, points, rng.normal(size=(6, 3)), 2.5)
    u = rng.normal(size=(inflated.n_nodes, 3))
    direction = rng.normal(size=u.shape)
    h = 1e-4
    numeric = (term.energy(u + h * direction) - term.energy(u - h * direction)) / (2 * h)
    assert term.gradient(u) @ direction.ravel() == pytest.approx(numeric, rel=1e-8)
    change = term.gradient(u + direction) - term.gradient(u)
    np.testing.assert_allclose(term.hessian().matrix() @ direction.ravel(), change, atol=1e-10 * np.abs(change).max())
    # the interpolated displacement is sum_a N_a u_a: a constant field moves every point by itself
    shift = np.array([1.0, -2.0, 0.5])
    np.testing.assert_allclose(term.residuals(np.broadcast_to(shift, u.shape)).reshape(-1, 3),
                               shift - term.values.reshape(-1, 3), atol=1e-12)
    units = rng.normal(size=(inflated.n_nodes, 3, 4))
    a = rng.normal(size=4)
    jacobian, residual = term.rows(u, units, a, scale=0.3)
    assert residual @ residual == pytest.approx(2 * 0.3 * term.energy(u + units @ a))
    b = a + 0.1 * rng.normal(size=4)
    np.testing.assert_allclose(term.rows(u, units, b, 0.3)[1], residual + jacobian @ (b - a), atol=1e-10)


@pytest.mark.parametrize("step", ["coarse", "pressure-field", "springs", "hyperelastic", "displacement"])
def test_every_step_takes_the_problems_further_terms(inflated, step):
    """Points deep in the lung asked to move 3 mm further along x than the plain fit moves them:
    with the term the step brings them closer to that, and without a term it is the same step."""
    coarse = fit.run_step("coarse", inflated, None)
    previous = None if step == "coarse" else coarse
    options = {"hyperelastic": fit.HyperelasticOptions(iterations=8), "pressure-field": None}.get(step)
    plain = fit.run_step(step, inflated, previous, options)
    mesh = inflated.mesh
    inner = np.linalg.norm(mesh.points / [20.0, 15.0, 25.0], axis=1) < 0.5
    chosen = np.flatnonzero(inner)[::max(1, inner.sum() // 8)][:8]
    points = mesh.points[chosen] + 0.01
    tets, barycentric = locate_points(mesh, points)
    moved = np.einsum("la,lai->li", barycentric, plain.displacement[mesh.tets[tets]])
    wanted = moved + [3.0, 0.0, 0.0]
    term = landmark_term(inflated, points, wanted, 200.0)
    pulled = fit.run_step(step, replace(inflated, terms=(term,)), previous, options)
    reached = np.einsum("la,lai->li", barycentric, pulled.displacement[mesh.tets[tets]])
    before, after = np.linalg.norm(moved - wanted, axis=1).mean(), np.linalg.norm(reached - wanted, axis=1).mean()
    assert after < 0.7 * before, (before, after)


def test_image_regularisers_gradient_and_matrix_agree_with_their_objective(inflated):
    """The image step's objective besides the image term (elastic departure, gradient jumps,
    surface springs, further terms): rhs is minus its gradient and matrix plus low_rank its Hessian."""
    rng = np.random.default_rng(5)
    mesh = inflated.mesh
    points = mesh.points[mesh.tets[rng.choice(mesh.n_tets, 5)]].mean(axis=1)
    term = landmark_term(inflated, points, rng.normal(size=(5, 3)), 3.0)
    n = 3 * mesh.n_nodes
    springs = (sp.identity(n, format="csr") * 0.2, rng.normal(size=n))
    regularisers = _Regularisers(inflated.stiffness, rng.normal(size=n), 0.4, 0.1 * fem.gradient_jump_matrix(mesh),
                                 0.7, (term,), 0.05)
    u = rng.normal(size=(mesh.n_nodes, 3))
    direction = rng.normal(size=u.shape)
    h = 1e-5
    numeric = (regularisers.objective(0.0, u + h * direction, springs)
               - regularisers.objective(0.0, u - h * direction, springs)) / (2 * h)
    gradient = -regularisers.rhs(np.zeros(n), u, springs)
    assert gradient @ direction.ravel() == pytest.approx(numeric, rel=1e-6)
    change = -regularisers.rhs(np.zeros(n), u + direction, springs) - gradient
    matrix = regularisers.matrix(sp.csr_matrix((n, n)), springs)
    np.testing.assert_allclose(matrix @ direction.ravel() + regularisers.low_rank.times(direction.ravel()), change,
                               atol=1e-9 * np.abs(change).max())


def test_the_coarse_fit_from_the_rest_state_is_the_coarse_fit_and_carries_its_load(inflated):
    plain = fit.fit_coarse(inflated)
    rest = fit.fit_coarse(inflated, fit.rest_state(inflated))
    np.testing.assert_array_equal(plain.displacement, rest.displacement)
    patterns = fit.region_load_patterns(inflated.mesh, inflated.regions)
    np.testing.assert_allclose(plain.load, sum(plain.magnitudes[p.name] * p.load for p in patterns))
    # the load is what the state balances: K u = f on the free dofs
    free = np.setdiff1d(np.arange(3 * inflated.n_nodes), fem.node_dofs(inflated.regions.fixed_nodes))
    residual = inflated.stiffness @ plain.displacement.ravel() - plain.load
    assert np.abs(residual[free]).max() < 1e-8 * np.abs(plain.load).max()


@pytest.mark.parametrize("old, new, name", [("mechanics", "fem", "make_solver"), ("mechanics", "fem.neo_hookean",
                                                                                   "_projected_blocks"),
                                            ("fitting", "fit", "fine_springs"), ("fitting", "fit.terms",
                                                                                "surface_plane_rms"),
                                            ("image_fit", "fit.image_mismatch", "sample_with_gradient"),
                                            ("image_fit", "fit.image", "trilinear_basis")])
def test_moved_names_resolve_through_their_old_modules_with_a_warning(old, new, name):
    sys.modules.pop(f"LungFERegLib.{old}", None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        module = importlib.import_module(f"LungFERegLib.{old}")
    assert any(issubclass(w.category, DeprecationWarning) and f"LungFERegLib.{old} moved" in str(w.message)
               for w in caught)
    assert getattr(module, name) is getattr(importlib.import_module(f"LungFERegLib.{new}"), name)
    with pytest.raises(AttributeError, match=f"LungFERegLib.{old}' has no attribute 'nothing_here'"):
        module.nothing_here


@pytest.mark.parametrize("old", ["pardiso", "ordering"])
def test_moved_modules_are_the_new_modules(old):
    sys.modules.pop(f"LungFERegLib.{old}", None)
    with pytest.warns(DeprecationWarning, match=f"LungFERegLib.{old} moved to LungFERegLib.fem.{old}"):
        module = importlib.import_module(f"LungFERegLib.{old}")
    assert module is importlib.import_module(f"LungFERegLib.fem.{old}")


def test_build_problem_is_the_problem_the_steps_read(inflated):
    """``build_problem`` (the README's example) assembles K, factors it with the fixed nodes held
    and collects the free surface: the same fit as the hand-made problem of the tests."""
    built = fit.build_problem(inflated.mesh, inflated.regions, inflated.target, 1.0, 0.3, 3.0,
                              lung_height_mm=inflated.lung_height_mm)
    assert abs(built.stiffness - inflated.stiffness).max() == 0.0
    np.testing.assert_array_equal(built.surface.nodes, inflated.surface.nodes)
    coarse = fit.run_step("coarse", built, None)
    np.testing.assert_allclose(coarse.displacement, fit.run_step("coarse", inflated, None).displacement, atol=1e-9)
    fine = fit.run_step("springs", built, coarse)
    assert fine.rms_residual_mm < coarse.rms_residual_mm and fine.load is coarse.load
