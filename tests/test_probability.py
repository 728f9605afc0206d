"""Collision-probability methods: Table 1, exact vs closed forms / Imhof / Monte Carlo, valid
bounds >= exact, degenerate inputs and bad-input errors."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate, stats

from safety_filter import probability as probability_module
from safety_filter.probability import (
    METHODS,
    VALID_UPPER_BOUND,
    collision_probability,
    method_doc,
)

TABLE1 = dict(mu_robot=[0.38, 0.0], cov_robot=np.diag([0.04, 0.04]), mu_obstacle=[0.0, 0.0],
              cov_obstacle=np.zeros((2, 2)), radius_robot=0.2, radius_obstacle=0.2)
BOUNDS = [name for name, valid in VALID_UPPER_BOUND.items() if valid and name != "exact"]


def random_cases(rng, n, dim, max_log_ratio=2.0, near_boundary=True):
    """Random rotated anisotropic relative Gaussians, radii and means (many near the boundary)."""
    rotations = np.linalg.qr(rng.normal(size=(n, dim, dim)))[0]
    scale = 10 ** rng.uniform(-2, 0, size=(n, 1))
    eig = scale**2 / 10 ** rng.uniform(0, max_log_ratio, size=(n, dim))
    cov = np.einsum("bij,bj,bkj->bik", rotations, eig, rotations)
    cov = 0.5 * (cov + cov.transpose(0, 2, 1))
    radius = rng.uniform(0.05, 1.0, size=n)
    direction = rng.normal(size=(n, dim))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    distance = rng.uniform(0, 2, size=n) * radius
    if near_boundary:
        distance = radius + rng.normal(size=n) * np.sqrt(eig.max(1)) * 2
    return np.abs(distance)[:, None] * direction, cov, radius


def probability(mean, cov, radius, method="exact", **options):
    return collision_probability(mean, cov, np.zeros(mean.shape[-1]), None, radius, 0.0, method,
                                 **options)


def quadrature_reference(mean, cov, radius):
    """Independent reference: nested adaptive Gauss-Kronrod (scipy ``quad``) of the density of
    ``w`` in the eigenbasis of ``S``, conditioning on the axes in order of decreasing variance
    (the opposite of ``exact``), the last axis by its normal CDF."""
    eig, vectors = np.linalg.eigh(cov)
    m, std = (vectors.T @ mean)[::-1], np.sqrt(eig)[::-1]

    def ball(half, axis):
        if axis == len(m) - 1:
            return (stats.norm.cdf((half - m[axis]) / std[axis])
                    - stats.norm.cdf((-half - m[axis]) / std[axis]))
        lo = max(-half, m[axis] - 9 * std[axis])
        hi = min(half, m[axis] + 9 * std[axis])
        if lo >= hi:
            return 0.0

        def integrand(w):
            return stats.norm.pdf(w, m[axis], std[axis]) * ball(
                np.sqrt(max(half**2 - w**2, 0.0)), axis + 1)

        points = [m[axis]] if lo < m[axis] < hi else None
        return integrate.quad(integrand, lo, hi, points=points, epsabs=1e-10, epsrel=1e-10)[0]

    return ball(radius, 0)


# --- Table 1 ----------------------------------------------------------------------------------

@pytest.mark.parametrize("method, expected", [
    ("thomas2021", 0.1772), ("zhu2019", 0.5398), ("exact", 0.4325), ("bounding_volume", 1.0),
    ("park2018", 1.0), ("hardy2013", 0.5152), ("ncx2_bound", 0.4325), ("pcc_bound", 0.4325),
    ("halfspace_bound", 0.5398),
])
def test_table1_values(method, expected):
    value = collision_probability(**TABLE1, method=method)
    assert isinstance(value, float)
    assert round(value, 4) == expected


@pytest.mark.parametrize("method", ["lambert2008", "monte_carlo"])
def test_table1_sampling_methods_match_the_truth_not_the_paper(method):
    value = collision_probability(**TABLE1, method=method, n_samples=40_000, rng=1)
    assert abs(value - 0.4325) < 4 * np.sqrt(0.4325 * 0.5675 / 40_000)


def test_paper_bound_is_zero_where_the_truth_is_not():
    # NOTES.md: mu = (0.5, 0), S = 0.04 I: bound 0, true 0.2321; 3-D (0.8, 0, 0), S = 0.09 I
    args = ([0.5, 0.0], np.eye(2) * 0.04, [0, 0], None, 0.2, 0.2)
    assert collision_probability(*args, method="thomas2021") == 0.0
    assert round(collision_probability(*args), 4) == 0.2321
    args3 = ([0.8, 0, 0], np.eye(3) * 0.09, [0, 0, 0], None, 0.2, 0.2)
    assert collision_probability(*args3, method="thomas2021") == 0.0
    assert round(collision_probability(*args3), 4) == 0.0297


# --- exact --------------------------------------------------------------------------------

@pytest.mark.parametrize("dim", [2, 3])
def test_exact_matches_ncx2_for_isotropic_covariance(dim):
    rng = np.random.default_rng(dim)
    sigma = 10 ** rng.uniform(-2.5, 0.5, size=300)
    radius = rng.uniform(0.01, 1.5, size=300)
    distance = rng.uniform(0, 3, size=300) * np.maximum(radius, sigma)
    mean = np.zeros((300, dim))
    mean[:, 0] = distance
    cov = sigma[:, None, None] ** 2 * np.eye(dim)
    expected = stats.ncx2.cdf(radius**2 / sigma**2, dim, distance**2 / sigma**2)
    np.testing.assert_allclose(probability(mean, cov, radius), expected, atol=1e-7, rtol=0)


@pytest.mark.parametrize("dim", [2, 3])
def test_exact_matches_adaptive_quadrature_for_anisotropic_covariance(dim):
    count = 40 if dim == 2 else 2
    mean, cov, radius = random_cases(np.random.default_rng(10 + dim), count, dim, max_log_ratio=3)
    expected = [quadrature_reference(m, c, r) for m, c, r in zip(mean, cov, radius, strict=True)]
    np.testing.assert_allclose(probability(mean, cov, radius), expected, atol=1e-7, rtol=0)


def fine_quadrature_everywhere(monkeypatch, dim):
    """Make ``exact`` the nested quadrature with a much finer rule for every pair (Ruben's
    series off): the reference the production numbers (series or rule) are held to."""
    monkeypatch.setitem(probability_module._EXACT_NODES, dim,
                        probability_module._tanh_sinh(0.04, 4.6))
    monkeypatch.setattr(probability_module, "_ruben",
                        lambda m, eigval, radius: np.full(len(m), np.nan))
    monkeypatch.setattr(probability_module, "_ruben_single", lambda m, eigval, radius: None)


@pytest.mark.parametrize("dim", [2, 3])
def test_exact_quadrature_rule_is_converged(dim, monkeypatch):
    """The production numbers (the rule; in 3-D Ruben's series where it applies) against a
    rule with 5x the nodes on hard cases (means near the boundary, variance ratios up to 1e4,
    radii from 0.01 to 100 standard deviations): within the 1e-8 accuracy claimed by
    ``exact``."""
    mean, cov, radius = random_cases(np.random.default_rng(15 + dim), 2000 if dim == 2 else 120,
                                     dim, max_log_ratio=4)
    production = probability(mean, cov, radius)
    fine_quadrature_everywhere(monkeypatch, dim)
    np.testing.assert_allclose(production, probability(mean, cov, radius), atol=1e-8, rtol=0)


@pytest.mark.parametrize("dim", [2, 3])
def test_exact_is_within_1e8_of_the_adaptive_quadrature_reference(dim):
    """The accuracy claim of ``exact`` (1e-8) against the independent nested adaptive
    quadrature (requested accuracy 1e-10), on rotated anisotropic cases near the boundary."""
    count = 30 if dim == 2 else 1  # (the 3-D reference is slow: nested adaptive quadrature)
    mean, cov, radius = random_cases(np.random.default_rng(40 + dim), count, dim,
                                     max_log_ratio=2)
    expected = [quadrature_reference(m, c, r) for m, c, r in zip(mean, cov, radius, strict=True)]
    np.testing.assert_allclose(probability(mean, cov, radius), expected, atol=1e-8, rtol=0)


def hard_cases(rng, n, dim):
    """The cases hardest for the quadrature rule of ``exact``, ``n`` of each kind: variance
    ratios up to 1e6 with means near the boundary; singular ``S`` (rank ``d - 1`` and, in 3-D,
    rank 1); radii from 0.01 to 100 standard deviations; and the mass well inside the ball with
    standard deviations of 0.15-0.3 radii, where the closed-form axis steps near the ends of
    the outer windows."""
    parts = [random_cases(rng, n, dim, max_log_ratio=6)]
    for rank in range(1, dim):
        mean, cov, radius = random_cases(rng, n, dim, max_log_ratio=3)
        eig, vectors = np.linalg.eigh(cov)
        eig[:, :dim - rank] = 0.0
        parts.append((mean, np.einsum("bij,bj,bkj->bik", vectors, eig, vectors), radius))
    mean, cov, _ = random_cases(rng, n, dim, max_log_ratio=3)
    largest = np.sqrt(np.linalg.eigvalsh(cov)[:, -1])
    radius = largest * 10 ** rng.uniform(-2, 2, size=n)
    distance = np.abs(radius + rng.normal(size=n) * largest * 2)
    parts.append((mean / np.linalg.norm(mean, axis=1, keepdims=True) * distance[:, None], cov,
                  radius))
    parts.append(inside_cases(rng, n, dim))
    mean, cov, radius = (np.concatenate(arrays) for arrays in zip(*parts, strict=True))
    return mean, 0.5 * (cov + cov.transpose(0, 2, 1)), radius


def inside_cases(rng, n, dim):
    """Unit radius, means within 0.5 of the centre per axis, rotated covariances with standard
    deviations of 0.15-0.3: the kind of :func:`hard_cases` with the largest errors."""
    rotations = np.linalg.qr(rng.normal(size=(n, dim, dim)))[0]
    std = rng.uniform(0.15, 0.3, size=(n, dim))
    cov = np.einsum("bij,bj,bkj->bik", rotations, std**2, rotations)
    return rng.uniform(-0.5, 0.5, size=(n, dim)), 0.5 * (cov + cov.transpose(0, 2, 1)), np.ones(n)


@pytest.mark.parametrize("dim", [2, 3])
def test_exact_is_within_1e8_of_a_much_finer_rule_on_the_hardest_cases(dim, monkeypatch):
    """The production numbers (the rule; in 3-D Ruben's series where it applies) against a
    rule with about 6x (2-D) and 7x (3-D) the nodes per level on :func:`hard_cases`: within
    the 1e-8 accuracy claimed by ``exact``."""
    mean, cov, radius = hard_cases(np.random.default_rng(70 + dim), 3000 if dim == 2 else 200,
                                   dim)
    production = probability(mean, cov, radius)
    fine_quadrature_everywhere(monkeypatch, dim)
    np.testing.assert_allclose(production, probability(mean, cov, radius), atol=1e-8, rtol=0)


@pytest.mark.parametrize("dim", [2, 3])
def test_exact_is_within_1e8_of_the_adaptive_quadrature_reference_where_the_rule_is_hardest(
        dim):
    """The accuracy claim (1e-8) against the independent reference on :func:`inside_cases`."""
    count = 40 if dim == 2 else 2  # (the 3-D reference takes seconds per case)
    mean, cov, radius = inside_cases(np.random.default_rng(80 + dim), count, dim)
    expected = [quadrature_reference(m, c, r) for m, c, r in zip(mean, cov, radius, strict=True)]
    np.testing.assert_allclose(probability(mean, cov, radius), expected, atol=1e-8, rtol=0)


# --- Ruben's series (3-D) -----------------------------------------------------------------

def mpc_cases(rng, n):
    """3-D pairs of the kind a planner sees: robot and obstacle uncertain (S = 1.5 x a rotated
    covariance with standard deviations 0.063-0.2 m), combined radius 0.4 m, means 0.2-1.2 m
    apart (the regime of ``pcc bench probability``)."""
    rotations = np.linalg.qr(rng.normal(size=(n, 3, 3)))[0]
    eig = 1.5 * 0.2**2 / 10 ** rng.uniform(0, 1, size=(n, 3))
    cov = np.einsum("bij,bj,bkj->bik", rotations, eig, rotations)
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    mean = direction * rng.uniform(0.2, 1.2, size=(n, 1))
    return mean, 0.5 * (cov + cov.transpose(0, 2, 1)), np.full(n, 0.4)


def series_case_sets(rng):
    """Named 3-D case sets for the series: the planner's regime, rotated anisotropic cases
    near the boundary (variance ratios up to 1e2 and 1e4), and :func:`hard_cases`."""
    return {"mpc": mpc_cases(rng, 400), "ratio 1e2": random_cases(rng, 400, 3, 2),
            "ratio 1e4": random_cases(rng, 400, 3, 4), "hard": hard_cases(rng, 80, 3)}


def eigenbasis(mean, cov, radius):
    pairs = probability_module.make_pairs(mean, cov, np.zeros(3), None, radius, 0.0)
    return pairs.m, pairs.eigval, pairs.radius


def fine_quadrature(monkeypatch, m, eigval, radius):
    """The nested quadrature with the much finer rule of :func:`fine_quadrature_everywhere`."""
    with monkeypatch.context() as patch:
        patch.setitem(probability_module._EXACT_NODES, 3, probability_module._tanh_sinh(0.04, 4.6))
        return probability_module._quadrature(m, eigval, radius)


def test_ruben_series_is_within_1e9_of_the_fine_quadrature(monkeypatch):
    """Wherever the series is used (its truncation bound reached 1e-10 within the cap) it is
    within 1e-9 of the nested quadrature with a much finer rule, on every case set; and it is
    used on every pair of the planner's regime and on a good share of the others."""
    for name, case in series_case_sets(np.random.default_rng(90)).items():
        m, eigval, radius = eigenbasis(*case)
        series = probability_module._ruben(m, eigval, radius)
        used = ~np.isnan(series)
        assert used.mean() >= (1.0 if name == "mpc" else 0.1), name
        np.testing.assert_allclose(series[used], fine_quadrature(monkeypatch, m[used],
                                   eigval[used], radius[used]), atol=1e-9, rtol=0, err_msg=name)


def test_ruben_series_is_within_1e9_of_the_adaptive_quadrature_reference():
    """The series against the independent nested adaptive quadrature (requested accuracy
    1e-10) on two planner-regime pairs."""
    mean, cov, radius = mpc_cases(np.random.default_rng(91), 2)
    m, eigval, radius = eigenbasis(mean, cov, radius)
    series = probability_module._ruben(m, eigval, radius)
    expected = [quadrature_reference(a, c, r) for a, c, r in zip(mean, cov, radius, strict=True)]
    np.testing.assert_allclose(series, expected, atol=1e-9, rtol=0)


def test_ruben_series_leaves_singular_and_slowly_converging_pairs_to_the_quadrature():
    """Singular S, variance ratio 1e6 and a radius of 100 standard deviations are not taken by
    the series (NaN: the quadrature's), and ``exact`` is the quadrature's number bit for bit
    wherever the series gives NaN and the series' number wherever it does not."""
    m = np.array([[0.1, 0.2, 0.3]] * 4)
    eigval = np.array([[0.0, 0.01, 0.04], [0.0, 0.0, 0.04], [1e-8, 0.01, 0.01],
                       [1e-4, 2e-4, 3e-4]])
    radius = np.array([0.4, 0.4, 0.4, 1.0])  # (the last: 100 sigma_min)
    assert np.isnan(probability_module._ruben(m, eigval, radius)).all()
    mean, cov, radius = hard_cases(np.random.default_rng(92), 80, 3)
    m, eigval, radius = eigenbasis(mean, cov, radius)
    series = probability_module._ruben(m, eigval, radius)
    fallback = np.isnan(series)
    assert 0.1 < fallback.mean() < 0.9
    assert np.isnan(series[eigval[:, 0] == 0]).all()
    exact = probability(mean, cov, radius)
    np.testing.assert_array_equal(exact[~fallback], series[~fallback])
    np.testing.assert_array_equal(exact[fallback], probability_module._quadrature(
        m[fallback], eigval[fallback], radius[fallback]))


def test_the_truncation_bound_not_the_estimate_keeps_the_series_accurate(monkeypatch):
    """With the a-priori term estimate switched off (every positive definite pair tries the
    series) ``exact`` stays within 1e-8 of the fine quadrature on :func:`hard_cases`: the bound
    alone decides accuracy. With the bound switched off too (every series stops at its first
    check) the error is far above 1e-8: a routing that sent the hard cases to the series
    would fail the accuracy tests."""
    mean, cov, radius = hard_cases(np.random.default_rng(93), 60, 3)
    m, eigval, radius_ = eigenbasis(mean, cov, radius)
    reference = fine_quadrature(monkeypatch, m, eigval, radius_)
    monkeypatch.setattr(probability_module, "_ruben_terms_estimate",
                        lambda half_x, mean_terms, ratio: np.zeros_like(half_x))
    np.testing.assert_allclose(probability(mean, cov, radius), reference, atol=1e-8, rtol=0)
    monkeypatch.setattr(probability_module, "_RUBEN_TOL", np.inf)
    assert np.abs(probability(mean, cov, radius) - reference).max() > 1e-4


def test_single_pair_series_gives_the_batched_numbers():
    """The single-pair series (Python floats) gives the batched series' numbers and routes
    like it, on the planner's regime and on :func:`hard_cases`."""
    rng = np.random.default_rng(94)
    for mean, cov, radius in (mpc_cases(rng, 60), hard_cases(rng, 12, 3)):
        batched = probability(mean, cov, radius)
        m, eigval, radius_ = eigenbasis(mean, cov, radius)
        series = probability_module._ruben(m, eigval, radius_)
        assert (~np.isnan(series)).sum() >= 15
        for i in range(len(radius)):
            single = collision_probability(mean[i], cov[i], np.zeros(3), None, radius[i], 0.0)
            assert isinstance(single, float)
            assert abs(single - batched[i]) <= 1e-14
            values, vectors = np.linalg.eigh(cov[i])
            routed = probability_module._ruben_single(
                (vectors.T @ mean[i]).tolist(), np.where(eigval[i] > 0, values, 0.0).tolist(),
                float(radius[i]))
            assert (routed is None) == bool(np.isnan(series[i]))


def _single_pair_cases(dim):
    rng = np.random.default_rng(50 + dim)
    mean, cov, radius = random_cases(rng, 40, dim, max_log_ratio=4)
    cases = [(m, 0.6 * c, np.zeros(dim), 0.4 * c, 0.5 * r, 0.5 * r)
             for m, c, r in zip(mean, cov, radius, strict=True)]
    vector = rng.normal(size=dim)
    cases += [
        (mean[0], np.zeros((dim, dim)), np.zeros(dim), None, 0.3, 0.1),  # no uncertainty
        (mean[1], np.outer(vector, vector) * 0.01, np.zeros(dim), None, 0.3, 0.1),  # rank 1
        (np.ones(dim), np.eye(dim) * 0.04, np.ones(dim), None, 0.2, 0.2),  # coincident
        (mean[2], np.eye(dim) * 0.04, mean[3], np.eye(dim) * 0.01, 0.2, 0.0),  # isotropic
        (mean[4], cov[4], mean[5], None, 0.0, 0.0),  # point robots
    ]
    return cases


@pytest.mark.parametrize("dim", [2, 3])
def test_single_pair_path_gives_the_batched_numbers(dim):
    """A single pair takes a fast path without the batch machinery: same numbers."""
    cases = _single_pair_cases(dim)
    singles = [collision_probability(*case) for case in cases]
    assert all(isinstance(value, float) for value in singles)
    for case, single in zip(cases, singles, strict=True):
        batched = collision_probability(*(
            None if value is None else np.asarray(value)[None] for value in case))
        np.testing.assert_allclose(single, batched[0], atol=1e-14, rtol=0)


def test_single_pair_path_leaves_borderline_input_to_the_validating_path():
    # asymmetric within the validation tolerance: symmetrised, as by the general path
    nearly = np.array([[0.04, 0.01 + 1e-14], [0.01, 0.02]])
    symmetric = 0.5 * (nearly + nearly.T)
    assert collision_probability([0.3, 0.1], nearly, [0, 0], None, 0.2, 0.2) == (
        collision_probability([0.3, 0.1], symmetric[None], [0, 0], None, 0.2, 0.2)[0])
    # a slightly negative eigenvalue within the PSD tolerance: the general path accepts it
    tolerated = ([0.3, 0.1], np.diag([0.04, -1e-14]), [0, 0], None, 0.2, 0.2)
    assert probability_module._exact_single(*tolerated) is None
    assert 0.0 <= collision_probability(*tolerated) <= 1.0
    # asymmetric beyond it: the general path raises
    with pytest.raises(ValueError, match="not symmetric"):
        collision_probability([0.3, 0.1], [[0.04, 0.011], [0.01, 0.02]], [0, 0], None, 0.2, 0.2)
    # arrays of shape (1,) are a batch of one, not a single pair
    assert collision_probability(**{**TABLE1, "radius_robot": [0.2]}).shape == (1,)


@pytest.mark.parametrize("dim", [2, 3])
def test_isotropic_closed_form_joins_the_quadrature(dim):
    """Exactly isotropic S uses the non-central chi-square CDF; a relative eigenvalue spread
    just above the switch uses the quadrature: the two agree."""
    rng = np.random.default_rng(60 + dim)
    mean, _, radius = random_cases(rng, 50, dim)
    sigma2 = 10 ** rng.uniform(-3, 0, size=50)
    isotropic = sigma2[:, None, None] * np.eye(dim)
    spread = isotropic.copy()
    spread[:, 0, 0] *= 1 + 1e-11
    np.testing.assert_allclose(probability(mean, spread, radius),
                               probability(mean, isotropic, radius), atol=1e-9, rtol=0)


@pytest.mark.parametrize("dim", [2, 3])
def test_exact_matches_monte_carlo_within_four_standard_errors(dim):
    mean, cov, radius = random_cases(np.random.default_rng(20 + dim), 30, dim, max_log_ratio=1.5)
    n_samples = 100_000
    exact = probability(mean, cov, radius)
    sampled = probability(mean, cov, radius, "monte_carlo", n_samples=n_samples, rng=3)
    stderr = np.sqrt(exact * (1 - exact) / n_samples)
    assert np.all(np.abs(sampled - exact) <= 4 * stderr + 1.0 / n_samples)


@pytest.mark.parametrize("dim", [2, 3])
def test_exact_is_invariant_under_rotation_and_split_of_the_covariance(dim):
    rng = np.random.default_rng(30 + dim)
    mean, cov, radius = random_cases(rng, 200, dim, max_log_ratio=4.0)
    rotation = np.linalg.qr(rng.normal(size=(dim, dim)))[0]
    exact = probability(mean, cov, radius)
    rotated = probability(mean @ rotation.T, rotation @ cov @ rotation.T, radius)
    split = collision_probability(mean, 0.3 * cov, np.zeros(dim), 0.7 * cov, 0.4 * radius,
                                  0.6 * radius)
    np.testing.assert_allclose(rotated, exact, atol=1e-7)
    np.testing.assert_allclose(split, exact, atol=1e-7)


def test_degenerate_inputs_give_correct_numbers():
    zero2 = np.zeros((2, 2))
    # no uncertainty at all: an indicator of overlap (closed spheres)
    assert collision_probability([0.3, 0], zero2, [0, 0], zero2, 0.2, 0.2) == pytest.approx(1.0)
    assert collision_probability([0.4, 0], zero2, [0, 0], zero2, 0.2, 0.2) == pytest.approx(1.0)
    assert collision_probability([0.41, 0], zero2, [0, 0], zero2, 0.2, 0.2) == 0.0
    # rank-1 robot covariance, deterministic obstacle: a 1-D interval probability
    half = np.sqrt(0.16 - 0.1**2)
    expected = stats.norm.cdf((half - 0.3) / 0.2) - stats.norm.cdf((-half - 0.3) / 0.2)
    value = collision_probability([0.3, 0.1], np.diag([0.04, 0.0]), [0, 0], None, 0.2, 0.2)
    assert value == pytest.approx(expected, abs=1e-9)
    # rank-2 in 3-D rotated: the deterministic axis shrinks the radius
    rotation = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))[0]
    cov = rotation @ np.diag([0.04, 0.04, 0.0]) @ rotation.T
    mean = rotation @ np.array([0.2, 0.0, 0.1])
    expected = stats.ncx2.cdf((0.16 - 0.01) / 0.04, 2, 0.04 / 0.04)
    assert collision_probability(mean, cov, np.zeros(3), None, 0.2, 0.2) == pytest.approx(
        expected, abs=1e-7)
    # coincident means: a central chi-square
    assert collision_probability([1, 2, 3], np.eye(3) * 0.04, [1, 2, 3], None, 0.2, 0.2) == (
        pytest.approx(stats.chi2.cdf(4.0, 3), abs=1e-8))


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("case", ["zero_cov", "singular", "coincident", "point_robots"])
def test_every_method_is_finite_on_degenerate_inputs(method, case):
    mean, cov, radius = {
        "zero_cov": ([0.3, 0.1], np.zeros((2, 2)), 0.2),
        "singular": ([0.3, 0.1], np.array([[0.04, 0.04], [0.04, 0.04]]), 0.2),
        "coincident": ([0.0, 0.0], np.diag([0.04, 0.01]), 0.2),
        "point_robots": ([0.3, 0.1], np.diag([0.04, 0.0]), 0.0),
    }[case]
    options = {"n_samples": 1000} if method in ("monte_carlo", "lambert2008") else {}
    value = collision_probability(mean, cov, [0, 0], None, radius, 0.0, method, **options)
    exact = collision_probability(mean, cov, [0, 0], None, radius, 0.0)
    assert 0.0 <= value <= 1.0
    if VALID_UPPER_BOUND[method]:
        assert value >= exact - 1e-9


