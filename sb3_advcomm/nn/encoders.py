"""Encoders of one agent's observation or of the global state: CNNs for grids, MLPs for vectors,
and scaling of bounded observations to [0, 1].

The release's encoder (SPEC.md section 3) is ``conv 8 (4x4, s2, same) -> 16 (4x4, s2, same) ->
32 (3x3, s2, valid)``, ReLU, flatten. Here every layer but the last uses TensorFlow-style "same"
padding and the last one is "valid" when the input is at least as large as its kernel, else "same",
so the same filter list works for any field of view from 4 up (a 16x16 crop gives 32 features).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch as th
from torch import nn

#: One convolution: ``(out_channels, kernel, stride)``.
ConvSpec = tuple[int, int, int]

#: The release's actor encoder (SPEC.md section 3).
PAPER_CNN_FILTERS: tuple[ConvSpec, ...] = ((8, 4, 2), (16, 4, 2), (32, 3, 2))
#: The release's critic encoder of the global state.
PAPER_CRITIC_CNN_FILTERS: tuple[ConvSpec, ...] = ((8, 4, 2), (16, 4, 2), (32, 4, 2))
#: Hidden sizes of the MLP encoder of a vector observation (an env wrapped by ``sb3_advcomm.wrappers``).
VECTOR_HIDDEN: tuple[int, ...] = (64, 64)


def check_filters(name: str, filters: Sequence[Sequence[int]]) -> tuple[ConvSpec, ...]:
    """Validate a filter list: at least one ``(channels, kernel, stride)`` of positive integers."""

    def is_spec(spec: object) -> bool:
        return (
            isinstance(spec, (tuple, list))
            and len(spec) == 3
            and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v > 0 for v in spec)
        )

    if not isinstance(filters, (tuple, list)) or len(filters) == 0 or not all(map(is_spec, filters)):
        raise ValueError(
            f"{name} must be a non-empty list of (channels, kernel, stride) positive integers, got {filters!r}"
        )
    return tuple((int(c), int(k), int(s)) for c, k, s in filters)


def same_padding(size: int, kernel: int, stride: int) -> tuple[int, int, int]:
    """TensorFlow "same" padding: ``(pad_before, pad_after, out_size)`` with ``out = ceil(size/stride)``."""
    out = math.ceil(size / stride)
    total = max((out - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2, out


class ConvEncoder(nn.Module):
    """A stack of ReLU convolutions followed by a flatten: ``(B, C, H, W) -> (B, features_dim)``."""

    def __init__(self, in_channels: int, size: tuple[int, int], filters: Sequence[ConvSpec]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        height, width = size
        for index, (channels, kernel, stride) in enumerate(filters):
            last = index == len(filters) - 1
            padding: tuple[int, int] = (0, 0)
            if last and height >= kernel and width >= kernel:
                height = (height - kernel) // stride + 1
                width = (width - kernel) // stride + 1
            else:
                top, bottom, height = same_padding(height, kernel, stride)
                left, right, width = same_padding(width, kernel, stride)
                if top == bottom and left == right:
                    padding = (top, left)  # symmetric: let the convolution pad (cheaper)
                else:
                    layers.append(nn.ZeroPad2d((left, right, top, bottom)))
            layers.append(nn.Conv2d(in_channels, channels, kernel, stride, padding=padding))
            layers.append(nn.ReLU())
            in_channels = channels
        layers.append(nn.Flatten())
        self.net = nn.Sequential(*layers)
        #: Output features per input.
        self.features_dim = in_channels * height * width

    def forward(self, x: th.Tensor) -> th.Tensor:
        return self.net(x)


def check_hidden(name: str, hidden: Sequence[int]) -> tuple[int, ...]:
    """Validate MLP sizes: a non-empty list of positive integers."""
    if (
        not isinstance(hidden, (tuple, list))
        or len(hidden) == 0
        or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v > 0 for v in hidden)
    ):
        raise ValueError(f"{name} must be a non-empty list of positive integers, got {hidden!r}")
    return tuple(int(v) for v in hidden)


class MlpEncoder(nn.Module):
    """``Linear -> ReLU`` for every hidden size: ``(B, D) -> (B, hidden[-1])``; a vector's CNN."""

    def __init__(self, in_features: int, hidden: Sequence[int]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for size in hidden:
            layers += [nn.Linear(in_features, size), nn.ReLU()]
            in_features = size
        self.net = nn.Sequential(*layers)
        #: Output features per input.
        self.features_dim = in_features

    def forward(self, x: th.Tensor) -> th.Tensor:
        return self.net(x)


def make_encoder(
    shape: tuple[int, ...], filters: Sequence[ConvSpec], hidden: Sequence[int]
) -> ConvEncoder | MlpEncoder:
    """The encoder of one observation of ``shape``: a CNN (``filters``) for ``(C, H, W)``, an MLP
    (``hidden``) for ``(D,)``; any other rank is a ``ValueError``."""
    if len(shape) == 3:
        return ConvEncoder(shape[0], shape[1:], filters)
    if len(shape) == 1:
        return MlpEncoder(shape[0], hidden)
    raise ValueError(f"an observation must be an image (C, H, W) or a vector (D,), got shape {shape}")


class BoundsScaler(nn.Module):
    """Map an observation to ``[0, 1]`` with the space's own bounds: ``(x - low) / (high - low)``.

    Observations stay integers (uint8) until here; our maps hold 0/1 or small counts, not 0..255,
    so dividing by 255 would be wrong. Infinite or empty ranges are left unscaled.
    """

    def __init__(self, low: np.ndarray, high: np.ndarray) -> None:
        super().__init__()
        low = np.asarray(low, dtype=np.float64)
        high = np.asarray(high, dtype=np.float64)
        finite = np.isfinite(low) & np.isfinite(high) & (high > low)
        offset = np.where(finite, low, 0.0)
        scale = np.where(finite, 1.0 / np.where(finite, high - low, 1.0), 1.0)
        self.register_buffer("offset", th.as_tensor(offset, dtype=th.float32), persistent=False)
        self.register_buffer("scale", th.as_tensor(scale, dtype=th.float32), persistent=False)

    def forward(self, x: th.Tensor) -> th.Tensor:
        return (x.float() - self.offset) * self.scale
