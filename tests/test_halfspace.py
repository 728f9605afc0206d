"""The optimal half-space's candidates as a CasADi function: the optimum (against a fine grid
of directions, including pairs that need more than one call's Newton steps), the same bits for
a pair alone and in any batch, and compiled code that returns the interpreted numbers."""

import numpy as np
import pytest
from scipy import stats

from pcc_envs import codegen
from safety_filter import halfspace, probability


def _pairs(seed: int, n: int, dim: int, max_log_ratio: float) -> probability.Pairs:
    """Rotated anisotropic relative Gaussians (variance ratios up to ``10**max_log_ratio``)
    with means from inside the ball to a few radii out."""
    rng = np.random.default_rng(seed)
    rotation = np.linalg.qr(rng.normal(size=(n, dim, dim)))[0]
    variance = 0.05 * 10.0 ** -rng.uniform(0, max_log_ratio, size=(n, dim))
    cov = np.einsum("bij,bj,bkj->bik", rotation, variance, rotation)
    radius = rng.uniform(0.1, 0.5, size=n)
    mean = rng.normal(size=(n, dim)) * radius[:, None] * rng.uniform(0.2, 3.0, size=(n, 1))
    return probability.make_pairs(mean, 0.5 * (cov + cov.transpose(0, 2, 1)), np.zeros(dim),
                                  None, radius, 0.0)


def test_pairs_that_need_further_calls_reach_the_optimum():
    pairs = _pairs(80, 400, 2, 6)
    _, converged, *_ = halfspace._evaluate(pairs.m, pairs.eigval, pairs.radius, None)
    assert (~converged.astype(bool)).sum() > 20  # the continuation is exercised
    angles = np.linspace(0, 2 * np.pi, 200_001)
    directions = np.stack([np.cos(angles), np.sin(angles)], -1)
    std = np.sqrt(np.einsum("ai,bij,aj->ba", directions, pairs.cov, directions))
    grid = stats.norm.cdf((pairs.radius[:, None] - pairs.mean @ directions.T) / std).min(1)
    direction, bound = probability.optimal_halfspace(pairs)
    assert np.all(bound <= grid * (1 + 1e-9) + 1e-300)
    # the bound is the half-space probability of the returned (unit, world) direction
    np.testing.assert_allclose(np.linalg.norm(direction, axis=1), 1.0, rtol=1e-12)
    own = stats.norm.cdf((pairs.radius - np.einsum("bi,bi->b", direction, pairs.mean))
                         / np.sqrt(np.einsum("bi,bij,bj->b", direction, pairs.cov, direction)))
    np.testing.assert_allclose(bound, own, rtol=1e-9, atol=1e-300)


@pytest.mark.parametrize("dim", [2, 3])
def test_a_pair_gets_the_same_bits_alone_and_in_any_batch(dim):
    pairs = _pairs(81 + dim, 600, dim, 4)  # more than one block of halfspace.BLOCK pairs
    assert len(pairs.radius) > halfspace.BLOCK
    direction, bound = probability.optimal_halfspace(pairs)
    for index in (np.array([5]), np.arange(3, 40), np.arange(590, 600)):
        part_direction, part_bound = probability.optimal_halfspace(pairs.take(index))
        np.testing.assert_array_equal(part_direction, direction[index])
        np.testing.assert_array_equal(part_bound, bound[index])


@pytest.mark.skipif(codegen.compiler() is None, reason="no C compiler")
@pytest.mark.parametrize("dim", [2, 3])
def test_compiled_candidates_equal_the_interpreted(dim, tmp_path, monkeypatch):
    monkeypatch.setenv("PCC_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("PCC_CODEGEN", "sync")
    pairs = _pairs(90 + dim, 300, dim, 6)
    args = (pairs.m, pairs.eigval, pairs.radius, 60)
    monkeypatch.setattr(halfspace, "_build",
                        lambda d, fresh: codegen.build(halfspace._pair_function(d, fresh)))
    monkeypatch.setattr(halfspace, "_LOCAL", type(halfspace._LOCAL)())
    compiled = halfspace.candidates(*args)
    assert halfspace._build(dim, True).poll() is not None
    monkeypatch.setenv("PCC_CODEGEN", "0")
    monkeypatch.setattr(halfspace, "_LOCAL", type(halfspace._LOCAL)())
    interpreted = halfspace.candidates(*args)
    for got, want in zip(compiled, interpreted, strict=True):
        np.testing.assert_array_equal(got, want)