# --- bounds -------------------------------------------------------------------------------

@st.composite
def pair_cases(draw):
    dim = draw(st.sampled_from([2, 3]))
    log_sigma = draw(st.floats(-2.5, 0.3))
    log_ratios = draw(st.lists(st.floats(0, 1), min_size=dim, max_size=dim))
    angles = draw(st.lists(st.floats(0, np.pi), min_size=3, max_size=3))
    obstacle_share = draw(st.floats(0, 1))
    radius = draw(st.floats(0.05, 1.0))
    offset = draw(st.floats(-3, 4))
    unit = np.array([np.cos(angles[0]), np.sin(angles[0]) * np.cos(angles[1]),
                     np.sin(angles[0]) * np.sin(angles[1])])[:dim]
    unit /= np.linalg.norm(unit)
    rotation = np.linalg.qr(np.array([[np.cos(a + k), np.sin(a * k + 1), 1.0]
                                      for k, a in enumerate(angles)])[:dim, :dim])[0]
    eig = 10.0 ** (2 * log_sigma - np.array(log_ratios))
    cov = rotation @ np.diag(eig) @ rotation.T
    mean = unit * max(0.0, radius + offset * np.sqrt(eig.max()))
    return mean, (1 - obstacle_share) * cov, obstacle_share * cov, radius


