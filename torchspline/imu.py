r"""The IMU: noise densities, gravity, biases, intrinsics and the measurement model.

Measurement model (Spline Fusion eq. 8, Kalibr's and basalt's conventions), for an IMU whose pose in
the trajectory's body frame is ``T_body_imu`` and whose clock reads ``t_imu = t_spline + timeshift``:

.. math::
   \omega_m &= M_g^{-1}\,(\omega_{imu}(t) + b_g), \qquad \omega_{imu} = R_{body,imu}^\top \omega_{body} \\
   a_m &= M_a^{-1}\,(R_{world,imu}(t)^\top (a_{world,imu}(t) - g_{world}) + b_a), \qquad
   a_{world,imu} = a_{world,body} + R_{world,body}(\alpha \times r + \omega \times (\omega \times r))

with :math:`r` the IMU's position in the body frame, :math:`\omega, \alpha` the body angular velocity and
acceleration, ``g_world`` the free-fall acceleration (about 9.81 m/s² pointing down, so a resting IMU
reads +9.81 m/s² upward) and :math:`M = I + S` basalt's scale-and-misalignment matrices (identity
unless IMU intrinsics are estimated). Residuals are formed on calibrated measurements,
:math:`r_g = \omega_{imu} + b_g - M_g \omega_m` and likewise for the accelerometer, and whitened by the
discrete noise :math:`\sigma_d = \sigma_c \sqrt{f}` of Kalibr's continuous densities at rate ``f``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from kornia.geometry.liegroup import So3
from torch import nn

from . import _native
from ._term_linearisation import TermLinearisation
from ._validation import as_real_number, broadcast_shapes, check_shape, rigid_transform_problem
from .errors import TorchsplineError
from .lie import cross3, exp_so3, hat_so3, left_perturb_parts, mat_t_vec, matvec, pose_from_parts, right_jacobian_se3
from .spline import RdSpline, SE3Spline, SplineEvaluation, SplitSpline

__all__ = [
    "ImuConfigError",
    "ImuNoise",
    "Gravity",
    "ConstantBias",
    "SplineBias",
    "ImuIntrinsics",
    "ImuModel",
    "ImuPrediction",
    "STANDARD_GRAVITY",
]

STANDARD_GRAVITY = 9.80665  # m/s^2


# The spline outputs the IMU term reads, as the solvers flatten them (torchspline._term_linearisation):
# e, angular velocity, angular acceleration, world acceleration.
_IMU_OUTPUTS = (0, 1, 2, 6, 7, 8, 12, 13, 14, 15, 16, 17)


class ImuConfigError(TorchsplineError):
    """An IMU noise configuration that cannot be used (missing, negative or non-finite values)."""


_NOISE_KEYS = (
    "accelerometer_noise_density",
    "accelerometer_random_walk",
    "gyroscope_noise_density",
    "gyroscope_random_walk",
    "update_rate",
)


@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time IMU noise densities, as in Kalibr's ``imu.yaml``.

    Attributes:
        accelerometer_noise_density: m/s² /√Hz.
        accelerometer_random_walk: m/s³ /√Hz.
        gyroscope_noise_density: rad/s /√Hz.
        gyroscope_random_walk: rad/s² /√Hz.
        update_rate: Hz.

    Each is given as a real number (an int, a float, a numpy scalar or a 0-d tensor, not a bool) and
    kept as a Python float.

    Raises:
        ImuConfigError: a value that is not a finite positive real number.

    Example:
        >>> noise = ImuNoise(2.0e-3, 3.0e-3, 1.7e-4, 2.0e-5, 200.0)
        >>> round(noise.gyroscope_sigma, 7)  # discrete: density * sqrt(rate)
        0.0024042
    """

    accelerometer_noise_density: float
    accelerometer_random_walk: float
    gyroscope_noise_density: float
    gyroscope_random_walk: float
    update_rate: float

    def __post_init__(self) -> None:
        for key in _NOISE_KEYS:
            value = getattr(self, key)
            number = as_real_number(value)
            if not math.isfinite(number):
                raise ImuConfigError(f"{key} must be a finite number (an int, float, numpy scalar or 0-d tensor), got {value!r}")
            if number <= 0:  # as Kalibr: the densities divide the residuals (a zero one is not a sensor)
                raise ImuConfigError(f"{key} must be positive, got {value!r}")
            # A Python float whatever came (a numpy scalar, a 0-d tensor): the sigmas are plain floats,
            # and equal noises compare and hash equal.
            object.__setattr__(self, key, number)

    @classmethod
    def from_kalibr(cls, config: dict) -> ImuNoise:
        """From a Kalibr ``imu.yaml`` mapping (other keys, e.g. ``rostopic``, are ignored).

        Raises:
            ImuConfigError: a key missing, or a value that is not a finite positive number (YAML's
                ``yes`` / ``no`` included: booleans are not numbers).
        """
        missing = [key for key in _NOISE_KEYS if key not in config]
        if missing:
            raise ImuConfigError(f"IMU configuration lacks {', '.join(missing)} (Kalibr imu.yaml keys: {', '.join(_NOISE_KEYS)})")
        values = {}
        for key in _NOISE_KEYS:
            if isinstance(config[key], bool):  # float(True) would be 1.0 (an `update_rate: yes` as 1 Hz)
                raise ImuConfigError(f"{key} must be a number, got {config[key]!r}")
            try:
                values[key] = float(config[key])
            except (TypeError, ValueError, OverflowError):
                raise ImuConfigError(f"{key} must be a number, got {config[key]!r}") from None
        return cls(**values)

    @property
    def gyroscope_sigma(self) -> float:
        """Discrete gyroscope noise per sample in rad/s, the density times √rate."""
        return self.gyroscope_noise_density * math.sqrt(self.update_rate)

    @property
    def accelerometer_sigma(self) -> float:
        """Discrete accelerometer noise per sample in m/s², the density times √rate."""
        return self.accelerometer_noise_density * math.sqrt(self.update_rate)


