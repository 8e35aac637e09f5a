"""The paper's evaluation protocol: object splits and paired statistics against WARP.

Use :func:`protocol_splits` to draw the repetitions (shape set, policy set, test set),
and :func:`relative_to_baseline` to turn per-execution costs into the paper's table:
each method's cost minus the baseline's mean cost on the same test object in the same
repetition, as a mean with a 95 % confidence interval (Student t).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy import stats

from sst_torch.errors import ConfigError, InputDataError

__all__ = [
    "Execution",
    "Split",
    "format_mean_ci",
    "mean_ci",
    "prediction_check",
    "protocol_splits",
    "relative_to_baseline",
    "summarise",
    "unpaired_executions",
]


@dataclass(frozen=True)
class Split:
    """One repetition of the protocol.

    Attributes:
        repetition: Index of the repetition.
        shape_set: Objects whose clouds train the shape space.
        policy_set: Objects (a subset of ``shape_set``) with collected policy data.
        test_set: Held-out objects, in none of the above.
    """

    repetition: int
    shape_set: tuple[str, ...]
    policy_set: tuple[str, ...]
    test_set: tuple[str, ...]


def protocol_splits(
    objects: Sequence[str],
    *,
    n_repetitions: int = 5,
    n_shape: int = 7,
    n_policy: int = 4,
    seed: int = 0,
    policy_candidates: Collection[str] | None = None,
) -> list[Split]:
    """Draw the paper's repetitions: 7 shape objects, 4 of them policy objects, the rest test.

    Args:
        objects: The catalogue, e.g. 12 names.
        n_repetitions: Number of repetitions.
        n_shape: Size of the shape data set.
        n_policy: Size of the policy set, drawn from the shape set.
        seed: Seed of the draws; the same seed gives the same splits.
        policy_candidates: Objects that may be policy objects (those with expert
            demonstrations); None allows every object. Each shape set is drawn so that
            it holds at least ``n_policy`` of them.

    Returns:
        One :class:`Split` per repetition; every object not in the shape set is a test
        object.
    """
    objects = tuple(objects)
    if len(set(objects)) != len(objects):
        raise InputDataError(f"object names must be unique; got {objects}")
    if not 0 < n_policy <= n_shape < len(objects):
        raise ConfigError(
            f"need 0 < n_policy ({n_policy}) <= n_shape ({n_shape}) < number of objects "
            f"({len(objects)}), so that at least one object is left to test on"
        )
    if n_repetitions < 1:
        raise ConfigError(f"n_repetitions must be at least 1; got {n_repetitions}")
    eligible = set(objects) if policy_candidates is None else set(policy_candidates)
    if len(eligible & set(objects)) < n_policy:
        raise ConfigError(
            f"only {sorted(eligible & set(objects))} may be policy objects, fewer than "
            f"n_policy={n_policy}; lower n_policy or add demonstrations"
        )
    rng = np.random.default_rng(seed)
    splits = []
    for rep in range(n_repetitions):
        while True:  # redraw shape sets that hold too few possible policy objects
            order = rng.permutation(len(objects))
            shape = tuple(objects[i] for i in order[:n_shape])
            able = [i for i, n in enumerate(shape) if n in eligible]
            if len(able) >= n_policy:
                break
        picks = sorted(rng.choice(able, n_policy, replace=False))
        policy = tuple(shape[i] for i in picks)
        test = tuple(objects[i] for i in order[n_shape:])
        splits.append(Split(rep, shape, policy, test))
    return splits


def mean_ci(values: Iterable[float], *, confidence: float = 0.95) -> tuple[float, float]:
    """Mean and half-width of its Student-t confidence interval.

    Args:
        values: At least one finite value.
        confidence: The interval's coverage, in ``(0, 1)``.

    Returns:
        ``(mean, half_width)``; the half-width is NaN for a single value, whose spread
        is unknown (:func:`format_mean_ci` prints it as ``n/a``).
    """
    x = np.asarray(list(values), dtype=float)
    if x.size == 0:
        raise InputDataError("mean_ci needs at least one value; got none")
    if not np.isfinite(x).all():
        raise InputDataError(f"mean_ci got {int((~np.isfinite(x)).sum())} NaN/inf values")
    if not 0 < confidence < 1:
        raise ConfigError(f"confidence must lie in (0, 1); got {confidence}")
    if x.size == 1:
        return float(x[0]), math.nan
    sem = x.std(ddof=1) / math.sqrt(x.size)
    return float(x.mean()), float(stats.t.ppf(0.5 + confidence / 2, x.size - 1) * sem)


@dataclass(frozen=True)
class Execution:
    """One execution of a method on a test object.

    Attributes:
        repetition: The protocol repetition.
        object: The test object's name.
        method: The method's name, e.g. ``"SST"`` or ``"WARP"``.
        seed: The simulation seed.
        cost: The simulated cost; NaN for a failed execution (the simulation failed, or
            the method gave a non-finite control, which is not run).
        anomaly: Whether the env flagged the simulation as anomalous
            (``info["anomaly"]``: a physically impossible outcome, such as the patty
            pushed through the table top and launched metres away). The cost is kept as
            simulated, but :func:`relative_to_baseline` leaves such executions out
            unless asked, as the cost model leaves them out of its data.
        predicted: The SST cost model's posterior mean at this control on this object's
            latent from its full cloud (NaN when not recorded or the control is not
            finite), whatever method chose
            the control (SST on partial clouds included): set
            against ``cost`` it shows where the model is right and wrong on new objects
            (:func:`prediction_check`).
    """

    repetition: int
    object: str
    method: str
    seed: int
    cost: float
    anomaly: bool = False
    predicted: float = math.nan


def relative_to_baseline(
    executions: Sequence[Execution],
    *,
    baseline: str = "WARP",
    confidence: float = 0.95,
    include_anomalous: bool = False,
    unit: Literal["execution", "object"] = "execution",
    missing_baseline: Literal["raise", "skip"] = "raise",
) -> dict[str, tuple[float, float, int]]:
    """Each method's cost minus the baseline's mean, paired per repetition and object.

    For every execution of a method, the baseline's mean cost on the same object in the
    same repetition is subtracted; the differences are then summarised by
    :func:`mean_ci`. Negative values mean the method beats the baseline.

    With ``unit="execution"`` (the paper's table) every execution counts as one sample.
    The executions of a method on one test object share that object (and, for a
    deterministic policy, the control), so they are not independent, and the interval is
    too narrow for the question "does the method beat the baseline on a new object?".
    ``unit="object"`` first averages the differences of each (repetition, object), and
    summarises those means: one sample per test object, a wider and more honest interval.

    Args:
        executions: All executions, the baseline's included. Executions with a
            non-finite cost are skipped, and so are those flagged anomalous unless
            ``include_anomalous``.
        baseline: The baseline method's name.
        confidence: The interval's coverage.
        include_anomalous: Count executions the env flagged anomalous with their
            simulated cost.
        unit: ``"execution"`` or ``"object"``: what one sample of the interval is.
        missing_baseline: What to do with a method's executions on a (repetition,
            object) where the baseline has no valid execution, so there is nothing to
            pair them with: ``"raise"`` (default) or ``"skip"`` them (count them with
            :func:`unpaired_executions`); with ``"skip"``, a baseline without any valid
            execution leaves every execution unpaired and gives ``{}``.

    Returns:
        ``{method: (mean, half_width, n)}`` for every method other than the baseline
        that has a paired execution; ``n`` counts executions or (repetition, object)
        pairs, as ``unit`` says.

    Raises:
        InputDataError: With ``missing_baseline="raise"``, if the baseline has no valid
            execution at all, or some (repetition, object) of a method has none.
    """
    if unit not in ("execution", "object"):
        raise ConfigError(f"unit={unit!r} is unknown; use 'execution' or 'object'")
    if missing_baseline not in ("raise", "skip"):
        raise ConfigError(f"missing_baseline={missing_baseline!r} is unknown; use 'raise' or 'skip'")
    executions = [e for e in executions if include_anomalous or not e.anomaly]
    base = _baseline_costs(executions, baseline)
    if not base:
        if missing_baseline == "skip":
            return {}
        raise InputDataError(
            f"no valid executions of the baseline {baseline!r} (none ran, or all had a non-finite "
            "cost or were flagged anomalous); run the baseline, pass include_anomalous=True to count "
            "flagged ones, or missing_baseline='skip'"
        )
    diffs: dict[str, dict[tuple[int, str], list[float]]] = {}
    for e in executions:
        if e.method == baseline or not math.isfinite(e.cost):
            continue
        key = (e.repetition, e.object)
        if key not in base:
            if missing_baseline == "skip":
                continue
            raise InputDataError(
                f"{e.method} ran on {e.object!r} in repetition {e.repetition}, but the "
                f"baseline {baseline!r} has no valid execution there (none ran, or all had "
                "a non-finite cost or were flagged anomalous); run the baseline there "
                "(again, with other seeds), pass include_anomalous=True, or "
                "missing_baseline='skip'"
            )
        diffs.setdefault(e.method, {}).setdefault(key, []).append(e.cost - float(np.mean(base[key])))
    out = {}
    for method, groups in diffs.items():
        samples = (
            [d for g in groups.values() for d in g]
            if unit == "execution"
            else [float(np.mean(g)) for g in groups.values()]
        )
        out[method] = (*mean_ci(samples, confidence=confidence), len(samples))
    return out


def _baseline_costs(executions: Sequence[Execution], baseline: str) -> dict[tuple[int, str], list[float]]:
    """The baseline's finite costs, keyed by (repetition, object)."""
    base: dict[tuple[int, str], list[float]] = {}
    for e in executions:
        if e.method == baseline and math.isfinite(e.cost):
            base.setdefault((e.repetition, e.object), []).append(e.cost)
    return base


