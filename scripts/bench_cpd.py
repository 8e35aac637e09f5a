"""Benchmark our batched torch CPD against pycpd 2.0.0 and print JSON.

Both register the same pair of default cups (``envs.CUPS[0]`` onto ``envs.CUPS[1]``,
1500 points each, in metres) with the same iteration budget. pycpd gets its data in
centimetres, where its defaults (beta=2, alpha=2, tolerance=1e-3 on sigma2) converge;
in metres it stops after 2 iterations. ``*_nn`` is the mean distance from the target's
points to the warped source; ``*_nn_reference`` the same from an independent sample
of the target cup four times denser (``reference_floor_nn`` is the target's own sample
against it), ``ours_pycpd_model`` our registration with pycpd's kernel width and
regulariser converted to our normalised units (the same model, so the same fit is
expected), and ``*_self_max_w`` the largest displacement when the source is
registered onto itself (ideally 0), and ``ours_refined`` our defaults followed by a
second stage with pycpd's model from the first stage's warp and ``sigma2``
(``CPDConfig.refine_beta``; opt-in). Ours normalises internally and runs in float32
with a rank-150 kernel; its time includes building that kernel. Then the canonical
cup (``select_canonical`` over the 12 cups) is registered onto the other 11 in one
batch, sharing one low-rank kernel.

    python scripts/bench_cpd.py --json runs/bench_cpd.json
    python scripts/bench_cpd.py --quick
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass, replace

import numpy as np
import torch
from _cli import parse_dataclass_args

import envs
from sst_torch.atomic import atomic_json_dump
from sst_torch.geometry import nn_distances, select_canonical
from sst_torch.registration import CPDConfig, LowRankG, register


@dataclass
class Args:
    """Command-line arguments."""

    n_points: int = 1500
    """Points sampled from each cup's volume."""
    max_iter: int = 100
    """EM iteration budget of both implementations."""
    rank: int = 150
    """Rank of our low-rank kernel (0: exact solve)."""
    repeats: int = 3
    """Timed runs of each implementation; the median is reported."""
    threads: int = 2
    """torch intra-op threads."""
    seed: int = 0
    """Seed of the point sampling and of the randomised eigen-solver."""
    json: str = ""
    """Write the JSON to this path (atomically) as well as printing it."""
    quick: bool = False
    """Tiny run for the tests: 300 points, 20 iterations, 1 repeat, 4 cups in the batch."""


def _cloud(name: str, n: int, seed: int) -> torch.Tensor:
    return torch.as_tensor(envs.get_object(name).sample_volume(n, seed=seed), dtype=torch.float64)


def parse_args() -> Args:
    return parse_dataclass_args(Args, __doc__)