def _orthonormal_complement(direction: torch.Tensor) -> torch.Tensor:
    """Two unit vectors ``(..., 2, 3)`` orthogonal to the unit ``direction`` ``(..., 3)`` and to each other."""
    helper = torch.zeros_like(direction)
    least = direction.abs().argmin(-1, keepdim=True)
    helper.scatter_(-1, least, 1.0)
    first = torch.nn.functional.normalize(cross3(direction, helper), dim=-1)
    second = cross3(direction, first)
    return torch.stack([first, second], dim=-2)


class Gravity(nn.Module):
    r"""Free-fall acceleration in the world frame, ``(..., 3)`` m/s².

    By default a direction of fixed magnitude (2 degrees of freedom): ``g = |g0| exp([δ₁ b₁ + δ₂ b₂]×) g0/|g0|``
    with ``b₁, b₂`` orthogonal to the initial ``g0`` and ``δ`` the parameter ``tangent`` ``(..., 2)``.
    With ``free=True`` the parameter ``vector`` ``(..., 3)`` is the gravity itself.

    Args:
        gravity_world: initial gravity, ``(..., 3)``, non-zero.
        free: estimate all three components instead of the direction only.

    Example:
        >>> g = Gravity(torch.tensor([0.0, 0.0, -9.81], dtype=torch.float64))
        >>> g().detach()
        tensor([ 0.0000,  0.0000, -9.8100], dtype=torch.float64)
    """

    def __init__(self, gravity_world: torch.Tensor, *, free: bool = False) -> None:
        super().__init__()
        check_shape(gravity_world, "gravity_world", ("...", 3))
        magnitude = gravity_world.norm(dim=-1, keepdim=True)
        if not bool((magnitude > 0).all()) or not bool(torch.isfinite(gravity_world).all()):
            raise ImuConfigError(f"gravity_world must be finite and non-zero, got {gravity_world.tolist()}")
        self.free = free
        if free:
            self.vector = nn.Parameter(gravity_world.detach().clone())
        else:
            direction = gravity_world.detach() / magnitude
            self.register_buffer("magnitude", magnitude.detach().clone())
            self.register_buffer("direction", direction.clone())
            self.register_buffer("basis", _orthonormal_complement(direction))
            self.tangent = nn.Parameter(torch.zeros(*gravity_world.shape[:-1], 2, dtype=gravity_world.dtype, device=gravity_world.device))

    def forward(self) -> torch.Tensor:
        """The gravity vector, ``(..., 3)``."""
        if self.free:
            return self.vector
        rotation = exp_so3((self.tangent.unsqueeze(-1) * self.basis).sum(-2))
        return self.magnitude * matvec(rotation, self.direction)

    def jacobian(self) -> torch.Tensor:
        r"""The gravity's derivative in its parameter: the identity ``(..., 3, 3)`` when ``free``, else
        ``(..., 3, 2)`` in ``tangent``: with :math:`w = \delta_1 b_1 + \delta_2 b_2`,
        :math:`\exp(w + B d) = \exp(J_l(w) B d) \exp(w)` to first order, so the derivative is
        :math:`-[g]_\times J_l(w) B` with SO(3)'s left Jacobian (kornia's ``So3.left_jacobian``)."""
        if self.free:
            return torch.eye(3, dtype=self.vector.dtype, device=self.vector.device).expand(*self.vector.shape, 3)
        basis_t = self.basis.mT  # (..., 3, 2)
        w = (basis_t @ self.tangent.unsqueeze(-1)).squeeze(-1)
        return -hat_so3(self()) @ So3.left_jacobian(w) @ basis_t


class ConstantBias(nn.Module):
    """A bias constant over the recording: parameter ``value`` ``(..., 3)``.

    Args:
        value: initial bias, ``(..., 3)``.
    """

    def __init__(self, value: torch.Tensor) -> None:
        super().__init__()
        check_shape(value, "value", ("...", 3))
        self.value = nn.Parameter(value.detach().clone())

    def forward(self, t_imu: torch.Tensor) -> torch.Tensor:
        """The bias at IMU times ``(..., M)``, shape ``(..., M, 3)``."""
        return self.value.unsqueeze(-2).expand(*broadcast_shapes(self.value.shape[:-1], t_imu.shape[:-1]), t_imu.shape[-1], 3)

    def random_walk_residuals(self, random_walk: float) -> torch.Tensor:
        """A constant bias has no random-walk term: an empty ``(..., 0, 3)`` tensor."""
        return self.value.new_zeros(*self.value.shape[:-1], 0, 3)

    def random_walk_linearisation(self, random_walk: float) -> TermLinearisation:
        """The empty :meth:`random_walk_residuals` as a
        :class:`~torchspline._term_linearisation.TermLinearisation` (no rows, no outputs, no parameters)."""
        residual = self.random_walk_residuals(random_walk).detach()
        return TermLinearisation(residual, residual.new_zeros(*residual.shape, 0), (), [], [])

    @property
    def parameter(self) -> nn.Parameter:
        """The bias's parameter, ``value`` ``(..., 3)``."""
        return self.value

    def jacobian(self, t_imu: torch.Tensor) -> torch.Tensor:
        """The bias at IMU times ``(..., M)`` differentiated in :attr:`parameter`: the identity, ``(..., M, 3, 3)``."""
        eye = torch.eye(3, dtype=self.value.dtype, device=self.value.device)
        return eye.expand(*broadcast_shapes(self.value.shape[:-1], t_imu.shape[:-1]), t_imu.shape[-1], 3, 3)


