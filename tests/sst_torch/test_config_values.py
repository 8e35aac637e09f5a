"""``sst_torch.config_values``: the settings take numpy scalars, and refuse bools and non-numbers."""

from __future__ import annotations

import json
from dataclasses import asdict

import numpy as np
import pytest

from sst_torch.acquisition import AcquisitionConfig, CollectionConfig
from sst_torch.cost_model import CostModelConfig
from sst_torch.encoders import AutoencoderConfig, PCAEncoder
from sst_torch.errors import ConfigError
from sst_torch.registration import CPDConfig
from sst_torch.shape_space import LatentFitConfig, ShapeSpaceConfig


def test_numpy_scalars_are_stored_as_the_python_numbers_they_equal() -> None:
    k = np.argmax(np.array([0.5, 0.9, 0.97]) > 0.95) + 1  # a np.int64, as a user computes it
    config = ShapeSpaceConfig(n_components=k, cpd=CPDConfig(beta=np.float32(2.0), low_rank=np.int64(150)))
    assert (config.n_components, config.cpd.beta, config.cpd.low_rank) == (3, 2.0, 150)
    assert type(config.n_components) is int and type(config.cpd.beta) is float and type(config.cpd.low_rank) is int
    json.dumps(asdict(config), default=str)  # (a numpy scalar would not go into JSON)
    assert LatentFitConfig(n_steps=np.int64(7), seed=np.uint32(3)).seed == 3
    assert AcquisitionConfig(beta=np.float64(4.0)).beta == 4.0
    assert PCAEncoder(np.int64(2)).n_components == 2 and type(PCAEncoder(np.int64(2)).n_components) is int
    assert CPDConfig(beta=2).beta == 2  # an int where a float is expected stays as it is


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: CPDConfig(beta=True), r"CPDConfig.beta must be a number; got True \(True and False are not numbers"),
        (lambda: CPDConfig(max_iter=True), r"CPDConfig.max_iter must be an integer; got True"),
        (lambda: CPDConfig(seed=None), r"CPDConfig.seed must be an integer; got None"),
        (lambda: CPDConfig(seed="a"), r"CPDConfig.seed must be an integer; got 'a'"),
        (lambda: CPDConfig(low_rank=2.5), r"CPDConfig.low_rank must be an integer or None; got 2.5"),
        (lambda: LatentFitConfig(seed=1.5), r"LatentFitConfig.seed must be an integer; got 1.5"),
        (lambda: AutoencoderConfig(seed=None), r"AutoencoderConfig.seed must be an integer; got None"),
        (lambda: CostModelConfig(control_nu=True), r"CostModelConfig.control_nu must be a number; got True"),
        (lambda: CollectionConfig(env_id="x", seed=None), r"CollectionConfig.seed must be an integer; got None"),
        (lambda: PCAEncoder(True), r"n_components must be an integer >= 1; got True"),
    ],
)
def test_bools_and_non_numbers_are_refused_naming_the_field(make, message) -> None:
    with pytest.raises(ConfigError, match=message):
        make()


def test_check_seed_takes_32_bit_seeds_only() -> None:
    from sst_torch.config_values import check_seed

    for seed in (0, 2**32 - 1, np.int64(7)):
        check_seed(seed)
    for bad in (-1, 2**32, True, 1.0, "3"):
        with pytest.raises(ConfigError, match=rf"^seed={bad!r} must be an integer in \[0, 2\*\*32\)"):
            check_seed(bad)
    with pytest.raises(ConfigError, match=r"^trial_seed=-2 "):
        check_seed(-2, "trial_seed")