@settings(max_examples=150, deadline=None, derandomize=True)
@given(pair_cases())
def test_every_valid_bound_is_at_least_exact(case):
    mean, cov_robot, cov_obstacle, radius = case
    args = (mean, cov_robot, np.zeros(len(mean)), cov_obstacle, 0.6 * radius, 0.4 * radius)
    exact = collision_probability(*args)
    for method in BOUNDS:
        assert collision_probability(*args, method=method) >= exact - 1e-7, method


@pytest.mark.parametrize("dim", [2, 3])
def test_valid_bounds_on_a_random_batch(dim):
    mean, cov, radius = random_cases(np.random.default_rng(40 + dim), 3000, dim, max_log_ratio=3)
    exact = probability(mean, cov, radius)
    values = {method: probability(mean, cov, radius, method) for method in BOUNDS}
    for method in BOUNDS:
        assert np.all(values[method] >= exact - 1e-7), method
    assert np.all(values["halfspace_bound"] <= values["zhu2019"] + 1e-15)
    np.testing.assert_array_equal(
        values["pcc_bound"], np.minimum(values["ncx2_bound"], values["halfspace_bound"]))


def test_halfspace_bound_is_the_optimal_halfspace():
    mean, cov, radius = random_cases(np.random.default_rng(50), 400, 2, max_log_ratio=3)
    angles = np.linspace(0, 2 * np.pi, 4001)
    directions = np.stack([np.cos(angles), np.sin(angles)], -1)
    std = np.sqrt(np.einsum("ai,bij,aj->ba", directions, cov, directions))
    grid = stats.norm.cdf((radius[:, None] - mean @ directions.T) / std).min(1)
    value = probability(mean, cov, radius, "halfspace_bound")
    assert np.all(value <= grid + 1e-12)
    assert np.all(value >= grid - 1e-4)  # the grid is 1.6e-3 rad coarse