class SplineBias(nn.Module):
    r"""A time-varying bias: a Euclidean B-spline in IMU time with a random-walk prior.

    The prior of a random walk with density :math:`\sigma_{rw}` is :math:`\int |\dot b(t)|^2 / \sigma_{rw}^2\,dt`;
    :meth:`random_walk_residuals` returns whitened residuals whose squares sum to this integral exactly
    (Gauss-Legendre quadrature with ``order - 1`` nodes per segment, exact for the squared derivative).

    Args:
        spline: an :class:`~torchspline.RdSpline` with D = 3, in IMU time.
    """

    def __init__(self, spline: RdSpline) -> None:
        super().__init__()
        check_shape(spline.control_points, "spline.control_points", ("...", "K", 3))
        self.spline = spline

    def forward(self, t_imu: torch.Tensor) -> torch.Tensor:
        """The bias at IMU times ``(..., M)`` (float64 s), shape ``(..., M, 3)``."""
        return self.spline.evaluate(t_imu).value

    def random_walk_residuals(self, random_walk: float) -> torch.Tensor:
        """Whitened prior residuals, ``(..., Q, 3)`` with ``Q = (order - 1) · segments``."""
        t, scale = self._quadrature(random_walk)
        rate = self.spline.evaluate(t, derivatives=1).first_derivative
        return rate * scale.to(rate).unsqueeze(-1)

    def random_walk_linearisation(self, random_walk: float) -> TermLinearisation:
        r""":meth:`random_walk_residuals` with their derivatives in :attr:`parameter`, in closed form,
        as a :class:`~torchspline._term_linearisation.TermLinearisation` that reads no spline output:
        the residuals are linear in the control points, so the derivative ``(..., Q, 3, K, 3)`` of row
        q's component i in control point k's component j is :math:`\dot w_k(t_q)\,\delta_{ij}` (the
        first-derivative basis, :meth:`~torchspline.RdSpline.basis_weights`) times the row's
        quadrature scale."""
        t, scale = self._quadrature(random_walk)
        points = self.spline.control_points
        rate_weights = self.spline.basis_weights(t, derivative=1) * scale.to(points).unsqueeze(-1)  # (Q, K)
        jacobian = _per_component(rate_weights).expand(*points.shape[:-2], -1, 3, -1, 3)
        residual = (rate_weights @ points.detach()).expand(*points.shape[:-2], -1, 3)
        return TermLinearisation(residual, residual.new_zeros(*residual.shape, 0), (), [(points, jacobian)], [])

    def _quadrature(self, random_walk: float) -> tuple[torch.Tensor, torch.Tensor]:
        """The prior's quadrature times ``(Q,)`` (float64 s) and each row's whitening scale ``(Q,)``
        (the square root of its node's weight over the random walk's density)."""
        spline = self.spline
        device = spline.control_points.device
        nodes, weights = torch.tensor(_gauss_legendre(spline.order - 1), dtype=torch.float64, device=device).unbind(0)
        segments = torch.arange(spline.num_segments, dtype=torch.float64, device=device)
        u = (0.5 * (nodes + 1)).unsqueeze(0) + segments.unsqueeze(1)  # (S, Q) in knot units
        t = (spline.t0 + u * spline.dt).flatten()
        scale = (0.5 * weights * spline.dt).repeat(spline.num_segments).sqrt() / max(random_walk, 1e-300)
        return t, scale

    @property
    def parameter(self) -> nn.Parameter:
        """The bias's parameter, the spline's ``control_points`` ``(..., K, 3)``."""
        return self.spline.control_points

    def jacobian(self, t_imu: torch.Tensor) -> torch.Tensor:
        r"""The bias at IMU times ``(..., M)`` differentiated in :attr:`parameter` flattened over its
        ``(K, 3)``, ``(..., M, 3, 3 K)`` (``...`` the times' and the control points' batches
        broadcast): :math:`b(t) = \sum_k w_k(t)\, c_k` is linear in the control points, so component
        i of sample t reads column ``3 k + i`` with weight :math:`w_k(t)`, the spline's basis at t
        (:meth:`~torchspline.RdSpline.basis_weights`)."""
        weights = self.spline.basis_weights(t_imu)  # (..., M, K)
        weights = weights.expand(*broadcast_shapes(self.parameter.shape[:-2], weights.shape[:-2]), *weights.shape[-2:])
        return _per_component(weights).flatten(-2)


