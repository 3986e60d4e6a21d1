"""The stacked ensemble's pool (strategies/ensemble.py) on members whose answer is known:
it never fits worse than its best member alone, weighs an over-confident member that knows
nothing at 0, and finds the product of two calibrated members that are independent given
the class (weights 1, the prior's correction as its bias)."""

from __future__ import annotations

import numpy as np
import torch

from fillsense.strategies.ensemble import PoolInference, fit_pool
from fillsense.strategies.inference import UnimodalInference


def _log_loss(log_probs: torch.Tensor, labels: torch.Tensor, w, b) -> float:
    z = (torch.as_tensor(w)[:, None, None] * log_probs.double()).sum(0) + torch.as_tensor(b)
    return float(torch.nn.functional.cross_entropy(z, labels))


def _posteriors(rng, labels: np.ndarray, means: np.ndarray) -> torch.Tensor:
    """Exact class posteriors of one unit-variance Gaussian feature per row (class means
    ``means``, equal priors)."""
    x = means[labels] + rng.standard_normal(len(labels))
    ll = -0.5 * (x[:, None] - means[None]) ** 2
    return torch.from_numpy(ll - np.logaddexp.reduce(ll, 1, keepdims=True))


def test_the_pool_finds_the_product_of_independent_members_and_drops_a_useless_one():
    rng = np.random.default_rng(0)
    n, c = 20_000, 3
    labels = rng.integers(0, c, n)
    a = _posteriors(rng, labels, np.array([0.0, 1.0, 2.0]))
    b = _posteriors(rng, labels, np.array([2.0, 0.0, 1.0]))
    # over-confident and uninformative: a random class at probability 0.9
    noise = torch.full((n, c), 0.05).scatter_(1, torch.from_numpy(rng.integers(0, c, (n, 1))), 0.9)
    log_probs = torch.stack([a, b, noise.log().double()])
    y = torch.from_numpy(labels)
    w, bias = fit_pool(log_probs, y)
    # 20,000 rows: the weights' standard error is about 0.02
    np.testing.assert_allclose(w[:2], [1.0, 1.0], atol=0.06)
    assert w[2] < 0.02
    assert np.ptp(bias) < 0.1  # equal priors: no correction
    fitted = _log_loss(log_probs, y, w, bias)
    for m in range(3):  # never worse than a member alone, on the rows it was fit on
        assert fitted <= _log_loss(log_probs, y, np.eye(3)[m], np.zeros(c)) + 1e-9


def test_the_pool_reads_a_missing_sense_as_uniform():
    torch.manual_seed(0)
    nets = {m: torch.nn.Linear(2, 3) for m in ("a", "b")}
    pool = PoolInference({m: UnimodalInference(net, m) for m, net in nets.items()}, 3)
    pool.set_pool(np.array([1.0, 0.5]), np.zeros(3))
    x = {m: torch.randn(4, 2) for m in nets}
    alone = PoolInference({"a": UnimodalInference(nets["a"], "a")}, 3)
    alone.set_pool(np.array([1.0]), np.zeros(3))
    want = alone.evaluate({"a": x["a"]}).scores
    masked = {**x, "present/b": torch.zeros(4, dtype=torch.bool)}
    torch.testing.assert_close(pool.evaluate(masked).scores, want)
    torch.testing.assert_close(pool.evaluate({"a": x["a"]}).scores, want)
