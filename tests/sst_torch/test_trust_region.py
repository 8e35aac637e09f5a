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

from sst_torch.acquisition import AcquisitionConfig, CollectionConfig, collect  # noqa: E402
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
    # no usable cost before: the first finite one improves
    assert region_length(math.inf, [torch.tensor([5.0])] * 3, config=cfg, q=1) == pytest.approx(0.8 / 1)


def test_region_box_is_centred_scaled_and_clipped() -> None:
    bounds = torch.tensor([[0.0, 0.0, -1.0], [1.0, 2.0, 1.0]], dtype=D)
    box = region_box(torch.tensor([0.5, 1.0, 0.0]), 0.2, bounds)
    torch.testing.assert_close(box, torch.tensor([[0.4, 0.8, -0.2], [0.6, 1.2, 0.2]], dtype=D))
    # near a bound the box is clipped, not shifted
    box = region_box(torch.tensor([0.95, 1.0, 0.0]), 0.2, bounds)
    assert box[1, 0] == 1.0 and box[0, 0] == pytest.approx(0.85)
    # weights are rescaled to geometric mean 1: the volume is that of the cube
    box = region_box(torch.tensor([0.5, 1.0, 0.0]), 0.2, bounds, weights=torch.tensor([4.0, 1.0, 0.25]))
    widths = (box[1] - box[0]) / (bounds[1] - bounds[0])
    torch.testing.assert_close(widths, torch.tensor([0.8, 0.2, 0.05], dtype=D))
    for kwargs in (dict(weights=torch.tensor([1.0, 0.0, 1.0])), dict(weights=torch.ones(2))):
        with pytest.raises(InputDataError, match="weights"):
            region_box(torch.tensor([0.5, 1.0, 0.0]), 0.2, bounds, **kwargs)
    with pytest.raises(InputDataError, match="length"):
        region_box(torch.tensor([0.5, 1.0, 0.0]), 0.0, bounds)
    with pytest.raises(InputDataError, match="ordered"):
        region_box(torch.tensor([0.5, 1.0, 0.0]), 0.2, bounds.flip(0))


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
    return region_box(center, length, PSI_BOUNDS, weights=lengthscales), length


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
        plain, _ = collect(runner=runner, config=replace(cfg, trust_region=None), **kw)
        # resuming with another trust-region setting, or none, is refused
        for other in (None, TrustRegionConfig()):
            with pytest.raises(ConfigError, match="trust_region"):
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
