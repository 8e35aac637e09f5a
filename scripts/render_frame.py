"""Write a PNG frame of a pour or a scoop mid-way (the object's first demonstration).

Example::

    python scripts/render_frame.py --task pour --object cup_tumbler --out pour_frame.png
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from _cli import check_output_paths, parse_dataclass_args, task_env_id

from envs.sim.experiments import make_env
from sst_torch.atomic import atomic_write_bytes


@dataclass
class Args:
    task: str = "pour"
    """Which task: "pour" or "scoop"."""
    object: str = ""
    """Object name; empty for the catalogue's first."""
    out: str = "frame.png"
    """Image path to write (atomically; its folder is created): PNG, or the format its extension names."""
    fraction: float = 0.5
    """Where in the executed controller the frame is taken, from 0 (start) to 1 (end)."""
    seed: int = 0
    """Reset seed."""


def parse_args() -> Args:
    args = parse_dataclass_args(Args, __doc__)
    task_env_id(args.task)  # an exit naming the tasks there are
    check_output_paths(files={"out": args.out})
    if not 0 <= args.fraction <= 1:
        raise SystemExit(f"--fraction must be in [0, 1]; got {args.fraction}")
    if not 0 <= args.seed < 2**32:  # np.random.seed's range
        raise SystemExit(f"--seed must be in [0, 2**32); got {args.seed}")
    return args


def main() -> None:
    args = parse_args()
    np.random.seed(args.seed)  # seeding: the reset uses args.seed
    from PIL import Image

    out = Path(args.out)
    try:  # before the simulation, so that a bad --out fails at once
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SystemExit(f"--out {args.out}: cannot create its folder ({exc})") from None
    env = make_env(args.task, render_mode="rgb_array")
    name = args.object or env.object_names[0]
    if name not in env.object_names:
        env.close()
        raise SystemExit(f"--object {name!r} is not one of the {args.task} env's objects: {list(env.object_names)}")
    env.reset(seed=args.seed, options={"object": name})
    info = env.execute_psi(env.demonstrations(name)[0], frame_every=1)
    frames = info["frames"]
    frame = frames[min(int(args.fraction * len(frames)), len(frames) - 1)]
    png = io.BytesIO()
    Image.fromarray(frame).save(png, format=Image.registered_extensions().get(out.suffix.lower(), "PNG"))
    atomic_write_bytes(png.getvalue(), out)
    print(f"wrote {args.out}: {frame.shape[1]}x{frame.shape[0]}, {name}, cost {info['cost']:.3f}")
    env.close()


if __name__ == "__main__":
    main()
