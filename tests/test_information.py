"""The matrix-based Renyi estimator against closed forms (sdmb/method/information.py)."""

import math

import pytest
import torch

from sdmb.method.information import (
                                     eigenvalues,
                                     gram_matrix,
                                     joint_renyi_entropy,
                                     mutual_information,
                                     renyi_entropy,
                                     scaled_width,
                                     spectrum_entropy,
                                     )

ALPHAS = [0.5, 1.0, 1.5, 2.0, 3.0]


def clustered(sizes: list[int], dim: int = 8) -> torch.Tensor:
    """Groups of identical points, groups far apart: K is a 0/1 block matrix at sigma = 1."""
    centres = 100.0 * torch.eye(len(sizes), dim)
    return torch.cat([centres[k].expand(m, dim) for k, m in enumerate(sizes)])  # [sum(sizes), dim]


def renyi_of_distribution(p: list[float], alpha: float) -> float:
    if alpha == 1.0:
        return -sum(q * math.log2(q) for q in p)
    return math.log2(sum(q**alpha for q in p)) / (1.0 - alpha)


@pytest.mark.parametrize("alpha", ALPHAS)
def test_orthogonal_points_give_log2_n(alpha):
    n = 16
    a = gram_matrix(10.0 * torch.eye(n), sigma=1.0)  # off-diagonal entries exp(-100)
    assert renyi_entropy(a, alpha).item() == pytest.approx(math.log2(n), abs=1e-5)


@pytest.mark.parametrize("alpha", ALPHAS)
def test_identical_points_give_zero(alpha):
    a = gram_matrix(torch.ones(16, 5), sigma=1.0)
    assert renyi_entropy(a, alpha).item() == pytest.approx(0.0, abs=1e-5)


@pytest.mark.parametrize("alpha", ALPHAS)
def test_clusters_give_the_renyi_entropy_of_their_proportions(alpha):
    # A block of m ones / n has eigenvalue m / n: S_alpha(A) is the Renyi entropy of the sizes.
    sizes = [1, 2, 5]
    a = gram_matrix(clustered(sizes), sigma=1.0)
    expected = renyi_of_distribution([m / sum(sizes) for m in sizes], alpha)
    assert renyi_entropy(a, alpha).item() == pytest.approx(expected, abs=1e-5)


