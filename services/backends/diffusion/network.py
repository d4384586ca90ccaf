"""The Diffusion Policy's noise-prediction network: a 1-D temporal convolutional U-Net with FiLM
conditioning (Chi et al., RSS 2023, "CNN-based" variant), written from the paper's description.

Input: a noisy action sequence [B, horizon, action_dim], the diffusion timestep [B] and the
global condition [B, cond_dim] (the normalised observations of the observation horizon,
flattened), and for a network of several tasks each sample's task index, whose learned
embedding joins the condition. Output: the predicted noise, same shape as the input sequence. Convolutions run
over time (channels = action dimensions). Every residual block modulates its features with a
per-channel scale and bias computed from [timestep embedding, condition] (FiLM). The horizon
must be divisible by 2 ** (len(channels) - 1): each level but the last halves it.

Batch invariance (`ConditionalUnet1D.set_batch_invariant`): CPU and GPU libraries pick their
matrix-multiply and convolution kernels by batch size, so a sample's result moves in the last
bits with the number of samples beside it. In batch-invariant mode the linear and convolution
layers compute each sample as its own matrix product (`torch.bmm`, one fixed-shape product per
sample; convolutions as im2col products), the activations run on samples padded to whole
vectors (vectorised transcendental functions take another code path in a tensor's tail), and
the timestep embedding is computed per sample, so a sample's output is bit-identical whatever
shares its batch. Inference uses it
(services.backends.diffusion.backend); training does not.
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
    tasks: int = 0
    """Tasks the network is conditioned on: a learned embedding per task index joins the
    condition (one network for a suite); 0: none."""
    task_embed_dim: int = 0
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


class _InvariantLayer:
    """A layer that can compute each sample alone (module docstring); off by default."""

    batch_invariant = False


class _Linear(_InvariantLayer, nn.Linear):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.batch_invariant or x.ndim != 2:
            return super().forward(x)
        weight = self.weight.t().unsqueeze(0).expand(x.shape[0], -1, -1)
        return torch.bmm(x.unsqueeze(1), weight).squeeze(1) + self.bias


def _conv_per_sample(x: torch.Tensor, weight: torch.Tensor, bias, stride: int, padding: int) -> torch.Tensor:
    """Conv1d (no dilation, one group) of x [B, cin, T] with weight [cout, cin, k] as one
    im2col matrix product per sample."""
    batch, cin, _ = x.shape
    cout, _, kernel = weight.shape
    cols = nn.functional.pad(x, (padding, padding)).unfold(2, kernel, stride)  # [B, cin, T_out, k]
    cols = cols.permute(0, 1, 3, 2).reshape(batch, cin * kernel, -1)
    out = torch.bmm(weight.reshape(1, cout, cin * kernel).expand(batch, -1, -1), cols)
    return out if bias is None else out + bias[None, :, None]


class _Conv1d(_InvariantLayer, nn.Conv1d):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.batch_invariant:
            return super().forward(x)
        return _conv_per_sample(x, self.weight, self.bias, self.stride[0], self.padding[0])


class _ConvTranspose1d(_InvariantLayer, nn.ConvTranspose1d):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.batch_invariant:
            return super().forward(x)
        # A transposed convolution is a convolution of the input spread `stride` apart with the
        # kernel flipped and its in/out channels swapped, padded by kernel - 1 - padding.
        stride, kernel = self.stride[0], self.kernel_size[0]
        spread = x.new_zeros(x.shape[0], x.shape[1], (x.shape[2] - 1) * stride + 1)
        spread[:, :, ::stride] = x
        weight = self.weight.flip(-1).transpose(0, 1)
        return _conv_per_sample(spread, weight, self.bias, 1, kernel - 1 - self.padding[0])


#: Elementwise CPU kernels run in vectors of up to 2 x 16 floats and finish a tensor's tail (and
#: each thread's share of a tensor over GRAIN elements) with scalar code that rounds differently.
_ROW_ALIGN, _GRAIN = 64, 32768


def _each_sample(fn, x: torch.Tensor) -> torch.Tensor:
    """Elementwise fn on x [B, ...] with every sample's result independent of B: each sample is
    padded to a multiple of _ROW_ALIGN values, and samples go through fn in groups small enough
    for one thread (a sample larger than that alone), so every value takes the vector path, or
    the same split alone and batched."""
    flat = x.reshape(x.shape[0], -1)
    size = flat.shape[1]
    padded = nn.functional.pad(flat, (0, -size % _ROW_ALIGN))
    group = max(1, _GRAIN // padded.shape[1])
    out = torch.cat([fn(padded[i : i + group]) for i in range(0, padded.shape[0], group)])
    return out[:, :size].reshape(x.shape)


class _Mish(_InvariantLayer, nn.Mish):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.batch_invariant:
            return super().forward(x)
        return _each_sample(super().forward, x)


class _SinusoidalEmbedding(_InvariantLayer, nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        if self.batch_invariant:  # a batch shares its timestep when sampling: embed it once
            if bool((t == t[0]).all()):
                return self._embed(t[:1]).expand(t.shape[0], -1)
            return torch.cat([self._embed(t[i : i + 1]) for i in range(t.shape[0])])
        return self._embed(t)

    def _embed(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        scale = math.log(10000) / (half - 1)
        freqs = torch.exp(torch.arange(half, device=t.device, dtype=torch.float32) * -scale)
        angles = t.float()[:, None] * freqs[None, :]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class _ConvBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish."""

    def __init__(self, cin: int, cout: int, kernel: int, groups: int):
        super().__init__(_Conv1d(cin, cout, kernel, padding=kernel // 2), nn.GroupNorm(groups, cout), _Mish())


class _FiLMResidualBlock(nn.Module):
    """Two conv blocks; between them the condition sets a per-channel scale and bias (FiLM)."""

    def __init__(self, cin: int, cout: int, cond: int, kernel: int, groups: int):
        super().__init__()
        self.first = _ConvBlock(cin, cout, kernel, groups)
        self.second = _ConvBlock(cout, cout, kernel, groups)
        self.film = nn.Sequential(_Mish(), _Linear(cond, 2 * cout))
        self.skip = _Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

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
            _Linear(c.step_embed_dim, 4 * c.step_embed_dim),
            _Mish(),
            _Linear(4 * c.step_embed_dim, c.step_embed_dim),
        )
        cond = c.step_embed_dim + c.cond_dim
        if c.tasks:
            # A table lookup: the same for a sample whatever shares its batch.
            self.task_embedding = nn.Embedding(c.tasks, c.task_embed_dim)
            cond += c.task_embed_dim
        dims = [c.action_dim, *c.channels]
        self.down = nn.ModuleList()
        for i, (cin, cout) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
            last = i == len(c.channels) - 1
            self.down.append(
                nn.ModuleList(
                    [
                        _FiLMResidualBlock(cin, cout, cond, c.kernel_size, c.groups),
                        _FiLMResidualBlock(cout, cout, cond, c.kernel_size, c.groups),
                        _Conv1d(cout, cout, 3, stride=2, padding=1) if not last else nn.Identity(),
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
                        _ConvTranspose1d(cin, cin, 4, stride=2, padding=1),
                    ]
                )
            )
        self.head = nn.Sequential(
            _ConvBlock(c.channels[0], c.channels[0], c.kernel_size, c.groups), _Conv1d(c.channels[0], c.action_dim, 1)
        )

    def set_batch_invariant(self, on: bool = True) -> ConditionalUnet1D:
        """Compute each sample of a batch alone, bit-identical whatever shares the batch (module
        docstring); slower per sample than the library's batched kernels on some shapes."""
        for module in self.modules():
            if isinstance(module, _InvariantLayer):
                module.batch_invariant = on
        return self

    def forward(
        self, sample: torch.Tensor, timestep: torch.Tensor, cond: torch.Tensor, task: torch.Tensor | None = None
    ) -> torch.Tensor:
        """sample [B, T, action_dim], timestep [B] (or a scalar), cond [B, cond_dim], and for a
        task-conditioned network task indices [B] -> [B, T, action_dim]."""
        if not torch.is_tensor(timestep) or timestep.ndim == 0:
            timestep = torch.full((sample.shape[0],), int(timestep), dtype=torch.long, device=sample.device)
        parts = [self.step_embedding(timestep), cond]
        if self.config.tasks:
            if task is None:
                raise ValueError(f"this network is conditioned on {self.config.tasks} tasks: pass their indices")
            parts.append(self.task_embedding(torch.as_tensor(task, dtype=torch.long, device=sample.device)))
        features = torch.cat(parts, dim=-1)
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
