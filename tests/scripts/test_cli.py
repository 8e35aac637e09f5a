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
    assert not config.control_shift
    shifted = cli.parse_dataclass_args(Args, "demo", ["--control-shift"]).cost_model_config()
    assert shifted.control_shift and not shifted.warm_start
    with pytest.raises(SystemExit):
        cli.parse_dataclass_args(Args, "demo", ["--help"])
    help_text = capsys.readouterr().out
    assert help_text.index("--count") < help_text.index("--kernel") < help_text.index("--warm-start")
    assert "How many." in help_text and "Matern smoothness" in help_text  # both classes' field docs
    from sst_torch.errors import ConfigError

    with pytest.raises(ConfigError, match="prior_mean='best' is unknown"):
        cli.parse_dataclass_args(Args, "demo", ["--prior-mean", "best"]).cost_model_config()


def test_output_paths_that_cannot_be_written_are_refused_by_flag(script_module, tmp_path, locked_folder) -> None:
    cli = script_module("_cli")
    a_file = tmp_path / "taken.json"
    a_file.write_text("{}")
    cli.check_output_paths(files={"json": str(tmp_path / "new" / "r.json"), "skip": None},
                           folders={"out": str(tmp_path / "out")})  # fine: both can be created
    cases = [
        ({"files": {"json": str(tmp_path)}}, "--json .* is a folder; give a file path"),
        ({"files": {"json": str(a_file / "r.json")}}, "taken.json is a file, not a folder"),
        ({"folders": {"out": str(a_file)}}, "--out .*taken.json is a file; give a folder"),
        ({"folders": {"cache-dir": str(a_file / "cache")}}, "--cache-dir .*taken.json is a file, not a folder"),
    ]
    for kwargs, message in cases:
        with pytest.raises(SystemExit, match=message):
            cli.check_output_paths(**kwargs)
    assert a_file.read_text() == "{}"
    # a folder where no file can be created (it was found at the first save, after the work)
    with pytest.raises(SystemExit, match="--json .*r.json: no file can be created in .*locked"):
        cli.check_output_paths(files={"json": str(locked_folder / "sub" / "r.json")})
    cli.check_output_paths(folders={"cache-dir": str(locked_folder)})  # (a cache whose every job is cached is only read)


@pytest.mark.parametrize(
    ("script", "flag"),
    [
        ("reconstruction_table", "--json"), ("transfer_grid", "--json"), ("make_demos", "--out"),
        ("draw_spatulas", "--json"), ("bench_cpd", "--json"), ("bench_cost_model", "--json"),
        ("bench_sim", "--json"), ("render_frame", "--out"), ("cpd_settings", "--json"),
    ],
)
def test_every_script_refuses_an_output_folder_before_any_work(script_module, monkeypatch, tmp_path, script, flag) -> None:
    # each used to run its registrations, simulations or fits first and fail at the write
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)  # (bench_sim sets it on import: undone after)
    module = script_module(script)
    monkeypatch.setattr("sys.argv", [script, flag, str(tmp_path)])
    with pytest.raises(SystemExit, match=f"{flag} .* is a folder; give a file path"):
        module.parse_args()


@pytest.mark.parametrize("script", ["transfer_grid", "render_frame"])
def test_scripts_name_the_tasks_for_an_unknown_task(script_module, monkeypatch, script) -> None:
    module = script_module(script)
    monkeypatch.setattr("sys.argv", [script, "--task", "stir"])
    with pytest.raises(SystemExit, match="--task 'stir' is unknown"):
        module.parse_args()


def test_bench_cpd_refuses_counts_below_one(script_module, monkeypatch) -> None:
    module = script_module("bench_cpd")
    for argv, message in [(["--repeats", "0"], "--repeats must be at least 1; got 0"),
                          (["--threads", "0"], "--threads must be at least 1; got 0")]:
        monkeypatch.setattr("sys.argv", ["bench_cpd", *argv])
        with pytest.raises(SystemExit, match=message):
            module.parse_args()


def test_reconstruction_table_checks_the_quick_sizes_against_the_components(script_module, monkeypatch) -> None:
    module = script_module("reconstruction_table")
    monkeypatch.setattr("sys.argv", ["reconstruction_table", "--quick", "--n-components", "6"])
    with pytest.raises(SystemExit, match="--train-sizes 6,8: PCA with --n-components 6 needs more"):
        module.parse_args()  # (--quick skipped the check, and PCA failed after the CPD warps)
    monkeypatch.setattr("sys.argv", ["reconstruction_table", "--quick"])
    assert module.parse_args().train_sizes == "6,8"


