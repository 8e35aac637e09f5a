"""Write a PNG frame of a pour or a scoop mid-way (the object's first demonstration).

Example::

    python scripts/render_frame.py --task pour --object cup_tumbler --out pour_frame.png
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from _cli import parse_dataclass_args

from envs.sim.experiments import make_env


@dataclass
class Args:
    task: str = "pour"
    """Which task: "pour" or "scoop"."""
    object: str = ""
    """Object name; empty for the catalogue's first."""
    out: str = "frame.png"
    """PNG path to write."""
    fraction: float = 0.5
    """Where in the executed controller the frame is taken, from 0 (start) to 1 (end)."""
    seed: int = 0
    """Reset seed."""


def parse_args() -> Args:
    return parse_dataclass_args(Args, __doc__)


def main() -> None:
    args = parse_args()
    np.random.seed(args.seed)  # seeding: the reset uses args.seed
    from PIL import Image

    env = make_env(args.task, render_mode="rgb_array")
    name = args.object or env.object_names[0]
    env.reset(seed=args.seed, options={"object": name})
    info = env.execute_psi(env.demonstrations(name)[0], frame_every=1)
    frames = info["frames"]
    frame = frames[min(int(args.fraction * len(frames)), len(frames) - 1)]
    Image.fromarray(frame).save(args.out)
    print(f"wrote {args.out}: {frame.shape[1]}x{frame.shape[0]}, {name}, cost {info['cost']:.3f}")
    env.close()


if __name__ == "__main__":
    main()
