r"""The clock offset and the rotation between a camera (or any trajectory) and an IMU, from angular
velocities alone.

Steps 3 and 4 of a calibration's initialisation (:mod:`torchspline.initialisation`):
:func:`estimate_time_offset` cross-correlates :math:`|\omega_{cam}|` with :math:`|\omega_{imu}|`, which
do not depend on the unknown rotation between the sensors, for a first Kalibr ``timeshift_cam_imu``
(:math:`t_{imu} = t_{cam} + \tau`); :func:`refine_offset_and_rotation` then finds the offset and the
rotation ``R_cam_imu`` with :math:`\omega_{cam} = R_{cam,imu}\,\omega_{imu}` (:func:`align_rotation`,
Kabsch) together.
"""

from __future__ import annotations

import math

import torch

from ._validation import check_increasing_seconds, check_positive, check_shape
from .errors import IllConditionedError, InitialisationError, ShapeError
from .lie import nearest_rotation
from .records import stack_padded
from .spline import SE3Spline, SplineEvaluation, SplitSpline

__all__ = ["align_rotation", "align_rotation_at_offset", "refine_offset_and_rotation", "estimate_time_offset"]

# The times per angular-velocity lookup in the grid of offsets _search_offsets tries.
_SEARCH_QUERIES = 65536


# --------------------------------------------------------------------------------------------------
# Rotation between the sensors


def align_rotation(
    angular_velocity_cam: torch.Tensor,
    angular_velocity_imu: torch.Tensor,
    *,
    centred: bool = True,
    min_excitation: float = 1e-2,
) -> torch.Tensor:
    r"""The rotation ``R_cam_imu`` that maps IMU angular velocities onto the camera's (Kabsch).

    .. math:: \min_{R \in SO(3),\, c} \sum_i \big|\omega_{cam,i} - R\,\omega_{imu,i} - c\big|^2, \qquad
              R = U \operatorname{diag}(1, 1, \det U V^\top) V^\top, \quad
              U S V^\top = \sum_i \bar\omega_{cam,i}\, \bar\omega_{imu,i}^\top

    (Kabsch, Acta Cryst. A32, 1976; Umeyama, TPAMI 1991, for the determinant), with
    :math:`\bar\omega` the samples minus their mean when ``centred``. The offset :math:`c = R\,b_g` absorbs a
    constant gyroscope bias :math:`b_g` in ``angular_velocity_imu``, which otherwise enters the
    cross-covariance through the mean angular velocity as :math:`M\, \mathrm{mean}(\omega_{cam})\, b_g^\top`
    (a net turn of the rig makes that large).

    The rotation is determined only if the angular velocity varies about at least two axes. The
    singular values :math:`s_1 \ge s_2 \ge s_3` of the cross-covariance measure this (for noise-free data
    they are :math:`M` times the variances of :math:`\omega` along its principal axes); :math:`s_2 < ` ``min_excitation``
    :math:`\cdot\, s_1` raises rather than return a rotation that the noise chose.

    Args:
        angular_velocity_cam: camera angular velocities in the camera frame, rad/s, ``(M, 3)``.
        angular_velocity_imu: IMU angular velocities (gyroscope readings) at the same instants, ``(M, 3)``.
        centred: remove the means first (estimate the offset ``c``).
        min_excitation: smallest admitted ``s_2 / s_1``; 0 disables the check.

    Returns:
        ``R_cam_imu``, ``(3, 3)``, a proper rotation (det +1).

    Raises:
        ShapeError: shapes other than ``(M, 3)`` with ``M >= 3``, or different ``M``.
        IllConditionedError: ``s_2 < min_excitation * s_1`` (rotation about one axis only, or none).

    Example:
        >>> from torchspline.lie import exp_so3
        >>> w_imu = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 0.0]], dtype=torch.float64)
        >>> R_cam_imu = exp_so3(torch.tensor([0.0, 0.0, torch.pi / 2], dtype=torch.float64))
        >>> torch.allclose(align_rotation(w_imu @ R_cam_imu.mT, w_imu), R_cam_imu)
        True
    """
    count = check_shape(angular_velocity_cam, "angular_velocity_cam", ("M", 3), minimum={"M": 3})
    check_shape(angular_velocity_imu, "angular_velocity_imu", ("M", 3), sizes=count)
    if isinstance(min_excitation, bool) or not (isinstance(min_excitation, (int, float)) and 0 <= min_excitation < 1):
        raise InitialisationError(f"min_excitation must be a number in [0, 1), got {min_excitation!r}")
    w_cam, w_imu = angular_velocity_cam, angular_velocity_imu.to(angular_velocity_cam.dtype)
    if centred:
        w_cam, w_imu = w_cam - w_cam.mean(0), w_imu - w_imu.mean(0)
    covariance = w_cam.mT @ w_imu
    u, singular, vh = torch.linalg.svd(covariance)
    if not bool(singular[1] >= min_excitation * singular[0]) or not bool(singular[0] > 0):
        raise IllConditionedError(
            "the angular velocity must vary about at least two axes to determine R_cam_imu: expected singular "
            f"values of the cross-covariance with s2 >= {min_excitation} * s1, got {singular.tolist()} "
            "(rotate the rig about all of its axes)"
        )
    # The Kabsch fix on the cross-covariance's own SVD (nearest_rotation of u @ vh, an orthogonal matrix
    # whose singular values are all 1, flipped an arbitrary direction: 89 deg off on two-axis motion).
    return nearest_rotation(covariance)


