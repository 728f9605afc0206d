"""MPC constraint forms: on each boundary the method's own probability is eps, the valid
methods keep the exact probability <= eps on and beyond it, CasADi expressions, bad input."""

from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from scipy import special

from safety_filter.constraints import (
    CONSTRAINT_METHODS,
    ConstraintCoefficients,
    casadi_constraint,
    constraint_coefficients,
    ncx2_noncentrality,
)
from safety_filter.probability import VALID_UPPER_BOUND, collision_probability

VALID = [m for m in CONSTRAINT_METHODS if VALID_UPPER_BOUND[m]]


def random_setup(seed, n, dim):
    """Rotated anisotropic robot/obstacle covariances (ratio up to 10), radii, references."""
    rng = np.random.default_rng(seed)
    rotation = np.linalg.qr(rng.normal(size=(n, dim, dim)))[0]
    eig = (10 ** rng.uniform(-1.5, -0.5, size=(n, 1))) ** 2 / 10 ** rng.uniform(0, 1, (n, dim))
    cov = np.einsum("bij,bj,bkj->bik", rotation, eig, rotation)
    share = rng.uniform(0, 1, size=(n, 1, 1))
    radius = rng.uniform(0.1, 0.3, size=n)
    direction = rng.normal(size=(n, dim))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    d_ref = direction * rng.uniform(0.3, 1.5, size=(n, 1))
    return d_ref, (1 - share) * cov, share * cov, radius


def prob(method, d, cov_robot, cov_obstacle, radius):
    return collision_probability(d, cov_robot, np.zeros(d.shape[-1]), cov_obstacle,
                                 0.5 * radius, 0.5 * radius, method)


def coefficients(method, d_ref, cov_robot, cov_obstacle, radius, eps):
    return constraint_coefficients(method, d_ref, cov_robot, cov_obstacle, 0.5 * radius,
                                   0.5 * radius, eps)


def on_ray_where(method, direction, setup, eps):
    """Per pair, the point t * direction where the method's probability crosses eps
    (bisection on t in [0, 5]; ~0 far out), and whether it is above eps at t = 0."""
    lo, hi = np.zeros(len(direction)), np.full(len(direction), 5.0)
    crossed = prob(method, 0 * direction, *setup) > eps
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        above = prob(method, mid[:, None] * direction, *setup) > eps
        lo, hi = np.where(above, mid, lo), np.where(above, hi, mid)
    return hi[:, None] * direction, crossed


def subset(coef, mask):
    return ConstraintCoefficients(coef.quadratic[mask], coef.linear[mask], coef.offset[mask])


def quadratic_boundary(coef, direction):
    """Points on ``d^T Q d = offset`` along ``direction`` (offset 1 for the quadratic forms)."""
    scale = np.einsum("bi,bij,bj->b", direction, coef.quadratic, direction)
    return direction / np.sqrt(scale)[:, None]


