"""Benchmark our batched torch CPD against pycpd 2.0.0 and print JSON.

Both register the same pair of default cups (``envs.CUPS[0]`` onto ``envs.CUPS[1]``,
1500 points each, in metres) with the same kernel, regulariser, stopping rule and
iteration budget. pycpd gets its data in centimetres, where its defaults (beta=2,
alpha=2, tolerance=1e-3 on the absolute change of sigma2) converge; in metres it stops
after 2 iterations. Ours gets metres and the same settings converted by
``pycpd_config``, and runs in float32 with a rank-150 kernel; its time includes
building that kernel, pycpd's its constructor. Ours also moves and scales the source
onto the target's centroid and RMS radius before warping (it normalises internally),
which pycpd's warp does itself; ``pycpd_aligned`` runs pycpd on the source so aligned,
which is our problem exactly (``tests/sst_torch/test_pycpd_compat.py``), and reports
how far its warp is from ours.

``*_nn`` is the mean distance from the target's points to the warped source;
``*_nn_reference`` the same from an independent sample of the target cup four times
denser (``reference_floor_nn`` is the target's own sample against it), and
``*_self_max_w`` the largest displacement when the source is registered onto itself
(ideally 0). ``ours_defaults`` is ours with the library's own defaults
(``CPDConfig()``: Myronenko & Song's smoother model and a relative stopping rule),
``ours_refined`` those defaults followed by a second stage with pycpd's kernel from the
first stage's warp and ``sigma2`` (``CPDConfig.refine_beta``; opt-in). Then the
canonical cup (``select_canonical`` over the 12 cups) is registered onto the other 11
in one batch, sharing one low-rank kernel, with the library's defaults (the shape
space's setting; a pycpd config holds for one target's scale only).

    python scripts/bench_cpd.py --json runs/bench_cpd.json
    python scripts/bench_cpd.py --quick
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass, replace

import numpy as np
import torch
from _cli import check_at_least, check_output_paths, parse_dataclass_args, provenance

import envs
from sst_torch.atomic import atomic_json_dump
from sst_torch.geometry import nn_distances, rms_radius, select_canonical
from sst_torch.registration import CPDConfig, LowRankG, pycpd_config, register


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
    """Threads of both implementations: torch's intra-op threads, and the BLAS and OpenMP pools
    numpy (pycpd) calls, limited with threadpoolctl."""
    seed: int = 0
    """Seed of the point sampling and of the randomised eigen-solver."""
    json: str = ""
    """Write the JSON to this path (atomically) as well as printing it."""
    quick: bool = False
    """Tiny run for the tests: 300 points, 20 iterations, 1 repeat, 4 cups in the batch."""


def _cloud(name: str, n: int, seed: int) -> torch.Tensor:
    return torch.as_tensor(envs.get_object(name).sample_volume(n, seed=seed), dtype=torch.float64)


def _pools() -> list[dict]:
    """The BLAS and OpenMP thread pools loaded now, with their thread counts."""
    from threadpoolctl import threadpool_info

    return [{k: p.get(k) for k in ("user_api", "internal_api", "num_threads")} for p in threadpool_info()]


def parse_args() -> Args:
    """The arguments, checked before the first registration."""
    args = parse_dataclass_args(Args, __doc__)
    check_at_least(args, {"n_points": 2, "max_iter": 1, "rank": 0, "repeats": 1, "threads": 1}, seed="seed")
    check_output_paths(files={"json": args.json or None})
    return args


def main() -> None:
    args = parse_args()
    from threadpoolctl import threadpool_limits  # (a BoTorch dependency)

    # pycpd's work is numpy's BLAS calls, which set_num_threads does not limit: without
    # this, pycpd ran on every core while ours had --threads
    with threadpool_limits(limits=args.threads):
        run(args)


def run(args: Args) -> None:
    started = provenance()  # (the code and machine this run starts on)
    if args.quick:
        args.n_points, args.max_iter, args.repeats = 300, 20, 1
    torch.set_num_threads(args.threads)

    # seeding: one block; the samples and the eigen-solver derive from args.seed
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)

    import pycpd

    source = _cloud(envs.CUPS[0], args.n_points, args.seed)
    target = _cloud(envs.CUPS[1], args.n_points, args.seed + 1)
    base = CPDConfig(low_rank=args.rank or None, dtype=torch.float32, seed=args.seed)
    # pycpd's defaults in centimetres (the units pycpd runs in), converted for our metres
    config = pycpd_config(source * 100.0, target * 100.0, max_iterations=args.max_iter, base=base)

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

    # Ours with the library's defaults: Myronenko & Song's smoother kernel and regulariser,
    # and a relative stopping rule.
    defaults = replace(base, max_iter=args.max_iter)
    defaults_s, defaults_res = timed(defaults)

    # Ours refined: the defaults, then a second stage with pycpd's kernel from the first
    # stage's warp and sigma2 (CPDConfig.refine_beta / refine_lambda; not the default).
    refined = replace(defaults, refine_beta=config.beta, refine_lambda=config.lambda_)
    refined_s, refined_res = timed(refined)

    pycpd_times, pycpd_warped, pycpd_iters = [], None, 0
    pycpd.DeformableRegistration(  # warm-up, as ours had (its first call's costs are not its speed)
        X=target.numpy() * 100.0, Y=source.numpy() * 100.0, max_iterations=args.max_iter
    ).register()
    for _ in range(args.repeats):
        start = time.perf_counter()  # its constructor builds G and sigma2: timed, as ours is
        reg = pycpd.DeformableRegistration(
            X=target.numpy() * 100.0, Y=source.numpy() * 100.0, max_iterations=args.max_iter
        )
        warped_cm, _ = reg.register()
        pycpd_times.append(time.perf_counter() - start)
        pycpd_warped, pycpd_iters = torch.as_tensor(warped_cm / 100.0), int(reg.iteration)

    # Our problem exactly: pycpd given the source already moved and scaled onto the
    # target's centroid and RMS radius (what ours does first), its kernel width scaled
    # alike. The warps then differ only by our rank-150 float32 kernel.
    shrink = float(rms_radius(target) / rms_radius(source))
    aligned = (source - source.mean(0)) * shrink + target.mean(0)
    reg = pycpd.DeformableRegistration(
        X=target.numpy() * 100.0, Y=aligned.numpy() * 100.0, beta=2.0 * shrink, max_iterations=args.max_iter
    )
    aligned_warped = torch.as_tensor(reg.register()[0] / 100.0)
    aligned_gap = (aligned_warped - ours_res.warped.double()).norm(dim=-1)
    pycpd_aligned = {
        "iters": int(reg.iteration),
        "nn": float(nn_distances(target, aligned_warped).mean()),
        "ours_gap_max": float(aligned_gap.max()),
        "ours_gap_mean": float(aligned_gap.mean()),
        "note": "pycpd (defaults but beta) on the source moved and scaled onto the target's centroid and RMS "
        "radius, beta=2 cm x R_target/R_source: our problem exactly; ours_gap_* is the distance from its "
        "warp to ours, point by point (m)",
    }

    # The fit judged against an independent, denser sample of the target cup (matching
    # the target's own sample points more closely than two samples match each other is
    # over-fitting), and the warp of the source onto itself (ideally the identity).
    reference = _cloud(envs.CUPS[1], 4 * args.n_points, args.seed + 2)

    def self_max_w(cfg: CPDConfig) -> float:  # the largest displacement of the source onto itself
        return float(register(source, source, config=cfg).displacements.norm(dim=-1).max())

    reg = pycpd.DeformableRegistration(
        X=source.numpy() * 100.0, Y=source.numpy() * 100.0, max_iterations=args.max_iter
    )
    pycpd_self = np.linalg.norm(reg.register()[0] / 100.0 - source.numpy(), axis=1).max()

    cups = list(envs.CUPS) if not args.quick else list(envs.CUPS[:5])
    clouds = [_cloud(name, args.n_points, args.seed + 10 + i) for i, name in enumerate(cups)]
    canon = select_canonical(clouds)
    others = torch.stack([c for i, c in enumerate(clouds) if i != canon]).float()
    batch_cfg = defaults
    start = time.perf_counter()
    lr = None
    if args.rank:
        lr = LowRankG.build(clouds[canon].float(), beta=batch_cfg.beta, k=args.rank, seed=args.seed)
    batch_res = register(clouds[canon].float(), others, config=batch_cfg, low_rank=lr)
    batch_s = time.perf_counter() - start

    pycpd_s = statistics.median(pycpd_times)

    def variant(seconds: float, res, cfg: CPDConfig) -> dict:  # the figures of one of our variants
        return {
            "beta": cfg.beta,
            "lambda": cfg.lambda_,
            "tol": cfg.tol,
            "tol_abs": cfg.tol_abs,
            "s": seconds,
            "speedup": pycpd_s / seconds,
            "iters": int(res.n_iter),
            "nn": float(nn_distances(target, res.warped.double()).mean()),
            "nn_reference": float(nn_distances(reference, res.warped.double()).mean()),
            "self_max_w": self_max_w(cfg),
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
        # pycpd's settings on the pair (source, source): the conversion depends on the target
        "ours_self_max_w": self_max_w(
            pycpd_config(source * 100.0, source * 100.0, max_iterations=args.max_iter, base=base)
        ),
        "pycpd_self_max_w": float(pycpd_self),
        "batched_per_shape_s": batch_s / len(others),
        "batched_iters": batch_res.n_iter.tolist(),
        "batched_nn": [float(nn_distances(o.double(), w.double()).mean()) for o, w in zip(others, batch_res.warped)],
        "ours_lowrank_build_s": build_s,
        "pycpd_aligned": pycpd_aligned,
        "ours_defaults": {
            **variant(defaults_s, defaults_res, defaults),
            "note": "ours with the library's defaults (CPDConfig(): Myronenko & Song's beta=2, lambda=3 in "
            "normalised units, stop on a relative sigma2 change below 1e-2); the batch runs these",
        },
        "ours_refined": {
            "refine_beta": refined.refine_beta,
            "refine_lambda": refined.refine_lambda,
            **variant(refined_s, refined_res, refined),
            "note": "ours (defaults), then a second stage with pycpd's model from the first stage's warp "
            "and sigma2 (CPDConfig.refine_beta, refine_lambda); time includes both kernels; not the default",
        },
        "ours_config": {
            "beta": config.beta, "lambda": config.lambda_, "w": config.w, "tol": config.tol,
            "tol_abs": config.tol_abs, "rank": args.rank, "dtype": "float32",
            "note": "pycpd's defaults (beta=2 cm, alpha=2, tolerance=1e-3 cm^2) converted by pycpd_config",
        },
        "pycpd_units": "centimetres (pycpd defaults beta=2, alpha=2, tolerance=1e-3 converge there; in metres it stops after 2 iterations)",
        "ours_units": "metres (normalised internally)",
        "n_points": args.n_points,
        "max_iter": args.max_iter,
        "pair": [envs.CUPS[0], envs.CUPS[1]],
        "canonical_cup": cups[canon],
        "batch_size": len(others),
        "threads": args.threads,
        "thread_pools": _pools(),  # (what threadpoolctl limited, as it ran: numpy's BLAS among them)
        "repeats": args.repeats,
        "device": "cpu",
        "provenance": started,
    }
    if args.json:
        atomic_json_dump(result, args.json)
    import json

    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
