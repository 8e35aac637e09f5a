"""Shared command-line parsing for the scripts: a dataclass of arguments becomes flags.

Each field ``some_name: T = default`` becomes ``--some-name`` (``bool`` fields are
store-true flags), and the docstring under the field becomes its ``--help`` text.
Supported types: ``str``, ``int``, ``float``, ``bool`` and their ``| None`` forms.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import sys
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

if TYPE_CHECKING:
    from sst_torch.acquisition import AcquisitionConfig
    from sst_torch.cost_model import CostModelConfig

T = TypeVar("T")

#: The Gymnasium id of each task name the scripts accept.
TASKS: dict[str, str] = {"pour": "sst/Pour-v1", "scoop": "sst/Scoop-v1"}


def task_env_id(task: str) -> str:
    """The Gymnasium id of ``--task``, or an exit naming the tasks there are."""
    if task not in TASKS:
        raise SystemExit(f"--task {task!r} is unknown; use one of {list(TASKS)}.")
    return TASKS[task]

_TYPES = {"str": str, "int": int, "float": float}


def parse_numbers(text: str, flag: str, kind: type) -> list:
    """The comma-separated values of ``--flag`` as ``kind`` (int or float), each once, or
    an exit naming the flag and an example."""
    example = {int: "0,1024", float: "0.25,0"}[kind]
    try:
        values = [kind(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise SystemExit(f"--{flag} {text!r} must be comma-separated {kind.__name__}s, e.g. {example}.") from None
    if not values:
        raise SystemExit(f"--{flag} is empty; give at least one value, e.g. {example}.")
    if len(set(values)) < len(values):
        raise SystemExit(f"--{flag} {text!r} repeats a value; give each once.")
    return values


def parse_names(text: str, flag: str) -> list[str]:
    """The comma-separated names of ``--flag`` (objects, say), each once, or an exit
    naming the flag and the repeated name."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise SystemExit(f"--{flag} {text!r} names nothing; give comma-separated names.")
    twice = [n for n in dict.fromkeys(names) if names.count(n) > 1]
    if twice:
        raise SystemExit(f"--{flag} lists {twice[0]!r} twice ({names}); name each once.")
    return names


@dataclass
class CostModelArgs:
    """The cost model's flags (:class:`~sst_torch.cost_model.CostModelConfig`), shared by
    the scripts that fit one: a script's ``Args`` subclasses this, and
    :meth:`cost_model_config` builds the configuration from them."""

    kernel: str = "product"
    """Cost-model kernel: "product" (shape kernel times control kernel), "shared" (a control kernel common to all
    shapes plus the product) or "rbf"."""
    control_nu: float = 2.5
    """Matern smoothness of the control factors (product: one, shared: two): 2.5, 1.5 or 0.5."""
    psi_features: str = "points"
    """What the cost model's kernel sees of psi: "points" (p1, p2) or "direction" (p1 and the unit p2 - p1)."""
    prior_mean: str = "learned"
    """The GP's constant prior mean: "learned" (fitted) or "worst" (fixed at the highest training cost)."""
    control_shift: bool = False
    """Let the cost model's kernel see each control relative to a fitted linear function of the shape, psi - A theta
    (CostModelConfig.control_shift), so that good controls may move with the shape."""
    warm_start: bool = False
    """Warm-start each GP refit from the previous fit (7.4x faster refits; the committed results/ used it). A rerun
    replays the same chain of fits, and a resumed one continues from the model saved beside its dataset, so both
    repeat the first run."""

    def cost_model_config(self) -> CostModelConfig:
        """The :class:`CostModelConfig` of these flags (a ConfigError names a bad value)."""
        from sst_torch.cost_model import CostModelConfig  # (botorch is slow to import; few scripts need it)

        return CostModelConfig(
            kernel=self.kernel,
            control_nu=self.control_nu,
            psi_features=self.psi_features,
            prior_mean=self.prior_mean,
            warm_start=self.warm_start,
            control_shift=self.control_shift,
        )