def plane_points(coef, rng, spread=0.5):
    """Points on ``linear^T d = offset`` (unit ``linear``), scattered along the plane."""
    normal = coef.linear
    tangent = rng.normal(size=normal.shape)
    tangent -= np.einsum("bi,bi->b", tangent, normal)[:, None] * normal
    return coef.offset[:, None] * normal + spread * tangent


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("eps", [0.01, 0.1, 0.4])
def test_ncx2_and_thomas_boundaries_have_probability_eps(dim, eps):
    d_ref, cov_robot, cov_obstacle, radius = random_setup(dim, 300, dim)
    rng = np.random.default_rng(1)
    direction = rng.normal(size=d_ref.shape)
    for method in ("ncx2_bound", "thomas2021"):
        coef = coefficients(method, d_ref, cov_robot, cov_obstacle, radius, eps)
        needed = coef.offset == 1  # the others always hold (kappa <= 0)
        assert needed.sum() > 100
        coef = subset(coef, needed)
        points = quadratic_boundary(coef, direction[needed])
        setup = (cov_robot[needed], cov_obstacle[needed], radius[needed])
        np.testing.assert_allclose(prob(method, points, *setup), eps, atol=1e-9, rtol=0)
        np.testing.assert_allclose(coef.values(points), 0, atol=1e-12)
        exact = prob("exact", points, *setup)
        if method == "ncx2_bound":
            assert np.all(exact <= eps + 1e-8)
        else:  # the paper's constraint admits points with exact probability above eps
            assert np.mean(exact > eps + 1e-3) > 0.5


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("eps", [0.01, 0.1, 0.4])
def test_zhu_boundary_has_probability_eps(dim, eps):
    setup_all = random_setup(10 + dim, 300, dim)
    d_ref, setup = setup_all[0], setup_all[1:]
    coef = coefficients("zhu2019", *setup_all, eps)
    np.testing.assert_allclose(coef.linear, d_ref / np.linalg.norm(d_ref, axis=1, keepdims=True))
    boundary = coef.offset[:, None] * coef.linear  # on the ray of d_ref
    np.testing.assert_allclose(prob("zhu2019", boundary, *setup), eps, atol=1e-9, rtol=0)
    assert np.all(prob("exact", boundary, *setup) <= eps + 1e-8)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("method", ["halfspace_bound", "pcc_bound"])
@pytest.mark.parametrize("eps", [0.01, 0.1, 0.4])
def test_tight_at_a_reference_on_the_boundary(dim, method, eps):
    """With d_ref on the method's boundary, g(d_ref) = 0; along the whole constraint boundary
    the method's probability and the exact one stay <= eps."""
    d_ref, cov_robot, cov_obstacle, radius = random_setup(20 + dim, 200, dim)
    d_ref, crossed = on_ray_where(method, d_ref / np.linalg.norm(d_ref, axis=1, keepdims=True),
                                  (cov_robot, cov_obstacle, radius), eps)
    # (where the probability is below eps even at d = 0 the constraint always holds)
    assert crossed.mean() > 0.8
    d_ref, cov_robot, cov_obstacle, radius = (a[crossed] for a in (d_ref, cov_robot,
                                                                     cov_obstacle, radius))
    setup = (cov_robot, cov_obstacle, radius)
    np.testing.assert_allclose(prob(method, d_ref, *setup), eps, atol=1e-9)
    coef = coefficients(method, d_ref, *setup, eps)
    np.testing.assert_allclose(coef.values(d_ref), 0.0, atol=1e-7)
    rng = np.random.default_rng(2)
    linear = np.linalg.norm(coef.linear, axis=1) > 0
    points = d_ref.copy()
    points[linear] = plane_points(subset(coef, linear), rng)
    directions = rng.normal(size=d_ref.shape)[~linear]
    points[~linear] = quadratic_boundary(subset(coef, ~linear), directions)
    np.testing.assert_allclose(coef.values(points), 0.0, atol=1e-9)
    assert np.all(prob(method, points, *setup) <= eps + 1e-9)
    assert np.all(prob("exact", points, *setup) <= eps + 1e-8)
    if method == "pcc_bound":
        assert 0 < linear.sum() < len(linear)  # both forms occur


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("method", VALID)
def test_valid_methods_keep_exact_below_eps_in_the_feasible_region(dim, method):
    eps = 0.1
    d_ref, cov_robot, cov_obstacle, radius = random_setup(30 + dim, 150, dim)
    coef = coefficients(method, d_ref, cov_robot, cov_obstacle, radius, eps)
    rng = np.random.default_rng(3)
    samples = d_ref[None] + rng.normal(size=(20,) + d_ref.shape) * 0.5
    g = coef.values(samples)
    feasible = g >= 0
    assert feasible.mean() > 0.2
    exact = collision_probability(samples, cov_robot, np.zeros(dim), cov_obstacle, 0.5 * radius,
                                  0.5 * radius)
    assert np.all(exact[feasible] <= eps + 1e-8)


