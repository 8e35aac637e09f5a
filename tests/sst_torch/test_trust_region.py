"""Tests of :mod:`sst_torch.trust_region` and of trust-region UCB collection."""

from __future__ import annotations

import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

import sst_toy_env  # noqa: E402, F401  (registers the toy env)
from sst_toy_env import ENV_ID, OBJECTS, PSI_HIGH, PSI_LOW, ToyPourEnv  # noqa: E402

from sst_torch.acquisition import AcquisitionConfig, CollectionConfig, Dataset, _trust_region, collect  # noqa: E402
from sst_torch.cost_model import CostModel, CostModelConfig, latent_bounds  # noqa: E402
from sst_torch.errors import ConfigError, InputDataError  # noqa: E402
from sst_torch.runner import Runner, RunnerConfig  # noqa: E402
from sst_torch.trust_region import TrustRegionConfig, region_box, region_length  # noqa: E402

D = torch.float64
PSI_BOUNDS = torch.tensor(np.stack([PSI_LOW, PSI_HIGH]), dtype=D)
THETA = {name: torch.tensor(rh, dtype=D) * 10 for name, rh in OBJECTS.items()}
FAST = AcquisitionConfig(num_restarts=2, raw_samples=64, mc_samples=64)


def test_config_is_validated() -> None:
    for bad in (dict(length_init=0.0), dict(length_min=math.nan), dict(length_max=True),
                dict(length_init=2.0), dict(length_min=0.9), dict(success_tolerance=0),
                dict(failure_tolerance=1.5), dict(failure_tolerance=False)):
        with pytest.raises(ConfigError, match="TrustRegionConfig"):
            TrustRegionConfig(**bad)
    cfg = TrustRegionConfig()
    assert cfg.failures_allowed(1) == 6 and cfg.failures_allowed(2) == 3 and cfg.failures_allowed(8) == 1
    assert TrustRegionConfig(failure_tolerance=4).failures_allowed(1) == 4
    with pytest.raises(ConfigError, match="trust_region"):
        CollectionConfig(env_id=ENV_ID, trust_region=True)


def test_region_length_follows_turbo_rules() -> None:
    cfg = TrustRegionConfig()
    assert region_length(1.0, [], config=cfg, q=1) == 0.8
    better = [torch.tensor([0.9 - 0.1 * i]) for i in range(3)]
    assert region_length(1.0, better, config=cfg, q=1) == 1.6  # doubled after 3 successes
    assert region_length(1.0, better * 2, config=cfg, q=1) == 1.6  # capped at length_max
    worse = [torch.tensor([2.0])] * 6
    assert region_length(1.0, worse, config=cfg, q=1) == 0.4  # halved after 6 failures
    assert region_length(1.0, worse[:5], config=cfg, q=1) == 0.8
    # a success resets the failure count; an improvement below 1e-3 relative is a failure
    assert region_length(1.0, worse[:5] + [torch.tensor([0.5])] + worse[:5], config=cfg, q=1) == 0.8
    assert region_length(1.0, [torch.tensor([0.9999])] * 6, config=cfg, q=1) == 0.4
    # NaN (left out of the model) counts as no improvement; a batch counts as one round
    assert region_length(1.0, [torch.tensor([math.nan, 3.0])] * 3, config=cfg, q=2) == 0.4
    # shrinking below length_min restarts at length_init: 0.8 / 2^7 < 0.5^7
    assert region_length(1.0, worse * 7, config=cfg, q=1) == 0.8
    assert region_length(1.0, worse * 6, config=cfg, q=1) == pytest.approx(0.8 / 64)
    # no usable cost before: the first finite one improves, and later ones must beat it
    assert region_length(math.inf, [torch.tensor([5.0]), torch.tensor([4.0]), torch.tensor([3.0])],
                         config=cfg, q=1) == 1.6
    assert region_length(math.inf, [torch.tensor([5.0])] * 3, config=cfg, q=1) == 0.8
    # a batch improves if its best finite cost does; exactly 1e-3 relative is not enough
    assert region_length(1.0, [torch.tensor([math.nan, 0.9 - 0.1 * i]) for i in range(3)], config=cfg, q=2) == 1.6
    assert region_length(1.0, [torch.tensor([0.999])] * 6, config=cfg, q=1) == 0.4
    # the success count restarts after each doubling
    wide = TrustRegionConfig(length_max=10.0)
    assert region_length(1.0, [torch.tensor([0.9 - 0.1 * i]) for i in range(6)], config=wide, q=1) == 3.2
    with pytest.raises(InputDataError, match="start_best is NaN"):
        region_length(math.nan, [], config=cfg, q=1)
    # q=0 was a bare ZeroDivisionError; numpy integers are integers
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ConfigError, match=rf"q={bad!r} must be an integer >= 1"):
            region_length(1.0, [], config=cfg, q=bad)
    assert cfg.failures_allowed(np.int64(2)) == 3


