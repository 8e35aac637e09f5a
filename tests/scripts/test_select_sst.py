"""Argument checks of ``scripts/select_sst.py`` (its run is tested with reproduce.py's
quick run, in test_reproduce.py)."""

from __future__ import annotations

import pytest


def test_bad_arguments_are_named_before_any_work(tmp_path, script_module):
    select = script_module("select_sst")
    with pytest.raises(SystemExit, match="--run is required"):
        select.parse_args([])
    with pytest.raises(SystemExit, match="does not exist"):
        select.parse_args(["--run", str(tmp_path / "nowhere")])
    with pytest.raises(SystemExit, match="holds no rep<i>_dataset.pt"):
        select.parse_args(["--run", str(tmp_path)])
    from sst_torch.acquisition import Dataset

    for name in ("rep0_dataset.pt", "rep2_dataset.pt", "rep0_dataset_cost_model.pt"):
        Dataset(config={"collection": {"env_id": "sst/Pour-v1", "env_module": "envs"}}).save(tmp_path / name)
    assert list(select.datasets_of(str(tmp_path), "")) == [0, 2]  # not the model beside it
    assert list(select.datasets_of(str(tmp_path), "2")) == [2]
    with pytest.raises(SystemExit, match=r"--repetitions \[1\] are not in"):
        select.parse_args(["--run", str(tmp_path), "--repetitions", "0,1"])
    with pytest.raises(SystemExit, match="--data-candidates 'a,b' must be comma-separated ints"):
        select.parse_args(["--run", str(tmp_path), "--data-candidates", "a,b"])
    with pytest.raises(SystemExit, match="--kappa '0.25,0.250' repeats a value"):
        select.parse_args(["--run", str(tmp_path), "--kappa", "0.25,0.250"])
    with pytest.raises(SystemExit, match="--kappa is empty"):
        select.parse_args(["--run", str(tmp_path), "--kappa", ","])
    with pytest.raises(SystemExit, match="--executions must be at least 1"):
        select.parse_args(["--run", str(tmp_path), "--executions", "0"])
    with pytest.raises(SystemExit, match="--repetitions selects among"):
        select.parse_args(["--run", str(tmp_path / "rep0_dataset.pt"), "--repetitions", "0"])
    with pytest.raises(SystemExit, match="is a folder"):
        select.parse_args(["--run", str(tmp_path), "--json", str(tmp_path)])
    assert select.parse_args(["--run", str(tmp_path)]).data_candidates == "0,1024"
    # kappas that print alike at 6 digits are still two settings (their names were both 'kappa=0.25')
    names = list(select.settings_of("0,1024", "0.25,0.2500001"))
    assert names == ["data_candidates=0,kappa=0.25", "data_candidates=0,kappa=0.2500001",
                     "data_candidates=1024,kappa=0.25", "data_candidates=1024,kappa=0.2500001"]
    # gradient refinement is a third axis; a setting without it keeps its old name
    names = list(select.settings_of("0", "0.25", "0,100"))
    assert names == ["data_candidates=0,kappa=0.25", "data_candidates=0,kappa=0.25,refine_steps=100"]
    assert [c.refine_steps for c in select.settings_of("0", "0.25", "0,100").values()] == [0, 100]
    with pytest.raises(SystemExit, match="refine_steps=-5"):
        select.parse_args(["--run", str(tmp_path), "--refine-steps", "0,-5"])
    # an invalid setting is named (a negative data_candidates)
    with pytest.raises(SystemExit, match="data_candidates=-1"):
        select.main(["--run", str(tmp_path / "rep0_dataset.pt"), "--data-candidates", "-1"])


def test_a_run_that_is_not_a_registered_envs_dataset_is_refused(tmp_path, script_module):
    from sst_torch.acquisition import Dataset

    select = script_module("select_sst")
    (tmp_path / "a.json").write_text("{}")
    with pytest.raises(SystemExit, match=r"--run .*a\.json'.*not a saved"):
        select.parse_args(["--run", str(tmp_path / "a.json")])
    # a collection of an env version since replaced cannot be re-simulated: named up
    # front (every execution of the selection failed, one by one)
    old = tmp_path / "old.pt"
    Dataset(config={"collection": {"env_id": "sst/Stir-v0", "env_module": "envs"}}).save(old)
    with pytest.raises(SystemExit, match=r"collected on sst/Stir-v0, which is not registered"):
        select.parse_args(["--run", str(old)])
