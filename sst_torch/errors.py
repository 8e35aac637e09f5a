"""Exceptions and warnings raised by :mod:`sst_torch`.

Use these classes to catch SST's own errors. Each derives from :class:`SSTError` and
from ``ValueError``, so callers that already catch ``ValueError`` keep working. Most
arguments of the wrong type get one of them too (a :class:`ConfigError` for a setting,
an :class:`InputDataError` for data); a few checks, in the runner and the acquisition
settings, raise the builtin ``TypeError``, which is not an :class:`SSTError`.
"""

from __future__ import annotations


class SSTError(Exception):
    """Base class of :mod:`sst_torch`'s own errors (not of the builtin ``TypeError`` a few
    of its type checks raise)."""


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


class ImputedDataWarning(SSTWarning):
    """Some data points were fitted at a stand-in value, not their own (an execution the
    env flagged anomalous, at the highest valid cost: :func:`sst_torch.acquisition.model_costs`)."""


class ModelFitWarning(SSTWarning):
    """A model fit failed; the previous model (or the initial hyperparameters) is kept."""
