"""Matrix-based Renyi alpha-order entropy and mutual information (Giraldo, Rao & Principe 2014).

The estimator never forms a density. A batch of n samples gives a Gaussian Gram matrix K
[n, n]; A = K / tr(K) is positive semi-definite with unit trace, so its eigenvalues act as a
probability vector and

    S_alpha(A)    = 1/(1 - alpha) log2 sum_i lambda_i(A)^alpha
    S_alpha(A, B) = S_alpha(A o B / tr(A o B))                          (joint: Hadamard product)
    I_alpha(A; B) = S_alpha(A) + S_alpha(B) - S_alpha(A, B)

in bits. This is how SDMB measures I_alpha([S_t, A_t]; Z_t) and H(Z_t) (the terms of paper eqs. 6,
9 and 11). It is a departure from the paper's eq. 8, which writes a density-ratio form
(1/(alpha-1)) log E[(p(r|s,a)/p(r))^alpha] and names no estimator: the Gram-matrix functional
needs no density model of the firing rates (docs/SDMB.md, "Where the paper is ambiguous").

Two facts a caller must keep in mind:
- The estimate depends on the batch size n: 0 <= S_alpha <= log2 n. Values are comparable only
  at a fixed n, so keep the number of samples fixed (SDMB takes a fixed number of tokens).
- The kernel width is a fixed length, not re-estimated per batch (see `scaled_width`).

Every function takes [..., n, d] samples or [..., n, n] matrices (leading dims are a batch of
independent estimates), is differentiable, and runs on whatever device its input is on.
"""

from __future__ import annotations

import math

import torch

ALPHA_ONE_TOL = 1e-4  # |alpha - 1| below this uses the von Neumann limit, where 1/(1 - alpha) blows up
EIGEN_FLOOR = 1e-12  # eigenvalues at or below this are treated as 0 (float64 round-off on a unit-trace matrix)
EIGH_JITTER = 1e-9  # added to the diagonal only when LAPACK / cuSOLVER fails to converge


def scaled_width(dim: int, scale: float = 1.0) -> float:
    """Kernel width sigma = scale * sqrt(dim): the rule used throughout.

    Why this rule: the squared distance between two samples grows linearly with their dimension,
    so sqrt(dim) keeps K's entries in the same range for a 23-d input and a 1024-d layer, and
    `scale` is the per-coordinate length (1.0 for standardised states). Why fixed rather than
    data-adaptive (median distance, Silverman's rule): an adaptive width rescales with the batch,
    which makes the estimate blind to the overall spread of Z, yet spreading or collapsing the
    firing rates is exactly what the entropy and compression terms act on; a fixed width also
    keeps the estimate comparable across training steps and puts no gradient through sigma.
    """
    return scale * math.sqrt(dim)


def gram_matrix(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """Unit-trace Gaussian Gram matrix A = K / tr(K) of the samples x [..., n, d] -> [..., n, n].

    K_ij = exp(-||x_i - x_j||^2 / (2 sigma^2)). Computed in float32 or wider (outside autocast),
    because bf16 Gram entries would swamp the small eigenvalues the entropy depends on.
    """
    with torch.autocast(x.device.type, enabled=False):
        x = x.float() if x.dtype in (torch.float16, torch.bfloat16) else x
        sq_norms = x.pow(2).sum(-1)  # [..., n]
        # ||x_i||^2 + ||x_j||^2 - 2 x_i.x_j, clamped: round-off can make it slightly negative.
        sq_dist = (sq_norms.unsqueeze(-1) + sq_norms.unsqueeze(-2) - 2.0 * x @ x.transpose(-1, -2)).clamp_min(0.0)
        kernel = torch.exp(-sq_dist / (2.0 * sigma**2))  # [..., n, n]
        return _unit_trace(kernel)


def renyi_entropy(a: torch.Tensor, alpha: float) -> torch.Tensor:
    """S_alpha(A) in bits for unit-trace PSD matrices a [..., n, n] -> [...].

    alpha = 2 uses sum_i lambda_i^2 = tr(A^2) = sum_ij A_ij^2 (A is symmetric): no
    eigendecomposition. |alpha - 1| < ALPHA_ONE_TOL gives the von Neumann entropy
    -sum_i lambda_i log2 lambda_i, the alpha -> 1 limit.
    """
    if alpha <= 0:
        raise ValueError(f"alpha must be > 0, got {alpha}")
    if alpha == 2:
        return -torch.log2(a.pow(2).sum((-2, -1)))
    return spectrum_entropy(eigenvalues(a), alpha).to(a.dtype)


def joint_renyi_entropy(a: torch.Tensor, b: torch.Tensor, alpha: float) -> torch.Tensor:
    """S_alpha(A, B) = S_alpha(A o B / tr(A o B)) in bits (Hadamard product) -> [...]."""
    return renyi_entropy(_unit_trace(a * b), alpha)


def mutual_information(a: torch.Tensor, b: torch.Tensor, alpha: float) -> torch.Tensor:
    """I_alpha(A; B) = S(A) + S(B) - S(A, B) in bits, from two unit-trace Gram matrices of the same n samples."""
    return renyi_entropy(a, alpha) + renyi_entropy(b, alpha) - joint_renyi_entropy(a, b, alpha)


def eigenvalues(a: torch.Tensor) -> torch.Tensor:
    """Eigenvalues of symmetric a [..., n, n] -> [..., n] in float64, clamped at 0.

    eigvalsh's gradient, V diag(dL/dlambda) V^T, has no 1/(lambda_i - lambda_j) terms, so
    repeated eigenvalues (a rank-deficient batch) still give finite gradients. float64 keeps
    round-off (~1e-16) far below EIGEN_FLOOR; the cost is nothing at n <= a few hundred.
    """
    a = a.double()
    a = 0.5 * (a + a.transpose(-1, -2))  # exactly symmetric, as eigvalsh assumes
    try:
        lam = torch.linalg.eigvalsh(a)
    except torch.linalg.LinAlgError:  # did not converge (near-degenerate spectrum): a tiny ridge fixes it
        eye = torch.eye(a.shape[-1], dtype=a.dtype, device=a.device)
        lam = torch.linalg.eigvalsh(a + EIGH_JITTER * eye)
    return lam.clamp_min(0.0)


def spectrum_entropy(lam: torch.Tensor, alpha: float) -> torch.Tensor:
    """Renyi entropy in bits of a spectrum lam [..., n] that sums to 1 -> [...] (in lam's dtype).

    Eigenvalues <= EIGEN_FLOOR contribute exactly 0; they are masked with the double-where
    trick so that lambda^alpha (alpha < 1) and lambda log lambda keep finite gradients at 0.
    """
    positive = lam > EIGEN_FLOOR
    safe = torch.where(positive, lam, torch.ones_like(lam))
    if abs(alpha - 1.0) < ALPHA_ONE_TOL:
        return -torch.where(positive, safe * torch.log2(safe), torch.zeros_like(lam)).sum(-1)
    power_sum = torch.where(positive, safe.pow(alpha), torch.zeros_like(lam)).sum(-1)
    return torch.log2(power_sum) / (1.0 - alpha)


def _unit_trace(m: torch.Tensor) -> torch.Tensor:
    """m / tr(m) over the last two dims."""
    return m / torch.diagonal(m, dim1=-2, dim2=-1).sum(-1)[..., None, None]
