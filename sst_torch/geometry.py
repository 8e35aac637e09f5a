"""Point-cloud geometry: validation, RMS radius, nearest-neighbour distances, the summed
distance ``D`` of the paper, and canonical-shape selection.

Use this module whenever two point clouds are compared. Everything works on batched
torch tensors and runs on any device; nothing here needs trimesh or pybullet.
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from os import PathLike

import torch
from torch import Tensor

from sst_torch.errors import InputDataError


def _as_tensor(cloud: Tensor, name: str) -> Tensor:
    """``cloud`` as a tensor, or an error that names what it got (a path, say)."""
    if isinstance(cloud, Tensor):
        return cloud
    try:
        return torch.as_tensor(cloud)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise InputDataError(
            f"{name} must be a tensor or array of shape `n x 3`; got {type(cloud).__name__}"
            + (f" {cloud!r} (load the file first, e.g. with numpy.load)" if isinstance(cloud, (str, PathLike)) else "")
        ) from exc


def as_cloud(cloud: Tensor, *, name: str = "cloud", min_points: int = 1) -> Tensor:
    r"""Check that ``cloud`` is a finite point cloud and return it as a tensor.

    Args:
        cloud: A `n x 3` or `batch_shape x n x 3` tensor (or anything ``torch.as_tensor``
            accepts).
        name: The name used in error messages.
        min_points: The smallest valid ``n``.

    Returns:
        The cloud as a floating-point tensor. A floating-point input keeps its dtype (a
        numpy float64 array stays float64; a list of Python floats gets
        ``torch.get_default_dtype()``); an integer input is cast to
        ``torch.get_default_dtype()`` (float32 unless changed).

    Raises:
        InputDataError: If the cloud has the wrong shape, too few points, or NaN/inf.
    """
    cloud = _as_tensor(cloud, name)
    if not cloud.is_floating_point():
        cloud = cloud.to(torch.get_default_dtype())
    if cloud.dim() < 2 or cloud.shape[-1] != 3:
        hint = ""
        if cloud.dim() == 2 and cloud.shape[0] == 3:
            hint = " It looks transposed (`3 x n`): pass cloud.T instead."
        elif cloud.dim() < 2:
            hint = " Reshape it to `n x 3`, e.g. cloud.reshape(-1, 3)."
        raise InputDataError(
            f"{name} must have shape `n x 3` or `batch_shape x n x 3`; got shape "
            f"{tuple(cloud.shape)}.{hint}"
        )
    if cloud.shape[-2] < min_points:
        raise InputDataError(
            f"{name} has {cloud.shape[-2]} points, but at least {min_points} are needed; "
            "sample more points from the object."
        )
    if not torch.isfinite(cloud).all():
        bad = (~torch.isfinite(cloud)).any(dim=-1).sum().item()
        raise InputDataError(
            f"{name} contains {bad} point(s) with NaN or inf coordinates; remove them "
            "first, e.g. cloud[torch.isfinite(cloud).all(-1)], or, for a padded batch (pad_clouds), "
            "pass its mask as target_mask."
        )
    return cloud


def masked_cloud(
    cloud: Tensor,
    mask: Tensor | None,
    *,
    name: str = "cloud",
    mask_name: str = "target_mask",
    min_points: int = 2,
    purpose: str = "CPD",
) -> tuple[Tensor, Tensor | None]:
    r"""Check ``mask`` against ``cloud`` and zero the masked-out points.

    Masked-out points may hold anything (e.g. NaN padding from :func:`pad_clouds
    <sst_torch.registration.pad_clouds>`); they are zeroed so that :func:`as_cloud`'s
    finiteness check sees only the real ones.

    Args:
        cloud: A `batch_shape x n x 3` cloud (tensor or array).
        mask: ``None``, or a boolean `batch_shape x n` tensor, True at real points.
        name: The cloud's name in error messages.
        mask_name: The mask's name in error messages.
        min_points: The fewest real points each cloud of the batch must keep.
        purpose: What needs them, for the error message.

    Returns:
        ``(cloud, mask)``: the cloud as a tensor, and the mask on its device.
    """
    cloud = _as_tensor(cloud, name)
    if mask is None:
        return cloud, None
    mask = torch.as_tensor(mask, device=cloud.device)
    if mask.dtype != torch.bool:
        raise InputDataError(
            f"{mask_name} must be a boolean tensor (True at real points); got {mask.dtype}. "
            "Convert it with .bool()."
        )
    if mask.shape != cloud.shape[:-1]:
        raise InputDataError(
            f"{mask_name} must have shape {tuple(cloud.shape[:-1])} to match {name} "
            f"{tuple(cloud.shape)}; got {tuple(mask.shape)}."
        )
    if cloud.is_floating_point():
        cloud = torch.where(mask.unsqueeze(-1), cloud, torch.zeros_like(cloud))
    if mask.dim() >= 1:
        counts = mask.reshape(-1, mask.shape[-1]).sum(-1)
        if (counts < min_points).any():
            bad = int(torch.nonzero(counts < min_points)[0, 0])
            raise InputDataError(
                f"{name} {bad} has {int(counts[bad])} unmasked point(s), but {purpose} needs at least "
                f"{min_points}; set more of its {mask_name} to True or leave it out of the batch."
            )
    return cloud, mask


def rms_radius(cloud: Tensor) -> Tensor:
    r"""The root-mean-square distance of a cloud's points from its centroid.

    Args:
        cloud: A `batch_shape x n x 3` tensor.

    Returns:
        A `batch_shape` tensor (0 for all-coincident points).
    """
    cloud = as_cloud(cloud)
    return (cloud - cloud.mean(-2, keepdim=True)).square().sum(-1).mean(-1).sqrt()


def nn_distances(a: Tensor, b: Tensor, *, chunk_size: int = 4096) -> Tensor:
    r"""Distance from every point of ``a`` to its nearest neighbour in ``b``.

    Args:
        a: A `batch_shape x n x 3` tensor of query points.
        b: A `batch_shape x m x 3` tensor of reference points (the batch shapes
            broadcast).
        chunk_size: Number of query points handled at once, which bounds the memory to
            `chunk_size x m` distances per batch element.

    Returns:
        A `batch_shape x n` tensor of Euclidean distances. It is differentiable with
        respect to both inputs.
    """
    a = as_cloud(a, name="a")
    b = as_cloud(b, name="b")
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise InputDataError(f"chunk_size must be an integer >= 1; got {chunk_size!r}.")
    dtype = torch.promote_types(a.dtype, b.dtype)
    a, b = a.to(dtype), b.to(dtype)
    try:
        batch = torch.broadcast_shapes(a.shape[:-2], b.shape[:-2])
    except RuntimeError:
        raise InputDataError(
            f"the batch shapes of a {tuple(a.shape)} and b {tuple(b.shape)} do not broadcast; give "
            "`batch_shape x n x 3` and `batch_shape x m x 3` clouds with matching (or size-1) batch dims."
        ) from None
    a = a.expand(*batch, *a.shape[-2:])
    b = b.expand(*batch, *b.shape[-2:])
    # The nearest-neighbour search works relative to b's centre and in at least float32:
    # the expansion below loses the digits of |x|^2 that the clouds' offset from the origin
    # takes up (in float32, a cloud 5 m from the origin got D(a, a) = 0.23), and half
    # precision has too few for any cloud.
    work = torch.promote_types(dtype, torch.float32)
    tiny = torch.finfo(work).tiny  # (half precision's is 6e-5: sqrt(d^2 + tiny) would double a 5 mm distance)
    with torch.no_grad():
        b_work = b.to(work)
        centre = b_work.mean(-2, keepdim=True)
        b_rel = b_work - centre
        b_sq = b_rel.pow(2).sum(-1).unsqueeze(-2)
    out = []
    for start in range(0, a.shape[-2], chunk_size):
        part = a[..., start : start + chunk_size, :]
        # Find the nearest neighbour by the fast expansion of squared distances, then
        # measure the distance to it exactly, so D(a, a) == 0 and the gradient is
        # that of the true distance (finite at coincidence thanks to ``tiny``).
        with torch.no_grad():
            rel = part.to(work) - centre
            d2 = rel.pow(2).sum(-1, keepdim=True) - 2.0 * rel @ b_rel.transpose(-1, -2) + b_sq
            idx = d2.argmin(dim=-1)
        nearest = torch.gather(b, -2, idx.unsqueeze(-1).expand(*idx.shape, 3))
        out.append(torch.sqrt((part - nearest).to(work).pow(2).sum(-1) + tiny).to(dtype))
    return torch.cat(out, dim=-1)


def summed_distance(a: Tensor, b: Tensor) -> Tensor:
    r"""The paper's shape distance ``D(a, b) = sum_m min_n ||a_m - b_n||``.

    ``D`` is not symmetric: every point of ``a`` looks for its nearest point in ``b``.
    It does not depend on the order of the points in either cloud.

    Args:
        a: A `batch_shape x n x 3` tensor.
        b: A `batch_shape x m x 3` tensor.

    Returns:
        A `batch_shape` tensor of summed distances (in the units of the clouds), in the
        clouds' dtype; half-precision sums are accumulated in float32.
    """
    d = nn_distances(a, b)
    return d.sum(dim=-1, dtype=torch.promote_types(d.dtype, torch.float32)).to(d.dtype)


def pairwise_summed_distance(clouds: Sequence[Tensor] | Tensor) -> Tensor:
    r"""The matrix ``D[i, j] = D(clouds[i], clouds[j])`` for a set of clouds.

    Args:
        clouds: A list of `n_i x 3` tensors (sizes may differ) or a `N x n x 3` tensor.

    Returns:
        A `N x N` tensor with a zero diagonal.
    """
    clouds = _as_cloud_list(clouds)
    n = len(clouds)
    dist = torch.zeros(n, n, dtype=clouds[0].dtype, device=clouds[0].device)
    for i in range(n):
        for j in range(n):
            if i != j:
                dist[i, j] = summed_distance(clouds[i], clouds[j])
    return dist


def select_canonical(
    clouds: Sequence[Tensor] | Tensor, *, candidates: Sequence[int] | None = None
) -> int:
    r"""Index of the canonical shape: ``argmin_s sum_i D(s, s_i)``.

    Args:
        clouds: A list of `n_i x 3` tensors or a `N x n x 3` tensor, at least one.
        candidates: Indices the canonical shape may be chosen from (for example the
            objects that carry a demonstration); None allows every cloud. The sum
            still runs over all clouds.

    Returns:
        The index of the cloud with the smallest summed distance to all others. Ties
        go to the lowest index.
    """
    n = clouds.shape[0] if isinstance(clouds, Tensor) else len(clouds)
    allowed = None
    if candidates is not None:  # checked before the quadratic distance matrix
        wrong = InputDataError(
            f"candidates must be a non-empty list of integer indices into the {n} clouds; got {candidates!r}"
        )
        try:
            items = list(candidates)
        except TypeError:
            raise wrong from None
        if not items or any(isinstance(c, bool) or not isinstance(c, numbers.Integral) for c in items):
            raise wrong
        allowed = sorted({int(c) for c in items})
        if allowed[0] < 0 or allowed[-1] >= n:
            raise wrong
    totals = pairwise_summed_distance(clouds).sum(dim=1)
    if allowed is None:
        return int(torch.argmin(totals).item())
    return allowed[int(torch.argmin(totals[allowed]).item())]


def _as_cloud_list(clouds: Sequence[Tensor] | Tensor) -> list[Tensor]:
    if isinstance(clouds, Tensor):
        if clouds.dim() != 3:
            raise InputDataError(
                f"a stack of clouds must have shape `N x n x 3`; got {tuple(clouds.shape)}"
            )
        clouds = list(clouds.unbind(0))
    clouds = [as_cloud(c, name=f"clouds[{i}]") for i, c in enumerate(clouds)]
    if not clouds:
        raise InputDataError("at least one cloud is needed; got an empty list")
    for i, c in enumerate(clouds):
        if c.dim() != 2:
            raise InputDataError(
                f"clouds[{i}] must have shape `n x 3`; got {tuple(c.shape)}"
            )
    dtype = clouds[0].dtype
    for c in clouds[1:]:
        dtype = torch.promote_types(dtype, c.dtype)
    return [c.to(dtype) for c in clouds]
