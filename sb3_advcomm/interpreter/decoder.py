"""The interpreter f^-1_psi: a decoder from one message to a map of the agent's field of view.

SPEC.md section 6 (the paper's appendix "White-Box Analysis"): convolutions, LeakyReLU, 2x
upsampling and zero padding, a last convolution with one channel and a sigmoid; binary
cross-entropy on the cells that matter only, batch 64, validation mAP every 10 epochs, the best
checkpoint kept. Scores are mAP (mean average precision, scikit-learn's ``average_precision_score``).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch as th
from torch import nn
from torch.nn import functional as F
from tqdm.auto import tqdm

from sb3_advcomm.extras import require
from sb3_advcomm.interpreter.samples import MessageSamples


class MessageDecoder(nn.Module):
    """Message ``(batch, F)`` -> logits of the ``fov x fov`` target map ``(batch, fov, fov)``.

    A linear layer (then LeakyReLU) fills a ``channels x s x s`` map; ``blocks`` times
    [3x3 convolution with zero padding, LeakyReLU, 2x nearest upsampling] grow it to
    ``s * 2**blocks >= fov``, halving the channels each block (at least 8); a last 3x3 convolution
    gives one channel, cropped to ``fov x fov``. ``blocks = max(0, floor(log2(fov / 2)))`` and
    ``s = ceil(fov / 2**blocks)`` (2 or 3 for every ``fov >= 2``), so any ``fov`` works, odd ones
    by the crop. ``forward`` returns logits (the loss applies the sigmoid inside the binary
    cross-entropy, which is the same loss computed stably); :meth:`predict_proba` the sigmoid.

    :param message_dim: ``F``, the size of a message
    :param fov: side of the target map
    :param channels: channels of the first map
    """

    def __init__(self, message_dim: int, fov: int, channels: int = 32) -> None:
        super().__init__()
        for name, value in (("message_dim", message_dim), ("fov", fov), ("channels", channels)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        self.message_dim, self.fov, self.channels = int(message_dim), int(fov), int(channels)
        self.blocks = max(0, math.floor(math.log2(fov / 2))) if fov >= 2 else 0
        self.start = math.ceil(fov / 2**self.blocks)
        self.linear = nn.Linear(message_dim, channels * self.start**2)
        layers: list[nn.Module] = []
        width = channels
        for _ in range(self.blocks):
            out = max(8, width // 2)
            layers += [nn.Conv2d(width, out, 3, padding=1), nn.LeakyReLU(), nn.Upsample(scale_factor=2)]
            width = out
        layers.append(nn.Conv2d(width, 1, 3, padding=1))
        self.convs = nn.Sequential(*layers)

    def forward(self, messages: th.Tensor) -> th.Tensor:
        x = F.leaky_relu(self.linear(messages)).view(-1, self.channels, self.start, self.start)
        return self.convs(x)[:, 0, : self.fov, : self.fov]

    def predict_proba(self, messages: th.Tensor) -> th.Tensor:
        """The decoded map: per cell, the probability that the target holds a 1."""
        return th.sigmoid(self(messages))


def masked_bce(logits: th.Tensor, targets: th.Tensor, masks: th.Tensor) -> th.Tensor:
    """Binary cross-entropy averaged over the mask cells; the others add nothing to the loss or its gradient."""
    per_cell = F.binary_cross_entropy_with_logits(logits, targets.to(logits.dtype), reduction="none")
    return th.where(masks, per_cell, th.zeros_like(per_cell)).sum() / masks.sum().clamp(min=1)


class MapScore(NamedTuple):
    """mAP over ``n_scored`` samples, with two references for what knowing nothing scores.

    ``base_rate``: the mean fraction of positives among a scored sample's mask cells.
    ``chance``: the mean expected AP of a random ranking of each scored sample's mask cells (above
    the base rate when masks are small: ``(H_n + (k - 1) / (n - 1) * (n - H_n)) / n`` for ``k``
    positives in ``n`` cells, ``H_n`` the harmonic number).
    """

    map: float
    n_scored: int
    base_rate: float
    chance: float


def mean_average_precision(scores: np.ndarray, targets: np.ndarray, masks: np.ndarray) -> MapScore:
    """mAP: the mean over samples of the average precision of the sample's mask cells.

    For each sample, its mask cells are ranked by ``scores`` (decoded probabilities) and scored
    against ``targets`` with scikit-learn's ``average_precision_score``. A sample whose mask cells
    hold only one class is left out (its AP is undefined with no positive, and 1 for any ranking
    with no negative); ``n_scored`` counts the samples used, and every value is NaN if none is.
    Inputs are ``(n, fov, fov)``.
    """
    sklearn = require("sklearn", "zoo", "the interpreter's mAP")
    average_precision_score = require("sklearn.metrics", "zoo", "the interpreter's mAP").average_precision_score
    scores, targets, masks = (np.asarray(a).reshape(len(a), -1) for a in (scores, targets, masks))
    masks = masks.astype(bool)
    aps, rates, chances = [], [], []
    with sklearn.config_context(skip_parameter_validation=True, assume_finite=True):
        for score, target, mask in zip(scores, targets, masks, strict=True):
            truth = target[mask] > 0
            n, k = truth.size, int(truth.sum())
            if k == 0 or k == n:
                continue
            aps.append(average_precision_score(truth, score[mask]))
            rates.append(k / n)
            harmonic = float(np.sum(1.0 / np.arange(1, n + 1)))
            chances.append((harmonic + (k - 1) / (n - 1) * (n - harmonic)) / n)
    if not aps:
        return MapScore(math.nan, 0, math.nan, math.nan)  # nothing to score
    return MapScore(float(np.mean(aps)), len(aps), float(np.mean(rates)), float(np.mean(chances)))


def decode(decoder: MessageDecoder, messages: np.ndarray, batch_size: int = 4096) -> np.ndarray:
    """Decoded maps ``(n, fov, fov)`` float32 (probabilities) of messages ``(n, F)``."""
    device = next(decoder.parameters()).device
    decoder.eval()
    out = []
    with th.no_grad():
        for start in range(0, len(messages), batch_size):
            chunk = th.as_tensor(messages[start : start + batch_size], dtype=th.float32, device=device)
            out.append(decoder.predict_proba(chunk).cpu().numpy())
    if not out:
        return np.zeros((0, decoder.fov, decoder.fov), dtype=np.float32)
    return np.concatenate(out)


def score(decoder: MessageDecoder, samples: MessageSamples) -> MapScore:
    """:func:`mean_average_precision` of the decoder on ``samples``."""
    return mean_average_precision(decode(decoder, samples.messages), samples.targets, samples.masks)


@dataclass
class FitResult:
    """A trained decoder (its best validation checkpoint) and how training went.

    ``history`` has one row per epoch: ``epoch`` (1-based), ``loss`` (mean training loss) and
    ``validation_map`` (NaN where not evaluated).
    """

    decoder: MessageDecoder
    best_epoch: int
    best_validation: MapScore
    history: list[dict[str, float]] = field(default_factory=list)


def fit_decoder(
    train: MessageSamples,
    validation: MessageSamples,
    epochs: int = 200,
    batch_size: int = 64,
    learning_rate: float = 1e-3,
    eval_every: int = 10,
    channels: int = 32,
    seed: int = 0,
    device: th.device | str = "cpu",
    progress_bar: bool = True,
) -> FitResult:
    """Train a :class:`MessageDecoder` on ``train`` with :func:`masked_bce` and Adam.

    Validation mAP is computed every ``eval_every`` epochs and after the last; the returned decoder
    holds the state with the best one (the first on ties; the last state if no validation sample can
    be scored). Initialisation and batch order follow ``seed``.
    """
    for name, value in (("epochs", epochs), ("batch_size", batch_size), ("eval_every", eval_every)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    if len(train) == 0 or len(validation) == 0:
        raise ValueError(f"train and validation need samples, got {len(train)} and {len(validation)}")
    fov = train.targets.shape[-1]
    with th.random.fork_rng(devices=[]):
        th.manual_seed(seed)
        decoder = MessageDecoder(train.messages.shape[1], fov, channels).to(device)
    optimizer = th.optim.Adam(decoder.parameters(), lr=learning_rate)
    generator = th.Generator().manual_seed(seed)
    messages = th.as_tensor(train.messages, dtype=th.float32, device=device)
    targets = th.as_tensor(train.targets, device=device)
    masks = th.as_tensor(train.masks, dtype=th.bool, device=device)
    unscored = MapScore(math.nan, 0, math.nan, math.nan)
    best_state, best_epoch, best = copy.deepcopy(decoder.state_dict()), epochs, unscored
    history: list[dict[str, float]] = []
    bar = tqdm(range(1, epochs + 1), desc="training the decoder", unit="epoch", disable=not progress_bar)
    for epoch in bar:
        decoder.train()
        total, count = 0.0, 0
        for index in th.randperm(len(train), generator=generator).split(batch_size):
            index = index.to(device)
            loss = masked_bce(decoder(messages[index]), targets[index], masks[index])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            total, count = total + loss.item() * len(index), count + len(index)
        row = {"epoch": epoch, "loss": total / count, "validation_map": math.nan}
        if epoch % eval_every == 0 or epoch == epochs:
            result = score(decoder, validation)
            row["validation_map"] = result.map
            if not math.isnan(result.map) and (math.isnan(best.map) or result.map > best.map):
                best_state, best_epoch, best = copy.deepcopy(decoder.state_dict()), epoch, result
            bar.set_postfix(loss=f"{row['loss']:.4f}", val_mAP=f"{result.map:.3f}")
        history.append(row)
    if not math.isnan(best.map):
        decoder.load_state_dict(best_state)
    decoder.eval()
    return FitResult(decoder, best_epoch, best, history)
