r"""Pinhole cameras with Kalibr's distortion models: projection, unprojection and camchain entries.

A :class:`CameraModel` is one entry of a Kalibr camchain (``camera_model: pinhole``). A point
:math:`(X, Y, Z)` of the camera frame (metres, :math:`Z` forward, :math:`X` right, :math:`Y` down) goes to
the normalized point :math:`(x, y) = (X / Z, Y / Z)`, which the distortion model maps to
:math:`(x', y')`, and then to the pixel

.. math:: u = f_u x' + p_u, \qquad v = f_v y' + p_v

with ``intrinsics = [fu, fv, pu, pv]`` in pixels and integer pixel centres (Kalibr's and OpenCV's
convention). The distortion models, with :math:`r^2 = x^2 + y^2`:

* ``"none"``: :math:`(x', y') = (x, y)`, no coefficients.
* ``"radtan"``, ``distortion_coeffs = [k1, k2, p1, p2]`` (Brown-Conrady, in OpenCV's and Kalibr's order):

  .. math:: x' = x (1 + k_1 r^2 + k_2 r^4) + 2 p_1 x y + p_2 (r^2 + 2 x^2), \qquad
            y' = y (1 + k_1 r^2 + k_2 r^4) + p_1 (r^2 + 2 y^2) + 2 p_2 x y

* ``"equidistant"``, ``distortion_coeffs = [k1, k2, k3, k4]`` (Kannala and Brandt, "A Generic Camera
  Model and Calibration Method for Conventional, Wide-Angle, and Fish-Eye Lenses", TPAMI 2006, eq. 6):

  .. math:: \theta = \operatorname{atan2}(r, 1), \qquad
            \theta_d = \theta (1 + k_1 \theta^2 + k_2 \theta^4 + k_3 \theta^6 + k_4 \theta^8), \qquad
            (x', y') = \frac{\theta_d}{r} (x, y)

Batches. ``intrinsics`` has shape ``(..., 4)`` and ``distortion_coeffs`` ``(..., 4)`` (``(..., 0)`` for
``"none"``); their leading dims broadcast against each other and against the leading dims of the points,
the point axis ``N`` excluded: intrinsics ``(B, 4)`` go with points ``(B, N, 3)``, one ``(4,)`` with any.

Implementation. The maps are kornia's: ``project_points_z1``, ``distort_points_affine`` (no distortion),
``distort_points_kannala_brandt`` (equidistant) and ``kornia.geometry.calibration.distort_points``
(radtan, called with ``new_K = I`` so that it reads normalized points and applies ``K`` once), and their
inverses ``undistort_points_affine``, ``undistort_points_kannala_brandt``, ``undistort_points`` and
``unproject_points_z1``. Their gradients were checked with ``torch.autograd.gradcheck`` in float64 with
respect to points, intrinsics and coefficients, away from and on the optical axis (``x = y = 0`` and
radius 1e-6): all pass and all are finite, so nothing is worked around. One approximation is kornia's:
``distort_points_kannala_brandt`` uses the undistorted pinhole for :math:`r^2 \le 10^{-8}`, which is off
by :math:`f r^3 |k_1 - 1/3|` (6.5e-11 px at :math:`r = 10^{-4}`, f = 191) and has a zero derivative with
respect to the coefficients there instead of :math:`f\, x\, \theta^{2i+1} / r` (at most 1.9e-10 px per
unit coefficient).

The one local addition is the radtan inverse, see :meth:`CameraModel.unproject`.
"""

from __future__ import annotations

import contextlib
import contextvars
import math
import numbers
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import torch
from kornia.geometry.calibration import distort_points, undistort_points
from kornia.geometry.camera import (
    distort_points_affine,
    distort_points_kannala_brandt,
    dx_distort_points_affine,
    dx_distort_points_kannala_brandt,
    dx_project_points_z1,
    project_points_z1,
    undistort_points_affine,
    undistort_points_kannala_brandt,
    unproject_points_z1,
)
from torch import nn