def unpaired_executions(
    executions: Sequence[Execution], *, baseline: str = "WARP", include_anomalous: bool = False
) -> dict[str, int]:
    """How many valid executions of each method :func:`relative_to_baseline` cannot pair:
    the baseline has no valid execution on their (repetition, object). Executions left
    out anyway (non-finite, or anomalous unless ``include_anomalous``) are not counted;
    only methods with such executions are listed, sorted by name."""
    executions = [e for e in executions if include_anomalous or not e.anomaly]
    base = _baseline_costs(executions, baseline)
    counts = Counter(
        e.method for e in executions
        if e.method != baseline and math.isfinite(e.cost) and (e.repetition, e.object) not in base
    )
    return dict(sorted(counts.items()))


def summarise(
    results: Mapping[str, tuple[float, float, int]], *, baseline: str = "WARP", confidence: float = 0.95
) -> str:
    """The paper's table for one task as Markdown: ``method-W | mean ± ci``.

    Args:
        results: :func:`relative_to_baseline`'s output.
        baseline: Its baseline method (the table's ``-W``).
        confidence: Its ``confidence``, named in the header.
    """
    short = baseline[0]
    lines = [f"| | mean ± {100 * confidence:g}% CI | n |", "|---|---|---|"]
    for method, (mean, ci, n) in results.items():
        lines.append(f"| {method}-{short} | {format_mean_ci(mean, ci)} | {n} |")
    return "\n".join(lines)