def test_paper_constraint_is_inside_the_combined_radius():
    # NOTES.md: eps = 0.1, S = 0.04 I, r = 0.4: ||mu|| down to 0.3893 m, true P 0.4157
    coef = constraint_coefficients("thomas2021", [0.5, 0.0], np.eye(2) * 0.04, None, 0.2, 0.2,
                                   0.1)
    boundary = 1 / np.sqrt(coef.quadratic[0, 0])
    assert round(boundary, 4) == 0.3893
    exact = collision_probability([boundary, 0], np.eye(2) * 0.04, [0, 0], None, 0.2, 0.2)
    assert round(exact, 4) == 0.4157
    ncx2 = constraint_coefficients("ncx2_bound", [0.5, 0.0], np.eye(2) * 0.04, None, 0.2, 0.2, 0.1)
    assert round(1 / np.sqrt(ncx2.quadratic[0, 0]), 3) == 0.615


def test_bounding_volume_boundary_switches_its_indicator():
    d_ref, cov_robot, cov_obstacle, radius = random_setup(40, 100, 3)
    coef = coefficients("bounding_volume", d_ref, cov_robot, cov_obstacle, radius, 0.1)
    boundary = quadratic_boundary(coef, d_ref)
    setup = (cov_robot, cov_obstacle, radius)
    assert np.all(prob("bounding_volume", 0.999 * boundary, *setup) == 1)
    assert np.all(prob("bounding_volume", 1.001 * boundary, *setup) == 0)
    # isotropic, deterministic obstacle: the ball of radius r + 3 sigma
    iso = constraint_coefficients("bounding_volume", [1, 0], np.eye(2) * 0.04, None, 0.2, 0.2,
                                  0.1)
    np.testing.assert_allclose(iso.quadratic, np.eye(2) / 1.0**2)


def test_degenerate_cases_have_constant_constraints():
    # the central chi-square already meets eps: the ncx2 constraint always holds
    always = constraint_coefficients("ncx2_bound", [0.1, 0], np.eye(2) * 0.04, None, 0.01, 0.01,
                                     0.4)
    assert always.values([0.0, 0.0]) == 1.0
    # singular S: the ncx2 bound is 1 everywhere, its constraint can never hold ...
    singular = np.diag([0.04, 0.0])
    never = constraint_coefficients("ncx2_bound", [0.5, 0], singular, None, 0.2, 0.2, 0.1)
    assert never.values([5.0, 5.0]) == -1.0
    # ... while pcc_bound falls back on the half-space, which is valid and feasible
    pcc = constraint_coefficients("pcc_bound", [0.5, 0], singular, None, 0.2, 0.2, 0.1)
    assert pcc.values([5.0, 0.0]) > 0
    assert collision_probability([pcc.offset, 0], singular, [0, 0], None, 0.2, 0.2) <= 0.1
    # thomas with a small radius: kappa <= 0, always holds
    assert constraint_coefficients("thomas2021", [0.1, 0], np.eye(2), None, 0.01, 0.01,
                                   0.1).values([0, 0]) == 1.0


@pytest.mark.parametrize("method", CONSTRAINT_METHODS)
def test_shapes_scaling_and_convexity(method):
    d_ref, cov_robot, cov_obstacle, radius = random_setup(50, 24, 2)
    coef = constraint_coefficients(method, d_ref.reshape(4, 6, 2), cov_robot.reshape(4, 6, 2, 2),
                                   cov_obstacle.reshape(4, 6, 2, 2), 0.5 * radius.reshape(4, 6),
                                   0.1, np.full(6, 0.1))
    assert isinstance(coef, ConstraintCoefficients)
    assert coef.quadratic.shape == (4, 6, 2, 2) and coef.linear.shape == (4, 6, 2)
    assert coef.offset.shape == (4, 6)
    assert np.all(np.linalg.eigvalsh(coef.quadratic) >= -1e-12)  # g convex in d
    quadratic = np.abs(coef.quadratic).sum(axis=(-2, -1)) > 0
    linear = np.linalg.norm(coef.linear, axis=-1)
    np.testing.assert_allclose(coef.offset[quadratic], 1.0)
    np.testing.assert_allclose(linear[linear > 0], 1.0)
    single = constraint_coefficients(method, d_ref[0], cov_robot[0], cov_obstacle[0],
                                     0.5 * radius[0], 0.1, 0.1)
    assert single.quadratic.shape == (2, 2) and single.offset.shape == ()
    np.testing.assert_allclose(single.quadratic, coef.quadratic[0, 0], atol=1e-14)


