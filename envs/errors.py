"""Exceptions raised by :mod:`envs`.

Each class also inherits the builtin that describes the problem, so ``except
ValueError`` or ``except KeyError`` keeps working. Messages name the bad value and say
how to fix it.
"""

from __future__ import annotations


class EnvError(Exception):
    """Base class of every error raised by :mod:`envs`."""


class UnknownObjectError(EnvError, KeyError):
    """An object name or index is not in the catalogue."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0]) if self.args else ""


class InvalidActionError(EnvError, ValueError):
    """An action is NaN, inf, of the wrong shape, or outside the action space."""


class MeshError(EnvError, ValueError):
    """A mesh cannot be read, is not watertight after repair, or has implausible units."""


class ParameterError(EnvError, ValueError):
    """A procedural family parameter is outside its valid range."""


class ResetNeededError(EnvError, ValueError):
    """An environment was stepped before ``reset``, or again after its episode ended."""


class InvalidArgumentError(EnvError, ValueError):
    """An environment argument, reset option or helper argument has an invalid value."""


class InvalidArgumentTypeError(EnvError, TypeError):
    """An environment argument or reset option has the wrong type (e.g. ``options`` is not a dict)."""


class SceneError(EnvError, ValueError):
    """A scene cannot be built or observed (a camera that sees nothing, a container too
    small for its particles, a collision shape PyBullet rejects, a name taken twice)."""


class DemoSearchError(EnvError, ValueError):
    """A scripted expert found no demonstration within the bound."""