def test_paper_bound_underestimates_off_the_boundary():
    mean, cov, radius = random_cases(np.random.default_rng(60), 500, 2, near_boundary=False)
    exact = probability(mean, cov, radius)
    thomas = probability(mean, cov, radius, "thomas2021")
    distance = np.linalg.norm(mean, axis=1)
    outside = distance >= radius
    near = outside & (distance < radius + np.sqrt(np.linalg.eigvalsh(cov)[:, 0]))
    assert np.all(thomas[outside] == 0)
    assert near.sum() > 10 and np.all(exact[near] > 1e-3)


# --- API ----------------------------------------------------------------------------------

def test_batches_broadcast_and_a_single_pair_is_a_float():
    rng = np.random.default_rng(70)
    mu = rng.normal(size=(4, 3, 2)) * 0.3
    cov = np.diag([0.04, 0.01])  # shared
    radius = np.array([0.1, 0.2, 0.3])  # broadcast over the last batch axis
    for method in METHODS:
        options = {"n_samples": 100} if method in ("monte_carlo", "lambert2008") else {}
        values = collision_probability(mu, cov, [0.0, 0.0], None, radius, 0.1, method, **options)
        assert values.shape == (4, 3)
        single = collision_probability(mu[1, 2], cov, [0.0, 0.0], None, radius[2], 0.1, method,
                                       **options)
        assert isinstance(single, float)
        if method not in ("monte_carlo", "lambert2008"):
            assert single == pytest.approx(values[1, 2], abs=1e-12)


