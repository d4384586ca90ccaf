"""The Diffusion Policy's noise-prediction network: a 1-D temporal convolutional U-Net with FiLM
conditioning (Chi et al., RSS 2023, "CNN-based" variant), written from the paper's description.

Input: a noisy action sequence [B, horizon, action_dim], the diffusion timestep [B] and the
global condition [B, cond_dim] (the normalised observations of the observation horizon,
flattened). Output: the predicted noise, same shape as the input sequence. Convolutions run
over time (channels = action dimensions). Every residual block modulates its features with a
per-channel scale and bias computed from [timestep embedding, condition] (FiLM). The horizon
must be divisible by 2 ** (len(channels) - 1): each level but the last halves it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
from torch import nn


@dataclass(frozen=True)
class UNetConfig:
    """Sizes of the U-Net."""

    action_dim: int = 7
    cond_dim: int = 0
    """Global condition size (observation horizon x observation size)."""
    channels: tuple[int, ...] = (64, 128, 256)
    """Channels per level; the time axis halves between levels."""
    step_embed_dim: int = 128
    """Size of the diffusion-timestep embedding."""
    kernel_size: int = 5
    groups: int = 8
    """GroupNorm groups (must divide every channel count)."""
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        out = asdict(self)
        out["channels"] = list(self.channels)
        out.pop("extra")
        return out

    @classmethod
    def from_dict(cls, data: dict) -> UNetConfig:
        data = dict(data)
        data["channels"] = tuple(data["channels"])
        return cls(**data)


class _SinusoidalEmbedding(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        scale = math.log(10000) / (half - 1)
        freqs = torch.exp(torch.arange(half, device=t.device, dtype=torch.float32) * -scale)
        angles = t.float()[:, None] * freqs[None, :]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class _ConvBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish."""

    def __init__(self, cin: int, cout: int, kernel: int, groups: int):
        super().__init__(nn.Conv1d(cin, cout, kernel, padding=kernel // 2), nn.GroupNorm(groups, cout), nn.Mish())


class _FiLMResidualBlock(nn.Module):
    """Two conv blocks; between them the condition sets a per-channel scale and bias (FiLM)."""

    def __init__(self, cin: int, cout: int, cond: int, kernel: int, groups: int):
        super().__init__()
        self.first = _ConvBlock(cin, cout, kernel, groups)
        self.second = _ConvBlock(cout, cout, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond, 2 * cout))
        self.skip = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        out = self.first(x)
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        out = self.second(scale * out + bias)
        return out + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """eps_theta(noisy actions, timestep, observation condition); see the module docstring."""

    def __init__(self, config: UNetConfig):
        super().__init__()
        self.config = config
        c = config
        if any(ch % c.groups for ch in c.channels):
            raise ValueError(f"groups {c.groups} must divide every channel count {c.channels}")
        self.step_embedding = nn.Sequential(
            _SinusoidalEmbedding(c.step_embed_dim),
            nn.Linear(c.step_embed_dim, 4 * c.step_embed_dim),
            nn.Mish(),
            nn.Linear(4 * c.step_embed_dim, c.step_embed_dim),
        )
        cond = c.step_embed_dim + c.cond_dim
        dims = [c.action_dim, *c.channels]
        self.down = nn.ModuleList()
        for i, (cin, cout) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
            last = i == len(c.channels) - 1
            self.down.append(
                nn.ModuleList(
                    [
                        _FiLMResidualBlock(cin, cout, cond, c.kernel_size, c.groups),
                        _FiLMResidualBlock(cout, cout, cond, c.kernel_size, c.groups),
                        nn.Conv1d(cout, cout, 3, stride=2, padding=1) if not last else nn.Identity(),
                    ]
                )
            )
        mid = c.channels[-1]
        self.mid = nn.ModuleList([_FiLMResidualBlock(mid, mid, cond, c.kernel_size, c.groups) for _ in range(2)])
        self.up = nn.ModuleList()
        # As in the reference implementation, the skip of the first level is not used: each up
        # level joins the skip of the level below it and upsamples, back to the full horizon.
        for cin, cout in reversed(list(zip(c.channels[:-1], c.channels[1:], strict=True))):
            self.up.append(
                nn.ModuleList(
                    [
                        _FiLMResidualBlock(2 * cout, cin, cond, c.kernel_size, c.groups),
                        _FiLMResidualBlock(cin, cin, cond, c.kernel_size, c.groups),
                        nn.ConvTranspose1d(cin, cin, 4, stride=2, padding=1),
                    ]
                )
            )
        self.head = nn.Sequential(
            _ConvBlock(c.channels[0], c.channels[0], c.kernel_size, c.groups), nn.Conv1d(c.channels[0], c.action_dim, 1)
        )

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """sample [B, T, action_dim], timestep [B] (or a scalar), cond [B, cond_dim] -> [B, T, action_dim]."""
        if not torch.is_tensor(timestep) or timestep.ndim == 0:
            timestep = torch.full((sample.shape[0],), int(timestep), dtype=torch.long, device=sample.device)
        features = torch.cat([self.step_embedding(timestep), cond], dim=-1)
        x = sample.transpose(1, 2)
        skips = []
        for first, second, downsample in self.down:
            x = second(first(x, features), features)
            skips.append(x)
            x = downsample(x)
        for block in self.mid:
            x = block(x, features)
        for first, second, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(second(first(x, features), features))
        return self.head(x).transpose(1, 2)


def parameter_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