def _per_component(weights: torch.Tensor) -> torch.Tensor:
    """A vector spline's derivatives in its control points from the scalar basis weights ``w``
    ``(..., M, K)``: ``(..., M, 3, K, 3)``, entry ``[m, i, k, j]`` = ``w[m, k]`` where ``i == j``
    (component i of a row reads component i of each control point)."""
    eye = torch.eye(3, dtype=weights.dtype, device=weights.device)
    return weights[..., None, :, None] * eye[:, None, :]


def _gauss_legendre(n: int) -> list[list[float]]:
    import numpy as np

    nodes, weights = np.polynomial.legendre.leggauss(max(n, 1))
    return [nodes.tolist(), weights.tolist()]


class ImuIntrinsics(nn.Module):
    """basalt's IMU scale and misalignment: ``calibrated = (I + S) raw - bias``.

    The gyroscope's ``S_g`` is a full 3x3 matrix (9 parameters, column-major as basalt's 12-vector
    after the bias); the accelerometer's ``S_a`` is lower triangular (6 parameters: column 0, then
    (1, 1), (2, 1), (2, 2)). Both start at zero (identity scale).

    Args:
        batch: leading dims of the parameters.
        dtype: their dtype.
        device: their device (None: torch's default).
    """

    def __init__(self, batch: tuple[int, ...] = (), dtype: torch.dtype = torch.float64, device: torch.device | str | None = None) -> None:
        super().__init__()
        self.gyroscope = nn.Parameter(torch.zeros(*batch, 9, dtype=dtype, device=device))
        self.accelerometer = nn.Parameter(torch.zeros(*batch, 6, dtype=dtype, device=device))

    def gyroscope_matrix(self) -> torch.Tensor:
        """``I + S_g``, ``(..., 3, 3)``."""
        s = self.gyroscope.unflatten(-1, (3, 3)).mT  # column-major
        return torch.eye(3, dtype=s.dtype, device=s.device) + s

    def accelerometer_matrix(self) -> torch.Tensor:
        """``I + S_a``, ``(..., 3, 3)``."""
        p = self.accelerometer
        zero = torch.zeros_like(p[..., 0])
        s = torch.stack([p[..., 0], zero, zero, p[..., 1], p[..., 3], zero, p[..., 2], p[..., 4], p[..., 5]], -1)
        return torch.eye(3, dtype=p.dtype, device=p.device) + s.unflatten(-1, (3, 3))


class ImuPrediction(NamedTuple):
    """Ideal (noise- and bias-free) IMU signals in the IMU frame.

    Attributes:
        angular_velocity_imu: rad/s, ``(..., M, 3)``.
        specific_force_imu: :math:`R^\\top (a - g)`, m/s², ``(..., M, 3)``.
    """

    angular_velocity_imu: torch.Tensor
    specific_force_imu: torch.Tensor


class _Kinematics(NamedTuple):
    """:meth:`ImuModel.predict`'s result with what its closed-form Jacobians read: the spline
    evaluation, ``R_body_imu`` and the lever ``(*B, 1, 3, 3)`` / ``(*B, 1, 3)``, gravity ``(*B, 1, 3)``
    and the specific force in the body frame ``(..., M, 3)``."""

    prediction: ImuPrediction
    evaluation: SplineEvaluation
    rotation_bi: torch.Tensor
    lever: torch.Tensor
    gravity: torch.Tensor
    specific_force_body: torch.Tensor


def _check_measurements(t_imu: torch.Tensor, gyroscope: torch.Tensor, accelerometer: torch.Tensor) -> None:
    check_shape(gyroscope, "gyroscope", ("...", t_imu.shape[-1], 3))
    check_shape(accelerometer, "accelerometer", ("...", t_imu.shape[-1], 3))