def _between_poses(t_s: torch.Tensor, t_poses_s: torch.Tensor, within_s: float) -> torch.Tensor:
    """Which times ``t_s`` ``(...)`` lie between two consecutive of the increasing ``t_poses_s`` ``(F,)``
    at most ``within_s`` apart (or on one of them): where poses on both sides hold a spline fitted to
    them, not beyond the last pose before a gap of them."""
    count = t_poses_s.shape[0]
    after = torch.searchsorted(t_poses_s, t_s.contiguous())  # the first pose at or after t
    before = torch.searchsorted(t_poses_s, t_s.contiguous(), right=True) - 1  # the last at or before
    ok = (before >= 0) & (after < count)
    span = t_poses_s[after.clamp_max(count - 1)] - t_poses_s[before.clamp_min(0)]
    return ok & (span <= within_s)


def _inside_span(
    spline: SE3Spline | SplitSpline,
    t_imu_s: torch.Tensor,
    timeshift: float,
    margin_s: float,
    support: tuple[torch.Tensor, float] | None = None,
) -> torch.Tensor:
    """Which IMU samples ``(M,)`` fall inside the spline at its time ``t_imu - timeshift``, ``margin_s``
    from either end, and, with ``support = (t_poses_s (F,), within_s)``, between two consecutive pose
    times the spline was fitted to (spline time) at most ``within_s`` apart (:func:`_between_poses`);
    at least 3 or an InitialisationError."""
    start, end = spline.time_range
    t_spline = t_imu_s - timeshift
    inside = (t_spline >= start + margin_s) & (t_spline <= end - margin_s)
    if support is not None:
        inside = inside & _between_poses(t_spline, *support)
    if int(inside.sum()) < 3:
        near = "" if support is None else f" and between two of its {support[0].shape[0]} poses at most {support[1]} s apart"
        raise InitialisationError(
            f"expected IMU samples within the camera trajectory [{start + margin_s}, {end - margin_s}] s{near} (camera "
            f"time, t_cam = t_imu - {timeshift}), got {int(inside.sum())} of {t_imu_s.shape[0]}"
        )
    return inside


def _camera_at_imu_times(
    camera_spline: SE3Spline | SplitSpline,
    t_imu_s: torch.Tensor,
    timeshift_cam_imu: float,
    margin_s: float,
    support: tuple[torch.Tensor, float] | None = None,
) -> tuple[torch.Tensor, SplineEvaluation]:
    """:func:`_inside_span`'s mask ``(M,)`` and the spline's evaluation there (``derivatives=2``)."""
    inside = _inside_span(camera_spline, t_imu_s, timeshift_cam_imu, margin_s, support)
    with torch.no_grad():
        evaluation = camera_spline.evaluate((t_imu_s - timeshift_cam_imu)[inside], derivatives=2)
    return inside, evaluation


def align_rotation_at_offset(
    camera_spline: SE3Spline | SplitSpline,
    t_imu_s: torch.Tensor,
    gyroscope: torch.Tensor,
    timeshift_cam_imu: float,
    *,
    margin_s: float = 0.0,
    min_excitation: float = 1e-2,
) -> torch.Tensor:
    """:func:`align_rotation` of the camera spline's angular velocity and the gyroscope at a clock offset.

    Each gyroscope sample at IMU time ``t`` is paired with the spline's ``angular_velocity_body`` at
    camera time ``t - timeshift_cam_imu`` (Kalibr's ``t_imu = t_cam + timeshift_cam_imu``); samples outside
    the spline are left out.

    Args:
        camera_spline: ``T_target_cam`` in camera time.
        t_imu_s: IMU timestamps, float64 s, ``(M,)``.
        gyroscope: angular velocity readings, rad/s, ``(M, 3)``.
        timeshift_cam_imu: seconds.
        margin_s: also leave out samples this close to either end of the spline (s).
        min_excitation: as in :func:`align_rotation`.

    Returns:
        ``R_cam_imu``, ``(3, 3)``.

    Raises:
        ShapeError: bad shapes or dtypes.
        InitialisationError: fewer than 3 IMU samples inside the spline.
        IllConditionedError: as in :func:`align_rotation`.
    """
    count = check_increasing_seconds(t_imu_s, "t_imu_s", 3, InitialisationError)
    check_shape(gyroscope, "gyroscope", (count, 3))
    inside, evaluation = _camera_at_imu_times(camera_spline, t_imu_s, float(timeshift_cam_imu), margin_s)
    return align_rotation(evaluation.angular_velocity_body, gyroscope[inside], min_excitation=min_excitation)