@dataclass
class AcquisitionArgs:
    """The UCB flags (:class:`~sst_torch.acquisition.AcquisitionConfig`), shared by the
    scripts that collect: a script's ``Args`` subclasses this, and
    :meth:`acquisition_config` builds the configuration from them."""

    beta: float = 2.0
    """UCB exploration weight (bound: mu - sqrt(beta) * sigma); with --beta-schedule gp-ucb, the schedule's scale."""
    beta_schedule: str = "constant"
    """"constant" (beta in every round, as in the committed results) or "gp-ucb" (Srinivas et al.'s beta_t, growing
    with each object's executions; --beta 2 is the theorem's, 0.4 their experiments')."""

    def acquisition_config(self, **settings: Any) -> AcquisitionConfig:
        """The :class:`AcquisitionConfig` of these flags and ``settings`` (e.g. ``batch``)."""
        from sst_torch.acquisition import AcquisitionConfig  # (botorch is slow to import)

        return AcquisitionConfig(beta=self.beta, beta_schedule=self.beta_schedule, **settings)


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of the dataclass ``cls`` (and of its dataclass bases)."""
    docs = {}
    for klass in reversed(cls.__mro__):
        if klass is object or not dataclasses.is_dataclass(klass):
            continue
        tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        body = tree.body[0].body
        for a, b in zip(body, body[1:]):
            if (
                isinstance(a, ast.AnnAssign)
                and isinstance(a.target, ast.Name)
                and isinstance(b, ast.Expr)
                and isinstance(b.value, ast.Constant)
            ):
                docs[a.target.id] = str(b.value.value)
    return docs


def parse_dataclass_args(cls: type[T], description: str | None, argv: list[str] | None = None) -> T:
    """Parse ``argv`` (default: ``sys.argv[1:]``) into an instance of the dataclass ``cls``."""
    parser = argparse.ArgumentParser(
        description=description, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    docs = field_docs(cls)
    own = cls.__dict__.get("__annotations__", {})
    # the script's own flags first, then those it inherits (e.g. CostModelArgs')
    for field in sorted(dataclasses.fields(cls), key=lambda f: f.name not in own):
        flag = "--" + field.name.replace("_", "-")
        kind = field.type if isinstance(field.type, str) else field.type.__name__
        kind = kind.replace(" | None", "").replace("None | ", "")
        help_text = docs.get(field.name, "")
        if kind == "bool":
            parser.add_argument(flag, action="store_true", help=help_text)
        elif kind in _TYPES:
            default: Any = field.default
            parser.add_argument(flag, type=_TYPES[kind], default=default, help=help_text)
        else:  # pragma: no cover - guards against a new field type
            raise TypeError(f"unsupported argument type {field.type!r} for --{field.name}")
    return cls(**vars(parser.parse_args(argv)))


#: The datasets :func:`load_dataset` has warned of as unfinished in this process.
_WARNED_UNFINISHED: set[str] = set()


def load_dataset(path: str, flag: str, *, env_id: str | None = None) -> Any:
    """The :class:`~sst_torch.acquisition.Dataset` saved at ``path``, or an exit naming ``--flag``.

    Refused: a missing file or a folder, a file that is not a saved dataset, a dataset
    collected on an env id that is not registered (such as an env version since
    replaced, whose costs can no longer be simulated), and, with ``env_id``, one
    collected on another env. Warned of on stderr: an unfinished collection
    (:meth:`~sst_torch.acquisition.Dataset.unfinished`, one stopped midway).
    """
    import importlib

    import gymnasium

    from sst_torch.acquisition import Dataset
    from sst_torch.errors import InputDataError

    try:
        data = Dataset.load(path)
    except FileNotFoundError:
        raise SystemExit(f"--{flag} {path!r}: no such file; give the dataset that collect.py --output wrote") from None
    except (OSError, InputDataError) as exc:
        raise SystemExit(f"--{flag} {path!r}: {exc}") from None
    collection = data.config.get("collection", {})
    if (unfinished := data.unfinished()) and str(path) not in _WARNED_UNFINISHED:  # (a smaller budget's figures)
        _WARNED_UNFINISHED.add(str(path))  # (once per process: adapt_catalogue reads it for every object)
        fix = ("it was adapted from an unfinished collection: finish that one (`collect.py --resume` with its "
               "command) and adapt again" if data.adapted_objects else
               "`collect.py --resume` with its command finishes a collect.py collection (a reproduce.py "
               "repetition's, the same reproduce.py command)")
        print(f"warning: --{flag} {path} is an unfinished collection: {unfinished} executions of "
              f"{collection['iterations']} per object; {fix}", file=sys.stderr)
    recorded = collection.get("env_id")
    if recorded is None:
        return data
    if env_id is not None and recorded != env_id:
        raise SystemExit(
            f"--{flag} {path} was collected on {recorded}, but this run simulates {env_id}: its costs are another "
            f"env's. Give a dataset collected on {env_id} (scripts/collect.py), or choose the run's env to match."
        )
    try:
        importlib.import_module(collection.get("env_module") or "envs")
    except ImportError as exc:
        raise SystemExit(f"--{flag} {path} was collected on {recorded}, whose module cannot be imported: {exc}") from None
    if recorded not in gymnasium.envs.registry:
        raise SystemExit(
            f"--{flag} {path} was collected on {recorded}, which is not registered (an env version since replaced, "
            "whose physics or objects changed): its costs cannot be simulated again. Collect a new dataset."
        )
    return data


def check_at_least(args: Any, minimums: dict[str, int], *, seed: str | None = None) -> None:
    """Exit naming the first option of ``args`` below its minimum.

    Args:
        args: The parsed arguments (a dataclass instance).
        minimums: ``{field_name: minimum}``, e.g. ``{"frames": 1}`` for ``--frames``.
        seed: A field holding a numpy seed, which must lie in ``[0, 2**32)``.
    """
    for name, low in minimums.items():
        value = getattr(args, name)
        if value < low:
            raise SystemExit(f"--{name.replace('_', '-')} must be at least {low}; got {value}")
    from sst_torch.config_values import SEED_LIMIT

    if seed is not None and not 0 <= getattr(args, seed) < SEED_LIMIT:
        value = getattr(args, seed)
        raise SystemExit(f"--{seed.replace('_', '-')} must be at least 0 and below 2**32 (numpy's seed range); got {value}")


def check_reset_seeds(args: Any, first: str, count: str) -> None:
    """Exit unless the reset seeds ``args.<first>``, ``+ 1``, ... (``args.<count>`` of them;
    ``first`` None: not given) lie in Gymnasium's range ``[0, 2**32)``."""
    start, n = getattr(args, first), getattr(args, count)
    if start is not None and not 0 <= start <= 2**32 - n:
        flag, flag_n = (f"--{name.replace('_', '-')}" for name in (first, count))
        raise SystemExit(f"{flag} must be at least 0, and its {flag_n} {n} seeds below 2**32 (Gymnasium's reset "
                         f"seeds); got {start}")


