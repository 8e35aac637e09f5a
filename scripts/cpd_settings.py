"""Choose CPD's kernel width ``beta`` and regulariser ``lambda`` on generated shapes.

The shapes are random cups and spatulas from ``generate_cups`` / ``generate_spatulas``
(seed ``--seed``), never the catalogue objects that the experiments transfer to. For
each ``(beta, lambda)`` pair on the grid it measures, with the rank-150 float32 CPD the
shape space uses:

- ``self_max_w``: the largest displacement left when a cloud is registered onto itself
  (metres; the warp of a shape onto itself should be the identity);
- ``landmark_err``: the mean distance between a landmark of the source carried by the
  displacement field and the same landmark on the target (metres): tip and rear corners
  and the handle's end of a spatula, rim, widest point and base centre of a cup. This is
  what the WARP baseline relies on;
- ``nn``: the mean distance from each target point to the warped source (metres), the
  quality of the fit that the shape space encodes.

The landmark error keeps falling as the warp gets stiffer (larger ``beta`` and
``lambda``), towards a warp that is only a translation and a scale and so encodes no
shape, while ``nn`` gets worse; the landmark error alone cannot choose. The rule is
therefore: keep Myronenko & Song's published defaults (``beta=2``, ``lambda=3``, in the
same unit-RMS normalisation as ours) if their ``self_max_w`` is below 1 mm on every
shape, and otherwise take the pair with the lowest mean ``landmark_err`` among those
that pass (if none passes, the lowest ``landmark_err`` of all, with ``identity_met``
false in the JSON). It prints a Markdown table and the chosen pair, and writes JSON with
``--json PATH``.

    python scripts/cpd_settings.py --json results/cpd_settings.json
    python scripts/cpd_settings.py --quick
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from _cli import check_at_least, check_output_paths, parse_dataclass_args, provenance

from envs.objects.cups import generate_cups
from envs.objects.spatulas import HANDLE_THICKNESS, NECK_LENGTH, generate_spatulas
from sst_torch.atomic import atomic_json_dump
from sst_torch.geometry import nn_distances
from sst_torch.registration import CPDConfig, register

#: Myronenko & Song's (2010) defaults of (beta, lambda) for unit-RMS normalised data.
PUBLISHED = (2.0, 3.0)
#: Largest displacement (metres) allowed when a shape is registered onto itself.
IDENTITY_TOL = 1e-3


@dataclass
class Args:
    """Command-line arguments."""

    betas: str = "0.3,0.6,1.0,2.0"
    """Comma-separated kernel widths (normalised units) to try."""
    lambdas: str = "0.5,2.0,3.0,8.0,16.0"
    """Comma-separated regulariser weights to try."""
    n_shapes: int = 5
    """Generated shapes per family; the first is the source of every pair."""
    n_points: int = 1500
    """Points sampled from each shape's volume."""
    rank: int = 150
    """Rank of the low-rank kernel (0: exact solve)."""
    threads: int = 2
    """torch intra-op threads."""
    seed: int = 1000
    """Seed of the generated shapes and of the point sampling."""
    json: str = ""
    """Write the JSON to this path (atomically) as well as printing the table."""
    quick: bool = False
    """Tiny run for the tests: 2 x 2 grid, 3 shapes per family, 300 points."""


def spatula_landmarks(params: dict) -> np.ndarray:
    """Tip corners and centre, rear corners, head centre and handle end (spatula frame)."""
    half_l, half_w, t = params["head_length"] / 2, params["head_width"] / 2, params["head_thickness"]
    angle = np.radians(params["handle_angle"])
    start = np.array([-half_l - NECK_LENGTH, 0.0, 0.5 * HANDLE_THICKNESS * np.cos(angle) + 0.5 * t])
    handle_end = start + params["handle_length"] * np.array([-np.cos(angle), 0.0, np.sin(angle)])
    return np.array(
        [
            [half_l, half_w, 0.0],
            [half_l, -half_w, 0.0],
            [half_l, 0.0, 0.0],
            [-half_l, half_w, t / 2],
            [-half_l, -half_w, t / 2],
            [0.0, 0.0, t / 2],
            handle_end,
        ]
    )


def cup_landmarks(params: dict) -> np.ndarray:
    """Rim at four azimuths, widest point at two, base centre and cavity floor (cup frame)."""
    r_lip, r_max = params["lip_diameter"] / 2, params["max_diameter"] / 2
    rim = [[r_lip * np.cos(a), r_lip * np.sin(a), params["height"]] for a in np.arange(4) * np.pi / 2]
    widest = [[r_max * s, 0.0, params["widest_height"]] for s in (1.0, -1.0)]
    return np.array(rim + widest + [[0.0, 0.0, 0.0], [0.0, 0.0, params["bottom"]]])


