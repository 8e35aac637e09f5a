"""The number fields of the settings dataclasses: numpy scalars accepted, bools refused.

Every settings dataclass (``CPDConfig``, ``ShapeSpaceConfig``, ``CostModelConfig``, ...)
calls :func:`normalise_numbers` first in its ``__post_init__``. A field annotated ``int``
or ``float`` (or ``int | None``, ...) then

- takes numpy and other numeric scalars, e.g. ``n_components=np.argmax(ratio > 0.95) + 1``
  or a ``np.float32`` read from a file, stored as the Python ``int`` or ``float`` they
  equal (so that the setting also goes into JSON);
- refuses ``True`` and ``False``, which Python counts as integers but which are never meant
  as a count, a seed or a width;
- refuses anything else that is not a number (``None`` where the annotation does not allow
  it, a string), naming the field and the value.

Range checks stay with each dataclass, which knows them. :func:`check_type` refuses an
argument of the wrong type (a dict for a settings dataclass, a path for a model) where it
is passed, not where it is first used.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Sequence

from sst_torch.errors import ConfigError, SSTError

__all__ = ["SEED_LIMIT", "as_count", "as_positive", "check_choices", "check_seed", "check_type", "normalise_numbers"]


def _kinds(annotation: object) -> tuple[set[str], bool]:
    """The number kinds (``"int"``, ``"float"``) an annotation names, and whether it allows None."""
    parts = {part.strip() for part in str(annotation).split("|")}
    return parts & {"int", "float"}, "None" in parts


def normalise_numbers(config: object) -> None:
    """Check and normalise the ``int`` and ``float`` fields of the dataclass ``config`` in place.

    Args:
        config: A dataclass instance, frozen or not, whose annotations are strings (``from
            __future__ import annotations``) or types.

    Raises:
        ConfigError: If a number field holds a bool, or something other than a real
            number (or None where its annotation allows None); an ``int`` field also
            refuses a number that is not integral, e.g. ``1.5``.
    """
    owner = type(config).__name__
    for field in dataclasses.fields(config):
        annotation = field.type if isinstance(field.type, str) else getattr(field.type, "__name__", field.type)
        kinds, optional = _kinds(annotation)
        if not kinds:
            continue
        value = getattr(config, field.name)
        if value is None and optional:
            continue
        if "int" in kinds and "float" not in kinds:
            ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
            expected, convert = "an integer", int
        else:
            ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
            expected, convert = "a number", (int if isinstance(value, numbers.Integral) else float)
        if not ok:
            hint = " (True and False are not numbers here)" if isinstance(value, bool) else ""
            none = " or None" if optional else ""
            raise ConfigError(f"{owner}.{field.name} must be {expected}{none}; got {value!r}{hint}.")
        if type(value) not in (int, float):
            object.__setattr__(config, field.name, convert(value))


def as_count(value: object, name: str, *, minimum: int = 1) -> int:
    """``value`` as a Python ``int`` of at least ``minimum`` (numpy integers taken), or a
    :class:`~sst_torch.errors.ConfigError` naming ``name`` (a bool, a float, a string)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise ConfigError(f"{name} must be an integer >= {minimum}; got {value!r}.")
    return int(value)


def as_positive(value: object, name: str) -> float:
    """``value`` as a finite Python ``float`` above 0 (numpy scalars taken), or a
    :class:`~sst_torch.errors.ConfigError` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{name} must be a finite number > 0; got {value!r}.")
    return float(value)


def check_choices(config: object, choices: dict[str, Sequence[str]]) -> None:
    """Raise a ``ConfigError`` naming the first field of ``config`` whose value is not one
    of its choices, e.g. ``check_choices(self, {"recommend": RECOMMENDATIONS})``."""
    for name, allowed in choices.items():
        value = getattr(config, name)
        if value not in allowed:
            raise ConfigError(f"{name}={value!r} is unknown; use one of {list(allowed)}.")


#: Seeds lie below this: ``derive_seed`` splits a larger one into 32-bit words, so that
#: ``derive_seed(2**32, 3, 0) == derive_seed(0, 1, 3)`` (another seed's jobs).
SEED_LIMIT = 2**32


def check_seed(value: object, name: str = "seed") -> None:
    """Raise a ``ConfigError`` unless ``value`` is an integer in ``[0, 2**32)`` (bools refused)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not 0 <= value < SEED_LIMIT:
        raise ConfigError(
            f"{name}={value!r} must be an integer in [0, 2**32): numpy's seed sequences take no negative "
            "seed, and a larger one is split into 32-bit words that give another seed's draws."
        )


def check_type(value: object, kind: type, name: str, *, fix: str, error: type[SSTError] = ConfigError) -> None:
    """Raise ``error`` (a :class:`ConfigError` unless given) unless ``value`` is a ``kind``,
    naming the argument, what it got, and ``fix``, e.g. ``"pass SSTPolicyConfig(**d) for a dict d"``."""
    if not isinstance(value, kind):
        shown = repr(value)
        shown = shown if len(shown) <= 60 else shown[:57] + "..."
        raise error(f"{name} must be a {kind.__name__}; got {type(value).__name__} {shown}: {fix}.")
