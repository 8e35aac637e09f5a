"""Exceptions and warnings raised by :mod:`sst_torch`.

Use these classes to catch SST's own errors. Each also inherits the builtin that
describes the problem (``ValueError`` for bad values, ``TypeError`` for bad types), so
callers that already catch the builtin keep working.
"""

from __future__ import annotations


class SSTError(Exception):
    """Base class of every error raised by :mod:`sst_torch`."""


class InputDataError(SSTError, ValueError):
    """A tensor or point cloud has the wrong shape, size or values (empty, NaN, inf)."""


class ConfigError(SSTError, ValueError):
    """A settings value is outside its valid range."""


class NotFittedError(SSTError, ValueError):
    """A model was used before ``fit`` was called on it."""


class SSTWarning(UserWarning):
    """Base class of SST's warnings: a data-quality problem that is not fatal."""


class DroppedDataWarning(SSTWarning):
    """Some data points were not usable (NaN or inf) and were dropped."""


class ModelFitWarning(SSTWarning):
    """A model fit failed; the previous model (or the initial hyperparameters) is kept."""