def _floats(text: str, flag: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise SystemExit(f"--{flag} {text!r} must be comma-separated numbers, e.g. 0.3,2.0") from None
    if not values or not all(math.isfinite(v) and v > 0 for v in values):
        raise SystemExit(f"--{flag} {text!r} must list at least one finite number above 0, e.g. 0.3,2.0")
    return values


def parse_args() -> Args:
    """The arguments, checked before the grid's registrations start (minutes at the defaults)."""
    args = parse_dataclass_args(Args, __doc__)
    if args.quick:
        args.betas, args.lambdas, args.n_shapes, args.n_points = "0.3,2.0", "2.0,3.0", 3, 300
    _floats(args.betas, "betas")
    _floats(args.lambdas, "lambdas")
    # (2 shapes: one source and one target; a rank of 0 is the exact solve)
    check_at_least(args, {"n_shapes": 2, "n_points": 2, "threads": 1, "rank": 0}, seed="seed")
    check_output_paths(files={"json": args.json or None})
    return args


def evaluate(shapes: list, landmarks, config: CPDConfig, n_points: int, seed: int) -> dict:
    """Self-registration, landmark transfer and fit of ``shapes[0]`` onto the others."""
    clouds = [
        torch.as_tensor(s.sample_volume(n_points, seed=seed + i), dtype=torch.float32)
        for i, s in enumerate(shapes)
    ]
    self_w = []
    for cloud in clouds:
        res = register(cloud, cloud, config=config)
        self_w.append(float(res.displacements.norm(dim=-1).max()))
    # one batch: register() builds the low-rank kernel of the source once for all targets
    res = register(clouds[0], torch.stack(clouds[1:]), config=config)
    lm_src = torch.as_tensor(landmarks(shapes[0].params), dtype=torch.float64)
    moved = lm_src + res.displacement_at(lm_src).to(torch.float64)
    lm_err, nn = [], []
    for i, shape in enumerate(shapes[1:]):
        lm_tgt = torch.as_tensor(landmarks(shape.params), dtype=torch.float64)
        lm_err.append(float((moved[i] - lm_tgt).norm(dim=-1).mean()))
        nn.append(float(nn_distances(clouds[i + 1], res.warped[i]).mean()))
    return {
        "self_max_w": max(self_w),
        "landmark_err": float(np.mean(lm_err)),
        "nn": float(np.mean(nn)),
    }


def main() -> None:
    args = parse_args()
    started = provenance()  # (the code and machine this run starts on)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    families = {
        "cup": (generate_cups(args.n_shapes, seed=args.seed), cup_landmarks),
        "spatula": (generate_spatulas(args.n_shapes, seed=args.seed), spatula_landmarks),
    }
    rows = []
    for beta, lam in itertools.product(_floats(args.betas, "betas"), _floats(args.lambdas, "lambdas")):
        config = CPDConfig(beta=beta, lambda_=lam, low_rank=args.rank or None, dtype=torch.float32, seed=args.seed)
        start = time.perf_counter()
        row = {"beta": beta, "lambda": lam}
        for family, (shapes, landmarks) in families.items():
            for key, value in evaluate(shapes, landmarks, config, args.n_points, args.seed).items():
                row[f"{family}_{key}"] = value
        row["seconds"] = time.perf_counter() - start
        row["self_max_w"] = max(row["cup_self_max_w"], row["spatula_self_max_w"])
        row["landmark_err"] = (row["cup_landmark_err"] + row["spatula_landmark_err"]) / 2
        rows.append(row)
        print(
            f"beta={beta} lambda={lam}: self {row['self_max_w']:.4f} landmark "
            f"{row['landmark_err']:.4f} nn {row['cup_nn']:.4f}/{row['spatula_nn']:.4f} ({row['seconds']:.1f} s)",
            flush=True,
        )
    identity = [r for r in rows if r["self_max_w"] < IDENTITY_TOL]
    published = [r for r in identity if (r["beta"], r["lambda"]) == PUBLISHED]
    chosen = published[0] if published else min(identity or rows, key=lambda r: r["landmark_err"])
    print("\n| beta | lambda | self max |W| (m) | landmark cup / spatula (m) | nn cup / spatula (m) |")
    print("|---|---|---|---|---|")
    for r in rows:
        mark = " **chosen**" if r is chosen else ""
        print(
            f"| {r['beta']} | {r['lambda']}{mark} | {r['self_max_w']:.4f} | {r['cup_landmark_err']:.4f} / "
            f"{r['spatula_landmark_err']:.4f} | {r['cup_nn']:.4f} / {r['spatula_nn']:.4f} |"
        )
    out = {
        "rows": rows,
        "chosen": {"beta": chosen["beta"], "lambda": chosen["lambda"]},
        "identity_met": bool(identity),
        "published_passes": bool(published),
        "args": vars(args),
        "provenance": started,
    }
    print(f"\nchosen: beta={chosen['beta']} lambda={chosen['lambda']}")
    if args.json:
        atomic_json_dump(out, args.json)


if __name__ == "__main__":
    main()