@pytest.mark.parametrize("symbol", [ca.SX, ca.MX])
@pytest.mark.parametrize("method", ["pcc_bound", "halfspace_bound", "ncx2_bound"])
def test_casadi_expression_matches_numpy(symbol, method):
    coef = constraint_coefficients(method, [0.5, 0.2, 0.1], np.diag([0.04, 0.02, 0.01]), None,
                                   0.2, 0.2, 0.1)
    d = symbol.sym("d", 3)
    point = np.array([0.3, -0.4, 0.2])
    numeric = ca.Function("g", [d], [casadi_constraint(d, coef.quadratic, coef.linear,
                                                       coef.offset)])
    assert float(numeric(point)) == pytest.approx(float(coef.values(point)), abs=1e-12)
    # CasADi coefficients (MPC parameters) work too, and nothing becomes a numpy object array
    q, c, b = symbol.sym("q", 3, 3), symbol.sym("c", 3), symbol.sym("b")
    expression = casadi_constraint(d, q, c, b)
    assert isinstance(expression, symbol) and expression.shape == (1, 1)
    parametric = ca.Function("g", [d, q, c, b], [expression])
    value = parametric(point, coef.quadratic, coef.linear, coef.offset)
    assert float(value) == pytest.approx(float(coef.values(point)), abs=1e-12)


@pytest.mark.parametrize("epsilon, message", [
    (0.0, r"epsilon must be in \(0, 1\), got 0.0"),
    (1.0, r"epsilon must be in \(0, 1\), got 1.0"),
    (np.nan, r"epsilon is not finite"),
    ([0.1, 0.2, 1.5], r"epsilon\[2\] must be in \(0, 1\), got 1.5"),
])
def test_bad_epsilon(epsilon, message):
    with pytest.raises(ValueError, match=message):
        constraint_coefficients("pcc_bound", np.ones((3, 2)), np.eye(2), None, 0.2, 0.2, epsilon)


def test_bad_method_and_inputs():
    with pytest.raises(ValueError, match="unknown method 'exact'; valid names: " + ", ".join(
            CONSTRAINT_METHODS)):
        constraint_coefficients("exact", [1, 0], np.eye(2), None, 0.2, 0.2, 0.1)
    with pytest.raises(ValueError, match=r"cov_robot is not positive semi-definite"):
        constraint_coefficients("pcc_bound", [1, 0], -np.eye(2), None, 0.2, 0.2, 0.1)
    with pytest.raises(ValueError, match=r"radius_obstacle is negative"):
        constraint_coefficients("pcc_bound", [1, 0], np.eye(2), None, 0.2, -0.2, 0.1)
    with pytest.raises(ValueError, match=r"d_ref\[1\] is not finite"):
        constraint_coefficients("pcc_bound", [1, np.inf], np.eye(2), None, 0.2, 0.2, 0.1)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("eps", [1e-4, 0.01, 0.1, 0.4, 0.9])
