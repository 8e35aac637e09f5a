"""Shared fixtures of the script tests."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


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
