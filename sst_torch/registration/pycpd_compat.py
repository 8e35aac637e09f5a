"""pycpd's deformable model, expressed as a :class:`CPDConfig` for one pair of clouds.

Use :func:`pycpd_config` to run the registration that
``pycpd.DeformableRegistration(X=target, Y=source, ...)`` runs, with this package's
implementation: to port code from pycpd, or to compare the two implementations on
the same model (``scripts/bench_cpd.py`` does).

pycpd works in the data's units and does not normalise; :func:`register` centres each
cloud and scales it to unit RMS radius first. The conversion follows from that:

- the kernel lives on the source, so its width is ``beta / R_source``;
- ``sigma2`` and the regulariser live in the target's frame, so ``lambda_ = alpha
  R_target**2`` (pycpd's ``alpha`` weighs ``sigma2``, so it is in inverse squared
  data units: its default 2 in centimetres is 2e4 in metres) and the absolute ``sigma2`` tolerance is ``tolerance / R_target**2``
  (pycpd stops on the absolute change of ``sigma2``, and has no relative rule);
- CPD's outlier term ``(2 pi sigma2)^(D/2) w / (1 - w) M / N`` is not scale-free, so
  ``w`` is converted to give the same term: ``w / (1 - w)`` times ``R_target**3``.

When the two clouds share their centroid and RMS radius, the two problems are the
same and the registrations agree to rounding (``tests/sst_torch/test_cpd.py`` checks
this against pycpd 2.0.0). Otherwise ours first matches the centroid and the scale,
which pycpd's warp has to absorb, so the results differ.
"""

from __future__ import annotations

import math
from dataclasses import replace

from torch import Tensor

from sst_torch.errors import ConfigError, InputDataError
from sst_torch.geometry import as_cloud
from sst_torch.registration.cpd import CPDConfig

__all__ = ["pycpd_config"]


def _rms_radius(cloud: Tensor) -> float:
    return float((cloud - cloud.mean(0)).square().sum(-1).mean().sqrt())


def pycpd_config(
    source: Tensor,
    target: Tensor,
    *,
    beta: float = 2.0,
    alpha: float = 2.0,
    tolerance: float = 1e-3,
    max_iterations: int = 100,
    w: float = 0.0,
    base: CPDConfig = CPDConfig(),
) -> CPDConfig:
    r"""The settings that make :func:`register` run pycpd's model on this pair.

    The keyword arguments are ``pycpd.DeformableRegistration``'s, with its defaults,
    in the data's units.

    Args:
        source: The `M x 3` cloud that is warped (pycpd's ``Y``).
        target: The `N x 3` cloud (pycpd's ``X``). One target: the conversion depends
            on its scale, so register a batch with one config per target.
        beta: pycpd's kernel width, in data units.
        alpha: pycpd's regularisation weight, in inverse squared data units.
        tolerance: pycpd's stopping tolerance on the absolute change of ``sigma2``,
            in squared data units.
        max_iterations: pycpd's iteration budget.
        w: pycpd's outlier weight, in ``[0, 1)``.
        base: The config whose other fields (``low_rank``, ``dtype``, ``seed``,
            ``sigma2_min``) are kept.

    Returns:
        A :class:`CPDConfig` with ``beta``, ``lambda_``, ``w``, ``tol=0``, ``tol_abs``
        and ``max_iter`` set.

    Raises:
        InputDataError: If a cloud is not `n x 3` with at least 2 points and a
            positive spread, or if the target is a batch.
        ConfigError: If a setting is invalid (``beta`` or ``alpha`` not positive, a
            negative ``tolerance``, ``w`` outside ``[0, 1)``).
    """
    source = as_cloud(source, name="source", min_points=2)
    target = as_cloud(target, name="target", min_points=2)
    for name, cloud in (("source", source), ("target", target)):
        if cloud.dim() != 2:
            raise InputDataError(
                f"pycpd_config needs one `n x 3` {name}; got shape {tuple(cloud.shape)}. The conversion "
                "depends on each target's scale: build one config per target."
            )
    r_source, r_target = _rms_radius(source.double()), _rms_radius(target.double())
    for name, radius in (("source", r_source), ("target", r_target)):
        if not radius > 0:
            raise InputDataError(f"the {name}'s points all coincide (RMS radius {radius}); pycpd's units are undefined.")
    for name, value, low in (("beta", beta, "> 0"), ("alpha", alpha, "> 0"), ("tolerance", tolerance, ">= 0")):
        if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)) or not (
            value > 0 or (low == ">= 0" and value == 0)
        ):
            raise ConfigError(f"pycpd_config's {name} must be a finite number {low}; got {value!r}.")
    if not (isinstance(max_iterations, int) and not isinstance(max_iterations, bool) and max_iterations >= 1):
        raise ConfigError(f"pycpd_config's max_iterations must be an integer >= 1; got {max_iterations!r}.")
    if not (isinstance(w, (int, float)) and not isinstance(w, bool) and 0.0 <= w < 1.0):
        raise ConfigError(f"pycpd_config's w (pycpd's outlier weight) must lie in [0, 1); got {w!r}.")
    ratio = w / (1.0 - w) * r_target**3
    return replace(
        base,
        beta=beta / r_source,
        lambda_=alpha * r_target**2,
        w=ratio / (1.0 + ratio),
        tol=0.0,
        tol_abs=tolerance / r_target**2,
        max_iter=max_iterations,
    )