def main() -> None:
    args = parse_args()
    if args.quick:
        args.n_points, args.max_iter, args.repeats = 300, 20, 1
    torch.set_num_threads(args.threads)

    # seeding: one block; the samples and the eigen-solver derive from args.seed
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)

    import pycpd

    source = _cloud(envs.CUPS[0], args.n_points, args.seed)
    target = _cloud(envs.CUPS[1], args.n_points, args.seed + 1)
    config = CPDConfig(max_iter=args.max_iter, low_rank=args.rank or None, dtype=torch.float32, seed=args.seed)

    def timed(cfg: CPDConfig):  # median seconds of ``args.repeats`` registrations, and the last result
        times, res = [], None
        for _ in range(args.repeats):
            start = time.perf_counter()
            res = register(source, target, config=cfg)
            times.append(time.perf_counter() - start)
        return statistics.median(times), res

    register(source, target, config=config)  # warm-up (allocator, kernels)
    ours_s, ours_res = timed(config)
    build_start = time.perf_counter()
    if args.rank:
        LowRankG.build(source, beta=config.beta, k=args.rank, seed=args.seed, dtype=torch.float32)
    build_s = time.perf_counter() - build_start

    # Ours with pycpd's model: its kernel width (2 cm) and regulariser (alpha=2, in
    # centimetres) expressed in our normalised units (lengths / R, lambda * R^2, with R
    # the source's RMS radius in cm). This separates the implementation from the choice
    # of model: our defaults (Myronenko & Song's) are a smoother kernel.
    radius_cm = 100.0 * float((source - source.mean(0)).square().sum(-1).mean().sqrt())
    matched = replace(config, beta=2.0 / radius_cm, lambda_=2.0 * radius_cm**2)
    matched_s, matched_res = timed(matched)

    # Ours refined: the defaults, then a second stage with pycpd's kernel from the first
    # stage's warp and sigma2 (CPDConfig.refine_beta / refine_lambda; not the default).
    refined = replace(config, refine_beta=matched.beta, refine_lambda=matched.lambda_)
    refined_s, refined_res = timed(refined)

    pycpd_times, pycpd_warped, pycpd_iters = [], None, 0
    for _ in range(args.repeats):
        reg = pycpd.DeformableRegistration(
            X=target.numpy() * 100.0, Y=source.numpy() * 100.0, max_iterations=args.max_iter
        )
        start = time.perf_counter()
        warped_cm, _ = reg.register()
        pycpd_times.append(time.perf_counter() - start)
        pycpd_warped, pycpd_iters = torch.as_tensor(warped_cm / 100.0), int(reg.iteration)

    # The fit judged against an independent, denser sample of the target cup (matching
    # the target's own sample points more closely than two samples match each other is
    # over-fitting), and the warp of the source onto itself (ideally the identity).
    reference = _cloud(envs.CUPS[1], 4 * args.n_points, args.seed + 2)
    ours_self = register(source, source, config=config).displacements.norm(dim=-1).max()
    reg = pycpd.DeformableRegistration(
        X=source.numpy() * 100.0, Y=source.numpy() * 100.0, max_iterations=args.max_iter
    )
    pycpd_self = np.linalg.norm(reg.register()[0] / 100.0 - source.numpy(), axis=1).max()

    cups = list(envs.CUPS) if not args.quick else list(envs.CUPS[:5])
    clouds = [_cloud(name, args.n_points, args.seed + 10 + i) for i, name in enumerate(cups)]
    canon = select_canonical(clouds)
    others = torch.stack([c for i, c in enumerate(clouds) if i != canon]).float()
    batch_cfg = CPDConfig(max_iter=args.max_iter, low_rank=args.rank or None, dtype=torch.float32, seed=args.seed)
    start = time.perf_counter()
    lr = None
    if args.rank:
        lr = LowRankG.build(clouds[canon].float(), beta=batch_cfg.beta, k=args.rank, seed=args.seed)
    batch_res = register(clouds[canon].float(), others, config=batch_cfg, low_rank=lr)
    batch_s = time.perf_counter() - start

    pycpd_s = statistics.median(pycpd_times)

    def variant(seconds: float, res) -> dict:  # the figures of one of our variants
        return {
            "s": seconds,
            "speedup": pycpd_s / seconds,
            "iters": int(res.n_iter),
            "nn": float(nn_distances(target, res.warped.double()).mean()),
            "nn_reference": float(nn_distances(reference, res.warped.double()).mean()),
        }
    result = {
        "ours_s": ours_s,
        "pycpd_s": pycpd_s,
        "speedup": pycpd_s / ours_s,
        "ours_iters": int(ours_res.n_iter),
        "pycpd_iters": pycpd_iters,
        "ours_nn": float(nn_distances(target, ours_res.warped.double()).mean()),
        "pycpd_nn": float(nn_distances(target, pycpd_warped).mean()),
        "ours_nn_reference": float(nn_distances(reference, ours_res.warped.double()).mean()),
        "pycpd_nn_reference": float(nn_distances(reference, pycpd_warped).mean()),
        "reference_floor_nn": float(nn_distances(reference, target).mean()),
        "ours_self_max_w": float(ours_self),
        "pycpd_self_max_w": float(pycpd_self),
        "batched_per_shape_s": batch_s / len(others),
        "batched_iters": batch_res.n_iter.tolist(),
        "batched_nn": [float(nn_distances(o.double(), w.double()).mean()) for o, w in zip(others, batch_res.warped)],
        "ours_lowrank_build_s": build_s,
        "ours_pycpd_model": {
            "beta": matched.beta,
            "lambda": matched.lambda_,
            **variant(matched_s, matched_res),
            "note": "ours with pycpd's beta=2 cm, alpha=2 converted to normalised units",
        },
        "ours_refined": {
            "refine_beta": refined.refine_beta,
            "refine_lambda": refined.refine_lambda,
            **variant(refined_s, refined_res),
            "self_max_w": float(register(source, source, config=refined).displacements.norm(dim=-1).max()),
            "note": "ours (defaults), then a second stage with pycpd's model from the first stage's warp "
            "and sigma2 (CPDConfig.refine_beta, refine_lambda); time includes both kernels; not the default",
        },
        "ours_config": {"beta": config.beta, "lambda": config.lambda_, "tol": config.tol, "rank": args.rank, "dtype": "float32"},
        "pycpd_units": "centimetres (pycpd defaults beta=2, alpha=2, tolerance=1e-3 converge there; in metres it stops after 2 iterations)",
        "ours_units": "metres (normalised internally)",
        "n_points": args.n_points,
        "max_iter": args.max_iter,
        "pair": [envs.CUPS[0], envs.CUPS[1]],
        "canonical_cup": cups[canon],
        "batch_size": len(others),
        "threads": args.threads,
        "repeats": args.repeats,
        "device": "cpu",
    }
    if args.json:
        atomic_json_dump(result, args.json)
    import json

    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
