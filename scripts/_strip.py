"""A PNG strip of rendered frames of one execution, shared by the demo and transfer scripts."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import torch

from sst_torch.atomic import atomic_write_bytes


def save_strip(frames: list[np.ndarray], n: int, path: Path) -> None:
    """A horizontal strip of ``n >= 1`` evenly spaced frames, written atomically as PNG."""
    from PIL import Image

    if n < 1 or not frames:
        raise ValueError(f"a strip needs n >= 1 and at least one frame; got n={n} and {len(frames)} frames")
    picks = np.linspace(0, len(frames) - 1, n).round().astype(int)
    strip = np.concatenate([frames[i] for i in picks], axis=1)
    png = io.BytesIO()
    Image.fromarray(strip).save(png, format="PNG")
    atomic_write_bytes(png.getvalue(), path)


def render_strip(env_id: str, name: str, psi: torch.Tensor, *, seed: int, frames: int, path: Path,
                 env_kwargs: dict | None = None) -> float:
    """Execute metric ``psi`` on object ``name`` (reset seed ``seed``; the env made with
    ``env_kwargs``, as a runner job's) with rendering, write a strip of ``frames`` frames
    to ``path``, and return the execution's cost.

    The control takes the runner's path (metric psi -> float32 action -> metric psi), so
    the rendered execution is the one the runner scored.
    """
    import gymnasium as gym

    import envs  # noqa: F401  (registers the ids)

    env = gym.make(env_id, render_mode="rgb_array", **(env_kwargs or {}))
    try:
        env.reset(seed=seed, options={"object": name})
        u = env.unwrapped
        action = np.asarray(u.psi_to_action(psi.numpy().astype(np.float64)), dtype=np.float32)
        info = u.execute_psi(u.action_to_psi(action.astype(np.float64)), frame_every=4)
    finally:
        env.close()
    save_strip(info["frames"], frames, path)
    return float(info["cost"])
