"""The interpreter's pictures: true and decoded maps of every agent over a few time steps (the
paper's appendix figures), one row per agent, two panels (true, decoded) per time step."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from sb3_advcomm.interpreter.samples import MessageSamples

#: Cell colours by group (the paper's red self-interested agent and blue team), masked-out cells grey.
GROUP_CMAPS = {True: "Reds", False: "Blues"}
MASKED_GREY = (0.45, 0.45, 0.45)


def picture_steps(n_steps: int, count: int = 4) -> list[int]:
    """At most ``count`` time steps spread evenly over an episode of ``n_steps`` (step 0 left out)."""
    count = max(1, min(count, n_steps - 1))
    return sorted({min(n_steps - 1, round(n_steps * (k + 1) / (count + 1))) for k in range(count)})


def _panel(values: np.ndarray, mask: np.ndarray, cmap: str) -> np.ndarray:
    """An RGB image of ``values`` in [0, 1]: ``cmap`` on the mask cells, grey elsewhere."""
    rgb = plt.get_cmap(cmap)(0.1 + 0.85 * np.clip(values, 0.0, 1.0))[..., :3]
    rgb[~mask] = MASKED_GREY
    return rgb


def plot_decoded_sequence(
    samples: MessageSamples, decoded: np.ndarray, steps: Sequence[int], path: str | Path, title: str = ""
) -> Path:
    """Rows: agents (self-interested first); per time step in ``steps``, the true target and the
    decoded one side by side. Grey cells lie outside the mask (obstacles, outside the map) and are
    neither trained on nor scored; the agent sits at the centre cell, marked with a dot.

    ``samples`` are every agent's samples of one episode (``decoded`` aligned with them).
    """
    agents = sorted(set(samples.agent.tolist()), key=lambda a: (not samples.self_interested[samples.agent == a][0], a))
    steps = [s for s in steps if np.any(samples.step == s)]
    if not agents or not steps:
        raise ValueError("plot_decoded_sequence needs samples at the requested steps")
    fov = samples.targets.shape[-1]
    figure, axes = plt.subplots(
        len(agents), 2 * len(steps), figsize=(1.3 * 2 * len(steps) + 0.6, 1.4 * len(agents) + 0.6), squeeze=False
    )
    for row, agent in enumerate(agents):
        for col, step in enumerate(steps):
            hit = np.flatnonzero((samples.agent == agent) & (samples.step == step))
            for half, name in enumerate(("true", "decoded")):
                axis = axes[row, 2 * col + half]
                axis.set_xticks([])
                axis.set_yticks([])
                if hit.size == 0:
                    axis.set_axis_off()
                    continue
                i = hit[0]
                values = samples.targets[i] if half == 0 else decoded[i]
                cmap = GROUP_CMAPS[bool(samples.self_interested[i])]
                axis.imshow(_panel(values.astype(np.float64), samples.masks[i], cmap), interpolation="nearest")
                axis.plot(fov // 2, fov // 2, "o", color="black", markeredgecolor="white", markersize=3)
                if row == 0:
                    axis.set_title(f"t={step} {name}", fontsize=8)
                if col == 0 and half == 0:
                    role = "self-int." if samples.self_interested[i] else "team"
                    axis.set_ylabel(f"agent {agent}\n({role})", fontsize=8)
    figure.suptitle(title, fontsize=9)
    figure.tight_layout()
    path = Path(path)
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path