def check_choices(args: Any, choices: dict[str, Sequence[str]]) -> None:
    """Exit naming the first option of ``args`` whose value is not one of its choices.

    Args:
        args: The parsed arguments (a dataclass instance).
        choices: ``{field_name: allowed values}``, e.g. ``{"adapt_recommend": RECOMMENDATIONS}``
            for ``--adapt-recommend``.
    """
    for name, allowed in choices.items():
        value = getattr(args, name)
        if value not in allowed:
            raise SystemExit(f"--{name.replace('_', '-')} {value!r} is unknown; use one of {list(allowed)}")


def git_commit() -> str:
    """The checked-out commit of these scripts, with ``+dirty`` when tracked files have changed."""
    import subprocess

    try:
        repo = Path(__file__).resolve().parent  # this checkout, wherever the script is run from
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True, cwd=repo
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, check=True, cwd=repo,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


def collection_cache_dir(output: str | Path) -> Path:
    """The runner cache of a ``collect.py`` dataset saved at ``output``: ``<stem>_cache``
    beside it (``transfer.py`` reuses it for that dataset's objects)."""
    output = Path(output)
    return output.with_name(output.stem + "_cache")


#: The packages whose versions can change a run's figures (recorded by :func:`provenance`).
PROVENANCE_PACKAGES = ("torch", "botorch", "gpytorch", "gymnasium", "pybullet", "numpy", "scipy", "trimesh")


