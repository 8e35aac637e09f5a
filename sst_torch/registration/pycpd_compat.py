"""pycpd's deformable model, expressed as a :class:`CPDConfig` for one pair of clouds.

Use :func:`pycpd_config` to port code from pycpd's ``DeformableRegistration`` to this
package, or to compare the two implementations on the same kernel, regulariser and
stopping rule (``scripts/bench_cpd.py`` does).

pycpd works in the data's units and does not normalise; :func:`register` centres each
cloud and scales it to unit RMS radius first. The conversion follows from that:

- the kernel lives on the source, so its width is ``beta / R_source``;
- ``sigma2`` and the regulariser live in the target's frame, so
  ``lambda_ = alpha * R_target**2`` (pycpd's ``alpha`` weighs ``sigma2``, so it is in
  inverse squared data units: its default 2 in centimetres is 2e4 in metres), and the
  absolute ``sigma2`` tolerance is ``tolerance / R_target**2`` (pycpd stops on the
  absolute change of ``sigma2`` and has no relative rule);
- CPD's outlier term ``(2 pi sigma2)^(D/2) w / (1 - w) M / N`` is not scale-free, so
  ``w`` is converted to give the same term: ``w / (1 - w)`` times ``R_target**3``.

When the two clouds share their centroid and RMS radius, the two problems are the same
and the registrations agree to rounding (``tests/sst_torch/test_pycpd_compat.py``
checks this against pycpd 2.0.0). Otherwise ours first moves and scales the source
onto the target's centroid and RMS radius, which pycpd's warp has to do itself, and
the results differ; pycpd given the source so aligned (and ``beta`` scaled by
``R_target / R_source``) solves our problem again.
"""

from __future__ import annotations

import math
import numbers
import operator
from dataclasses import replace

import torch
from torch import Tensor

from sst_torch.errors import ConfigError, InputDataError
from sst_torch.geometry import as_cloud, rms_radius
from sst_torch.registration.cpd import CPDConfig, _scale_floor

__all__ = ["pycpd_config"]


def _real(name: str, value: object, *, positive: bool) -> float:
    """``value`` as a float, if it is a finite real number (> 0, or >= 0)."""
    if not isinstance(value, numbers.Real) or isinstance(value, bool):
        raise ConfigError(f"pycpd_config's {name} must be a real number; got {value!r} ({type(value).__name__}).")
    value = float(value)
    if not math.isfinite(value) or value < 0 or (positive and value == 0):
        raise ConfigError(f"pycpd_config's {name} must be finite and {'> 0' if positive else '>= 0'}; got {value!r}.")
    return value


def pycpd_config(
    source: Tensor,
    target: Tensor,
    *,
    beta: float = 2.0,
    alpha: float = 2.0,
    tolerance: float = 1e-3,
    max_iterations: int = 100,
    w: float = 0.0,
    base: CPDConfig | None = None,
) -> CPDConfig:
    r"""The settings that give :func:`register` pycpd's kernel, regulariser and stopping rule.

    The keyword arguments are ``pycpd.DeformableRegistration``'s, with its defaults,
    in the data's units. Where source and target differ in centroid or RMS radius,
    ours aligns those first (see the module docstring), so the warps differ from
    pycpd's.

    Args:
        source: The `M x 3` cloud that is warped (pycpd's ``Y``).
        target: The `N x 3` cloud (pycpd's ``X``). One target: the conversion depends
            on its scale, so register each target of a batch with its own config.
        beta: pycpd's kernel width, in data units.
        alpha: pycpd's regularisation weight, in inverse squared data units.
        tolerance: pycpd's stopping tolerance on the absolute change of ``sigma2``,
            in squared data units.
        max_iterations: pycpd's iteration budget.
        w: pycpd's outlier weight, in ``[0, 1)``.
        base: The config whose other fields (``low_rank``, ``dtype``, ``seed``,
            ``sigma2_min``) are kept; ``None`` is ``CPDConfig()``. It must not set a
            refinement stage, which pycpd does not have.

    Returns:
        A :class:`CPDConfig` with ``beta``, ``lambda_``, ``w``, ``tol=0``, ``tol_abs``
        and ``max_iter`` set.

    Raises:
        InputDataError: If a cloud is not `n x 3` with at least 2 points, NaN-free, or
            if its points all coincide (``register`` does not scale such a cloud), or
            if the target is a batch.
        ConfigError: If a setting is invalid (``beta`` or ``alpha`` not positive, a
            negative ``tolerance``, ``w`` outside ``[0, 1)`` or too close to 1 for the
            target's scale), or ``base`` sets ``refine_beta``.
    """
    base = CPDConfig() if base is None else base
    if not isinstance(base, CPDConfig):
        raise ConfigError(f"pycpd_config's base must be a CPDConfig or None; got {type(base).__name__}.")
    if base.refine_beta is not None:
        raise ConfigError(
            f"pycpd_config's base sets refine_beta={base.refine_beta!r}; pycpd has no second stage. "
            "Pass a base without refine_beta / refine_lambda."
        )
    beta, alpha = _real("beta", beta, positive=True), _real("alpha", alpha, positive=True)
    tolerance, w = _real("tolerance", tolerance, positive=False), _real("w", w, positive=False)
    if w >= 1.0:
        raise ConfigError(f"pycpd_config's w (pycpd's outlier weight) must lie in [0, 1); got {w!r}.")
    try:
        if isinstance(max_iterations, bool):
            raise TypeError
        max_iterations = operator.index(max_iterations)
    except TypeError:
        raise ConfigError(f"pycpd_config's max_iterations must be an integer; got {max_iterations!r}.") from None
    if max_iterations < 1:
        raise ConfigError(f"pycpd_config's max_iterations must be an integer >= 1; got {max_iterations!r}.")

    source = as_cloud(source, name="source", min_points=2)
    target = as_cloud(target, name="target", min_points=2)
    dtype = base.dtype or torch.promote_types(source.dtype, target.dtype)
    radii = {}
    for name, cloud in (("source", source), ("target", target)):
        if cloud.dim() != 2:
            raise InputDataError(
                f"pycpd_config needs one `n x 3` {name}; got shape {tuple(cloud.shape)}. The conversion "
                "depends on each target's scale: build one config per target and register them one by one."
            )
        # the RMS radius register divides by (computed in float64 for the conversion;
        # register leaves a cloud unscaled at or below its dtype's floor)
        radius = float(rms_radius(cloud.double()))
        if not radius > _scale_floor(dtype):
            raise InputDataError(
                f"the {name}'s points all coincide (RMS radius {radius:.3g}), so register does not scale it "
                "and pycpd's settings have no conversion; pass clouds with some spread."
            )
        radii[name] = radius
    r_source, r_target = radii["source"], radii["target"]
    ratio = w / (1.0 - w) * r_target**3
    converted_w = ratio / (1.0 + ratio)
    if converted_w >= 1.0:
        raise ConfigError(
            f"pycpd_config's w={w!r} becomes {converted_w!r} at the target's RMS radius {r_target:.3g} "
            "(the outlier term scales with the radius cubed); lower w or express the data in smaller units."
        )
    return replace(
        base,
        beta=beta / r_source,
        lambda_=alpha * r_target**2,
        w=converted_w,
        tol=0.0,
        tol_abs=tolerance / r_target**2,
        max_iter=max_iterations,
    )