def test_cpd_settings_checks_its_grid_before_any_registration(script_module, monkeypatch) -> None:
    module = script_module("cpd_settings")
    cases = [
        (["--n-shapes", "1"], "--n-shapes must be at least 2; got 1"),
        (["--betas", ""], "--betas '' must list at least one finite number above 0"),
        (["--lambdas", "abc"], "--lambdas 'abc' must be comma-separated numbers"),
        (["--betas", "0.3,-1"], "--betas '0.3,-1' must list at least one finite number above 0"),
        (["--threads", "0"], "--threads must be at least 1; got 0"),
    ]
    for argv, message in cases:
        monkeypatch.setattr("sys.argv", ["cpd_settings", *argv])
        with pytest.raises(SystemExit, match=message):
            module.parse_args()


def test_demo_refuses_an_out_that_is_a_file(script_module, monkeypatch, tmp_path) -> None:
    module = script_module("demo")
    taken = tmp_path / "taken"
    taken.write_text("x")
    monkeypatch.setattr("sys.argv", ["demo", "--out", str(taken)])
    with pytest.raises(SystemExit, match=r"--out .*taken is a file; give a folder"):  # (it failed at the first cache write, minutes in)
        module.parse_args()


def test_demo_refuses_a_batch_below_one(script_module, monkeypatch) -> None:
    module = script_module("demo")
    monkeypatch.setattr("sys.argv", ["demo", "--batch", "0"])
    with pytest.raises(SystemExit, match="--batch must be at least 1; got 0"):
        module.parse_args()


def _no_catalogue(*_args, **_kwargs):
    raise AssertionError("read the catalogue before refusing the flags")


def test_collect_refuses_repeated_objects_and_no_components_before_reading_the_catalogue(
    script_module, monkeypatch, tmp_path
) -> None:
    module = script_module("collect")
    monkeypatch.setattr(module, "read_task", _no_catalogue)  # (each was refused after it, and the shape space's fit)
    out = tmp_path / "data.pt"
    cases = [
        (["--objects", "cup_tumbler,cup_shot,cup_tumbler"], "--objects lists 'cup_tumbler' twice"),
        (["--objects", " , "], "--objects ' , ' names nothing"),
        (["--n-components", "0"], "--n-components must be at least 1; got 0"),
    ]
    for argv, message in cases:
        monkeypatch.setattr("sys.argv", ["collect", "--output", str(out), *argv])
        with pytest.raises(SystemExit, match=message):
            module.main()
    assert not out.exists()


def test_evaluate_names_a_bad_shape_space_before_reading_the_catalogue(script_module, monkeypatch, tmp_path) -> None:
    module = script_module("evaluate_cost_model")
    monkeypatch.setattr(module, "read_task", _no_catalogue)
    (tmp_path / "space.pt").write_text("not a shape space")
    for path, message in [(tmp_path / "nope.pt", "--shape-space .*nope.pt"), (tmp_path, "is a folder"),
                          (tmp_path / "space.pt", "--shape-space .*space.pt.*is not a saved shape space")]:
        monkeypatch.setattr("sys.argv", ["evaluate_cost_model", "--shape-space", str(path)])
        with pytest.raises(SystemExit, match=message):
            module.main()


def test_parse_names_keeps_the_order_and_refuses_repeats(script_module) -> None:
    parse_names = script_module("_cli").parse_names
    assert parse_names(" b,a ,c", "objects") == ["b", "a", "c"]
    with pytest.raises(SystemExit, match=r"--held-out lists 'a' twice \(\['a', 'b', 'a'\]\)"):
        parse_names("a,b,a", "held-out")


def test_adaptation_choices_are_checked_by_flag_before_any_work(script_module, monkeypatch, tmp_path) -> None:
    missing = str(tmp_path / "none.pt")  # (refused before the dataset is read)
    cases = [
        ("transfer", ["--object", "cup_tulip", "--adapt", "2", "--adapt-hyperparameters", "fixed"],
         r"--adapt-hyperparameters 'fixed' is unknown; use one of \['refit', 'keep'\]"),
        ("transfer", ["--object", "cup_tulip", "--adapt", "2", "--adapt-proposals", "sobol"],
         r"--adapt-proposals 'sobol' is unknown; use one of \['ucb', 'random'\]"),
        ("adapt_catalogue", ["--recommend", "best"], r"--recommend 'best' is unknown; use one of \['model', 'observed'\]"),
        ("adapt_catalogue", ["--hyperparameters", "fixed"], r"--hyperparameters 'fixed' is unknown"),
    ]
    for script, argv, message in cases:
        monkeypatch.setattr("sys.argv", [script, "--dataset", missing, *argv])
        with pytest.raises(SystemExit, match=message):
            script_module(script).parse_args()
    monkeypatch.setattr("sys.argv", ["adapt_catalogue", "--dataset", missing, "--hyperparameters", "keep"])
    assert script_module("adapt_catalogue").parse_args().hyperparameters == "keep"