def test_region_box_is_centred_scaled_and_clipped() -> None:
    bounds = torch.tensor([[0.0, 0.0, -1.0], [1.0, 2.0, 1.0]], dtype=D)
    box = region_box(torch.tensor([0.5, 1.0, 0.0]), 0.2, bounds)
    torch.testing.assert_close(box, torch.tensor([[0.4, 0.8, -0.2], [0.6, 1.2, 0.2]], dtype=D))
    # near a bound the box is clipped, not shifted
    box = region_box(torch.tensor([0.95, 1.0, 0.0]), 0.2, bounds)
    assert box[1, 0] == 1.0 and box[0, 0] == pytest.approx(0.85)
    # lengthscales weight the sides, rescaled to geometric mean 1 (the cube's volume)
    centre = torch.tensor([0.5, 1.0, 0.0])
    box = region_box(centre, 0.2, bounds, lengthscales=torch.tensor([2.0, 0.5, 1.0]))
    fraction = (box[1] - box[0]) / (bounds[1] - bounds[0])
    torch.testing.assert_close(fraction, torch.tensor([0.4, 0.1, 0.2], dtype=D))
    # ... after clamping to TuRBO's [0.005, 2]: a lengthscale of 40 counts as 2
    torch.testing.assert_close(region_box(centre, 0.2, bounds, lengthscales=torch.tensor([40.0, 0.5, 1.0])), box)
    # length and lengthscales are fractions of the GP's box (widths), not of the object's bounds
    box = region_box(centre, 0.1, bounds, widths=torch.tensor([2.0, 4.0, 4.0]))
    torch.testing.assert_close(box, torch.tensor([[0.4, 0.8, -0.2], [0.6, 1.2, 0.2]], dtype=D))
    for kwargs in (dict(lengthscales=torch.tensor([1.0, 0.0, 1.0])), dict(lengthscales=torch.ones(2))):
        with pytest.raises(InputDataError, match="lengthscales"):
            region_box(centre, 0.2, bounds, **kwargs)
    with pytest.raises(InputDataError, match="widths"):
        region_box(centre, 0.2, bounds, widths=torch.tensor([1.0, -1.0, 1.0]))
    with pytest.raises(InputDataError, match="length"):
        region_box(torch.tensor([0.5, 1.0, 0.0]), 0.0, bounds)
    with pytest.raises(InputDataError, match=r"bounds must be ordered \(lower <= upper\); in dims \[0, 1, 2\]"):
        region_box(torch.tensor([0.5, 1.0, 0.0]), 0.2, bounds.flip(0))
    with pytest.raises(InputDataError, match=r"a `2 x 3` tensor \(lower, upper\), as center has 3 dims; got shape"):
        region_box(torch.tensor([0.5, 1.0, 0.0]), 0.2, bounds[:, :2])