def test_monte_carlo_is_reproducible_with_a_seed():
    args = (*TABLE1.values(), "monte_carlo")
    first = collision_probability(*args, n_samples=1000, rng=5)
    assert first == collision_probability(*args, n_samples=1000, rng=np.random.default_rng(5))


@pytest.mark.parametrize("method", METHODS)
def test_every_method_documents_its_source_and_validity(method):
    doc = " ".join(method_doc(method).split())
    assert len(doc) > 80
    assert ("NOT" in doc) != VALID_UPPER_BOUND[method]
    assert ("valid upper bound" in doc) == VALID_UPPER_BOUND[method] or "NOT a valid" in doc


GOOD = dict(mu_robot=[0.3, 0.0], cov_robot=np.diag([0.04, 0.04]), mu_obstacle=[0.0, 0.0],
            cov_obstacle=np.zeros((2, 2)), radius_robot=0.2, radius_obstacle=0.2)


@pytest.mark.parametrize("change, message", [
    (dict(mu_robot=[np.nan, 0.0]), r"mu_robot\[0\] is not finite"),
    (dict(cov_robot=[[0.04, np.inf], [0.0, 0.04]]), r"cov_robot\[0, 1\] is not finite"),
    (dict(cov_robot=[[0.04, 0.01], [0.0, 0.04]]), r"cov_robot is not symmetric"),
    (dict(cov_robot=np.stack([np.eye(2), np.diag([1.0, -0.1])])),
     r"cov_robot\[1\] is not positive semi-definite"),
    (dict(cov_obstacle=np.eye(3)), r"cov_obstacle must have shape \(\.\.\., 2, 2\)"),
    (dict(mu_obstacle=[0.0, 0.0, 0.0]), r"mu_obstacle has dimension 3, expected 2"),
    (dict(mu_robot=[0.0] * 4, mu_obstacle=[0.0] * 4, cov_robot=np.eye(4),
          cov_obstacle=np.eye(4)), r"must be 2 or 3, got 4"),
    (dict(mu_robot=1.0), r"mu_robot must have shape \(\.\.\., d\)"),
    (dict(radius_robot=[0.2, -0.1]), r"radius_robot\[1\] is negative"),
    (dict(radius_obstacle="wide"), r"radius_obstacle must be numeric"),
    (dict(mu_robot=np.zeros((3, 2)), radius_robot=np.ones(4)), r"batch shapes do not broadcast"),
])
def test_bad_inputs_raise_clear_errors(change, message):
    with pytest.raises(ValueError, match=message):
        collision_probability(**{**GOOD, **change})