from ._validation import as_finite_float, broadcast_shapes, check_positive, check_shape, shape_str
from .errors import ShapeError, TorchsplineError

__all__ = ["CameraModel", "CameraModelError", "second_derivatives"]

# Depth of second_derivatives() contexts open in this thread or task: a fixed camera's projection keeps
# its curvature inside. A ContextVar, as compiled_kernels()'s switch, so that one thread's block does not
# turn another's fast path off.
_SECOND_DERIVATIVES: contextvars.ContextVar[int] = contextvars.ContextVar("torchspline_second_derivatives", default=0)


@contextlib.contextmanager
def second_derivatives() -> Iterator[None]:
    """Inside: a fixed camera's :meth:`CameraModel.project` builds kornia's whole graph, whose second
    derivatives are the projection's, instead of its value plus a detached first-order Jacobian (faster,
    and exact for gradients and Gauss-Newton, but flat: every second derivative in the points zero).
    The implicit gradients' exact Hessian (``hessian="exact"``) builds its cost inside one; without it the
    Hessian of a reprojection cost was 1e-3 off, 80-120 % of its distance from Gauss-Newton's."""
    token = _SECOND_DERIVATIVES.set(_SECOND_DERIVATIVES.get() + 1)
    try:
        yield
    finally:
        _SECOND_DERIVATIVES.reset(token)


# Kalibr's names of the coefficients of each distortion model, in file order.
_COEFFICIENT_NAMES: dict[str, tuple[str, ...]] = {
    "none": (),
    "radtan": ("k1", "k2", "p1", "p2"),
    "equidistant": ("k1", "k2", "k3", "k4"),
}
_REQUIRED_KEYS = ("camera_model", "intrinsics", "distortion_model", "distortion_coeffs", "resolution")

# Newton steps after kornia's fixed-point radtan undistortion (see CameraModel.unproject).
_RADTAN_FIXED_POINT_STEPS = 5
_RADTAN_NEWTON_STEPS = 4


class CameraModelError(TorchsplineError):
    """A camera description (a Kalibr camchain entry or constructor argument) is invalid or unsupported."""


def _models() -> str:
    return ", ".join(repr(m) for m in _COEFFICIENT_NAMES)


def _check_resolution(resolution: object) -> tuple[int, int]:
    ok = (
        isinstance(resolution, Sequence)
        and not isinstance(resolution, str)
        and len(resolution) == 2
        and all(isinstance(n, numbers.Integral) and not isinstance(n, bool) and n > 0 for n in resolution)
    )
    if not ok:
        raise CameraModelError(f"resolution must be two positive integers [width, height], got {resolution!r}")
    width, height = resolution  # type: ignore[misc]
    return int(width), int(height)


def _check_numbers(value: object, key: str, count: int, names: Sequence[str]) -> list[float]:
    """A Kalibr list entry as floats, or a CameraModelError naming the key."""
    expected = f"a list of {count} numbers [{', '.join(names)}]" if count else "an empty list"
    if not isinstance(value, Sequence) or isinstance(value, str):
        raise CameraModelError(f"{key} must be {expected}, got {value!r}")
    if len(value) != count:
        raise CameraModelError(f"{key} must be {expected}, got {len(value)} values: {list(value)!r}")
    if not all(isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(as_finite_float(v)) for v in value):
        raise CameraModelError(f"{key} must be {expected} (finite), got {list(value)!r}")
    return [float(v) for v in value]


def _pinhole_matrix(intrinsics: torch.Tensor) -> torch.Tensor:
    """``K`` of shape ``(..., 3, 3)`` from ``[fu, fv, pu, pv]`` of shape ``(..., 4)``, differentiably."""
    fu, fv, pu, pv = intrinsics.unbind(-1)
    zero, one = torch.zeros_like(fu), torch.ones_like(fu)
    return torch.stack([fu, zero, pu, zero, fv, pv, zero, zero, one], dim=-1).unflatten(-1, (3, 3))