def refine_offset_and_rotation(
    camera_spline: SE3Spline | SplitSpline,
    t_imu_s: torch.Tensor,
    gyroscope: torch.Tensor,
    timeshift_cam_imu: float,
    *,
    search_s: float = 0.05,
    margin_s: float = 0.0,
    tolerance_s: float = 1e-5,
    min_excitation: float = 1e-2,
) -> tuple[float, torch.Tensor]:
    r"""Clock offset and ``R_cam_imu`` together, from a starting offset (e.g. :func:`estimate_time_offset`).

    Minimises the residual of the centred Kabsch fit of :func:`align_rotation` over the offset :math:`d`,

    .. math:: \min_d \min_{R, c} \sum_i \big|\omega_{cam}(t_i - d) - R\,\omega_{m,i} - c\big|^2,

    on a grid of 51 offsets over ``timeshift_cam_imu ± search_s`` and then by golden-section search
    around the best one, with :math:`\omega_{cam}` interpolated (cubic Hermite, 32 points per knot
    interval; under 1e-9 relative in simulation) rather than evaluated at every shifted time. Both
    must be estimated together: over a recording, a time shift changes :math:`\omega` by
    :math:`d\,\dot\omega`, and :math:`\sum_i \dot\omega_i \omega_i^\top` is nearly antisymmetric, so a
    rotation fitted at a wrong offset partly absorbs it and a correlation at that rotation stays biased
    (by 2 to 7 ms in simulations where this joint fit was within 1.2 ms).

    Args:
        camera_spline: ``T_target_cam`` in camera time.
        t_imu_s: IMU timestamps, float64 s, ``(M,)``.
        gyroscope: angular velocity readings, rad/s, ``(M, 3)``.
        timeshift_cam_imu: starting offset (s), ``t_imu = t_cam + timeshift``.
        search_s: half-width of the searched offsets (s).
        margin_s: leave out IMU samples this close to either end of the spline (s), beyond those the
            search needs; the same samples enter every offset's fit.
        tolerance_s: width of the final bracket (s).
        min_excitation: as in :func:`align_rotation`, checked at the result.

    Returns:
        ``(timeshift_cam_imu, R_cam_imu (3, 3))``.

    Raises:
        ShapeError: bad shapes or dtypes.
        InitialisationError: fewer than 3 IMU samples inside the spline, bad keyword values, or the best
            offset on the edge of the searched range (the start was more than ``search_s`` off).
        IllConditionedError: as in :func:`align_rotation`.
    """
    count = check_increasing_seconds(t_imu_s, "t_imu_s", 3, InitialisationError)
    check_shape(gyroscope, "gyroscope", (count, 3))
    search_s = check_positive(search_s, "search_s", " of seconds", InitialisationError)
    tolerance_s = check_positive(tolerance_s, "tolerance_s", " of seconds", InitialisationError)
    start = float(timeshift_cam_imu)
    inside = _inside_span(camera_spline, t_imu_s, start, margin_s + search_s)
    times, valid = stack_padded([t_imu_s[inside]])
    start_t = torch.tensor([start], dtype=torch.float64, device=t_imu_s.device)
    offsets, edge = _search_offsets(camera_spline, times, gyroscope[inside][None], valid, start_t, search_s, tolerance_s)
    if bool(edge[0]):
        raise InitialisationError(_edge_message(start, search_s))
    timeshift = float(offsets[0])
    inside, evaluation = _camera_at_imu_times(camera_spline, t_imu_s, timeshift, margin_s)
    rotation = align_rotation(evaluation.angular_velocity_body, gyroscope[inside], min_excitation=min_excitation)
    return timeshift, rotation


def _edge_message(start: float, search_s: float) -> str:
    return (
        f"the best offset lies on the edge of the searched range {start} ± {search_s} s: expected a starting "
        "timeshift_cam_imu within search_s of the optimum; widen search_s or improve the start"
    )