def test_ncx2_noncentrality_solves_the_cdf_equation(dim, eps):
    """The cached table (and the large-ball expansion beyond 1e7) solve F_ncx2 = eps."""
    threshold = np.exp(np.random.default_rng(0).uniform(-3, np.log(1e8), 300))
    kappa = ncx2_noncentrality(threshold, dim, np.full(300, eps))
    needed = special.chndtr(threshold, dim, 0.0) > eps
    np.testing.assert_array_equal(kappa == 0, ~needed)
    error = special.chndtr(threshold[needed], dim, kappa[needed]) - eps
    table = threshold[needed] <= 1e7
    assert np.abs(error[table]).max() < 1e-9
    assert np.abs(error[~table]).max() < 2e-8
    if eps < 0.5:
        assert np.all(error[~table] <= 0)  # the expansion errs on the safe side
    # a few distinct values: each pair reads its value's table, the numbers of a uniform eps
    moderate = threshold[threshold < 1e4][:30]
    per_pair = np.full(len(moderate) + 1, eps)
    per_pair[0] = 0.5 * eps
    mixed = ncx2_noncentrality(np.concatenate([[10.0], moderate]), dim, per_pair)
    np.testing.assert_array_equal(mixed[1:], ncx2_noncentrality(moderate, dim, eps))
    # many distinct values take scipy's chndtrinc per pair: it solves the equation too
    spread = eps * (1.0 + 1e-3 * np.arange(len(moderate)))
    kappa = ncx2_noncentrality(moderate, dim, spread)
    needed = special.chndtr(moderate, dim, 0.0) > spread
    np.testing.assert_array_equal(kappa == 0, ~needed)
    error = special.chndtr(moderate[needed], dim, kappa[needed]) - spread[needed]
    assert np.abs(error).max() < 1e-9


@pytest.mark.parametrize("method", ["pcc_bound", "ncx2_bound", "halfspace_bound"])
def test_a_few_per_pair_probabilities_give_each_value_its_own_numbers(method):
    """The filter's per-pair probabilities (a few values of the budget's grid) in one call
    give every pair the numbers of a call with its value alone (one ncx2 table per value)."""
    from safety_filter.testing import filter_like_inputs

    *args, _ = filter_like_inputs(10, 6, 2, seed=4)
    eps = np.broadcast_to(np.array([0.01, 0.002, 0.01, 0.05, 0.002, 0.01]), (10, 6))
    together = constraint_coefficients(method, *args, eps)
    for value in np.unique(eps):
        alone = constraint_coefficients(method, *args, value)
        rows = eps == value
        for name in ("quadratic", "linear", "offset"):
            np.testing.assert_array_equal(getattr(together, name)[rows],
                                          getattr(alone, name)[rows])


def equivalence_cases(seed, n, dim):
    """Seeded inputs over the regimes of the filter and the edge cases: near and far pairs,
    anisotropic (ratio up to 100), isotropic and exactly diagonal, singular and zero
    covariances, coincident means, tiny radii (the ncx2 constraint always holds)."""
    d_ref, cov_robot, cov_obstacle, radius = random_setup(seed, n, dim)
    rng = np.random.default_rng(seed + 100)
    d_ref *= np.exp(rng.uniform(np.log(0.3), np.log(30.0), size=(n, 1)))  # near to far
    tenth = n // 10
    cov_robot[:tenth] = np.eye(dim) * rng.uniform(0.001, 0.05, size=(tenth, 1, 1))  # isotropic
    cov_obstacle[:tenth] = 0.0
    singular = np.diag([0.04] + [0.0] * (dim - 1))
    cov_robot[tenth:2 * tenth], cov_obstacle[tenth:2 * tenth] = singular, 0.0
    cov_robot[2 * tenth:3 * tenth] = np.diag(rng.uniform(0.001, 0.1, size=dim))  # diagonal
    d_ref[3 * tenth:3 * tenth + 5] = 0.0  # coincident means
    radius[4 * tenth:4 * tenth + 5] = 1e-3
    sym = (cov_robot + np.swapaxes(cov_robot, -1, -2)) / 2
    return d_ref, sym, cov_obstacle, radius