def test_unknown_method_and_options_are_rejected():
    with pytest.raises(ValueError, match="unknown method 'magic'; valid names: exact, monte_carlo"):
        collision_probability(**GOOD, method="magic")
    with pytest.raises(ValueError, match="unknown option.*n_samples.*'exact'"):
        collision_probability(**GOOD, method="exact", n_samples=10)
    with pytest.raises(ValueError, match="n_samples must be a positive integer"):
        collision_probability(**GOOD, method="monte_carlo", n_samples=0)
    with pytest.raises(ValueError, match="k_sigma must be >= 0"):
        collision_probability(**GOOD, method="bounding_volume", k_sigma=-1)


@pytest.mark.parametrize("dim", [2, 3])
def test_halfspace_floor_is_below_every_halfspace_bound(dim):
    """The lower bound that lets callers skip the half-space optimiser holds for the optimal
    direction and for random directions, and is tight for isotropic covariances."""
    rng = np.random.default_rng(40 + dim)
    mean, cov, radius = random_cases(rng, 400, dim)
    pairs = probability_module.make_pairs(mean, cov, np.zeros(dim), None, radius, 0.0)
    floor = probability_module.halfspace_floor(pairs)
    optimal = probability_module.optimal_halfspace(pairs)[1]
    assert np.all(floor <= optimal * (1 + 1e-12) + 1e-300)
    directions = rng.normal(size=(400, 8, dim))
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    values = probability_module.halfspace_probability(directions, pairs.m, pairs.eigval,
                                                      pairs.radius)
    assert np.all(floor[:, None] <= values * (1 + 1e-12) + 1e-300)
    iso = probability_module.make_pairs(mean, np.tile(0.01 * np.eye(dim), (400, 1, 1)),
                                        np.zeros(dim), None, radius, 0.0)
    outside = np.linalg.norm(mean, axis=1) > radius
    np.testing.assert_allclose(probability_module.halfspace_floor(iso)[outside],
                               probability_module.optimal_halfspace(iso)[1][outside], rtol=1e-9)


def test_pairs_take_selects_pairs():
    rng = np.random.default_rng(5)
    mean, cov, radius = random_cases(rng, 10, 3)
    pairs = probability_module.make_pairs(mean, cov, np.zeros(3), None, radius, 0.0)
    index = np.array([7, 2])
    part = pairs.take(index)
    assert part.batch_shape == (2,)
    np.testing.assert_array_equal(part.m, pairs.m[index])
    np.testing.assert_array_equal(probability_module.evaluate(part, "exact"),
                                  probability_module.evaluate(pairs, "exact")[index])
