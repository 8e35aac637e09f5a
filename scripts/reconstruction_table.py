"""Reproduce the paper's reconstruction table: PCA against the autoencoder on spatulas.

The canonical spatula is ``select_canonical`` over the smallest training set (the
training sets are nested, so it belongs to all of them). CPD warps it onto 6, 50,
100 and 500 generated spatulas; a 5-dimensional PCA and a 5-dimensional
autoencoder are fitted on each set. Each of 10 novel spatulas is then reconstructed
by the latent fit (``ShapeSpace.encode(partial=True)``, 5 restarts) and scored by the
mean distance from its points to the nearest point of the reconstruction, in metres.
Prints a Markdown table; ``--json PATH`` writes
``{"pca": {"6": [mean, std], ...}, "autoencoder": {...}}`` (std over the novel shapes).

    python scripts/reconstruction_table.py --json runs/reconstruction.json
    python scripts/reconstruction_table.py --quick
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

import numpy as np
import torch
from _cli import check_at_least, check_output_paths, parse_dataclass_args, parse_numbers, provenance

from envs.objects import generate_spatulas
from sst_torch.atomic import atomic_json_dump
from sst_torch.encoders import AutoencoderConfig, AutoencoderEncoder, PCAEncoder
from sst_torch.geometry import nn_distances, select_canonical
from sst_torch.registration import CPDConfig, LowRankG
from sst_torch.shape_space import LatentFitConfig, ShapeSpace, register_all


@dataclass
class Args:
    """Command-line arguments."""

    train_sizes: str = "6,50,100,500"
    """Comma-separated numbers of training spatulas (nested sets)."""
    n_novel: int = 10
    """Novel spatulas the error is measured on (at least 2: the table gives the std over them)."""
    n_points: int = 1000
    """Points sampled from each spatula's volume."""
    n_components: int = 5
    """Latent dimension of both encoders."""
    restarts: int = 5
    """Random restarts of the latent fit."""
    fit_steps: int = 150
    """Adam steps of each latent-fit restart."""
    fit_points: int = 300
    """Points of the novel cloud used by the latent fit (the error uses all)."""
    ae_epochs: int = 1500
    """Autoencoder training epochs."""
    rank: int = 150
    """Rank of the CPD kernel."""
    threads: int = 2
    """torch intra-op threads."""
    seed: int = 0
    """Seed of the generated spatulas, the sampling, the encoders and the fits."""
    json: str = ""
    """Write the JSON to this path (atomically)."""
    quick: bool = False
    """Tiny run for the tests: sizes 6,8; 2 novel; 200 points; short fits."""


def parse_args() -> Args:
    """The arguments, checked before the CPD warps (minutes at the default sizes)."""
    args = parse_dataclass_args(Args, __doc__)
    check_output_paths(files={"json": args.json or None})
    check_at_least(
        args,
        {"n_novel": 2, "n_points": 2, "n_components": 1, "restarts": 1, "fit_steps": 1, "fit_points": 2,
         "ae_epochs": 1, "rank": 1, "threads": 1},
        seed="seed",
    )
    if args.quick:  # (before the checks below, which then hold for the quick sizes too)
        args.train_sizes, args.n_novel, args.n_points = "6,8", 2, 200
        args.fit_steps, args.fit_points, args.ae_epochs = 20, 100, 50
    sizes = parse_numbers(args.train_sizes, "train-sizes", int)  # (a repeated size ran twice, one JSON entry)
    if args.fit_points > args.n_points:  # (was capped at --n-points without a word)
        raise SystemExit(
            f"--fit-points {args.fit_points} is more than the --n-points {args.n_points} sampled per spatula; "
            "give at most --n-points."
        )
    if min(sizes) <= args.n_components:
        raise SystemExit(
            f"--train-sizes {args.train_sizes}: PCA with --n-components {args.n_components} needs more training "
            f"spatulas than that in every set; use sizes above {args.n_components} or a smaller --n-components."
        )
    return args


def main() -> None:
    args = parse_args()
    started = provenance()  # (the code and machine this run starts on)
    sizes = sorted(parse_numbers(args.train_sizes, "train-sizes", int))  # (checked in parse_args)
    torch.set_num_threads(args.threads)

    # seeding: one block; every random choice below derives from args.seed
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)

    spatulas = generate_spatulas(sizes[-1] + args.n_novel, seed=args.seed)
    clouds = [
        torch.as_tensor(s.sample_volume(args.n_points, seed=args.seed + i), dtype=torch.float64)
        for i, s in enumerate(spatulas)
    ]
    train, novel = clouds[: sizes[-1]], torch.stack(clouds[sizes[-1] :])
    canon = select_canonical(train[: sizes[0]])
    canonical = train[canon]
    cpd = CPDConfig(low_rank=args.rank, dtype=torch.float32, seed=args.seed)
    start = time.monotonic()  # (the warps alone: the kernel and the registrations)
    low_rank = LowRankG.build(canonical, beta=cpd.beta, k=args.rank, seed=args.seed, dtype=torch.float32)
    warps = register_all(canonical, train, cpd=cpd, low_rank=low_rank, batch_size=16).double()
    warp_s = time.monotonic() - start

    gen = torch.Generator().manual_seed(args.seed)
    subsets = torch.stack([torch.randperm(args.n_points, generator=gen)[: args.fit_points] for _ in novel])
    fit = LatentFitConfig(n_restarts=args.restarts, n_steps=args.fit_steps, seed=args.seed)
    table: dict[str, dict[str, list[float]]] = {"pca": {}, "autoencoder": {}}
    for n in sizes:
        for kind in table:
            if kind == "pca":
                encoder = PCAEncoder(args.n_components)
            else:
                encoder = AutoencoderEncoder(
                    args.n_components, config=AutoencoderConfig(epochs=args.ae_epochs, seed=args.seed)
                )
            space = ShapeSpace.from_warps(
                canonical, warps[:n], encoder=encoder, cpd=cpd, low_rank=low_rank, canonical_index=canon
            )
            observed = torch.stack([c[idx] for c, idx in zip(novel, subsets)])
            theta = space.encode(observed, partial=True, fit=fit)
            errors = nn_distances(novel, space.decode(theta)).mean(-1)
            table[kind][str(n)] = [float(errors.mean()), float(errors.std())]

    lines = [
        f"| training spatulas | {' | '.join(str(n) for n in sizes)} |",
        f"|---|{'---|' * len(sizes)}",
    ]
    for kind, row in table.items():
        cells = " | ".join(f"{row[str(n)][0]:.4f} ± {row[str(n)][1]:.4f}" for n in sizes)
        lines.append(f"| {kind} | {cells} |")
    print("\n".join(lines))
    print(
        f"\nmean per-point reconstruction error (m) on {len(novel)} novel spatulas; "
        f"k={args.n_components}, {args.restarts} restarts; canonical = training spatula {canon}; "
        f"warps {warp_s:.1f} s, total {time.monotonic() - start:.1f} s"
    )
    report = {**table, "provenance": started}
    if args.json:
        atomic_json_dump(report, args.json)
    else:
        print(json.dumps(report))


if __name__ == "__main__":
    main()