def collection_files(dataset: str | Path, shape_space: str | None = None) -> dict[str, Path]:
    """The files of a collection saved at ``dataset`` (``collect.py --output``): it, its
    cost model and its shape space (``shape_space`` if the collection was given one)."""
    from sst_torch.acquisition import companion_path, model_checkpoint_path

    return {"dataset": Path(dataset), "cost model": model_checkpoint_path(dataset),
            "shape space": Path(shape_space) if shape_space else companion_path(dataset, "shape_space")}


def provenance() -> dict[str, Any]:
    """Where a run's figures come from, for its JSON: the commit (:func:`git_commit`), the
    machine (architecture, CPU model, logical CPUs, and the 1-minute load average when
    this is called; ``None`` where the OS does not say) and the Python and package versions.

    Call it when a run starts, so that the commit is the code that ran. Timings are only
    comparable between runs with the same ``cpu`` and ``cpu_count`` at a similar load; a
    package missing from the environment is recorded as ``None``.
    """
    import os
    import platform
    from importlib import metadata

    versions: dict[str, str | None] = {}
    for name in PROVENANCE_PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {
        "commit": git_commit(),
        "machine": platform.machine(),
        "cpu": _cpu_model() or platform.processor() or None,
        "cpu_count": os.cpu_count(),
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "python": platform.python_version(),
        "versions": versions,
    }


def _cpu_model() -> str | None:
    """The CPU's model name from ``/proc/cpuinfo`` (Linux), or None."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def check_output_paths(
    *, files: dict[str, str | None] | None = None, folders: dict[str, str | None] | None = None
) -> None:
    """Exit before any work when an output cannot be written, naming the flag.

    Args:
        files: ``{flag: path}`` of files the script will write (``None``: not asked
            for): refused if the path is a folder, lies under an existing file, or under
            a folder where no file can be created (permissions, a read-only file system).
        folders: ``{flag: path}`` of folders it will write into: refused if the path is
            an existing file, or lies under one (a read-only one is not refused: a cache
            folder whose every job is cached is only read).
    """

    from sst_torch.atomic import unwritable_folder

    def file_above(path: Path) -> Path | None:
        return next((p for p in path.parents if p.exists() and not p.is_dir()), None)

    def unwritable(flag: str, value: str, folder: Path | None) -> None:
        if folder is not None:
            raise SystemExit(
                f"--{flag} {value}: no file can be created in {folder} (permissions, or a read-only file system); "
                "choose another path."
            )

    for flag, value in (files or {}).items():
        if value is None:
            continue
        path = Path(value)
        if path.is_dir():
            raise SystemExit(f"--{flag} {value} is a folder; give a file path, e.g. {path / 'results.json'}.")
        if (above := file_above(path)) is not None:
            raise SystemExit(f"--{flag} {value}: {above} is a file, not a folder; choose another path.")
        unwritable(flag, value, unwritable_folder(path))
    for flag, value in (folders or {}).items():
        if value is None:
            continue
        path = Path(value)
        if path.exists() and not path.is_dir():
            raise SystemExit(f"--{flag} {value} is a file; give a folder (it is created if missing).")
        if (above := file_above(path)) is not None:
            raise SystemExit(f"--{flag} {value}: {above} is a file, not a folder; choose another path.")
