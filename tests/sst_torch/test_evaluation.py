"""Tests of the evaluation protocol's splits and paired statistics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from sst_torch.errors import ConfigError, InputDataError
from sst_torch.evaluation import (
    Execution,
    format_mean_ci,
    mean_ci,
    prediction_check,
    protocol_splits,
    relative_to_baseline,
    summarise,
    unpaired_executions,
)

NAMES = [f"obj{i}" for i in range(12)]


def test_splits_follow_the_protocol_and_are_seeded():
    splits = protocol_splits(NAMES, seed=3)
    assert len(splits) == 5
    for s in splits:
        assert len(s.shape_set) == 7 and len(s.policy_set) == 4 and len(s.test_set) == 5
        assert set(s.policy_set) <= set(s.shape_set)
        assert not set(s.test_set) & set(s.shape_set)
        assert set(s.shape_set) | set(s.test_set) == set(NAMES)
    assert splits == protocol_splits(NAMES, seed=3)
    assert splits != protocol_splits(NAMES, seed=4)
    assert len({s.test_set for s in splits}) > 1


def test_policy_objects_come_from_the_candidates():
    able = NAMES[:6]
    for s in protocol_splits(NAMES, seed=2, policy_candidates=able):
        assert set(s.policy_set) <= set(able) & set(s.shape_set)
    with pytest.raises(ConfigError, match="n_policy"):
        protocol_splits(NAMES, policy_candidates=NAMES[:3])


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"n_shape": 12}, r"n_policy \(4\) <= n_shape \(12\) < number of objects \(12\)"),
        ({"n_policy": 8}, r"n_policy \(8\) <= n_shape \(7\)"),
        ({"n_policy": 0}, r"need 0 < n_policy \(0\)"),
        ({"n_repetitions": 0}, r"n_repetitions must be at least 1; got 0"),
    ],
)
def test_bad_split_settings(kw, match):
    with pytest.raises(ConfigError, match=match):
        protocol_splits(NAMES, **kw)


def test_mean_ci_matches_the_t_interval():
    x = np.array([0.1, 0.4, 0.35, 0.8, 0.2])
    mean, half = mean_ci(x)
    lo, hi = stats.t.interval(0.95, len(x) - 1, loc=x.mean(), scale=stats.sem(x))
    assert mean == pytest.approx(x.mean())
    assert half == pytest.approx((hi - lo) / 2)
    # one sample: its spread is unknown, not zero
    single = mean_ci([0.3])
    assert single[0] == 0.3 and math.isnan(single[1])
    assert format_mean_ci(*single) == "+0.300 ± n/a"
    assert format_mean_ci(mean, half) == f"{mean:+.3f} ± {half:.3f}"
    assert summarise({"SST": (-0.3, math.nan, 1)}) == "| | mean ± 95% CI | n |\n|---|---|---|\n| SST-W | -0.300 ± n/a | 1 |"
    with pytest.raises(InputDataError, match="at least one"):
        mean_ci([])
    with pytest.raises(InputDataError, match="NaN"):
        mean_ci([0.1, float("nan")])


def test_relative_to_baseline_pairs_per_object_and_repetition():
    ex = []
    # WARP costs 0.8 on A and 0.2 on B; SST costs 0.1 less on each, FSST the same as WARP.
    for obj, warp in [("A", 0.8), ("B", 0.2)]:
        for s in range(4):
            ex.append(Execution(0, obj, "WARP", s, warp + (0.01 if s % 2 else -0.01)))
            ex.append(Execution(0, obj, "SST", 100 + s, warp - 0.1))
            ex.append(Execution(0, obj, "FSST", 200 + s, warp))
    ex.append(Execution(0, "A", "SST", 999, float("nan")))  # skipped
    out = relative_to_baseline(ex)
    assert set(out) == {"SST", "FSST"}
    assert out["SST"][0] == pytest.approx(-0.1) and out["SST"][2] == 8
    assert out["SST"][1] == pytest.approx(0.0, abs=1e-12)
    assert out["FSST"][0] == pytest.approx(0.0, abs=1e-12)
    assert "SST-W | -0.100" in summarise(out)


def test_anomalous_executions_are_left_out_unless_asked():
    ex = [Execution(0, "A", "WARP", s, 0.4) for s in range(3)]
    ex += [Execution(0, "A", "SST", 10 + s, 0.3) for s in range(3)]
    ex.append(Execution(0, "A", "SST", 99, 12.0, anomaly=True))  # patty launched through the table
    ex.append(Execution(0, "A", "WARP", 98, 9.0, anomaly=True))
    only_anomalous = [Execution(0, "B", "WARP", 0, 9.0, anomaly=True), Execution(0, "B", "SST", 1, 0.3)]
    with pytest.raises(InputDataError, match="flagged anomalous"):
        relative_to_baseline(ex + only_anomalous)
    out = relative_to_baseline(ex)
    assert out["SST"][0] == pytest.approx(-0.1) and out["SST"][2] == 3
    counted = relative_to_baseline(ex, include_anomalous=True)
    warp_mean = (3 * 0.4 + 9.0) / 4
    assert counted["SST"][2] == 4
    assert counted["SST"][0] == pytest.approx((3 * 0.3 + 12.0) / 4 - warp_mean)


def test_missing_baseline_is_an_error():
    ex = [Execution(0, "A", "WARP", 0, 0.5), Execution(0, "B", "SST", 1, 0.1)]
    with pytest.raises(InputDataError, match="'B'"):
        relative_to_baseline(ex)
    with pytest.raises(InputDataError, match="baseline"):
        relative_to_baseline([Execution(0, "A", "SST", 0, 0.5)])


def test_missing_baseline_can_be_skipped_and_counted():
    # WARP's only execution on B was flagged anomalous: SST's two there have no pair
    ex = [
        Execution(0, "A", "WARP", 0, 0.5), Execution(0, "A", "SST", 1, 0.1),
        Execution(0, "B", "WARP", 2, 0.0, anomaly=True), Execution(0, "B", "SST", 3, 0.2),
        Execution(0, "B", "SST", 4, 0.3), Execution(0, "B", "R", 5, math.nan),
        Execution(0, "B", "R", 6, 0.9, anomaly=True),
    ]
    with pytest.raises(InputDataError, match="missing_baseline='skip'"):
        relative_to_baseline(ex)
    skipped = relative_to_baseline(ex, missing_baseline="skip")
    assert skipped == {"SST": (pytest.approx(-0.4), pytest.approx(math.nan, nan_ok=True), 1)}
    # the failed and the anomalous R executions are left out anyway, so not counted
    assert unpaired_executions(ex) == {"SST": 2}
    # counted with the anomalous ones, WARP's 0.0 on B pairs them all
    assert unpaired_executions(ex, include_anomalous=True) == {}
    assert relative_to_baseline(ex, include_anomalous=True)["SST"][0] == pytest.approx((-0.4 + 0.2 + 0.3) / 3)
    # no valid baseline execution at all: an error by default, nothing paired when skipping
    no_warp = [e for e in ex if e.method != "WARP"]
    with pytest.raises(InputDataError, match="no valid executions of the baseline 'WARP'"):
        relative_to_baseline(no_warp)
    # every WARP execution finite but flagged: the message said "no finite executions"
    flagged = no_warp + [Execution(0, "A", "WARP", 7, 0.5, True)]
    with pytest.raises(InputDataError, match="flagged anomalous.*include_anomalous=True"):
        relative_to_baseline(flagged)
    assert relative_to_baseline(no_warp, missing_baseline="skip") == {}
    assert unpaired_executions(no_warp) == {"SST": 3}
    with pytest.raises(ConfigError, match="missing_baseline='drop'"):
        relative_to_baseline(ex, missing_baseline="drop")


def test_per_object_interval_counts_one_sample_per_test_object():
    # SST beats WARP by 0.3 on A and loses by 0.1 on B, identically on all 10 executions:
    # per execution the interval is narrow (n=20), per object it spans both (n=2).
    ex = []
    for obj, delta in [("A", -0.3), ("B", 0.1)]:
        for s in range(10):
            ex.append(Execution(0, obj, "WARP", s, 0.5 + (0.02 if s % 2 else -0.02)))
            ex.append(Execution(0, obj, "SST", 100 + s, 0.5 + delta + 0.01 * (s % 3)))
    per_execution = relative_to_baseline(ex)["SST"]
    per_object = relative_to_baseline(ex, unit="object")["SST"]
    assert per_execution[2] == 20 and per_object[2] == 2
    assert per_object[0] == pytest.approx(per_execution[0])  # equal group sizes: the same mean
    means = [-0.3 + 0.01 * 9 / 10, 0.1 + 0.01 * 9 / 10]
    assert per_object[:2] == pytest.approx(mean_ci(means))
    assert per_object[1] > 5 * per_execution[1]
    with pytest.raises(ConfigError, match="unit='repetition'"):
        relative_to_baseline(ex, unit="repetition")


def test_prediction_check_compares_predicted_and_simulated_costs():
    nan = float("nan")
    ex = [
        Execution(0, "A", "WARP", 1, 0.8, predicted=0.6),
        Execution(0, "A", "WARP", 2, 0.4, predicted=0.5),
        Execution(0, "A", "SST", 1, 0.1, predicted=0.2),
        Execution(0, "A", "SST", 2, 0.3, predicted=0.3),
        Execution(0, "A", "SST", 3, 9.0, anomaly=True, predicted=0.3),  # left out
        Execution(0, "A", "R", 1, nan, predicted=0.3),  # failed simulation: left out
        Execution(0, "A", "FSST", 1, 0.5),  # no prediction recorded: left out
    ]
    check = prediction_check(ex)
    assert set(check) == {"WARP", "SST", "all"}
    assert check["WARP"] == pytest.approx({"n": 2, "predicted": 0.55, "simulated": 0.6, "mae": 0.15, "spearman": 1.0})
    assert check["SST"] == pytest.approx({"n": 2, "predicted": 0.25, "simulated": 0.2, "mae": 0.05, "spearman": 1.0})
    assert check["all"]["n"] == 4 and check["all"]["mae"] == pytest.approx(0.1)
    # predictions 0.6, 0.5, 0.2, 0.3 against costs 0.8, 0.4, 0.1, 0.3: ranks agree
    assert check["all"]["spearman"] == pytest.approx(1.0)
    flipped = [Execution(0, "A", "SST", i, c, predicted=1 - c) for i, c in enumerate([0.1, 0.5, 0.9])]
    assert prediction_check(flipped)["all"]["spearman"] == pytest.approx(-1.0)
    # ties get average ranks (as the library's spearman): 0.8333 for these
    tied = [Execution(0, "A", "SST", i, c, predicted=p) for i, (p, c) in enumerate([(1, 1), (2, 3), (2, 2), (3, 3)])]
    assert prediction_check(tied)["SST"]["spearman"] == pytest.approx(5 / 6)
    # one control per object (R): a constant prediction has no rank correlation
    same = [Execution(0, "A", "R", i, c, predicted=0.4) for i, c in enumerate([0.1, 0.5, 0.9])]
    assert math.isnan(prediction_check(same)["R"]["spearman"])
    assert prediction_check([Execution(0, "A", "SST", 1, 0.1)]) == {}
    one = prediction_check([Execution(0, "A", "SST", 1, 0.1, predicted=0.2)])
    assert one["all"]["n"] == 1 and math.isnan(one["all"]["spearman"])