def test_provenance_names_the_commit_machine_and_package_versions(script_module, monkeypatch) -> None:
    import json
    import os
    import re
    import subprocess

    import torch

    cli = script_module("_cli")
    record = cli.provenance()
    json.dumps(record)  # (it goes into each script's JSON as it is)
    # the checkout's commit (this test runs in a clone or a working tree; dirty or not)
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                          cwd=cli.__file__.rsplit("/", 1)[0])
    if head.returncode == 0:
        assert re.fullmatch(re.escape(head.stdout.strip()) + r"(\+dirty)?", record["commit"]), record["commit"]
    assert record["cpu_count"] == os.cpu_count() and record["machine"]
    assert set(record["versions"]) == set(cli.PROVENANCE_PACKAGES)
    assert record["versions"]["torch"] == torch.__version__
    # a package that is not installed is recorded as missing, not an error
    monkeypatch.setattr(cli, "PROVENANCE_PACKAGES", ("torch", "no-such-package-sst"))
    assert cli.provenance()["versions"] == {"torch": torch.__version__, "no-such-package-sst": None}


def test_an_adapted_collections_policy_objects_are_its_records() -> None:
    # (the scripts read them from Dataset.policy_objects)
    import torch

    from sst_torch.acquisition import Dataset

    n = 4
    data = Dataset(objects=["cup_a", "cup_b", "my_cup", "cup_c"], theta=torch.zeros(n, 2, dtype=torch.float64),
                   psi=torch.zeros(n, 6, dtype=torch.float64), cost=torch.zeros(n, dtype=torch.float64),
                   seeds=[0] * n, source=["demo", "demo", "transfer", "transfer"], rounds=[0] * n, errors=[None] * n,
                   config={"objects": ["cup_a", "cup_b"],
                           "adaptations": [{"object": "my_cup"}, {"object": "cup_c"}]})
    assert data.policy_objects == ["cup_a", "cup_b"] and data.adapted_objects == ["my_cup", "cup_c"]
    # a dataset saved without the record: its rows' objects, in order; no adaptation
    data.config = {}
    assert data.policy_objects == ["cup_a", "cup_b", "my_cup", "cup_c"] and data.adapted_objects == []


def test_an_unfinished_collection_is_named_when_a_script_reads_it(script_module, tmp_path, capsys) -> None:
    import torch

    from sst_torch.acquisition import Dataset

    cli = script_module("_cli")

    def dataset(objects, sources, config):
        n = len(objects)
        return Dataset(objects=objects, theta=torch.zeros(n, 2, dtype=torch.float64),
                       psi=torch.zeros(n, 6, dtype=torch.float64), cost=torch.zeros(n, dtype=torch.float64),
                       seeds=list(range(n)), source=sources, rounds=[0] * n, errors=[None] * n, config=config)

    # cup_a finished its 2 executions after its demonstration; cup_b was stopped after 1
    record = {"collection": {"iterations": 2}, "objects": ["cup_a", "cup_b"]}
    objects = ["cup_a", "cup_a", "cup_a", "cup_b", "cup_b"]
    data = dataset(objects, ["demo", "ucb", "ucb", "demo", "cross_demo"], record)
    assert data.counted("cup_a") == 2 and data.counted("cup_b") == 1
    assert data.unfinished() == {"cup_b": 1}
    data.save(tmp_path / "stopped.pt")
    loaded = cli.load_dataset(str(tmp_path / "stopped.pt"), "dataset")
    assert len(loaded) == len(objects)  # (read all the same: a smaller budget may be the point)
    err = capsys.readouterr().err
    assert "--dataset" in err and "is an unfinished collection: {'cup_b': 1} executions of 2 per object" in err
    assert "`collect.py --resume` with its command finishes a collect.py collection" in err
    cli.load_dataset(str(tmp_path / "stopped.pt"), "dataset")  # (said once per process: adapt_catalogue's objects)
    assert "unfinished" not in capsys.readouterr().err
    adapted = dataset([*objects, "cup_new"], ["demo", "ucb", "ucb", "demo", "cross_demo", "transfer"],
                      {**record, "adaptations": [{"object": "cup_new"}]})
    assert adapted.unfinished() == {"cup_b": 1}  # (the trials' object is no policy object)
    adapted.save(tmp_path / "adapted.pt")
    cli.load_dataset(str(tmp_path / "adapted.pt"), "dataset")
    assert "it was adapted from an unfinished collection: finish that one" in capsys.readouterr().err
    # finished, or without a record: nothing to say; an object of the record with no row is unfinished
    finished = dataset([*objects, "cup_b"], ["demo", "ucb", "ucb", "demo", "cross_demo", "ucb"], record)
    assert finished.unfinished() == {}
    assert dataset(objects, ["demo", "ucb", "ucb", "demo", "ucb"], {**record, "objects": ["cup_a", "cup_b", "cup_c"]}
                   ).unfinished() == {"cup_b": 1, "cup_c": 0}
    assert dataset(objects, ["demo"] * 5, {"objects": ["cup_a", "cup_b"]}).unfinished() == {}
    finished.save(tmp_path / "finished.pt")
    cli.load_dataset(str(tmp_path / "finished.pt"), "dataset")
    assert "unfinished" not in capsys.readouterr().err
