"""Shared fixtures: the scripts, imported as modules or run in this process."""

from __future__ import annotations

import contextlib
import importlib.util
import io
import subprocess
import sys
import traceback
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def script_module(monkeypatch):
    """Import ``scripts/<name>.py`` as a module (undone after the test): ``script_module("reproduce")``."""

    def load(name: str):
        monkeypatch.syspath_prepend(str(ROOT / "scripts"))  # for its `from _cli import ...`
        spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        monkeypatch.setitem(sys.modules, spec.name, module)  # its dataclass looks itself up there
        spec.loader.exec_module(module)
        return module

    return load


@pytest.fixture
def run_script(script_module, monkeypatch):
    """Run ``scripts/<name>.py argv...`` in this process: ``run_script("reproduce", "--help")``.

    Returns a :class:`subprocess.CompletedProcess` as ``python scripts/<name>.py`` would
    give one: exit status 0 on return, a ``SystemExit``'s status (1 with its message on
    stderr when it carries one, as the interpreter does), and 1 with the traceback on
    stderr for any other exception. For the checks that refuse bad input before any
    simulation, it saves the interpreter's start and imports (seconds per call); the
    scripts' end-to-end tests still run them as subprocesses.
    """

    def run(name: str, *argv: str) -> subprocess.CompletedProcess:
        module = script_module(name)
        monkeypatch.setattr(sys, "argv", [str(ROOT / "scripts" / f"{name}.py"), *argv])
        out, err = io.StringIO(), io.StringIO()
        code = 0
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                module.main()
            except SystemExit as exc:
                if exc.code is None or isinstance(exc.code, int):
                    code = exc.code or 0
                else:
                    code = 1
                    print(exc.code, file=sys.stderr)
            except Exception:  # noqa: BLE001 (reported like an uncaught exception)
                code = 1
                traceback.print_exc()
        return subprocess.CompletedProcess([name, *argv], code, out.getvalue(), err.getvalue())

    return run


@pytest.fixture(scope="session")
def quick_pour_collection(tmp_path_factory):
    """``scripts/collect.py --task pour --quick`` run once per session: ``(dataset path,
    the script's JSON summary)``. Its dataset, cost model and shape space are shared by
    the tests that read them (``test_collect.py``, ``test_transfer.py``); copy them before
    changing anything."""
    import json

    path = tmp_path_factory.mktemp("quick_pour") / "pour.pt"
    out = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "collect.py"), "--task", "pour", "--quick", "--output", str(path),
         "--no-progress"],
        capture_output=True, text=True, timeout=300, cwd=ROOT,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return path, json.loads(out.stdout.strip().splitlines()[-1])


@pytest.fixture
def fit_that_retries(monkeypatch):
    """Make the first attempt of every BoTorch fit in a module fail, so that BoTorch
    retries from hyperparameters sampled from the priors (and, to be quick, keeps them
    without optimising): ``fits = fit_that_retries("sst_torch.cost_model")``.

    ``fits`` gets one list per call of the module's ``fit_gpytorch_mll``: the
    hyperparameters (a copy of the marginal likelihood's state dict) each attempt started
    from, so that a test can check that the retry happened and started elsewhere.
    """
    import botorch.fit
    from linear_operator.utils.errors import NotPSDError

    def patch(module: str) -> list[list[dict]]:
        fits: list[list[dict]] = []

        def fit(mll, **kwargs):
            attempts: list[dict] = []
            fits.append(attempts)

            def optimizer(mll, closure=None, **kw):
                attempts.append({name: value.clone() for name, value in mll.state_dict().items()})
                if len(attempts) == 1:
                    raise NotPSDError("first attempt fails")

            return botorch.fit.fit_gpytorch_mll(mll, optimizer=optimizer, **kwargs)

        monkeypatch.setattr(f"{module}.fit_gpytorch_mll", fit)
        return fits

    return patch


@pytest.fixture
def locked_folder(tmp_path, monkeypatch):
    """``tmp_path / "locked"``, a folder where no file can be created (mode 0o555; for root,
    which ignores the permission bits, ``os.access`` reports it so, the check the code
    makes). Its mode is restored afterwards, so that pytest can remove it."""
    import os

    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    if os.access(locked, os.W_OK):
        real = os.access
        monkeypatch.setattr(os, "access", lambda p, mode: Path(p) != locked and real(p, mode))
    yield locked
    locked.chmod(0o755)

