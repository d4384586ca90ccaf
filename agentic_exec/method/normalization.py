"""Running input normalisation for the agentic policy's network (docs/training.md, Normaliser).

`RunningNormalizer` keeps a per-feature running mean and variance of everything it has been
shown and maps an input x to clip((x - mean) / sqrt(var + eps), -clip, clip). Its statistics are
registered buffers, so they are part of `state_dict()` and travel inside the checkpoint: the
supervisor that loads a checkpoint normalises exactly as the trainer did.

Contract:
- `update(x)` is the only thing that changes the statistics; nothing updates them implicitly
  (not `forward`, not training mode). The trainer calls it, inference never does.
- Until the first `update` the normaliser is the identity (count 0), so a freshly initialised
  network behaves exactly as one without a normaliser.
- Statistics are float64 (a running mean over millions of decisions must not drift in float32);
  `forward` computes in the input's dtype (float32), the same arithmetic for inference and
  training, so the policy's and the trainer's log-probabilities agree.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

#: Added to the variance before the square root: a feature that has been constant so far (var 0)
#: maps deviations to +-clip instead of dividing by zero.
EPS = 1e-8


def _rows(x, dim: int) -> torch.Tensor:
    """`x` as a float64 CPU tensor [N, dim]."""
    t = x.detach() if isinstance(x, torch.Tensor) else torch.from_numpy(np.asarray(x))
    t = t.to(dtype=torch.float64, device="cpu")
    if t.ndim != 2 or t.shape[1] != dim:
        raise ValueError(f"normaliser update needs rows of {dim} features, got shape {tuple(t.shape)}")
    return t


class RunningNormalizer(nn.Module):
    """Per-feature running mean/variance over `dim` features (dim may be 0: a no-op).

    Buffers: `mean` [dim], `var` [dim] (population variance), `count` [] (samples seen), all
    float64. `update` merges a batch with the parallel-variance formula (Chan et al.), so the
    result does not depend on how the data was split into batches."""

    def __init__(self, dim: int, clip: float = 10.0):
        super().__init__()
        if dim < 0 or not clip > 0:
            raise ValueError(f"RunningNormalizer needs dim >= 0 (got {dim}) and clip > 0 (got {clip})")
        self.dim, self.clip = int(dim), float(clip)
        self.register_buffer("mean", torch.zeros(self.dim, dtype=torch.float64))
        self.register_buffer("var", torch.ones(self.dim, dtype=torch.float64))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))

    @torch.no_grad()
    def update(self, x) -> None:
        """Merge the rows of `x` ([N, dim] tensor or array; N may be 0) into the statistics."""
        x = _rows(x, self.dim)
        n = x.shape[0]
        if n == 0:
            return
        if self.dim == 0:  # nothing to normalise; count anyway so count means "rows seen"
            self.count += n
            return
        batch_mean = x.mean(dim=0)
        batch_var = x.var(dim=0, unbiased=False)
        total = self.count + n
        delta = batch_mean - self.mean
        # M2 (sum of squared deviations) of the union = M2_a + M2_b + delta^2 * n_a * n_b / n
        m2 = self.var * self.count + batch_var * n + delta.square() * self.count * n / total
        self.mean.copy_(self.mean + delta * n / total)
        self.var.copy_(m2 / total)
        self.count.copy_(total)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.dim == 0 or float(self.count) == 0.0:
            return x  # identity until fitted
        mean = self.mean.to(x.dtype)
        std = torch.sqrt(self.var + EPS).to(x.dtype)
        return ((x - mean) / std).clamp(-self.clip, self.clip)

    def extra_repr(self) -> str:
        return f"dim={self.dim}, clip={self.clip}"