class ImuModel(nn.Module):
    """An IMU rigidly attached to a trajectory's body, with its noise, biases, gravity and clock.

    All quantities are ``nn.Parameter`` s; freeze any of them with ``requires_grad_(False)`` (the
    constructor's ``estimate_*`` flags do that for the extrinsic and the time shift).

    Args:
        noise: the IMU's noise densities.
        gravity: gravity in the world frame (default ``(0, 0, -9.80665)``).
        gyroscope_bias: a :class:`ConstantBias` or :class:`SplineBias` (default: constant zero).
        accelerometer_bias: likewise.
        T_body_imu: the IMU's pose in the trajectory's body frame, ``(..., 4, 4)``, rigid (as
            :class:`~torchspline.CameraRig`'s ``T_cam_imu``; default: identity, the trajectory is the
            IMU's). Held as a reference plus left increment ``body_imu_tangent``.
        timeshift_spline_imu: seconds, ``t_imu = t_spline + timeshift`` (parameter ``timeshift``); a
            float, or a float64 tensor of the batch shape for a batch of IMUs.
        intrinsics: optional :class:`ImuIntrinsics`.
        estimate_extrinsic: whether ``body_imu_tangent`` requires grad.
        estimate_timeshift: whether ``timeshift`` requires grad.
        dtype: of the defaults (zero biases, identity extrinsic, standard gravity).
        device: of the defaults; None: that of the given ``T_body_imu``, gravity or biases (in this
            order), else torch's default device.

    Raises:
        ShapeError: ``T_body_imu`` not ``(..., 4, 4)`` floating point.
        ImuConfigError: ``T_body_imu`` not rigid, saying which requirement it misses.
    """

    def __init__(
        self,
        noise: ImuNoise,
        *,
        gravity: Gravity | None = None,
        gyroscope_bias: ConstantBias | SplineBias | None = None,
        accelerometer_bias: ConstantBias | SplineBias | None = None,
        T_body_imu: torch.Tensor | None = None,
        timeshift_spline_imu: float | torch.Tensor = 0.0,
        intrinsics: ImuIntrinsics | None = None,
        estimate_extrinsic: bool = False,
        estimate_timeshift: bool = False,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        self.noise = noise
        if device is None:  # the device of the parts given, so that defaults are created beside them
            parts = [part for part in (gravity, gyroscope_bias, accelerometer_bias) if part is not None]
            given = [T_body_imu] + [t for part in parts for t in part.parameters()]
            device = next((t.device for t in given if t is not None), None)
        zero = torch.zeros(3, dtype=dtype, device=device)
        self.gravity = gravity if gravity is not None else Gravity(torch.tensor([0.0, 0.0, -STANDARD_GRAVITY], dtype=dtype, device=device))
        self.gyroscope_bias = gyroscope_bias if gyroscope_bias is not None else ConstantBias(zero)
        self.accelerometer_bias = accelerometer_bias if accelerometer_bias is not None else ConstantBias(zero)
        reference = torch.eye(4, dtype=dtype, device=device) if T_body_imu is None else T_body_imu.detach().clone()
        check_shape(reference, "T_body_imu", ("...", 4, 4))
        problem = rigid_transform_problem(reference)
        if problem is not None:
            raise ImuConfigError(f"T_body_imu {problem}")
        self.register_buffer("body_imu_reference", reference)
        self.body_imu_tangent = nn.Parameter(
            torch.zeros(*reference.shape[:-2], 6, dtype=reference.dtype, device=reference.device), requires_grad=estimate_extrinsic
        )
        timeshift = torch.as_tensor(timeshift_spline_imu, dtype=torch.float64, device=reference.device).detach().clone()
        self.timeshift = nn.Parameter(timeshift, requires_grad=estimate_timeshift)
        self.intrinsics = intrinsics

    def T_body_imu(self) -> torch.Tensor:
        """The extrinsic, ``(..., 4, 4)``."""
        return pose_from_parts(*left_perturb_parts(self.body_imu_tangent, self.body_imu_reference))

    def bias_and_gravity_fields(self) -> dict[str, list]:
        """``gyroscope_bias`` (rad/s), ``accelerometer_bias`` (m/s²) and ``gravity_world`` (m/s²) as
        nested lists, the ``imu0:`` entries of the YAML files torchspline writes. Constant biases only
        (a :class:`SplineBias` has no single value)."""
        return {
            "gyroscope_bias": self.gyroscope_bias.value.detach().tolist(),
            "accelerometer_bias": self.accelerometer_bias.value.detach().tolist(),
            "gravity_world": self.gravity().detach().tolist(),
        }

    def predict(self, trajectory: SE3Spline | SplitSpline, t_imu: torch.Tensor) -> ImuPrediction:
        """Ideal gyroscope and accelerometer signals at IMU times.

        Args:
            trajectory: the body's trajectory ``T_world_body`` in spline time.
            t_imu: IMU timestamps, float64 seconds, ``(M,)`` or ``(..., M)``.

        Returns:
            An :class:`ImuPrediction` of ``(..., M, 3)`` tensors.

        Raises:
            TimeRangeError: an IMU time whose spline time lies outside the trajectory.
        """
        return self._kinematics(trajectory, t_imu).prediction

    def _kinematics(self, trajectory: SE3Spline | SplitSpline, t_imu: torch.Tensor) -> _Kinematics:
        """:meth:`predict` with the spline evaluation and the quantities its closed-form Jacobians read."""
        return self._kinematics_of(self._evaluate(trajectory, t_imu))

    def _evaluate(self, trajectory: SE3Spline | SplitSpline, t_imu: torch.Tensor) -> SplineEvaluation:
        """The trajectory with two derivatives at the samples' spline times ``t_imu - timeshift``."""
        return trajectory.evaluate(t_imu - self.timeshift.unsqueeze(-1), derivatives=2)

    def _kinematics_of(self, out: SplineEvaluation) -> _Kinematics:
        """:meth:`_kinematics` from the trajectory's evaluation at the samples' spline times."""
        rotation_wb = out.pose[..., :3, :3]
        omega, alpha = out.angular_velocity_body, out.angular_acceleration_body
        body_imu = self.T_body_imu().to(rotation_wb.dtype)
        rotation_bi, lever = body_imu[..., None, :3, :3], body_imu[..., None, :3, 3]
        # Rigid-body kinematics of the IMU point: a_imu = a_body + R_wb (alpha x r + w x (w x r)).
        lever_acc = cross3(alpha, lever) + cross3(omega, cross3(omega, lever))
        acceleration_imu_world = out.acceleration_world + matvec(rotation_wb, lever_acc)
        gravity = self.gravity().to(rotation_wb.dtype).unsqueeze(-2)
        specific_force_body = mat_t_vec(rotation_wb, acceleration_imu_world - gravity)
        prediction = ImuPrediction(mat_t_vec(rotation_bi, omega), mat_t_vec(rotation_bi, specific_force_body))
        return _Kinematics(prediction, out, rotation_bi, lever, gravity, specific_force_body)

    def residuals(
        self, trajectory: SE3Spline | SplitSpline, t_imu: torch.Tensor, gyroscope: torch.Tensor, accelerometer: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Whitened gyroscope and accelerometer residuals, predicted minus measured.

        Args:
            trajectory: the body's trajectory.
            t_imu: IMU timestamps, float64 seconds, ``(..., M)``.
            gyroscope: measured angular velocity (rad/s), ``(..., M, 3)``.
            accelerometer: measured specific force (m/s²), ``(..., M, 3)``.

        Returns:
            ``(r_gyroscope, r_accelerometer)``, each ``(..., M, 3)``, in units of the discrete sigma.
        """
        _check_measurements(t_imu, gyroscope, accelerometer)
        evaluation = self._evaluate(trajectory, t_imu)
        native = self._native_rows(evaluation, t_imu, gyroscope, accelerometer, None, jacobians=False)
        if native is not None:
            return native.residual[..., :3], native.residual[..., 3:]
        return self._whitened(self._kinematics_of(evaluation).prediction, t_imu, gyroscope, accelerometer)

    def _whitened(
        self, pred: ImuPrediction, t_imu: torch.Tensor, gyroscope: torch.Tensor, accelerometer: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`residuals` from the prediction."""
        dtype = pred.angular_velocity_imu.dtype
        if self.intrinsics is not None:
            gyroscope = matvec(self.intrinsics.gyroscope_matrix().to(dtype).unsqueeze(-3), gyroscope)
            accelerometer = matvec(self.intrinsics.accelerometer_matrix().to(dtype).unsqueeze(-3), accelerometer)
        r_gyro = pred.angular_velocity_imu + self.gyroscope_bias(t_imu).to(dtype) - gyroscope
        r_accel = pred.specific_force_imu + self.accelerometer_bias(t_imu).to(dtype) - accelerometer
        return r_gyro / self.noise.gyroscope_sigma, r_accel / self.noise.accelerometer_sigma

    def linearised_residuals(
        self,
        trajectory: SE3Spline | SplitSpline,
        t_imu: torch.Tensor,
        gyroscope: torch.Tensor,
        accelerometer: torch.Tensor,
        weight: torch.Tensor | None = None,
    ) -> TermLinearisation | None:
        r""":meth:`residuals` as one ``(..., M, 6)`` tensor (gyroscope, then accelerometer) with its
        Jacobians in closed form, for the solvers (:class:`~torchspline._term_linearisation.ClosedFormTerm`):
        about ten products per row instead of forward mode's 27 tangent directions through every
        operation (one chunk of 4,096 rows of the batched mocap problem, beyond the spline's first pass:
        75 ms by forward mode, 4.8-5.5 ms this way, docs/benchmarks.md).

        With ``R = R_0 (I + [e]_\times)``, :math:`z = R_0^\top (a - g)`, the lever acceleration
        :math:`c = \alpha \times r + \omega \times (\omega \times r)` and :math:`y = z + c`:
        :math:`r_g = (R_{bi}^\top \omega + b_g - \omega_m) / \sigma_g` and
        :math:`r_a = (R_{bi}^\top y + b_a - a_m) / \sigma_a`, so
        :math:`\partial y / \partial e = [z]_\times`, :math:`\partial y / \partial a = R_0^\top = -\partial y / \partial g`,
        :math:`\partial y / \partial \alpha = -[r]_\times`,
        :math:`\partial y / \partial \omega = -[\omega \times r]_\times - [\omega]_\times [r]_\times`,
        :math:`\partial y / \partial r = [\alpha]_\times + [\omega]_\times^2`, and a left rotation
        :math:`\epsilon` of :math:`R_{bi}` moves :math:`R_{bi}^\top x` by :math:`R_{bi}^\top [x]_\times \epsilon`.
        The extrinsic's tangent enters through SE(3)'s left Jacobian (a tangent step is the left
        perturbation :math:`J_l(\phi)\,\delta` of ``T_body_imu``), gravity's through :meth:`Gravity.jacobian`.

        Under ``torch.no_grad()`` in float64 on the CPU these formulas run per sample in C
        (:func:`torchspline._native.imu_linearised`; tests/test_closed_form.py holds both to the
        forward-mode linearisation).

        Args:
            trajectory: as for :meth:`residuals`.
            t_imu: as for :meth:`residuals`.
            gyroscope: as for :meth:`residuals`.
            accelerometer: as for :meth:`residuals`.
            weight: constant weights of the rows ``(..., M, 6)`` (masks, inflated sigmas), applied
                as :meth:`~torchspline._term_linearisation.TermLinearisation.scaled` applies them; a
                row weighted zero is zero whatever its reading holds (NaN for a dropped sample).

        Returns:
            A :class:`~torchspline._term_linearisation.TermLinearisation` over the parameters that
            require grad (a :class:`SplineBias`'s control points through its basis,
            :meth:`SplineBias.jacobian`), or None with IMU intrinsics (no closed form here).
        """
        if self.intrinsics is not None:
            return None
        _check_measurements(t_imu, gyroscope, accelerometer)
        if weight is not None:
            # Readings weighted zero read zero: NaN times the weight's zero would stay NaN (each residual
            # component reads only its own reading, so a component's weight decides).
            gyroscope = torch.where(weight[..., :3] == 0, 0.0, gyroscope)
            accelerometer = torch.where(weight[..., 3:] == 0, 0.0, accelerometer)
        evaluation = self._evaluate(trajectory, t_imu)
        native = self._native_rows(evaluation, t_imu, gyroscope, accelerometer, weight, jacobians=True)
        if native is not None:
            # The C loop's bias blocks are a constant bias's; a spline bias's come from its basis.
            spline_blocks = self._bias_blocks(t_imu, native.residual.shape[:-1], weight, splines_only=True)
            return self._assembled(native._replace(**spline_blocks))
        kinematics = self._kinematics_of(evaluation)
        residual = torch.cat(torch.broadcast_tensors(*self._whitened(kinematics.prediction, t_imu, gyroscope, accelerometer)), -1)
        out, lever, y = kinematics.evaluation, kinematics.lever, kinematics.specific_force_body
        rotation_wb, omega, alpha = out.pose[..., :3, :3], out.angular_velocity_body, out.angular_acceleration_body
        rotation_ib = kinematics.rotation_bi.mT  # R_bi^T, (*B, 1, 3, 3)
        z = mat_t_vec(rotation_wb, out.acceleration_world - kinematics.gravity)
        omega_lever = cross3(omega, lever)
        sigma_g, sigma_a = self.noise.gyroscope_sigma, self.noise.accelerometer_sigma
        dtype, rows = residual.dtype, residual.shape[:-1]

        def full(x: torch.Tensor) -> torch.Tensor:
            """A block ``(..., a, b)`` over every row, ``(*rows, a, b)`` (the trajectory's, the readings'
            and the sensor parts' batches broadcast, as in the residuals)."""
            return x.expand(*rows, *x.shape[-2:])

        hat_lever, hat_omega = hat_so3(lever), hat_so3(omega)
        d_acceleration = full(rotation_ib @ rotation_wb.mT / sigma_a)  # also minus the gravity's
        zeros = residual.new_zeros(*rows, 3, 3)
        gyro_omega = full(rotation_ib / sigma_g)
        accel_e = full(rotation_ib @ hat_so3(z) / sigma_a)
        accel_omega = full(-(rotation_ib @ (hat_so3(omega_lever) + hat_omega @ hat_lever)) / sigma_a)
        accel_alpha = full(-(rotation_ib @ hat_lever) / sigma_a)
        d_outputs = torch.cat(
            [torch.cat([zeros, gyro_omega, zeros, zeros], -1), torch.cat([accel_e, accel_omega, accel_alpha, d_acceleration], -1)], -2
        )

        d_extrinsic = d_gravity = None
        if self.body_imu_tangent.requires_grad:
            # exp(phi + d) = exp(J_l(phi) d) exp(phi): a tangent step's left perturbation of T_body_imu,
            # which turns R_bi by its rotation part and moves the lever by [-[r]x, I] of it.
            left = right_jacobian_se3(-self.body_imu_tangent.detach()).to(dtype).unsqueeze(-3)  # J_l(phi), (*B, 1, 6, 6)
            epsilon = left[..., 3:, :]
            d_lever = rotation_ib @ (hat_so3(alpha) + hat_omega @ hat_omega) / sigma_a
            gyro_extrinsic = rotation_ib @ hat_omega @ epsilon / sigma_g
            accel_extrinsic = rotation_ib @ hat_so3(y) @ epsilon / sigma_a + d_lever @ (left[..., :3, :] - hat_lever @ epsilon)
            d_extrinsic = torch.cat([full(gyro_extrinsic), full(accel_extrinsic)], -2)
        if self._gravity_parameter().requires_grad:
            accel_gravity = full(-(d_acceleration @ self.gravity.jacobian().detach().to(dtype).unsqueeze(-3)))
            d_gravity = torch.cat([accel_gravity.new_zeros(accel_gravity.shape), accel_gravity], -2)
        found = _native.ImuRows(residual, d_outputs, d_extrinsic, d_gravity, None, None)._replace(**self._bias_blocks(t_imu, rows, None))
        found = self._assembled(found)
        return found if weight is None else found.scaled(weight)

    def _bias_blocks(
        self, t_imu: torch.Tensor, rows: tuple[int, ...], weight: torch.Tensor | None, splines_only: bool = False
    ) -> dict[str, torch.Tensor | None]:
        """The whitened residuals' Jacobians ``(*rows, 6, P)`` in each bias's parameter that requires
        grad (:meth:`ConstantBias.jacobian`, :meth:`SplineBias.jacobian`; zero in the other sensor's
        three rows), times ``weight`` ``(*rows, 6)`` where given, as :class:`~torchspline._native.ImuRows`
        fields; with ``splines_only``, the spline biases' alone."""
        sigmas = (self.noise.gyroscope_sigma, self.noise.accelerometer_sigma)
        blocks = {}
        for i, (name, bias) in enumerate((("d_gyroscope_bias", self.gyroscope_bias), ("d_accelerometer_bias", self.accelerometer_bias))):
            if splines_only and not isinstance(bias, SplineBias):
                continue
            if not bias.parameter.requires_grad:
                blocks[name] = None
                continue
            block = bias.jacobian(t_imu).detach()
            block = block.expand(*rows, *block.shape[-2:]) / sigmas[i]
            zero = block.new_zeros(block.shape)
            block = torch.cat([block, zero] if i == 0 else [zero, block], -2)
            blocks[name] = block if weight is None else block * weight.unsqueeze(-1)
        return blocks

    def _gravity_parameter(self) -> nn.Parameter:
        """Gravity's parameter: the vector when free, else the direction's tangent."""
        return self.gravity.vector if self.gravity.free else self.gravity.tangent

    def _assembled(self, rows: _native.ImuRows) -> TermLinearisation:
        """The :class:`~torchspline._term_linearisation.TermLinearisation` of the residuals and their
        Jacobians ``(..., M, 6, ...)``, the parameters in one order whichever code formed them (a
        parameter's block is read only where it requires grad)."""
        blocks = [
            (self.body_imu_tangent, rows.d_extrinsic),
            (self._gravity_parameter(), rows.d_gravity),
            (self.gyroscope_bias.parameter, rows.d_gyroscope_bias),
            (self.accelerometer_bias.parameter, rows.d_accelerometer_bias),
        ]
        parameters = [(p, block) for p, block in blocks if p.requires_grad]
        residual = rows.residual
        query_time = [(self.timeshift, residual.new_full(residual.shape[:-1], -1.0))] if self.timeshift.requires_grad else []
        return TermLinearisation(residual, rows.d_outputs, _IMU_OUTPUTS, parameters, query_time)

    def _native_rows(
        self,
        out: SplineEvaluation,
        t_imu: torch.Tensor,
        gyroscope: torch.Tensor,
        accelerometer: torch.Tensor,
        weight: torch.Tensor | None,
        jacobians: bool,
    ) -> _native.ImuRows | None:
        """The residuals (and with ``jacobians`` their closed-form Jacobians, a spline bias's blocks
        those of a constant one) by the C loop, reshaped to the samples' batch ``(..., M, ...)``; None
        where it does not apply (grad mode on, IMU intrinsics, or what
        :func:`torchspline._native.imu_linearised` declines)."""
        if torch.is_grad_enabled() or self.intrinsics is not None:
            return None
        rotation_wb = out.pose[..., :3, :3]
        dtype = rotation_wb.dtype
        # A spline bias enters as the readings less its values (the residuals are linear in the bias),
        # the loop's constant bias then zero; its Jacobian blocks come from _bias_blocks.
        biases = (self.gyroscope_bias, self.accelerometer_bias)
        readings = [x if isinstance(bias, ConstantBias) else x - bias(t_imu) for x, bias in zip((gyroscope, accelerometer), biases)]
        body_imu, gravity = self.T_body_imu().detach().to(dtype), self.gravity().to(dtype)
        values = [b.value if isinstance(b, ConstantBias) else b.parameter.new_zeros(b.parameter.shape[:-2] + (3,)) for b in biases]
        sequence_parts = [body_imu[..., :3, :3], gravity, *values]
        # The rows' batch as the torch code's broadcasting gives it: the trajectory's, the readings'
        # and each per-sequence part's (a batched extrinsic, gravity or bias over one trajectory).
        sequence_batch = broadcast_shapes(*(x.shape[: x.ndim - (2 if i == 0 else 1)] for i, x in enumerate(sequence_parts)))
        *batch, rows = broadcast_shapes(rotation_wb.shape[:-2], *(x.shape[:-1] for x in readings), (*sequence_batch, 1))
        flat = math.prod(batch)

        def rows_of(x: torch.Tensor, tail: int) -> torch.Tensor:
            """``(..., M, *E)`` per sample as ``(flat, M, *E)``, ``E`` the ``tail`` trailing dims."""
            return x.expand(*batch, rows, *x.shape[x.ndim - tail :]).reshape(flat, rows, *x.shape[x.ndim - tail :])

        def per_sequence(x: torch.Tensor, tail: int) -> torch.Tensor:
            """``(..., *E)`` per batch element as ``(flat, *E)``."""
            return x.detach().expand(*batch, *x.shape[x.ndim - tail :]).reshape(flat, *x.shape[x.ndim - tail :])

        rates = (out.angular_velocity_body, out.angular_acceleration_body, out.acceleration_world)
        evaluation = [rows_of(rotation_wb, 2)] + [rows_of(x, 1) for x in rates]
        measured = [rows_of(x, 1) for x in readings]
        weights = rows_of(torch.ones(6, dtype=dtype, device=rotation_wb.device) if weight is None else weight, 1)
        parts = [per_sequence(body_imu[..., :3, :3], 2), per_sequence(body_imu[..., :3, 3], 1), per_sequence(gravity, 1)]
        parts += [per_sequence(value.to(dtype), 1) for value in values]
        left = None
        if jacobians and self.body_imu_tangent.requires_grad:
            left = per_sequence(right_jacobian_se3(-self.body_imu_tangent.detach()).to(dtype), 2)
        estimated = jacobians and self._gravity_parameter().requires_grad
        gravity_jacobian = per_sequence(self.gravity.jacobian().to(dtype), 2) if estimated else None
        sigmas = (self.noise.gyroscope_sigma, self.noise.accelerometer_sigma)
        found = _native.imu_linearised(evaluation, measured, weights, parts, left, gravity_jacobian, sigmas, jacobians)
        if found is None:
            return None
        return _native.ImuRows(*(None if x is None else x.reshape(*batch, rows, *x.shape[2:]) for x in found))

    def bias_prior_residuals(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Whitened random-walk residuals of the gyroscope and accelerometer biases, ``(..., Q, 3)``
        (empty for constant biases)."""
        return (
            self.gyroscope_bias.random_walk_residuals(self.noise.gyroscope_random_walk),
            self.accelerometer_bias.random_walk_residuals(self.noise.accelerometer_random_walk),
        )
