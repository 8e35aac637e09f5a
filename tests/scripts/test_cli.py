"""``scripts/_cli.py``: dataclass fields become flags, inherited ones included."""

from __future__ import annotations

from dataclasses import dataclass

import pytest


def test_inherited_cost_model_flags_parse_and_come_after_the_scripts_own(script_module, capsys) -> None:
    cli = script_module("_cli")

    @dataclass
    class Args(cli.CostModelArgs):
        count: int = 3
        """How many."""

    args = cli.parse_dataclass_args(Args, "demo", ["--count", "4", "--control-nu", "0.5", "--warm-start"])
    assert args.count == 4 and args.control_nu == 0.5 and args.warm_start and args.kernel == "product"
    config = args.cost_model_config()
    assert (config.control_nu, config.warm_start, config.kernel, config.prior_mean) == (0.5, True, "product", "learned")
    with pytest.raises(SystemExit):
        cli.parse_dataclass_args(Args, "demo", ["--help"])
    help_text = capsys.readouterr().out
    assert help_text.index("--count") < help_text.index("--kernel") < help_text.index("--warm-start")
    assert "How many." in help_text and "Matern smoothness" in help_text  # both classes' field docs
    from sst_torch.errors import ConfigError

    with pytest.raises(ConfigError, match="prior_mean='best' is unknown"):
        cli.parse_dataclass_args(Args, "demo", ["--prior-mean", "best"]).cost_model_config()