def test_psi_lengthscales_of_the_fitted_kernel() -> None:
    rng = np.random.default_rng(0)
    theta = torch.tensor(rng.uniform(0, 1, (30, 2)))
    psi = torch.tensor(rng.uniform(PSI_LOW, PSI_HIGH, (30, 6)))
    cost = psi[:, 0] * 3 + theta[:, 0]
    model = CostModel(psi_bounds=PSI_BOUNDS, theta_bounds=latent_bounds(theta))
    assert model.psi_lengthscales is None  # unfitted
    model.fit(theta, psi, cost)
    ls = model.psi_lengthscales
    assert ls.shape == (6,) and (ls > 0).all()
    assert ls[0] < ls[1:].min()  # the cost changes along psi[0] only
    rbf = CostModel(psi_bounds=PSI_BOUNDS, theta_bounds=latent_bounds(theta), config=CostModelConfig(kernel="rbf"))
    assert rbf.fit(theta, psi, cost).psi_lengthscales.shape == (6,)
    direction = CostModelConfig(psi_features="direction")
    model = CostModel(psi_bounds=PSI_BOUNDS, theta_bounds=latent_bounds(theta), config=direction)
    assert model.fit(theta, psi, cost).psi_lengthscales is None


def _replayed_box(data, upto: int, name: str, lengthscales, cfg: CollectionConfig) -> tuple[torch.Tensor, float]:
    """The box (and side length) the collection should have used for ``name`` from the first ``upto`` rows."""
    cost = data.model_cost[:upto]
    rows = [r for r in range(upto) if data.objects[r] == name]
    before = [cost[r].item() for r in rows if data.source[r] != "ucb"]
    rounds = sorted({data.rounds[r] for r in rows if data.source[r] == "ucb"})
    per_round = [cost[[r for r in rows if data.rounds[r] == k]] for k in rounds]
    length = region_length(min(before), per_round, config=cfg.trust_region, q=cfg.acquisition.batch)
    center = data.psi[rows[int(cost[rows].argmin())]]
    widths = PSI_BOUNDS[1] - PSI_BOUNDS[0]
    return region_box(center, length, PSI_BOUNDS, lengthscales=lengthscales, widths=widths), length


def test_collect_proposes_inside_each_objects_trust_region_and_resumes(tmp_path: Path) -> None:
    names = ["cup_a", "cup_c"]
    env = ToyPourEnv()
    demos = {n: torch.tensor(env.demonstrations(n)) for n in names}
    kw = dict(
        objects=names, thetas=torch.stack([THETA[n] for n in names]), demonstrations=demos, psi_bounds=PSI_BOUNDS,
        theta_bounds=latent_bounds(torch.stack(list(THETA.values()))),
    )
    cfg = CollectionConfig(
        env_id=ENV_ID, iterations=8, seed=2, acquisition=FAST, env_module="sst_toy_env",
        trust_region=TrustRegionConfig(failure_tolerance=2),
    )
    seen = []  # (rows so far, the refitted model's psi lengthscales)
    with Runner(RunnerConfig(n_workers=1, progress=False, cache_dir=str(tmp_path / "cache"))) as runner:
        data, _ = collect(runner=runner, config=cfg, output=tmp_path / "tr.pt",
                          on_batch=lambda d, m: seen.append((len(d), m.psi_lengthscales)), **kw)
        n_run = runner.n_executed
        # the whole-box collection proposes elsewhere
        plain, _ = collect(runner=runner, config=replace(cfg, trust_region=None), output=tmp_path / "plain.pt", **kw)
        with pytest.raises(ConfigError, match=r"trust_region: None in the dataset, \{'length_init': 0.8"):
            collect(runner=runner, config=cfg, output=tmp_path / "plain.pt", resume=True, **kw)
        # resuming with another trust-region setting, or none, is refused
        for other, message in ((None, r"trust_region: \{.*\} in the dataset, None given"),
                               (TrustRegionConfig(), "trust_region.failure_tolerance: 2 in the dataset, None given")):
            with pytest.raises(ConfigError, match=message):
                collect(runner=runner, config=replace(cfg, trust_region=other), output=tmp_path / "tr.pt",
                        resume=True, **kw)
        # interrupted after 4 UCB rounds and resumed: the same proposals, nothing re-run
        part, _ = collect(runner=runner, config=replace(cfg, iterations=4), output=tmp_path / "part.pt", **kw)
        before = runner.n_executed
        resumed, _ = collect(runner=runner, config=cfg, output=tmp_path / "part.pt", resume=True, **kw)
        assert runner.n_executed == before  # every simulation came from the cache
    assert n_run == len(data) == 4 + 2 * 8
    torch.testing.assert_close(resumed.psi, data.psi, rtol=0, atol=1e-9)
    assert not torch.allclose(plain.psi[4:], data.psi[4:])
    lengths = set()
    for upto, lengthscales in seen[:-1]:
        for name in names:
            box, length = _replayed_box(data, upto, name, lengthscales, cfg)
            lengths.add(length)
            nxt = [r for r in range(upto, len(data)) if data.objects[r] == name][:1]
            for r in nxt:
                assert data.rounds[r] == data.rounds[upto]  # the next round's proposal
                assert ((data.psi[r] >= box[0] - 1e-9) & (data.psi[r] <= box[1] + 1e-9)).all()
    assert len(lengths) > 1 and min(lengths) < 0.8  # the regions shrank during the collection


