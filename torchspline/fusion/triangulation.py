"""Landmarks from feature tracks given a trajectory and the rig, by the midpoint method (:func:`triangulate_tracks`)."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from ..errors import ShapeError
from ..lie import inverse_se3
from ..records import FeatureTracks
from ..rig import CameraRig
from ..spline import SE3Spline, SplitSpline

__all__ = ["Triangulation", "triangulate_tracks"]


class Triangulation(NamedTuple):
    """What :func:`triangulate_tracks` returns, one entry per track (landmark of the record).

    Attributes:
        points_world: the landmarks, metres, ``(..., L, 3)``.
        inverse_depth: ``1 / z`` of each landmark in its reference camera frame, 1/m, ``(..., L)``; the
            fallback where not ``valid``.
        parallax_rad: the largest angle between the reference ray and another ray of the track, ``(..., L)``.
        valid: enough parallax and in front of every camera that saw it, bool ``(..., L)``.
    """

    points_world: torch.Tensor
    inverse_depth: torch.Tensor
    parallax_rad: torch.Tensor
    valid: torch.Tensor


def _world_cameras(trajectory: SE3Spline | SplitSpline, rig: CameraRig, t_cam: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    t = rig.exposure_time(t_cam, rows).clamp(*trajectory.time_range)
    world_imu = trajectory.evaluate(t, derivatives=0).pose
    return world_imu @ inverse_se3(rig.T_cam_imu().to(world_imu.dtype))


@torch.no_grad()
def triangulate_tracks(
    trajectory: SE3Spline | SplitSpline,
    rig: CameraRig,
    tracks: FeatureTracks,
    *,
    min_parallax_rad: float = math.radians(1.0),
    min_depth_m: float = 0.1,
    fallback_inverse_depth: float = 0.0,
) -> Triangulation:
    r"""Landmarks of feature tracks by the midpoint method, given a trajectory and the rig.

    Each observation (the reference included) at pixel :math:`p` of the frame at :math:`t_{cam}` is the
    ray from the camera centre :math:`c` along :math:`d = R_{wc}\,\pi^{-1}(p) / |\pi^{-1}(p)|`, the
    camera taken at the row's exposure time (the measured row, as the residual does). The landmark
    minimises the summed squared distances to its rays:

    .. math:: \Big(\sum_o I - d_o d_o^\top\Big) X = \sum_o (I - d_o d_o^\top)\, c_o .

    Observations whose ``mask`` is False are left out (``mask = t_cam_s <= t`` triangulates from the
    first frames only). A track is ``valid`` when its parallax reaches ``min_parallax_rad`` and its
    point is at least ``min_depth_m`` in front of every camera that saw it.

    Args:
        trajectory: ``T_world_imu`` in IMU time (a guess).
        rig: the camera rig (intrinsics, extrinsic, time shift, line delay).
        tracks: unbatched tracks, ``O`` observations of ``L`` landmarks.
        min_parallax_rad: the smallest parallax of a valid track.
        min_depth_m: the smallest depth of a valid track in each camera.
        fallback_inverse_depth: the inverse depth given where not valid (0: at infinity, which the
            residual's homogeneous form keeps finite).

    Returns:
        A :class:`Triangulation`, ``(L, ...)``.

    Raises:
        ShapeError: batched tracks.

    Example:
        >>> from torchspline.sim_tracks import tracks_scenario
        >>> scenario = tracks_scenario(duration_s=1.0, landmarks=100, pixel_noise_px=0.0)
        >>> found = triangulate_tracks(scenario.trajectory, scenario.rig, scenario.observations)
        >>> truth = scenario.landmarks_world[scenario.track_landmark]
        >>> bool(found.valid.any()), bool((found.points_world - truth)[found.valid].abs().max() < 1e-6)
        (True, True)
    """
    if tracks.t_cam_s.ndim != 1:
        raise ShapeError(f"tracks.t_cam_s must have shape (O,) (unbatched tracks), got {tuple(tracks.t_cam_s.shape)}")
    count = tracks.reference_t_cam_s.shape[-1]
    camera = rig.camera
    used = torch.ones_like(tracks.landmark, dtype=torch.bool) if tracks.mask is None else tracks.mask
    landmark = tracks.landmark[used]
    ref_world_cam = _world_cameras(trajectory, rig, tracks.reference_t_cam_s, tracks.reference_pixels[:, 1])  # (L, 4, 4)
    obs_world_cam = _world_cameras(trajectory, rig, tracks.t_cam_s[used], tracks.pixels[used][:, 1])  # (O', 4, 4)

    def rays(world_cam: torch.Tensor, pixels: torch.Tensor) -> torch.Tensor:
        ray_cam = camera.unproject(pixels).to(world_cam.dtype)
        return torch.nn.functional.normalize((world_cam[:, :3, :3] @ ray_cam.unsqueeze(-1)).squeeze(-1), dim=-1)

    ref_ray, obs_ray = rays(ref_world_cam, tracks.reference_pixels), rays(obs_world_cam, tracks.pixels[used])
    directions = torch.cat([ref_ray, obs_ray])
    centres = torch.cat([ref_world_cam[:, :3, 3], obs_world_cam[:, :3, 3]])
    index = torch.cat([torch.arange(count, device=landmark.device), landmark])
    eye = torch.eye(3, dtype=directions.dtype, device=directions.device)
    projector = eye - directions.unsqueeze(-1) * directions.unsqueeze(-2)  # (R, 3, 3)
    system = torch.zeros(count, 3, 3, dtype=directions.dtype, device=directions.device).index_add_(0, index, projector)
    right = torch.zeros(count, 3, dtype=directions.dtype, device=directions.device).index_add_(
        0, index, (projector @ centres.unsqueeze(-1)).squeeze(-1)
    )

    cosine = (obs_ray * ref_ray[landmark]).sum(-1).clamp(-1.0, 1.0)
    parallax = torch.zeros(count, dtype=directions.dtype, device=directions.device).scatter_reduce(
        0, landmark, torch.arccos(cosine), "amax", include_self=True
    )
    enough = parallax >= min_parallax_rad
    # Tracks without parallax have a singular system: solve a regularised one there and mark them invalid.
    points = torch.linalg.solve(torch.where(enough[:, None, None], system, system + eye), right)

    def depth_in(world_cam: torch.Tensor, which: torch.Tensor) -> torch.Tensor:
        cam_world = inverse_se3(world_cam)
        return (cam_world[:, 2, :3] * points[which]).sum(-1) + cam_world[:, 2, 3]

    ref_depth = depth_in(ref_world_cam, torch.arange(count, device=landmark.device))
    nearest = ref_depth.clone().scatter_reduce(0, landmark, depth_in(obs_world_cam, landmark), "amin", include_self=True)
    valid = enough & (nearest >= min_depth_m)
    inverse_depth = torch.where(valid, 1.0 / torch.where(valid, ref_depth, torch.ones_like(ref_depth)), fallback_inverse_depth)
    return Triangulation(points, inverse_depth, parallax, valid)
