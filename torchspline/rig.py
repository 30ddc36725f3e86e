r"""A camera on a trajectory: extrinsic, clock offset and rolling-shutter row timing.

The trajectory is ``T_world_imu`` in IMU time. ``T_cam_imu`` maps IMU-frame points into the camera
frame. Kalibr's ``timeshift_cam_imu`` relates the clocks, ``t_imu = t_cam + timeshift``. A rolling
shutter exposes row ``v`` ``line_delay`` seconds per row after row 0, so an observation at row ``v`` of
the frame stamped ``t_cam`` was taken at IMU time

.. math:: t = t_{cam} + \mathrm{timeshift} + \mathrm{line\_delay} \cdot v .

``row_time="measured"`` uses the measured row (Spline Fusion's approximation); ``row_time="exact"``
solves :math:`t = t_{cam} + \mathrm{timeshift} + \mathrm{line\_delay} \cdot \hat v(t)` for the predicted row
:math:`\hat v` by Newton's method, as kontiki does, with the row's time derivative taken by forward-mode
autodiff along the point's motion in the camera frame. The Newton iterations run without a graph and
one final step with the graph gives the implicit-function gradient,
:math:`dt/d\theta = \partial_\theta(\ldots) / (1 - \mathrm{line\_delay}\,\dot{\hat v})`.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import torch
from torch import nn

from ._validation import check_shape, rigid_transform_problem
from .camera import CameraModel
from .errors import TorchsplineError
from .lie import cross3, hat_so3, left_perturb_parts, mat_t_vec, matvec, pose_from_parts, right_jacobian_se3
from .spline import SE3Spline, SplitSpline

__all__ = ["CameraRig", "LinearisedProjection", "LinearisedRelativeProjection"]

RowTime = Literal["measured", "exact"]


class LinearisedProjection(NamedTuple):
    """:meth:`CameraRig.linearised_projection`'s prediction of ``F`` frames' ``N`` points and its first
    derivatives.

    Attributes:
        pixels: ``(..., F, N, 2)``.
        valid: ``(..., F, N)``, as :meth:`~torchspline.camera.CameraModel.project` marks them.
        d_pose: ``(..., F, N, 2, 6)``, in the query's ``[e, position]`` (``R = R_0 (I + [e]x)``, the
            world-frame position), the first six of the solvers' flattened spline outputs.
        d_extrinsic: ``(..., F, N, 2, 6)`` in ``cam_imu_tangent``, or None where it is frozen.
        query_time: ``(parameter, (..., F, N))``: the derivative of each point's query time in the
            time shift and (rolling shutter) the line delay, where they require grad.
    """

    pixels: torch.Tensor
    valid: torch.Tensor
    d_pose: torch.Tensor
    d_extrinsic: torch.Tensor | None
    query_time: list[tuple[nn.Parameter, torch.Tensor]]


class LinearisedRelativeProjection(NamedTuple):
    """:meth:`CameraRig.linearised_relative_projection`'s prediction of ``n`` observations and its first
    derivatives.

    Attributes:
        pixels: ``(n, 2)``.
        valid: ``(n,)``: in front of the observing camera.
        d_reference: ``(n, 2, 6)`` in the reference query's ``[e, position]``.
        d_observation: ``(n, 2, 6)`` in the observation query's ``[e, position]``.
        d_depth: ``(n, 2)`` in the inverse depth.
        d_extrinsic: ``(n, 2, 6)`` in ``cam_imu_tangent``, or None where it is frozen.
        query_time: ``(parameter, (n,), (n,))``: the derivatives of the reference's and the
            observation's query times in the time shift and (rolling shutter) the line delay.
    """

    pixels: torch.Tensor
    valid: torch.Tensor
    d_reference: torch.Tensor
    d_observation: torch.Tensor
    d_depth: torch.Tensor
    d_extrinsic: torch.Tensor | None
    query_time: list[tuple[nn.Parameter, torch.Tensor, torch.Tensor]]


class CameraRig(nn.Module):
    """A camera rigidly attached to the IMU whose trajectory is fitted.

    Args:
        camera: the camera's intrinsics and distortion.
        T_cam_imu: ``(..., 4, 4)``, rigid (finite, last row ``[0, 0, 0, 1]``, rotation block orthonormal
            within 1e-6, 7.6e-6 in float32, with determinant +1); held as a reference plus the left
            increment ``cam_imu_tangent``.
        timeshift_cam_imu: seconds, ``t_imu = t_cam + timeshift`` (parameter ``timeshift``).
        line_delay: seconds per image row (parameter ``line_delay``; 0 for a global shutter).
        estimate_extrinsic: whether ``cam_imu_tangent`` requires grad.
        estimate_timeshift: whether ``timeshift`` requires grad.
        estimate_line_delay: whether ``line_delay`` requires grad.

    Raises:
        ShapeError: ``T_cam_imu`` not ``(..., 4, 4)`` floating point.
        TorchsplineError: ``T_cam_imu`` not rigid, saying which requirement it misses.
    """

    def __init__(
        self,
        camera: CameraModel,
        T_cam_imu: torch.Tensor,
        *,
        timeshift_cam_imu: float = 0.0,
        line_delay: float = 0.0,
        estimate_extrinsic: bool = True,
        estimate_timeshift: bool = True,
        estimate_line_delay: bool = False,
    ) -> None:
        super().__init__()
        check_shape(T_cam_imu, "T_cam_imu", ("...", 4, 4))
        # A NaN extrinsic would make every observation invalid, a cost of exactly 0: a perfect-looking fit.
        problem = rigid_transform_problem(T_cam_imu)
        if problem is not None:
            raise TorchsplineError(f"T_cam_imu {problem}")
        self.camera = camera
        self.register_buffer("cam_imu_reference", T_cam_imu.detach().clone())
        self.cam_imu_tangent = nn.Parameter(
            torch.zeros(*T_cam_imu.shape[:-2], 6, dtype=T_cam_imu.dtype, device=T_cam_imu.device), requires_grad=estimate_extrinsic
        )
        scalar = {"dtype": torch.float64, "device": T_cam_imu.device}
        self.timeshift = nn.Parameter(torch.tensor(float(timeshift_cam_imu), **scalar), requires_grad=estimate_timeshift)
        self.line_delay = nn.Parameter(torch.tensor(float(line_delay), **scalar), requires_grad=estimate_line_delay)
        self._global_shutter = float(line_delay) == 0.0 and not estimate_line_delay

    def T_cam_imu(self) -> torch.Tensor:
        """The extrinsic, ``(..., 4, 4)``."""
        return pose_from_parts(*left_perturb_parts(self.cam_imu_tangent, self.cam_imu_reference))

    def kalibr_fields(self) -> dict[str, object]:
        """``T_cam_imu`` (nested lists), ``timeshift_cam_imu`` (s) and ``line_delay`` (s/row): the
        camera-IMU entries of a Kalibr camchain's camera, as torchspline writes them."""
        return {
            "T_cam_imu": self.T_cam_imu().detach().tolist(),
            "timeshift_cam_imu": self.timeshift.detach().item(),
            "line_delay": self.line_delay.detach().item(),
        }

    def _imu_and_camera_points(
        self, rotation_wi: torch.Tensor, position_wi: torch.Tensor, points_world: torch.Tensor, point_dims: int, *, detach: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """World points ``(..., 3)`` in the IMU frame of poses ``(R_wi, p_wi)`` that broadcast with them, and
        in the camera frame; the extrinsic's batch dims lead, followed by ``point_dims`` point dims.
        Returns ``(points_imu, points_cam, R_ci)``, with ``R_ci`` shaped to broadcast with the points."""
        cam_imu = self.T_cam_imu()
        cam_imu = (cam_imu.detach() if detach else cam_imu).to(rotation_wi.dtype)
        expand = (...,) + (None,) * point_dims
        rotation_ci, position_ci = cam_imu[expand + (slice(0, 3), slice(0, 3))], cam_imu[expand + (slice(0, 3), 3)]
        points_imu = mat_t_vec(rotation_wi, points_world - position_wi)
        return points_imu, matvec(rotation_ci, points_imu) + position_ci, rotation_ci

    def _camera_points(self, trajectory: SE3Spline | SplitSpline, t: torch.Tensor, points_world: torch.Tensor, derivative: bool):
        """World points in the camera frame at IMU times ``t`` ``(..., M)``: ``(..., M, 3)`` and, if asked,
        their time derivative."""
        out = trajectory.evaluate(t, derivatives=1 if derivative else 0)
        rotation_wi, position_wi = out.pose[..., :3, :3], out.pose[..., :3, 3]
        points_imu, points_cam, rotation_ci = self._imu_and_camera_points(rotation_wi, position_wi, points_world, 1)
        if not derivative:
            return points_cam, None
        # d/dt R^T (P - p) = -w x (R^T (P - p)) - R^T v
        rate_imu = -cross3(out.angular_velocity_body, points_imu) - mat_t_vec(rotation_wi, out.velocity_world)
        return points_cam, matvec(rotation_ci, rate_imu)

    def exposure_time(self, t_cam: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """IMU time at which image row ``rows`` of frames stamped ``t_cam`` was exposed:
        ``t_cam + timeshift + line_delay * rows`` (float64 s, broadcast shape)."""
        return t_cam + self.timeshift + self.line_delay * rows.to(torch.float64)

    @property
    def is_global_shutter(self) -> bool:
        """Built with ``line_delay=0`` and ``estimate_line_delay=False``: all rows of a frame share one
        exposure time, and residuals evaluate the trajectory once per frame. Fixed at construction (a
        later ``requires_grad_`` on ``line_delay`` does not turn a global-shutter rig into a rolling one)."""
        return self._global_shutter

    def project_frames(
        self, trajectory: SE3Spline | SplitSpline, t_cam: torch.Tensor, points_world: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Global-shutter prediction with one trajectory evaluation per frame, at ``t_cam + timeshift``.

        Args:
            trajectory: ``T_world_imu`` in IMU time.
            t_cam: frame times on the camera clock, float64 s, ``(..., F)``.
            points_world: ``(..., F, N, 3)``.

        Returns:
            ``(pixels (..., F, N, 2), valid (..., F, N))``.
        """
        frames, points = points_world.shape[-3], points_world.shape[-2]
        check_shape(points_world, "points_world", ("...", t_cam.shape[-1], points, 3))
        out = trajectory.evaluate(t_cam + self.timeshift, derivatives=0)
        rotation_wi, position_wi = out.pose[..., :3, :3].unsqueeze(-3), out.pose[..., :3, 3].unsqueeze(-2)
        points_cam = self._imu_and_camera_points(rotation_wi, position_wi, points_world, 2)[1]
        pixels, valid = self.camera.project(points_cam.flatten(-3, -2))  # the camera's batch dims lead
        return pixels.unflatten(-2, (frames, points)), valid.unflatten(-1, (frames, points))

    def linearised_projection(
        self, trajectory: SE3Spline | SplitSpline, t_cam: torch.Tensor, points_world: torch.Tensor, rows: torch.Tensor
    ) -> LinearisedProjection | None:
        r"""The prediction of :meth:`project_frames` (global shutter) or of :meth:`project` at the
        measured rows (rolling shutter) with its Jacobians in closed form, evaluating the trajectory
        once; None where the camera's intrinsics are estimated.

        With :math:`x_i = R_{wi}^\top (P - p_{wi})`, :math:`x_c = R_{ci} x_i + t_{ci}` and :math:`J_\pi` the
        projection's Jacobian at :math:`x_c`: :math:`\partial x_i / \partial e = [x_i]_\times`,
        :math:`\partial x_i / \partial p_{wi} = -R_{wi}^\top`, and a tangent step :math:`\delta` of
        ``cam_imu_tangent`` :math:`\phi` moves :math:`x_c` by :math:`[I, -[x_c]_\times]\, J_l(\phi)\, \delta`
        (a left perturbation, as for the IMU's extrinsic). The query time
        :math:`t_{cam} + \mathrm{timeshift} + \mathrm{line\_delay}\, v` moves by 1 per second of time shift
        and by :math:`v` per second of line delay; the solvers take the outputs' time derivatives from
        their record of the trajectory.

        Args:
            trajectory: ``T_world_imu`` in IMU time.
            t_cam: frame times on the camera clock, float64 s, ``(..., F)``.
            points_world: ``(..., F, N, 3)``.
            rows: the measured image rows (px), ``(..., F, N)`` (read for a rolling shutter only).

        Returns:
            A :class:`LinearisedProjection`, or None.
        """
        frames, points = points_world.shape[-3], points_world.shape[-2]
        check_shape(points_world, "points_world", ("...", t_cam.shape[-1], points, 3))
        if self.is_global_shutter:  # one query per frame, as project_frames
            out = trajectory.evaluate(t_cam + self.timeshift, derivatives=0)
            rotation_wi, position_wi = out.pose[..., :3, :3].unsqueeze(-3), out.pose[..., :3, 3].unsqueeze(-2)
        else:  # one query per point, at its measured row, as project(row_time="measured")
            check_shape(rows, "rows", ("...", frames, points))
            t_points = t_cam.unsqueeze(-1).expand(*t_cam.shape, points).flatten(-2)
            out = trajectory.evaluate(self.exposure_time(t_points, rows.flatten(-2)), derivatives=0)
            pose = out.pose.unflatten(-3, (frames, points))
            rotation_wi, position_wi = pose[..., :3, :3], pose[..., :3, 3]
        dtype = rotation_wi.dtype
        points_imu, points_cam, rotation_ci = self._imu_and_camera_points(rotation_wi, position_wi, points_world, 2, detach=True)
        found = self.camera.project_with_jacobian(points_cam.flatten(-3, -2))
        if found is None:
            return None
        shape = (frames, points)
        pixels, valid, d_pixels = found[0].unflatten(-2, shape), found[1].unflatten(-1, shape), found[2].unflatten(-3, shape)
        d_imu = d_pixels @ rotation_ci  # in the point's IMU-frame coordinates
        d_pose = torch.cat([d_imu @ hat_so3(points_imu), -(d_imu @ rotation_wi.mT)], -1)
        d_extrinsic = None
        if self.cam_imu_tangent.requires_grad:
            left = right_jacobian_se3(-self.cam_imu_tangent.detach()).to(dtype)[..., None, None, :, :]  # J_l(phi)
            d_extrinsic = d_pixels @ (left[..., :3, :] - hat_so3(points_cam) @ left[..., 3:, :])
        query_time = []
        if self.timeshift.requires_grad:
            query_time.append((self.timeshift, torch.ones_like(valid, dtype=torch.float64)))
        if self.line_delay.requires_grad and not self.is_global_shutter:
            query_time.append((self.line_delay, rows.to(torch.float64).expand(valid.shape)))
        return LinearisedProjection(pixels, valid, d_pose, d_extrinsic, query_time)

    def linearised_relative_projection(
        self,
        reference: SE3Spline | SplitSpline,
        trajectory: SE3Spline | SplitSpline,
        t_reference: torch.Tensor,
        rows_reference: torch.Tensor,
        ray: torch.Tensor,
        inverse_depth: torch.Tensor,
        t_cam: torch.Tensor,
        rows: torch.Tensor,
    ) -> LinearisedRelativeProjection | None:
        r"""The image of an inverse-depth landmark (:class:`~torchspline.residuals.InverseDepthReprojectionResidual`)
        with its Jacobians in closed form, evaluating each trajectory once; None where the camera's
        intrinsics are estimated.

        Frame ``a`` (the reference, at its measured row's time on ``reference``) holds the ray ``f`` at
        inverse depth :math:`\rho`; frame ``b`` (the observation, on ``trajectory``) sees
        :math:`h = R_{ba} f + \rho\, t_{ba}`. With the IMU poses :math:`(R_a, p_a)`, :math:`(R_b, p_b)`,
        :math:`T_{ic} = T_{ci}^{-1}`, :math:`\ell = R_{ic} f + \rho\, p_{ic}`,
        :math:`q = R_a \ell + \rho (p_a - R_b p_{ic} - p_b)` and :math:`s = R_b^\top q`, so that
        :math:`h = R_{ci} s`: :math:`\partial h/\partial e_a = -R_{ci} R_b^\top R_a [\ell]_\times`,
        :math:`\partial h/\partial p_a = \rho R_{ci} R_b^\top = -\partial h/\partial p_b`,
        :math:`\partial h/\partial e_b = R_{ci} ([s]_\times + \rho [p_{ic}]_\times)`,
        :math:`\partial h/\partial \rho = t_{ba}`; a left step :math:`\epsilon = J_l(\phi)\,\delta` of
        ``T_cam_imu`` turns :math:`T_{ba}` into :math:`\exp(\epsilon) T_{ba} \exp(-\epsilon)`, which moves
        :math:`h` by :math:`[\rho (I - R_{ba}),\; R_{ba} [f]_\times - [h]_\times]\,\epsilon`. Both query
        times move by 1 per second of time shift and by their rows per second of line delay.

        Args:
            reference: ``T_world_imu`` evaluated at the references' row times.
            trajectory: ``T_world_imu`` evaluated at the observations' row times.
            t_reference: the reference frames' times on the camera clock, ``(n,)``.
            rows_reference: the reference pixels' rows, ``(n,)``.
            ray: the reference pixels unprojected to ``z = 1``, ``(n, 3)``.
            inverse_depth: ``(n,)``.
            t_cam: the observations' frame times on the camera clock, ``(n,)``.
            rows: the observed pixels' rows, ``(n,)``.

        Returns:
            A :class:`LinearisedRelativeProjection`, or None.
        """
        out_a = reference.evaluate(self.exposure_time(t_reference, rows_reference), derivatives=0)
        out_b = trajectory.evaluate(self.exposure_time(t_cam, rows), derivatives=0)
        rotation_a, position_a = out_a.pose[..., :3, :3], out_a.pose[..., :3, 3]
        rotation_b, position_b = out_b.pose[..., :3, :3], out_b.pose[..., :3, 3]
        dtype = rotation_a.dtype
        cam_imu = self.T_cam_imu().detach().to(dtype)
        rotation_ci, translation_ci = cam_imu[..., :3, :3], cam_imu[..., :3, 3]
        position_ic = -mat_t_vec(rotation_ci, translation_ci)  # T_ic's translation
        ray, rho = ray.to(dtype), inverse_depth.to(dtype).unsqueeze(-1)
        ray_imu = mat_t_vec(rotation_ci, ray)
        lever = ray_imu + rho * position_ic
        baseline = matvec(rotation_a, position_ic) + position_a - matvec(rotation_b, position_ic) - position_b  # p_wc,a - p_wc,b
        s = mat_t_vec(rotation_b, matvec(rotation_a, ray_imu) + rho * baseline)  # q = R_a l + rho (p_a - R_b p_ic - p_b)
        h = matvec(rotation_ci, s)
        found = self.camera.project_with_jacobian(h.unsqueeze(-2))
        if found is None:
            return None
        pixels, valid, d_pixels = found[0].squeeze(-2), found[1].squeeze(-1), found[2].squeeze(-3)
        valid = valid & (rho.squeeze(-1) >= 0)  # h in front with rho < 0: the point h / rho is behind both cameras
        to_cam = rotation_ci @ rotation_b.mT  # R_ci R_b^T
        d_h_a = torch.cat([-(to_cam @ rotation_a @ hat_so3(lever)), rho.unsqueeze(-1) * to_cam], -1)
        d_h_b = torch.cat([rotation_ci @ (hat_so3(s) + rho.unsqueeze(-1) * hat_so3(position_ic)), -rho.unsqueeze(-1) * to_cam], -1)
        d_depth = (d_pixels @ matvec(to_cam, baseline).unsqueeze(-1)).squeeze(-1)
        d_extrinsic = None
        if self.cam_imu_tangent.requires_grad:
            relative = to_cam @ rotation_a @ rotation_ci.mT  # R_ba
            eye = torch.eye(3, dtype=dtype, device=h.device)
            step = torch.cat([rho.unsqueeze(-1) * (eye - relative), relative @ hat_so3(ray) - hat_so3(h)], -1)
            d_extrinsic = d_pixels @ step @ right_jacobian_se3(-self.cam_imu_tangent.detach()).to(dtype)  # J_l(phi)
        query_time = []
        if self.timeshift.requires_grad:
            ones = torch.ones_like(rho.squeeze(-1))
            query_time.append((self.timeshift, ones, ones))
        if self.line_delay.requires_grad:
            query_time.append((self.line_delay, rows_reference.to(dtype), rows.to(dtype)))
        return LinearisedRelativeProjection(pixels, valid, d_pixels @ d_h_a, d_pixels @ d_h_b, d_depth, d_extrinsic, query_time)

    def project(
        self,
        trajectory: SE3Spline | SplitSpline,
        t_cam: torch.Tensor,
        points_world: torch.Tensor,
        rows: torch.Tensor,
        *,
        row_time: RowTime = "measured",
        newton_steps: int = 3,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Predicted pixels of world points observed in frames stamped ``t_cam``.

        Args:
            trajectory: ``T_world_imu`` in IMU time.
            t_cam: each observation's frame time on the camera clock, float64 s, ``(..., M)``.
            points_world: ``(..., M, 3)``.
            rows: each observation's measured image row (px), ``(..., M)``: the exposure time of
                ``row_time="measured"`` and the starting guess of ``"exact"``.
            row_time: ``"measured"`` or ``"exact"`` (see the module docstring).
            newton_steps: Newton iterations of ``"exact"`` before its final step.

        Returns:
            The tuple ``(pixels (..., M, 2), valid (..., M), t_imu (..., M))`` with the prediction, whether
            the point is in front of the camera, and the IMU time each observation was evaluated at.
        """
        check_shape(points_world, "points_world", ("...", t_cam.shape[-1], 3))
        line_delay = self.line_delay
        t = self.exposure_time(t_cam, rows)
        if row_time == "measured":
            points_cam, _ = self._camera_points(trajectory, t, points_world, derivative=False)
            pixels, valid = self.camera.project(points_cam)
            return pixels, valid, t
        if row_time != "exact":
            raise ValueError(f"row_time must be 'measured' or 'exact', got {row_time!r}")
        start, end = trajectory.time_range

        def newton_step(t_k: torch.Tensor, with_graph: bool):
            points_cam, rate = self._camera_points(trajectory, t_k, points_world, derivative=True)
            pixels, row_rate = torch.func.jvp(lambda p: self.camera.project(p)[0][..., 1], (points_cam,), (rate.detach(),))
            g = t_k - self.exposure_time(t_cam, pixels)
            slope = 1.0 - line_delay.detach() * row_rate.detach().to(torch.float64)
            t_next = t_k.detach() - g / slope if with_graph else (t_k - g / slope).detach()
            return t_next.clamp(start, end)

        t_k = t.detach()
        with torch.no_grad():
            for _ in range(newton_steps):
                t_k = newton_step(t_k, with_graph=False)
        t_final = newton_step(t_k, with_graph=True)
        points_cam, _ = self._camera_points(trajectory, t_final, points_world, derivative=False)
        pixels, valid = self.camera.project(points_cam)
        return pixels, valid, t_final