def format_mean_ci(mean: float, half_width: float) -> str:
    """``+0.123 ± 0.045``; ``+0.123 ± n/a`` where the interval is unknown (one sample)."""
    return f"{mean:+.3f} ± {half_width:.3f}" if math.isfinite(half_width) else f"{mean:+.3f} ± n/a"


def prediction_check(executions: Sequence[Execution]) -> dict[str, dict[str, float | int]]:
    """How well the recorded predictions (:attr:`Execution.predicted`) match the costs.

    Only executions with a finite cost and prediction that the env did not flag
    anomalous count.

    Returns:
        ``{method: {"n", "predicted", "simulated", "mae", "spearman"}}``: the means of
        the method's predictions and costs, the mean absolute error, and the Spearman
        rank correlation of prediction and cost over the method's executions (NaN for
        fewer than 2 executions or constant values; a method that runs one control per
        object, such as R, varies only between objects). Under ``"all"`` the same over
        every method, where differences between methods and objects weigh in too.
        Methods without a recorded prediction are left out; an empty dict if none has
        one.
    """
    valid = [
        e for e in executions
        if not e.anomaly and math.isfinite(e.cost) and math.isfinite(e.predicted)
    ]
    if not valid:
        return {}

    def summary(group: list[Execution]) -> dict[str, float | int]:
        pred = np.array([e.predicted for e in group])
        cost = np.array([e.cost for e in group])
        varies = len(group) >= 2 and np.ptp(pred) > 0 and np.ptp(cost) > 0
        return {
            "n": len(group),
            "predicted": float(pred.mean()),
            "simulated": float(cost.mean()),
            "mae": float(np.abs(pred - cost).mean()),
            # average ranks for ties, as sst_torch.cost_model.spearman
            "spearman": float(stats.spearmanr(pred, cost).statistic) if varies else math.nan,
        }

    out = {m: summary([e for e in valid if e.method == m]) for m in dict.fromkeys(e.method for e in valid)}
    out["all"] = summary(valid)
    return out