def test_alpha_two_shortcut_equals_the_eigenvalue_route():
    torch.manual_seed(0)
    a = gram_matrix(torch.randn(3, 32, 6), sigma=scaled_width(6))  # a batch of three estimates
    via_eigenvalues = spectrum_entropy(eigenvalues(a), 2.0).float()
    torch.testing.assert_close(renyi_entropy(a, 2.0), via_eigenvalues, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("alpha", ALPHAS)
def test_mutual_information_with_itself_is_the_entropy(alpha):
    # Exact where the kernel is idempotent under the Hadamard product (0/1 entries: A o A ~ A).
    a = gram_matrix(clustered([3, 1, 4]), sigma=1.0)
    torch.testing.assert_close(mutual_information(a, a, alpha), renyi_entropy(a, alpha), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("alpha", ALPHAS)
def test_mutual_information_with_itself_is_at_most_the_entropy(alpha):
    # A Gaussian kernel is not idempotent (K o K is K at sigma / sqrt 2), and S(A, B) >= S(A)
    # (Giraldo et al. 2014), so I(X; X) <= S(X) for continuous data.
    torch.manual_seed(1)
    a = gram_matrix(torch.randn(32, 4), sigma=scaled_width(4))
    assert mutual_information(a, a, alpha).item() <= renyi_entropy(a, alpha).item() + 1e-5


@pytest.mark.parametrize("alpha", ALPHAS)
def test_mutual_information_is_symmetric_and_bounded(alpha):
    torch.manual_seed(2)
    x = torch.randn(32, 5)
    z = torch.tanh(x[:, :3] + 0.3 * torch.randn(32, 3))
    a, b = gram_matrix(x, scaled_width(5)), gram_matrix(z, scaled_width(3, 0.5))
    i_ab, i_ba = mutual_information(a, b, alpha), mutual_information(b, a, alpha)
    torch.testing.assert_close(i_ab, i_ba)
    assert joint_renyi_entropy(a, b, alpha) >= torch.maximum(renyi_entropy(a, alpha), renyi_entropy(b, alpha)) - 1e-5
    assert 0.0 <= i_ab.item() <= min(renyi_entropy(a, alpha).item(), renyi_entropy(b, alpha).item()) + 1e-5


def test_dependent_variables_share_more_information_than_independent_ones():
    torch.manual_seed(3)
    x = torch.randn(64, 4)
    a = gram_matrix(x, scaled_width(4))
    dependent = gram_matrix(x[:, :2] + 0.1 * torch.randn(64, 2), scaled_width(2))
    independent = gram_matrix(torch.randn(64, 2), scaled_width(2))
    assert mutual_information(a, dependent, 2.0) > mutual_information(a, independent, 2.0)


@pytest.mark.parametrize("alpha", ALPHAS)
def test_rank_deficient_batch_gives_finite_values_and_gradients(alpha):
    torch.manual_seed(4)
    distinct = torch.randn(4, 6)
    for x in (distinct.repeat(8, 1), torch.zeros(32, 6)):  # rank 4 of 32, and rank 1
        x = x.clone().requires_grad_(True)
        z = torch.sigmoid(x[:, :3])
        a, b = gram_matrix(x, scaled_width(6)), gram_matrix(z, scaled_width(3, 0.5))
        total = renyi_entropy(a, alpha) + mutual_information(a, b, alpha)
        total.backward()
        assert torch.isfinite(total)
        assert torch.isfinite(x.grad).all()


def test_alpha_near_one_approaches_the_von_neumann_entropy():
    torch.manual_seed(5)
    a = gram_matrix(torch.randn(32, 3), sigma=scaled_width(3))
    lam = eigenvalues(a)
    von_neumann = -(lam[lam > 0] * torch.log2(lam[lam > 0])).sum().item()
    assert renyi_entropy(a, 1.0).item() == pytest.approx(von_neumann, abs=1e-6)
    gaps = [abs(renyi_entropy(a, 1.0 + d).item() - von_neumann) for d in (1e-1, 1e-2, 1e-3)]
    assert gaps[0] > gaps[1] > gaps[2] and gaps[2] < 1e-2
    assert renyi_entropy(a, 1.0 - 1e-3).item() == pytest.approx(von_neumann, abs=1e-2)
    # S_alpha is non-increasing in alpha.
    values = [renyi_entropy(a, alpha).item() for alpha in ALPHAS]
    assert all(u >= v - 1e-6 for u, v in zip(values, values[1:]))


def test_batched_estimates_equal_one_at_a_time():
    torch.manual_seed(6)
    x = torch.randn(4, 16, 3)
    a = gram_matrix(x, scaled_width(3))
    for alpha in (1.0, 2.0, 3.0):
        batched = renyi_entropy(a, alpha)
        assert batched.shape == (4,)
        torch.testing.assert_close(batched, torch.stack([renyi_entropy(gram_matrix(xi, scaled_width(3)), alpha) for xi in x]))


def test_low_precision_input_is_estimated_in_float32():
    x = torch.randn(16, 3).bfloat16()
    a = gram_matrix(x, scaled_width(3))
    assert a.dtype == torch.float32
    assert renyi_entropy(a, 1.5).dtype == torch.float32


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    torch.manual_seed(7)
    x, z = torch.randn(32, 5), torch.rand(32, 7)
    for alpha in (1.0, 1.5, 2.0):
        cpu = mutual_information(gram_matrix(x, 2.0), gram_matrix(z, 1.0), alpha)
        gpu = mutual_information(gram_matrix(x.cuda(), 2.0), gram_matrix(z.cuda(), 1.0), alpha)
        torch.testing.assert_close(gpu.cpu(), cpu, rtol=1e-4, atol=1e-4)