def _radtan(x: torch.Tensor, y: torch.Tensor, coeffs: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Radtan distortion of normalized ``(x, y)`` and its 2x2 Jacobian ``(a, b, b, d)`` (symmetric)."""
    k1, k2, p1, p2 = coeffs.unbind(-1)
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2
    # d(radial)/dx = s x, d(radial)/dy = s y
    s = 2 * k1 + 4 * k2 * r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    a = radial + s * x * x + 2 * p1 * y + 6 * p2 * x
    b = s * x * y + 2 * p1 * x + 2 * p2 * y
    d = radial + s * y * y + 6 * p1 * y + 2 * p2 * x
    return xd, yd, a, b, d


def _derivatives_possible() -> bool:
    """Whether anything may differentiate the current computation: autograd recording, a torch.func
    transform or an open forward-mode dual level."""
    return (
        torch.is_grad_enabled() or torch._C._functorch.peek_interpreter_stack() is not None or torch.autograd.forward_ad._current_level >= 0
    )


class CameraModel(nn.Module):
    """A pinhole camera with no, radial-tangential or equidistant (fisheye) distortion, as in Kalibr.

    Args:
        intrinsics: ``[fu, fv, pu, pv]`` in pixels, shape ``(..., 4)``; ``fu, fv > 0``.
        distortion_model: ``"none"``, ``"radtan"`` or ``"equidistant"`` (Kalibr's names).
        distortion_coeffs: shape ``(..., 4)``: ``[k1, k2, p1, p2]`` for ``"radtan"``, ``[k1, k2, k3, k4]``
            for ``"equidistant"``; None or shape ``(..., 0)`` for ``"none"``. Same dtype and device as
            ``intrinsics``; leading dims broadcast against those of ``intrinsics``.
        resolution: ``(width, height)`` in pixels; kept for :meth:`to_kalibr`, which needs it.
        estimate_intrinsics: register ``intrinsics`` and ``distortion_coeffs`` as ``nn.Parameter`` (copies,
            to be optimised); otherwise they are buffers that keep the autograd history of the tensors
            given, so intrinsics computed upstream still receive gradients.
        min_depth: points with ``z <= min_depth`` (metres) are invalid in :meth:`project`; positive.

    Raises:
        ShapeError: ``intrinsics`` or ``distortion_coeffs`` of the wrong shape or dtype, or leading dims
            that do not broadcast.
        CameraModelError: an unknown distortion model, non-positive or non-finite focal lengths, a bad
            resolution or ``min_depth``, or coefficients on another dtype or device than the intrinsics.

    Example:
        >>> camera = CameraModel(
        ...     torch.tensor([458.654, 457.296, 367.215, 248.375], dtype=torch.float64),
        ...     "radtan",
        ...     torch.tensor([-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05], dtype=torch.float64),
        ...     (752, 480),
        ... )
        >>> pixels, valid = camera.project(torch.tensor([[0.1, -0.2, 1.0], [0.0, 0.0, -1.0]], dtype=torch.float64))
        >>> pixels.round(decimals=3), valid
        (tensor([[412.4360, 158.2060],
                [367.2150, 248.3750]], dtype=torch.float64), tensor([ True, False]))
        >>> camera.unproject(pixels[:1])
        tensor([[ 0.1000, -0.2000,  1.0000]], dtype=torch.float64)
    """

    intrinsics: torch.Tensor
    distortion_coeffs: torch.Tensor

    def __init__(
        self,
        intrinsics: torch.Tensor,
        distortion_model: str = "none",
        distortion_coeffs: torch.Tensor | None = None,
        resolution: tuple[int, int] | None = None,
        *,
        estimate_intrinsics: bool = False,
        min_depth: float = 1e-6,
    ) -> None:
        super().__init__()
        check_shape(intrinsics, "intrinsics", ("...", 4))
        if not isinstance(distortion_model, str) or distortion_model not in _COEFFICIENT_NAMES:  # a list or a dict: unhashable
            raise CameraModelError(f"distortion_model must be one of {_models()}, got {distortion_model!r}")
        names = _COEFFICIENT_NAMES[distortion_model]
        if distortion_coeffs is None:
            if names:
                raise CameraModelError(
                    f"distortion_model {distortion_model!r} needs distortion_coeffs of shape (..., {len(names)}) "
                    f"[{', '.join(names)}], got None"
                )
            distortion_coeffs = intrinsics.new_zeros(0)
        if check_shape(distortion_coeffs, "distortion_coeffs", ("...", "D"))["D"] != len(names):
            listed = f" [{', '.join(names)}]" if names else ""
            raise ShapeError(
                f"distortion_coeffs for distortion_model {distortion_model!r} must have shape "
                f"{shape_str(('...', len(names)))}{listed}, got {shape_str(tuple(distortion_coeffs.shape))}"
            )
        if distortion_coeffs.dtype != intrinsics.dtype or distortion_coeffs.device != intrinsics.device:
            raise CameraModelError(
                f"distortion_coeffs must have the dtype and device of intrinsics ({intrinsics.dtype} on "
                f"{intrinsics.device}), got {distortion_coeffs.dtype} on {distortion_coeffs.device}"
            )
        try:
            broadcast_shapes(intrinsics.shape[:-1], distortion_coeffs.shape[:-1])
        except ShapeError:
            raise ShapeError(
                f"the leading dims of intrinsics {shape_str(tuple(intrinsics.shape))} and distortion_coeffs "
                f"{shape_str(tuple(distortion_coeffs.shape))} must broadcast"
            ) from None
        focal = intrinsics[..., :2].detach()
        if not bool((focal > 0).all()) or not bool(torch.isfinite(intrinsics.detach()).all()):
            raise CameraModelError(f"intrinsics [fu, fv, pu, pv] must be finite with fu, fv > 0, got {intrinsics.detach().tolist()}")
        self.min_depth = check_positive(min_depth, "min_depth", " of metres", CameraModelError)
        self.distortion_model = distortion_model
        self.resolution = None if resolution is None else _check_resolution(resolution)
        self.estimate_intrinsics = estimate_intrinsics
        if estimate_intrinsics:
            self.intrinsics = nn.Parameter(intrinsics.detach().clone())
            self.distortion_coeffs = nn.Parameter(distortion_coeffs.detach().clone())
        else:
            self.register_buffer("intrinsics", intrinsics.clone())
            self.register_buffer("distortion_coeffs", distortion_coeffs.clone())

    @classmethod
    def from_kalibr(cls, cam: Mapping[str, Any], *, estimate_intrinsics: bool = False, dtype: torch.dtype = torch.float64) -> CameraModel:
        """The camera of one Kalibr camchain entry, e.g. the mapping under ``cam0:``.

        Keys other than the five read here (``T_cam_imu``, ``rostopic``, ``cam_overlaps``, ...) are ignored.

        Args:
            cam: a mapping with ``camera_model: pinhole``, ``intrinsics: [fu, fv, pu, pv]``,
                ``distortion_model`` (``none``, ``radtan`` or ``equidistant``), ``distortion_coeffs`` (4
                numbers, or ``[]`` for ``none``) and ``resolution: [width, height]``.
            estimate_intrinsics: as in :class:`CameraModel`.
            dtype: floating-point dtype of the intrinsics and coefficients (CPU tensors).

        Returns:
            The camera, with intrinsics of shape ``(4,)``.

        Raises:
            CameraModelError: a missing key, a camera model other than ``pinhole``, an unknown distortion
                model, a wrong number of intrinsics or coefficients, non-numeric or non-finite values,
                non-positive focal lengths, or a resolution that is not two positive integers.

        Example:
            >>> camera = CameraModel.from_kalibr({
            ...     "camera_model": "pinhole", "intrinsics": [190.98, 190.98, 254.93, 256.90],
            ...     "distortion_model": "equidistant", "distortion_coeffs": [-0.0055, 0.0412, -0.0466, 0.0134],
            ...     "resolution": [512, 512]})
            >>> camera.to_kalibr()["distortion_coeffs"]
            [-0.0055, 0.0412, -0.0466, 0.0134]
        """
        if not isinstance(cam, Mapping):
            raise CameraModelError(f"a Kalibr camera entry must be a mapping, got {type(cam).__name__}")
        # Kalibr writes ``distortion_coeffs: []`` for ``none``; an entry without the key means the same.
        optional = ("distortion_coeffs",) if cam.get("distortion_model") == "none" else ()
        missing = [k for k in _REQUIRED_KEYS if k not in cam and k not in optional]
        if missing:
            raise CameraModelError(
                f"Kalibr camera entry is missing {', '.join(repr(k) for k in missing)}; it has "
                f"{', '.join(repr(k) for k in cam) or 'no keys'}"
            )
        if cam["camera_model"] != "pinhole":
            raise CameraModelError(
                f"camera_model must be 'pinhole' (the only projection torchspline implements), got {cam['camera_model']!r}"
            )
        model = cam["distortion_model"]
        if not isinstance(model, str) or model not in _COEFFICIENT_NAMES:  # a list or a dict: unhashable
            raise CameraModelError(f"distortion_model must be one of {_models()}, got {model!r}")
        intrinsics = _check_numbers(cam["intrinsics"], "intrinsics", 4, ("fu", "fv", "pu", "pv"))
        names = _COEFFICIENT_NAMES[model]
        coeffs = _check_numbers(cam.get("distortion_coeffs", []), f"distortion_coeffs for {model!r}", len(names), names)
        resolution = _check_resolution(cam["resolution"])
        return cls(
            torch.tensor(intrinsics, dtype=dtype),
            model,
            torch.tensor(coeffs, dtype=dtype),
            resolution,
            estimate_intrinsics=estimate_intrinsics,
        )

    def to_kalibr(self) -> dict[str, Any]:
        """The Kalibr camchain entry of this camera, the inverse of :meth:`from_kalibr`.

        Returns:
            A mapping with the keys ``camera_model`` (``"pinhole"``), ``intrinsics``, ``distortion_model``,
            ``distortion_coeffs`` and ``resolution`` (``[width, height]``), in plain Python floats and
            ints, ready for a YAML writer.

        Raises:
            CameraModelError: batched intrinsics or coefficients (a camchain entry is one camera), or no
                resolution.
        """
        if self.intrinsics.ndim != 1 or self.distortion_coeffs.ndim != 1:
            raise CameraModelError(
                "to_kalibr writes one camera: intrinsics must have shape (4,) and distortion_coeffs "
                f"({self.distortion_coeffs.shape[-1]},), got {shape_str(tuple(self.intrinsics.shape))} and "
                f"{shape_str(tuple(self.distortion_coeffs.shape))}"
            )
        if self.resolution is None:
            raise CameraModelError("to_kalibr needs the resolution (width, height), got None")
        return {
            "camera_model": "pinhole",
            "intrinsics": [float(v) for v in self.intrinsics.detach().cpu().double().tolist()],
            "distortion_model": self.distortion_model,
            "distortion_coeffs": [float(v) for v in self.distortion_coeffs.detach().cpu().double().tolist()],
            "resolution": list(self.resolution),
        }

    def _params_for(self, points: torch.Tensor, name: str, size: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Intrinsics and coefficients with a point axis, ``(..., 1, 4)`` and ``(..., 1, D)``, once the
        leading dims of ``points`` (``(..., N, size)``) are known to broadcast against them."""
        lead = points.shape[:-2]
        try:
            broadcast_shapes(lead, self.intrinsics.shape[:-1], self.distortion_coeffs.shape[:-1])
        except ShapeError:
            raise ShapeError(
                f"{name} must have shape (..., N, {size}) with leading dims broadcastable against the "
                f"intrinsics' {shape_str(tuple(self.intrinsics.shape[:-1]))}, got {shape_str(tuple(points.shape))}"
            ) from None
        return self.intrinsics.unsqueeze(-2), self.distortion_coeffs.unsqueeze(-2)

    def _kannala_brandt_params(self, intrinsics: torch.Tensor, coeffs: torch.Tensor) -> torch.Tensor:
        shape = broadcast_shapes(intrinsics.shape[:-1], coeffs.shape[:-1])
        return torch.cat([intrinsics.expand(*shape, 4), coeffs.expand(*shape, 4)], dim=-1)

    def project(self, points_cam: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pixels of camera-frame points, and which of them are valid.

        A point is valid where ``z > min_depth`` and its pixel is finite. Points that are not valid still
        get finite pixels, and finite gradients, when their coordinates are finite: their depth is replaced
        by 1 before dividing, so a residual masked with ``torch.where(valid, ...)`` (which differentiates
        both branches) back-propagates no NaN. Pixels outside the image are not marked invalid.

        With fixed intrinsics and coefficients the graph is the pixels' first-order expansion in the
        points (exact first derivatives, zero second ones); inside :func:`second_derivatives` it is
        kornia's whole projection.

        Args:
            points_cam: points in the camera frame (metres, ``z`` forward), shape ``(..., N, 3)``; the
                leading dims broadcast against those of the intrinsics.

        Returns:
            ``(pixels, valid)`` of shapes ``(..., N, 2)`` and ``(..., N)`` (bool), ``...`` the broadcast
            leading dims.

        Raises:
            ShapeError: ``points_cam`` of the wrong shape or dtype, or leading dims that do not broadcast.

        Example:
            >>> camera = CameraModel(torch.tensor([500.0, 500.0, 320.0, 240.0]), resolution=(640, 480))
            >>> camera.project(torch.tensor([[0.2, -0.1, 2.0]]))
            (tensor([[370., 215.]]), tensor([True]))
        """
        check_shape(points_cam, "points_cam", ("...", "N", 3))
        intrinsics, coeffs = self._params_for(points_cam, "points_cam", 3)
        z = points_cam[..., 2]
        in_front = z > self.min_depth
        safe_z = torch.where(in_front, z, torch.ones_like(z))
        safe_points = torch.cat([points_cam[..., :2], safe_z.unsqueeze(-1)], dim=-1)
        if self._parameters_fixed() and _derivatives_possible() and not _SECOND_DERIVATIVES.get():
            pixels = self._project_linearised(safe_points, intrinsics, coeffs)
        else:  # also where no derivative can be taken (costs): the same pixels without the Jacobians
            pixels = self._project_safe(safe_points, intrinsics, coeffs)
        valid = in_front & torch.isfinite(pixels).all(dim=-1)
        return pixels, valid

    def _parameters_fixed(self) -> bool:
        """Constant intrinsics and coefficients, and no torch.autograd.forward_ad dual level open outside
        torch.func (whose dual tensors cannot nest the torch.func transform of
        :meth:`_project_linearised`; inside ``torch.func.jvp`` the level is open too, and nesting works)."""
        if torch.autograd.forward_ad._current_level >= 0 and torch._C._functorch.peek_interpreter_stack() is None:
            return False
        wrapped = torch._C._functorch.is_functorch_wrapped_tensor
        return not any(p.requires_grad or wrapped(p) for p in (self.intrinsics, self.distortion_coeffs))

    def project_with_jacobian(self, points_cam: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
        """:meth:`project`'s ``(pixels, valid)`` and the pixels' Jacobian in the points, ``(..., N, 2, 3)``,
        for closed-form linearisations; None where the intrinsics or coefficients are estimated (or
        carry tangents), whose derivatives this leaves out. Points that are not valid get the
        Jacobian at depth 1 (their residuals are masked out)."""
        check_shape(points_cam, "points_cam", ("...", "N", 3))
        if not self._parameters_fixed():
            return None
        intrinsics, coeffs = self._params_for(points_cam, "points_cam", 3)
        z = points_cam[..., 2]
        in_front = z > self.min_depth
        safe_points = torch.cat([points_cam[..., :2], torch.where(in_front, z, torch.ones_like(z)).unsqueeze(-1)], dim=-1)
        pixels, jacobian = self._projection_jacobian(safe_points, intrinsics, coeffs)
        return pixels, in_front & torch.isfinite(pixels).all(dim=-1), jacobian

    def _projection_jacobian(
        self, points_cam: torch.Tensor, intrinsics: torch.Tensor, coeffs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`_project_safe`'s pixels ``(..., N, 2)`` and their Jacobian in the (detached) points
        ``(..., N, 2, 3)``, neither with a graph: the distortion's 2x2 Jacobian (kornia's
        ``dx_distort_points_affine`` and ``dx_distort_points_kannala_brandt``; :func:`_radtan`'s times
        the focal lengths for radtan, which kornia does not differentiate) after kornia's
        ``dx_project_points_z1``. In place of two reverse passes through kornia's model, one per pixel
        coordinate (float64, 4096 points, one :meth:`project_with_jacobian`, best of 20 on the 2-core
        VM): radtan 0.55 against 1.10 ms, equidistant 0.55 against 1.13 ms, undistorted 0.23 against
        0.52 ms (radtan's and the undistorted Jacobians written out whole took 0.41 and 0.18 ms; one
        chain of kornia's pieces for every model is worth the difference). tests/test_camera.py
        compares it with kornia's model in forward mode, on the optical axis too."""
        base = points_cam.detach()
        pixels = self._project_safe(base, intrinsics, coeffs).detach()
        xy = project_points_z1(base)
        if self.distortion_model == "radtan":
            _, _, a, b, d = _radtan(xy[..., 0], xy[..., 1], coeffs)
            focal = intrinsics[..., :2].unsqueeze(-1)  # (..., 1, 2, 1): rows u, v
            distortion = focal * torch.stack([torch.stack([a, b], -1), torch.stack([b, d], -1)], -2)
        elif self.distortion_model == "equidistant":
            distortion = dx_distort_points_kannala_brandt(xy, self._kannala_brandt_params(intrinsics, coeffs))
        else:
            distortion = dx_distort_points_affine(xy, intrinsics)
        return pixels, distortion @ dx_project_points_z1(base)

    def _project_linearised(self, points_cam: torch.Tensor, intrinsics: torch.Tensor, coeffs: torch.Tensor) -> torch.Tensor:
        """:meth:`_project_safe` as its value plus its 2x3 Jacobian times the points' deviation from
        their (detached) value: exact value and first derivatives, for constant camera parameters.

        Derivatives then cost a 2x3 product per point and tangent direction instead of a pass through
        kornia's distortion model per direction: linearising the reprojection errors of EuRoC imu_april
        (179,524 corners, 31 tangent directions per Levenberg-Marquardt linearisation) spent 16 s of a
        58 s calibration in ``distort_points`` before (docs/benchmarks.md has the figures after).
        Second derivatives with respect to the points are not those of the projection (they are zero):
        :func:`second_derivatives` turns this path off.
        """
        pixels, jacobian = self._projection_jacobian(points_cam, intrinsics, coeffs)
        return pixels + (jacobian @ (points_cam - points_cam.detach()).unsqueeze(-1)).squeeze(-1)

    def _project_safe(self, points_cam: torch.Tensor, intrinsics: torch.Tensor, coeffs: torch.Tensor) -> torch.Tensor:
        """Pixels of points with ``z`` already made safe, through kornia's distortion models."""
        xy = project_points_z1(points_cam)
        if self.distortion_model == "radtan":
            # new_K = I: kornia reads normalized points and applies K once, instead of a pixel round trip.
            identity = torch.eye(3, dtype=xy.dtype, device=xy.device)
            return distort_points(xy, _pinhole_matrix(self.intrinsics), self.distortion_coeffs, new_K=identity)
        if self.distortion_model == "equidistant":
            return distort_points_kannala_brandt(xy, self._kannala_brandt_params(intrinsics, coeffs))
        return distort_points_affine(xy, intrinsics)

    def unproject(self, pixels: torch.Tensor) -> torch.Tensor:
        r"""Points on the ``z = 1`` plane that :meth:`project` maps to ``pixels``.

        Accuracy (float64, re-projection error over every pixel of the image): below 1e-12 px for EuRoC's
        radtan cam0 and for a 512x512 equidistant fisheye, limited by rounding; float32 reaches about 1e-4
        px. A pixel has no inverse where the model folds over: for ``"equidistant"`` beyond the distorted
        angle :math:`\theta_d(\pi/2)` (rays at 90 degrees or more from the axis, which a fisheye of more than
        180 degrees images in its corners) and for ``"radtan"`` beyond the radius where
        :math:`r (1 + k_1 r^2 + k_2 r^4)` stops increasing. There the result is finite where possible but
        not an inverse; check ``project(unproject(pixels))`` when such pixels can occur.

        ``"equidistant"`` uses kornia's ``undistort_points_kannala_brandt`` (10 Newton steps on
        :math:`\theta`). ``"radtan"`` starts from kornia's ``undistort_points`` (OpenCV's fixed-point
        iteration, 5 steps) and takes 4 Newton steps on the 2x2 system, because the fixed point converges
        only linearly. Measured on a 189x121 grid over the EuRoC cam0 image (float64, one CPU thread, best
        of 30): kornia's fixed point needs 30 steps for 8.5e-13 px (11.8 ms), this whole method reaches
        1.7e-13 px in 5.3 ms; with k1 = -0.4, k2 = 0.15 the fixed point needs 50 steps for 1.4e-12 px
        (20.0 ms), this method 2.4e-13 px in 5.6 ms.

        Args:
            pixels: shape ``(..., N, 2)``; the leading dims broadcast against those of the intrinsics.

        Returns:
            Points ``(x, y, 1)`` on the normalized plane, shape ``(..., N, 3)``, differentiable (through the
            unrolled iterations) with respect to pixels, intrinsics and coefficients.

        Raises:
            ShapeError: ``pixels`` of the wrong shape or dtype, or leading dims that do not broadcast.

        Example:
            >>> camera = CameraModel(torch.tensor([500.0, 500.0, 320.0, 240.0]), resolution=(640, 480))
            >>> camera.unproject(torch.tensor([[370.0, 215.0]]))
            tensor([[ 0.1000, -0.0500,  1.0000]])
        """
        check_shape(pixels, "pixels", ("...", "N", 2))
        intrinsics, coeffs = self._params_for(pixels, "pixels", 2)
        if self.distortion_model == "equidistant":
            xy = undistort_points_kannala_brandt(pixels, self._kannala_brandt_params(intrinsics, coeffs))
        elif self.distortion_model == "radtan":
            xy = self._undistort_radtan(pixels, intrinsics, coeffs)
        else:
            xy = undistort_points_affine(pixels, intrinsics)
        return unproject_points_z1(xy)

    def _undistort_radtan(self, pixels: torch.Tensor, intrinsics: torch.Tensor, coeffs: torch.Tensor) -> torch.Tensor:
        # kornia's fixed point as the start, then Newton: 2x faster and 1e-13 px where the fixed point alone
        # needs 30-50 steps (measurements in the unproject docstring).
        identity = torch.eye(3, dtype=pixels.dtype, device=pixels.device)
        start = undistort_points(
            pixels,
            _pinhole_matrix(self.intrinsics),
            self.distortion_coeffs,
            new_K=identity,
            num_iters=_RADTAN_FIXED_POINT_STEPS,
        )
        target_x, target_y = undistort_points_affine(pixels, intrinsics).unbind(-1)
        x, y = start.unbind(-1)
        for _ in range(_RADTAN_NEWTON_STEPS):
            xd, yd, a, b, d = _radtan(x, y, coeffs)
            ex, ey = xd - target_x, yd - target_y
            det = a * d - b * b
            x = x - (d * ex - b * ey) / det
            y = y - (a * ey - b * ex) / det
        return torch.stack([x, y], dim=-1)

    def extra_repr(self) -> str:
        return (
            f"distortion_model={self.distortion_model!r}, resolution={self.resolution}, "
            f"intrinsics_shape={tuple(self.intrinsics.shape)}, estimate_intrinsics={self.estimate_intrinsics}"
        )