# The overlap, relative to that of the best lag inside max_offset_s, that a lag beyond it needs for its
# correlation to count where the best inside correlates at _GOOD_INSIDE or more (estimate_time_offset):
# EuRoC imu_april's 2 s clock offset leaves 97 % of its 72 s (and correlates 0.48 inside), a lag of half
# a recording 50 %.
_BEYOND_OVERLAP = 0.8
_GOOD_INSIDE = 0.9


def _alignment_costs(w_cam: torch.Tensor, w_imu: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Per sequence, the residual sum of squares of the centred Kabsch fit of :func:`align_rotation`
    (without its excitation check), ``(..., B)`` from angular velocities ``(..., B, M, 3)`` whose rows
    ``valid`` ``(B, M)`` holds."""
    weight = valid.unsqueeze(-1).to(w_cam.dtype)
    count = weight.sum(-2, keepdim=True)
    w_imu = w_imu.to(w_cam.dtype)
    a = (w_cam - (w_cam * weight).sum(-2, keepdim=True) / count) * weight
    b = (w_imu - (w_imu * weight).sum(-2, keepdim=True) / count) * weight
    rotation = nearest_rotation(a.mT @ b)  # Kabsch, as align_rotation
    return (a - b @ rotation.mT).square().sum((-1, -2))


# Grid points per knot interval of _angular_velocity_lookup. The offset search reads the angular
# velocity at every IMU sample for each of its 66 offsets: evaluating the spline there, the search
# took 0.28 s of the batched preparation of 8 simulated 10 s mocap sequences (cProfile; 0.18 s in
# the spline's C evaluations). Interpolated from 32
# points per 0.05 s knot interval instead, the angular velocity was at most 9.6e-10 rad/s off (of
# 1.7 rad/s), the searched offsets and the fits' answers were the same to the bit, and the
# preparation took 0.29 against 0.44 s batched and 0.47 against 0.70 s one sequence at a time
# (medians of 7, alternating in one process).
_LOOKUP_POINTS_PER_KNOT = 32


def _angular_velocity_lookup(spline: SE3Spline | SplitSpline, t_imu_s: torch.Tensor, start: torch.Tensor, search_s: float):
    """The spline's ``angular_velocity_body`` at spline times, as a function of times ``(..., B, M)``
    (``(..., M)`` for an unbatched spline) returning ``(..., B, M, 3)``: cubic Hermite interpolation of
    the angular velocity and its derivative (``angular_acceleration_body``) on a uniform grid of
    :data:`_LOOKUP_POINTS_PER_KNOT` points per knot interval, over the times :func:`_search_offsets`
    reads (``t_imu_s - start`` ``(B, M)``, ``start`` ``(B,)``, within ``search_s``), clamped to the
    grid's ends."""
    # Grid points t0 + i h on one lattice whatever the times, so that a sequence's lookups are the same
    # in a batch and alone (where the splines agree).
    begin, end = spline.time_range
    h = spline.dt / _LOOKUP_POINTS_PER_KNOT
    shifted = t_imu_s - start.unsqueeze(-1)
    last = spline.num_segments * _LOOKUP_POINTS_PER_KNOT
    first = min(max(0, math.floor((float(shifted.min()) - search_s - begin) / h)), last - 1)
    stop = max(min(last, math.ceil((float(shifted.max()) + search_s - begin) / h)), first + 1)
    index = torch.arange(first, stop + 1, dtype=torch.float64, device=t_imu_s.device)
    grid = (begin + h * index).clamp(begin, end)
    with torch.no_grad():
        evaluation = spline.evaluate(grid, derivatives=2)
    nodes = torch.cat([evaluation.angular_velocity_body, h * evaluation.angular_acceleration_body], -1)  # (B?, count, 6)
    low, count = begin + h * first, stop - first + 1

    def at(t: torch.Tensor) -> torch.Tensor:
        x = ((t - low) / h).clamp(0.0, count - 1)
        k = x.floor().clamp(max=count - 2)
        u = (x - k).unsqueeze(-1)
        k = k.long()
        table = nodes.expand(*t.shape[:-1], count, 6)
        left = table.gather(-2, k.unsqueeze(-1).expand(*k.shape, 6))
        right = table.gather(-2, (k + 1).unsqueeze(-1).expand(*k.shape, 6))
        u2 = u * u
        u3 = u2 * u
        return (
            (2 * u3 - 3 * u2 + 1) * left[..., :3]
            + (u3 - 2 * u2 + u) * left[..., 3:]
            + (3 * u2 - 2 * u3) * right[..., :3]
            + (u3 - u2) * right[..., 3:]
        )

    return at


def _search_offsets(
    spline: SE3Spline | SplitSpline,
    t_imu_s: torch.Tensor,
    gyroscope: torch.Tensor,
    valid: torch.Tensor,
    start: torch.Tensor,
    search_s: float,
    tolerance_s: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`refine_offset_and_rotation`'s search for ``B`` sequences in lockstep, one lookup
    (:func:`_angular_velocity_lookup`) per step for all of them, from one spline evaluation.

    Args:
        spline: unbatched, or batch ``(B,)``: sequence ``b`` reads element ``b``.
        t_imu_s: ``(B, M)``, each row padded with times inside its spline for every searched offset.
        gyroscope: ``(B, M, 3)``.
        valid: ``(B, M)``, False on the padding.
        start: ``(B,)``, the starting offsets (s).
        search_s, tolerance_s: as for :func:`refine_offset_and_rotation`.

    Returns:
        ``(offsets (B,), edge (B,))``: ``edge`` where the best grid offset is an end of the grid (the
        offset is then meaningless).
    """

    w_cam_at = _angular_velocity_lookup(spline, t_imu_s, start, search_s)

    def costs(offsets: torch.Tensor) -> torch.Tensor:
        return _alignment_costs(w_cam_at(t_imu_s - offsets.unsqueeze(-1)), gyroscope, valid)

    steps = 25
    fractions = torch.arange(2 * steps + 1, dtype=torch.float64, device=start.device) / steps - 1.0
    grid = start + search_s * fractions.unsqueeze(-1)  # (2 steps + 1, B)
    # Several grid offsets per lookup, up to _SEARCH_QUERIES times (which bounds the temporaries):
    # fewer, larger calls. With the spline evaluations the lookup replaced, one sequence's 51 offsets
    # of 2000 IMU samples took 51 calls of 3-4 ms each, where two of 26 offsets took 35 ms each.
    per_call = max(1, _SEARCH_QUERIES // t_imu_s.numel())
    grid_costs = torch.cat([costs(offsets) for offsets in grid.split(per_call)])
    best = grid_costs.argmin(0)  # the first of equal costs
    edge = (best == 0) | (best == 2 * steps)
    best = best.clamp(1, 2 * steps - 1).unsqueeze(0)
    # Golden-section search on the bracket of the best grid point (Press et al., Numerical Recipes, 10.2).
    low, high = grid.gather(0, best - 1)[0], grid.gather(0, best + 1)[0]
    ratio = (math.sqrt(5.0) - 1.0) / 2.0
    left, right = high - ratio * (high - low), low + ratio * (high - low)
    cost_left, cost_right = costs(left), costs(right)
    while True:
        open_ = high - low > tolerance_s
        if not bool(open_.any()):
            break
        to_left = open_ & (cost_left < cost_right)  # the minimum is in [low, right]
        to_right = open_ & ~(cost_left < cost_right)  # in [left, high]
        high, right, cost_right, low, left, cost_left = (
            torch.where(to_left, right, high),
            torch.where(to_left, left, right),
            torch.where(to_left, cost_left, cost_right),
            torch.where(to_right, left, low),
            torch.where(to_right, right, left),
            torch.where(to_right, cost_right, cost_left),
        )
        left = torch.where(to_left, high - ratio * (high - low), left)
        right = torch.where(to_right, low + ratio * (high - low), right)
        probe = costs(torch.where(to_left, left, right))
        cost_left = torch.where(to_left, probe, cost_left)
        cost_right = torch.where(to_right, probe, cost_right)
    return 0.5 * (low + high), edge


# --------------------------------------------------------------------------------------------------
# Clock offset


# A gap between samples over this many times their median spacing is left out of the correlation rather
# than bridged by a line: the IMU samples of initialise_camera_imu have one wherever the target was out of
# view, and a 12 s one bridged had moved a simulated 20 s recording's offset by 80 ms (a failed start).
_GAP_SPACINGS = 10.0


def _resample(t: torch.Tensor, values: torch.Tensor, grid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Linear interpolation of ``values`` ``(M, C)`` sampled at increasing ``t`` ``(M,)`` on ``grid``
    ``(...)``; zero outside ``[t[0], t[-1]]`` and inside gaps of the samples over :data:`_GAP_SPACINGS`
    times their median spacing. Returns the values ``(..., C)`` and the inside mask ``(...)``."""
    right = torch.searchsorted(t, grid).clamp(1, t.shape[0] - 1)
    left = right - 1
    spacing = t.diff()
    inside = (grid >= t[0]) & (grid <= t[-1]) & (spacing[left] <= _GAP_SPACINGS * spacing.median())
    weight = ((grid - t[left]) / (t[right] - t[left])).clamp(0.0, 1.0).unsqueeze(-1)
    resampled = values[left] + weight * (values[right] - values[left])
    return torch.where(inside.unsqueeze(-1), resampled, torch.zeros_like(resampled)), inside


# Grid points per row that one group of chunks of _lagged_sums transforms at once, which bounds its
# working memory. With one transform over the whole grid instead, the coarse offset of a simulated
# 600 s mocap recording (6M points at 0.1 ms, a 2^24-point transform) took 6.8 s and 2.5 GB of peak
# memory more than the process held; in groups of 2^18 points 1.0-1.1 s and under 30 MB (2^19: 130-140
# MB, 2^20: 320 MB, in the same time), the same offset to 1e-13 s (2-core VM).
_GROUP_POINTS = 1 << 18


def _lagged_sums(
    a: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    b: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    start: float,
    resolution: float,
    length: int,
    lags: int,
) -> tuple[torch.Tensor, float, float]:
    """The masked lagged sums of two signals resampled on the grid ``start + resolution * i``,
    ``i < length``, for :func:`estimate_time_offset`.

    Args:
        a, b: ``(t (M,), values (M, C), mean (C,))`` each: the samples, and what to subtract from the
            resampled values inside their span (zero outside).

    Returns:
        The sums over ``n`` of ``a[n] b[n + k]``, ``a[n] mb[n + k]``, ``ma[n] b[n + k]``, ``a²[n] mb[n + k]``,
        ``ma[n] b²[n + k]`` (``C`` rows each) and ``ma[n] mb[n + k]`` (one row) for ``k = -lags..lags``
        (``(5 C + 1, 2 lags + 1)``, ``ma``, ``mb`` the inside masks, ``b`` zero off the grid), and the
        grid points inside each span.

    The grid is cut into chunks, ``a`` on each correlated by FFT with the points of ``b`` it can
    meet (the chunk and ``lags`` more on either side) (Padfield, IEEE TIP 2012, for the masked sums), the
    transform sized so that nothing wraps around; groups of chunks share one batched transform (one
    batched transform took 10 ms where a single 1-D one of the same length took 30 ms), and the
    working memory follows :data:`_GROUP_POINTS`, not the recording's length.
    """
    window = 2 * lags + 1
    size = 1 << math.ceil(math.log2(min(length + 2 * lags, max(4 * window, 1 << 14))))
    step = size - 2 * lags  # a's points per chunk; with b's 2 lags more they fill the transform
    chunks = math.ceil(length / step)
    group = max(1, _GROUP_POINTS // size)
    device = a[0].device
    total, count_a, count_b = None, 0.0, 0.0

    def resampled(samples, index):
        t, values, mean = samples
        out, inside = _resample(t, values, start + resolution * index.to(torch.float64))
        inside = inside & (index >= 0) & (index < length)
        out = torch.where(inside.unsqueeze(-1), out - mean, torch.zeros_like(out))
        return out.mT, inside.to(out.dtype).unsqueeze(-2)  # (G, C, n), (G, 1, n)

    for first in range(0, chunks, group):
        offsets = step * torch.arange(first, min(first + group, chunks), device=device).unsqueeze(-1)  # (G, 1)
        values_a, mask_a = resampled(a, offsets + torch.arange(step, device=device))
        values_b, mask_b = resampled(b, offsets + torch.arange(-lags, step + lags, device=device))
        count_a += float(mask_a.sum())
        count_b += float(mask_b[..., lags : lags + step].sum())
        channels = values_a.shape[-2]
        fa = torch.fft.rfft(torch.cat([values_a, mask_a, values_a * values_a], -2), size).conj()
        fb = torch.fft.rfft(torch.cat([values_b, mask_b, values_b * values_b], -2), size)
        fa_a, fa_m, fa_aa = fa[:, :channels], fa[:, channels : channels + 1], fa[:, channels + 1 :]
        fb_b, fb_m, fb_bb = fb[:, :channels], fb[:, channels : channels + 1], fb[:, channels + 1 :]
        products = torch.cat([fa_a * fb_b, fa_a * fb_m, fa_m * fb_b, fa_aa * fb_m, fa_m * fb_bb, fa_m * fb_m], -2)
        sums = torch.fft.irfft(products, size)[..., :window].sum(0)  # lag k at index k + lags
        total = sums if total is None else total + sums
    return total, count_a, count_b


def estimate_time_offset(
    t_a: torch.Tensor,
    signal_a: torch.Tensor,
    t_b: torch.Tensor,
    signal_b: torch.Tensor,
    *,
    max_offset_s: float = 0.5,
    resolution_s: float = 1e-4,
    min_overlap: float = 0.5,
) -> float:
    r"""The clock offset :math:`d` with :math:`s_b(t + d) \approx s_a(t)`, by normalized cross-correlation.

    Sign convention: an event at time :math:`t` on clock ``a`` is at :math:`t + d` on clock ``b``, so
    :math:`d > 0` when ``signal_b`` lags ``signal_a``. With ``a`` the camera's :math:`|\omega_{cam}|` (camera
    clock) and ``b`` the gyroscope's :math:`|\omega_{imu}|` (IMU clock), :math:`d` is Kalibr's
    ``timeshift_cam_imu``, :math:`t_{imu} = t_{cam} + d`.

    Both signals are interpolated linearly on one grid of spacing ``resolution_s`` :math:`= h`; for every
    lag :math:`k` with :math:`|k| h \le` ``max_offset_s`` the correlation coefficient of :math:`s_a(t)`
    and :math:`s_b(t + k h)` is taken over the times where both exist (Padfield, "Masked object
    registration in the Fourier domain", IEEE TIP 2012: FFT correlations give every lag's masked sums at
    once), and beyond, up to the longer signal's span, to see whether a much better peak lies
    outside (no lag is taken where the signals cannot overlap, however large ``max_offset_s``).
    Multi-channel signals ``(M, C)`` pool the channels' covariances and variances. A parabola through
    the best lag and its two neighbours gives the sub-sample peak.

    Args:
        t_a: sample times of ``signal_a``, float64 s, strictly increasing, ``(Ma,)``.
        signal_a: ``(Ma,)`` or ``(Ma, C)``.
        t_b: sample times of ``signal_b``, float64 s, strictly increasing, ``(Mb,)``.
        signal_b: ``(Mb,)`` or ``(Mb, C)``, as many channels as ``signal_a``.
        max_offset_s: largest ``|d|`` searched (s).
        resolution_s: grid spacing (s).
        min_overlap: a lag counts only if the signals overlap over at least this fraction of the
            shorter one (guards against a spurious peak of a few samples at the edges).

    Returns:
        :math:`d` in seconds.

    Raises:
        ShapeError: bad shapes or dtypes.
        InitialisationError: non-increasing times, bad keyword values, no lag with enough overlap, a
            constant signal, a peak at ``±max_offset_s``, or a much better peak beyond it (lags up
            to the longer signal's span are correlated, so that an offset beyond the range is refused
            rather than answered by a lesser peak inside it).

    Example:
        >>> t = torch.linspace(0.0, 2.0, 401, dtype=torch.float64)
        >>> pulse = lambda s: torch.exp(-((s - 1.0) / 0.05) ** 2)
        >>> round(estimate_time_offset(t, pulse(t), t, pulse(t - 0.0123)), 4)  # b lags a by 12.3 ms
        0.0123
    """
    count_a = check_increasing_seconds(t_a, "t_a", 3, InitialisationError)
    count_b = check_increasing_seconds(t_b, "t_b", 3, InitialisationError)
    if signal_a.ndim not in (1, 2) or signal_b.ndim != signal_a.ndim:
        raise ShapeError(
            f"signal_a and signal_b must both have shape (M,) or (M, C), got {tuple(signal_a.shape)} and {tuple(signal_b.shape)}"
        )
    if signal_a.ndim == 1:
        check_shape(signal_a, "signal_a", (count_a,))
        check_shape(signal_b, "signal_b", (count_b,))
    else:
        check_shape(signal_b, "signal_b", (count_b, "C"), sizes=check_shape(signal_a, "signal_a", (count_a, "C")))
    max_offset_s = check_positive(max_offset_s, "max_offset_s", " of seconds", InitialisationError)
    resolution_s = check_positive(resolution_s, "resolution_s", " of seconds", InitialisationError)
    if resolution_s * 2 > max_offset_s:
        raise InitialisationError(f"resolution_s must be at most max_offset_s / 2 = {max_offset_s / 2}, got {resolution_s}")
    if isinstance(min_overlap, bool) or not (isinstance(min_overlap, (int, float)) and 0 < min_overlap <= 1):
        raise InitialisationError(f"min_overlap must be a fraction in (0, 1], got {min_overlap!r}")
    # The correlation is taken over every lag up to the longer signal's span, not max_offset_s only:
    # the angular speed of a swaying rig correlates with itself at wrong lags too, so an offset beyond
    # the window came back as the best wrong lag inside it (a simulated 20 s dance: +1.5 s as -0.30 s,
    # then a rotation 173 deg off; EuRoC imu_april shifted 2 s: +0.22 s, 136 deg). A much better peak
    # beyond max_offset_s is now refused. Lags beyond the distance of the signals' far ends leave no
    # overlap: a larger max_offset_s adds nothing but memory (1e9 s asked for terabytes).
    reach = max(abs(float(t_b[-1] - t_a[0])), abs(float(t_a[-1] - t_b[0])))
    wide = max(min(max_offset_s, reach), float(t_a[-1] - t_a[0]), float(t_b[-1] - t_b[0]))
    lags, inner = int(round(wide / resolution_s)), int(round(min(max_offset_s, wide) / resolution_s))
    # Only b within the widest lag of a's span can meet a.
    start, end = float(t_a[0]) - wide, float(t_a[-1]) + wide
    length = int(math.ceil((end - start) / resolution_s)) + 1
    values_a = signal_a.reshape(count_a, -1).to(torch.float64)
    values_b = signal_b.reshape(count_b, -1).to(torch.float64)
    # Means removed first: the coefficient is invariant to them, and the sums lose less to rounding
    # (the means of the samples: all of a's, b's on the grid's span, where they can meet a).
    near = (t_b >= start) & (t_b <= end)
    mean_b = values_b[near].mean(0) if bool(near.any()) else values_b.new_zeros(values_b.shape[-1])
    sums, points_a, points_b = _lagged_sums((t_a, values_a, values_a.mean(0)), (t_b, values_b, mean_b), start, resolution_s, length, lags)
    channels = values_a.shape[-1]
    sum_ab, sum_a, sum_b, sum_aa, sum_bb = sums[:-1].unflatten(0, (5, channels))
    overlap = sums[-1].round()
    n = overlap.clamp_min(1.0)
    covariance = (sum_ab - sum_a * sum_b / n).sum(0)
    variance_a = (sum_aa - sum_a.square() / n).sum(0).clamp_min(0.0)
    variance_b = (sum_bb - sum_b.square() / n).sum(0).clamp_min(0.0)
    enough = overlap >= min_overlap * min(points_a, points_b)
    valid = enough & (variance_a * variance_b > 0)
    if not bool(valid.any()):
        raise InitialisationError(
            "expected two non-constant signals that overlap, within max_offset_s = "
            f"{max_offset_s} s, over at least {min_overlap:.0%} of the shorter one; got t_a in "
            f"[{float(t_a[0])}, {float(t_a[-1])}] s and t_b in [{float(t_b[0])}, {float(t_b[-1])}] s"
        )
    scale = (variance_a * variance_b).sqrt().clamp_min(torch.finfo(torch.float64).tiny)
    correlation = torch.where(valid, covariance / scale, torch.full_like(covariance, -math.inf))
    lag = torch.arange(correlation.numel(), device=correlation.device) - lags
    inside = lag.abs() <= inner
    best = int(correlation.where(inside, torch.full_like(correlation, -math.inf)).argmax())
    # Where the best lag inside already correlates well, lags beyond the range count only where the
    # signals overlap nearly as much: over half the samples, slow smooth motion correlates by chance (a
    # simulated 12 s recording turning at 0.2-0.35 rad/s peaked at 0.994 at -5.7 s, over 52 % of the
    # overlap of its true 7 ms, 0.980, and was refused at any max_offset_s). Where it does not, every
    # lag counts: 12 s signals 4 s apart correlate 0.47 at best inside 0.5 s, and are refused.
    good_inside = float(correlation[best]) >= _GOOD_INSIDE
    comparable = (overlap >= _BEYOND_OVERLAP * overlap[best]) | (not good_inside)
    beyond = correlation.where(~inside & comparable, torch.full_like(correlation, -math.inf))
    far = int(beyond.argmax())
    # Periodic motion peaks again a period away (0.98-0.994 at 1.8 s in the simulated dances, against
    # the true lag's 0.988-0.998; 1 - c 1.4x the true lag's at worst, 4 s): a peak beyond the range is
    # taken for the offset only where it is clearly the better one, its distance from 1 under half the
    # best inside's (EuRoC imu_april, its IMU clock 2 s off: 0.771 beyond against 0.480 inside, 2.3x).
    if float(1.0 - beyond[far]) * 2.0 < float(1.0 - correlation[best]):
        raise InitialisationError(
            f"the correlation peaks at d = {(far - lags) * resolution_s:+.4f} s ({float(beyond[far]):.3f}, against "
            f"{float(correlation[best]):.3f} at best within max_offset_s = {max_offset_s} s): expected the offset inside "
            "the range; widen max_offset_s if the clocks can be that far apart (or, where the motion repeats, the peak "
            "lies a period away: move less regularly)"
        )
    if abs(best - lags) == inner or not bool(valid[best - 1] & valid[best + 1]):
        raise InitialisationError(
            f"the correlation peaks at the edge of the searched offsets (d = {(best - lags) * resolution_s:+.4f} s, "
            f"max_offset_s = {max_offset_s} s): expected the offset inside the range; widen max_offset_s"
        )
    left, centre, right = correlation[best - 1 : best + 2].tolist()
    curvature = left - 2.0 * centre + right
    fraction = 0.5 * (left - right) / curvature if curvature < 0 else 0.0
    return (best - lags + fraction) * resolution_s