def test_trust_region_replays_the_objects_own_rounds_in_order() -> None:
    """The region of one object from a hand-built dataset: its own rows only, its UCB
    rounds in order, NaN and anomalous rows as failures, non-UCB rows as the start."""
    rows = [  # (object, source, round, cost, anomalous)
        ("cup_a", "demo", 0, 0.5, False),
        ("cup_b", "demo", 0, 0.3, False),
        ("cup_a", "sobol", 0, 0.4, False),
        ("cup_a", "ucb", 1, 0.2, False),    # success
        ("cup_b", "ucb", 1, 0.001, False),  # another object's: ignored
        ("cup_a", "ucb", 2, 0.1, False),    # success: doubled to 1.6
        ("cup_b", "ucb", 2, 0.001, False),
        ("cup_a", "ucb", 3, math.nan, False),  # failure
        ("cup_a", "ucb", 4, 0.0, True),     # anomalous: failure, halved to 0.8
        ("cup_a", "ucb", 5, 0.05, False),   # success
        ("cup_a", "ucb", 6, 0.01, False),   # success: doubled to 1.6
    ]
    rng = np.random.default_rng(0)
    n = len(rows)
    data = Dataset(
        objects=[r[0] for r in rows], theta=torch.stack([THETA[r[0]] for r in rows]),
        psi=torch.tensor(rng.uniform(PSI_LOW, PSI_HIGH, (n, 6))), cost=torch.tensor([r[3] for r in rows], dtype=D),
        seeds=list(range(n)), source=[r[1] for r in rows], rounds=[r[2] for r in rows], errors=[None] * n,
        anomaly=[r[4] for r in rows],
    )
    model = CostModel(psi_bounds=PSI_BOUNDS, theta_bounds=latent_bounds(torch.stack(list(THETA.values()))))
    finite = torch.isfinite(data.model_cost)
    model.fit(data.theta[finite], data.psi[finite], data.model_cost[finite])
    tr = TrustRegionConfig(length_max=10.0, success_tolerance=2, failure_tolerance=2)
    config = CollectionConfig(env_id=ENV_ID, trust_region=tr)
    # the object's bounds are narrower than the model's box
    own = torch.stack([PSI_BOUNDS[0] * 0.9, PSI_BOUNDS[1] * 0.9])
    box = _trust_region(data, model, "cup_a", own, config)
    expected = region_box(data.psi[10], 1.6, own, lengthscales=model.psi_lengthscales,
                          widths=PSI_BOUNDS[1] - PSI_BOUNDS[0])
    torch.testing.assert_close(box, expected)
    # replayed in reverse, or from cup_a's demonstration rows only, it would differ
    assert not torch.allclose(box, region_box(data.psi[10], 0.2, own, lengthscales=model.psi_lengthscales,
                                              widths=PSI_BOUNDS[1] - PSI_BOUNDS[0]))
    assert not torch.allclose(box, region_box(data.psi[2], 1.6, own, lengthscales=model.psi_lengthscales,
                                              widths=PSI_BOUNDS[1] - PSI_BOUNDS[0]))
    # an object with no usable cost yet searches its whole box
    data.cost[[1, 4, 6]] = math.nan
    assert torch.equal(_trust_region(data, model, "cup_b", own, config), own)