REFERENCE = Path(__file__).parent / "data" / "constraint_reference.npz"


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("method", CONSTRAINT_METHODS)
@pytest.mark.parametrize("eps", [1e-4, 0.1, 0.9, "per-pair"])
def test_coefficients_equal_the_recorded_reference(dim, method, eps):
    """The coefficients equal those of the implementation before the closed-form speed-up
    (every tenth pair recorded in tests/data/constraint_reference.npz, at commit 51f0f2a)."""
    from safety_filter.testing import filter_like_inputs

    reference = np.load(REFERENCE)
    d_ref, cov_robot, cov_obstacle, radius = equivalence_cases(60 + dim, 400, dim)
    label = eps
    if eps == "per-pair":
        eps = np.random.default_rng(dim).uniform(0.01, 0.3, size=len(radius))
    cases = [(d_ref, cov_robot, cov_obstacle, 0.5 * radius, 0.5 * radius, eps),
             (d_ref, cov_robot, None, 0.2, 0.5 * radius, eps),  # deterministic obstacle
             (d_ref + 1e-9 * cov_robot[..., 0], cov_robot * (1 + 1e-12), cov_obstacle,
              0.5 * radius, 0.5 * radius, eps)]
    if not isinstance(eps, np.ndarray):
        shape = {2: (10, 15), 3: (20, 9)}[dim]
        cases.append(filter_like_inputs(*shape, dim, seed=dim)[:-1] + (eps,))
    for i, args in enumerate(cases):
        new = constraint_coefficients(method, *args)
        for name in ("quadratic", "linear", "offset"):
            a = getattr(new, name)
            a = a.reshape((-1,) + a.shape[2:]) if i == 3 else a
            b = reference[f"{dim}/{method}/{label}/{i}/{name}"]
            np.testing.assert_allclose(a[::10], b, rtol=1e-10, atol=1e-10 * np.abs(b).max())


@pytest.mark.parametrize("dim", [2, 3])
def test_covariance_fast_accept_matches_the_check(dim):
    """Exactly symmetric positive definite input is accepted as is; slightly asymmetric,
    singular and zero covariances take validation's path with the same result."""
    from safety_filter.constraints import checked_covariance, plainly_valid_covariance
    from safety_filter.validation import check_covariance

    _, cov, _, _ = random_setup(70 + dim, 50, dim)
    cov = (cov + np.swapaxes(cov, -1, -2)) / 2
    asymmetric = cov.copy()
    asymmetric[:, 0, 1] *= 1 + 1e-12
    for value in (cov, asymmetric, np.zeros((4, dim, dim)), np.diag([0.04] + [0.0] * (dim - 1)),
                  cov.tolist()):
        np.testing.assert_array_equal(checked_covariance("c", value, dim),
                                      check_covariance("c", value, dim))
    assert plainly_valid_covariance(cov, dim)
    assert not any(plainly_valid_covariance(value, dim) for value in (
        asymmetric, np.zeros((4, dim, dim)), np.diag([0.04] + [0.0] * (dim - 1)), cov.tolist(),
        cov.astype(np.float32), cov[:0]))
    bad = cov.copy()
    bad[3] *= -1
    assert not plainly_valid_covariance(bad, dim)
    with pytest.raises(ValueError, match=r"c\[3\] is not positive semi-definite"):
        checked_covariance("c", bad, dim)


def test_constraints_bench_reports_every_shape():
    from benchmarks.constraints_bench import SHAPES, bench_result

    result = bench_result(repeats=2, methods=["pcc_bound"])
    assert len(result["rows"]) == sum(len(shapes) for shapes in SHAPES.values())
    for row in result["rows"]:
        assert row["method"] == "pcc_bound" and row["pairs"] == row["horizon"] * row["neighbours"]
        assert row["median_ms"] > 0 and row["ratio_median"] > 0


@pytest.mark.parametrize("dim", [2, 3])
def test_lazy_kappa_table_gives_the_numbers_of_the_whole_table(dim):
    """The table fills the intervals a query needs; filled piecewise, in any order, its
    numbers are those of the table filled at once."""
    from safety_filter.constraints import _KappaTable

    eps = 0.0371
    whole, piecewise = _KappaTable(dim, eps), _KappaTable(dim, eps)
    every = np.concatenate([np.arange(0, 40), np.arange(300, 330), [whole.intervals - 1]])
    reference = whole.coefficients(every)
    rng = np.random.default_rng(dim)
    for part in np.array_split(rng.permutation(len(every)), 7):
        np.testing.assert_array_equal(piecewise.coefficients(every[part]), reference[part])
    np.testing.assert_array_equal(piecewise.coefficients(every), reference)
