r"""Simulated target-free visual-inertial recordings: feature tracks of landmarks in a room, and an IMU.

A handheld camera-IMU rig (the rig and IMU of :func:`~torchspline.sim.camera_imu_scenario`:
:func:`~torchspline.sim.euroc_like_rig` and :func:`~torchspline.sim.euroc_like_imu`) walks about
the middle of a 10 x 8 x 3 m room, turning, pitching and rolling, and a tracker follows
landmarks scattered on its walls and floor. Each landmark is imaged where it lies in the image, in front
of the camera and not too far; a track follows it while it stays visible, for at most a randomly drawn
number of frames, after which a new track (a new id) starts on the same landmark. Rolling-shutter rows are
solved as a fixed point by :func:`~torchspline.sim.simulate_target_observations` (the world playing the
target), so a pixel ``(u, v)`` of the frame stamped ``t_cam`` is the landmark's image at IMU time

.. math:: t = t_{cam} + \mathrm{timeshift} + \mathrm{line\_delay} \cdot v .

The observations are a :class:`~torchspline.records.FeatureTracks` whose landmark ``l`` is track ``l``:
its reference observation is the track's first, and its other observations are the record's
observations (the reference is not repeated among them: its residual would be zero by construction).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ._validation import check_non_negative, check_positive
from .errors import TorchsplineError
from .imu import ImuModel
from .records import FeatureTracks, ImuMeasurements
from .rig import CameraRig
from .spline import SE3Spline

__all__ = ["TracksScenario", "tracks_scenario", "room_landmarks", "write_tracks_scenario"]

# The room, metres: x in [-5, 5], y in [-4, 4], z (up) in [0, 3]; the rig walks about (0, 0, 1.5).
_ROOM_HALF_SIZE = (5.0, 4.0)
_ROOM_HEIGHT = 3.0


@dataclass
class TracksScenario:
    """A simulated feature-track recording and its truth (see :func:`tracks_scenario`).

    Attributes:
        trajectory: the true ``T_world_imu`` (world = the room, z up), IMU time.
        rig: the true camera rig (intrinsics, ``T_cam_imu``, time shift, line delay).
        imu: the true IMU model (noise, biases, gravity ``(0, 0, -9.80665)``).
        landmarks_world: the landmarks, metres, ``(N, 3)``.
        t_cam_s: the frame times on the camera clock, float64 s, ``(F,)``.
        imu_data: the simulated IMU samples (IMU clock).
        observations: the tracks; landmark ``l`` of the record is track ``l`` (``L`` tracks, ``O``
            observations besides the references, ordered by frame then track).
        track_landmark: the landmark each track follows, int64 ``(L,)`` (indexes ``landmarks_world``).
        observation_frame: each observation's frame, int64 ``(O,)`` (indexes ``t_cam_s``).
        reference_frame: each track's first frame, int64 ``(L,)``.
        true_pixels: the noise-free pixels of the observations, ``(O, 2)``.
        true_reference_pixels: the noise-free pixels of the references, ``(L, 2)``.
        outlier: observations whose pixel was replaced by a random one, bool ``(O,)``.
        pixel_noise_px: the sigma of the pixel noise.
    """

    trajectory: SE3Spline
    rig: CameraRig
    imu: ImuModel
    landmarks_world: torch.Tensor
    t_cam_s: torch.Tensor
    imu_data: ImuMeasurements
    observations: FeatureTracks
    track_landmark: torch.Tensor
    observation_frame: torch.Tensor
    reference_frame: torch.Tensor
    true_pixels: torch.Tensor
    true_reference_pixels: torch.Tensor
    outlier: torch.Tensor
    pixel_noise_px: float

    def true_inverse_depth(self) -> torch.Tensor:
        """Each track's inverse depth (1/m) along its reference ray: ``1 / z`` of its landmark in the
        camera frame at the reference observation's exposure time (its true row), ``(L,)``."""
        from .lie import inverse_se3

        t = self.rig.exposure_time(self.t_cam_s[self.reference_frame], self.true_reference_pixels[:, 1])
        world_cam = self.trajectory.evaluate(t, derivatives=0).pose @ inverse_se3(self.rig.T_cam_imu().detach())
        cam_world = inverse_se3(world_cam)
        points = self.landmarks_world[self.track_landmark]
        depth = (cam_world[:, 2, :3] * points).sum(-1) + cam_world[:, 2, 3]
        return 1.0 / depth


# The files write_tracks_scenario writes into its folder, in the order it returns them.
TRACKS_SCENARIO_FILES = (
    "imu0.csv",
    "tracks.csv",
    "camchain.yaml",
    "imu.yaml",
    "truth_trajectory.txt",
    "truth.yaml",
    "truth_landmarks.csv",
    "truth_outliers.csv",
    "truth_dense_trajectory.txt",
)


def room_landmarks(count: int, *, generator: torch.Generator | None = None, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """Points scattered uniformly over the four walls and the floor of the room, ``(count, 3)`` metres.

    The room spans x in [-5, 5], y in [-4, 4] and z in [0, 3]; each surface gets points in proportion to
    its area.

    Example:
        >>> points = room_landmarks(200, generator=torch.Generator().manual_seed(0))
        >>> points.shape, bool((points[:, 2] >= 0).all() and (points[:, 2] <= 3).all())
        (torch.Size([200, 3]), True)
    """
    half_x, half_y = _ROOM_HALF_SIZE
    height = _ROOM_HEIGHT
    # Surfaces: walls x = -hx, x = +hx, y = -hy, y = +hy, then the floor.
    areas = torch.tensor([2 * half_y * height] * 2 + [2 * half_x * height] * 2 + [4 * half_x * half_y], dtype=dtype)
    surface = torch.multinomial(areas / areas.sum(), count, replacement=True, generator=generator)
    a, b = torch.rand(2, count, generator=generator, dtype=dtype)
    x = torch.where(surface == 0, -half_x, torch.where(surface == 1, half_x, (2 * a - 1) * half_x))
    free_y = torch.where(surface < 2, 2 * a - 1, 2 * b - 1) * half_y
    y = torch.where(surface == 2, -half_y, torch.where(surface == 3, half_y, free_y))
    z = torch.where(surface == 4, torch.zeros_like(b), b * height)
    return torch.stack([x, y, z], -1)


def _handheld_trajectory(duration_s: float, T_cam_imu: torch.Tensor, generator: torch.Generator) -> SE3Spline:
    """``T_world_imu`` of a camera walking about the room's middle at eye height, looking horizontally
    while it turns (about 0.35 rad/s plus a sway), pitches and rolls, on control poses 0.1 s apart that
    cover ``[-0.4, duration_s + 0.4]`` s."""
    from .lie import exp_so3
    from .sim import sway_waves

    f64 = torch.float64
    dt = 0.1
    k = int(duration_s / dt) + 8
    wave = sway_waves(k, dt, generator)
    position = torch.tensor([0.0, 0.0, 1.5], dtype=f64) + wave[:, :3] * torch.tensor([0.8, 0.6, 0.15], dtype=f64)
    turn = torch.zeros(k, 3, dtype=f64)
    turn[:, 2] = 0.35 * dt * torch.arange(k, dtype=f64) + 0.6 * wave[:, 5]
    tilt = torch.zeros(k, 3, dtype=f64)
    tilt[:, :2] = 0.25 * wave[:, 3:5]
    # The camera looks along world x, its x axis along -y and its y axis (image rows) along -z.
    level = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=f64)
    world_cam = torch.eye(4, dtype=f64).repeat(k, 1, 1)
    world_cam[:, :3, :3] = exp_so3(turn) @ exp_so3(tilt) @ level
    world_cam[:, :3, 3] = position
    return SE3Spline.from_poses(world_cam @ T_cam_imu, dt=dt, t0=-4 * dt)


def _split_runs(frames: np.ndarray, lengths: list[int]) -> list[np.ndarray]:
    """Consecutive runs of ``frames`` (sorted frame indices) cut into tracks of at most ``lengths[i]``
    frames each (drawn in order); pieces of one frame are dropped."""
    tracks = []
    runs = np.split(frames, np.flatnonzero(np.diff(frames) != 1) + 1) if frames.size else []
    draw = iter(lengths)
    for run in runs:
        start = 0
        while start < len(run):
            piece = run[start : start + next(draw)]
            start += len(piece)
            if len(piece) >= 2:
                tracks.append(piece)
    return tracks


@torch.no_grad()
def tracks_scenario(
    *,
    duration_s: float = 20.0,
    rolling_shutter: bool = True,
    pixel_noise_px: float = 0.5,
    outlier_fraction: float = 0.0,
    landmarks: int = 500,
    frame_rate_hz: float = 20.0,
    max_track_frames: int = 30,
    max_depth_m: float = 10.0,
    imu_noise: bool = True,
    seed: int = 0,
) -> TracksScenario:
    """A target-free visual-inertial recording: a handheld rig in a room, feature tracks and a 200 Hz IMU.

    The rig (camera with EuRoC cam0's intrinsics, ``T_cam_imu``, 7 ms clock offset, 30 µs/row rolling
    shutter or a global one) and the IMU's noise densities and constant biases are those of
    :func:`~torchspline.sim.camera_imu_scenario`; gravity is ``(0, 0, -9.80665)`` in the room's frame.
    Frames are ``frame_rate_hz`` apart in ``(0, duration_s)``; landmarks lie 1.4-8 m from the camera.
    Tracks are cut to at most ``max_track_frames`` consecutive frames (each track's limit drawn uniformly
    in ``[max(2, max_track_frames // 3), max_track_frames]``); pieces of a single frame are dropped, so
    every track has at least two observations.

    Args:
        duration_s: length of the recording, s.
        rolling_shutter: line delay 30 µs/row, else 0.
        pixel_noise_px: sigma of the Gaussian pixel noise (references included), px.
        outlier_fraction: fraction of the non-reference observations whose pixel is replaced by one drawn
            uniformly over the image, in ``[0, 1)``.
        landmarks: number of landmarks on the room's walls and floor.
        frame_rate_hz: camera frame rate.
        max_track_frames: the longest a track may be, frames (>= 2).
        max_depth_m: landmarks further than this (along the optical axis) are not observed.
        imu_noise: add white IMU noise.
        seed: random seed of the motion, the landmarks, the track lengths and the noise.

    Returns:
        A :class:`TracksScenario`.

    Raises:
        ValueError: a duration under :data:`~torchspline.sim.MIN_DURATION_S` (or not finite), a
            frame rate or ``max_depth_m`` not a positive number, a noise negative or not finite, an
            outlier fraction outside ``[0, 1)``, fewer than one landmark or ``max_track_frames`` below 2.

    Example:
        >>> scenario = tracks_scenario(duration_s=1.0, landmarks=100, seed=1)
        >>> tracks = scenario.observations
        >>> tracks.pixels.shape[-1], bool(torch.bincount(tracks.landmark).min() >= 1)
        (2, True)
    """
    from .imu import STANDARD_GRAVITY
    from .sim import check_duration, euroc_like_imu, euroc_like_rig, simulate_imu, simulate_target_observations

    duration_s = check_duration(duration_s)
    frame_rate_hz = check_positive(frame_rate_hz, "frame_rate_hz", " of hertz", TorchsplineError)
    pixel_noise_px = check_non_negative(pixel_noise_px, "pixel_noise_px", " of pixels", TorchsplineError)
    max_depth_m = check_positive(max_depth_m, "max_depth_m", " of metres", TorchsplineError)
    if not 0 <= outlier_fraction < 1:
        raise TorchsplineError(f"outlier_fraction must be in [0, 1), got {outlier_fraction}")
    if landmarks < 1 or max_track_frames < 2:
        raise TorchsplineError(f"landmarks must be >= 1 and max_track_frames >= 2, got {landmarks} and {max_track_frames}")
    f64 = torch.float64
    gen = torch.Generator().manual_seed(seed)
    rig = euroc_like_rig(rolling_shutter)
    imu = euroc_like_imu(torch.tensor([0.0, 0.0, -STANDARD_GRAVITY], dtype=f64))
    T_cam_imu = rig.T_cam_imu().detach()
    trajectory = _handheld_trajectory(duration_s, T_cam_imu, gen)
    points = room_landmarks(landmarks, generator=gen)
    imu_data = simulate_imu(
        trajectory, imu, torch.arange(0.0, duration_s, 1 / imu.noise.update_rate, dtype=f64), noise=imu_noise, generator=gen
    )

    period = 1.0 / frame_rate_hz
    t_cam = torch.arange(period, duration_s - period / 2, period, dtype=f64)
    # Rows converge by a factor line_delay * (row rate) ~ 1e-2 per iteration; a global shutter needs one.
    images = simulate_target_observations(trajectory, rig, points, t_cam, iterations=8 if rolling_shutter else 1)
    t_row = rig.exposure_time(t_cam.unsqueeze(-1), images.pixels[..., 1]).clamp(*trajectory.time_range)
    world_imu = trajectory.evaluate(t_row.flatten(), derivatives=0).pose.unflatten(0, t_row.shape)
    cam_world = T_cam_imu @ torch.linalg.inv(world_imu)  # (F, N, 4, 4)
    depth = (cam_world[..., 2, :3] * points).sum(-1) + cam_world[..., 2, 3]
    visible = images.mask & (depth <= max_depth_m)

    # Tracks: per landmark, runs of consecutive visible frames cut to random lengths.
    visible_np = visible.numpy()
    pieces: list[tuple[int, int, np.ndarray]] = []
    for n in range(landmarks):
        frames = np.flatnonzero(visible_np[:, n])
        lengths = torch.randint(max(2, max_track_frames // 3), max_track_frames + 1, (max(1, len(frames)),), generator=gen).tolist()
        pieces.extend((int(piece[0]), n, piece) for piece in _split_runs(frames, lengths))
    pieces.sort(key=lambda piece: (piece[0], piece[1]))
    count = len(pieces)
    track_landmark = torch.tensor([n for _, n, _ in pieces], dtype=torch.int64)
    reference_frame = torch.tensor([piece[0] for _, _, piece in pieces], dtype=torch.int64)
    lengths_np = np.array([len(piece) - 1 for _, _, piece in pieces], dtype=np.int64)
    obs_track = torch.from_numpy(np.repeat(np.arange(count), lengths_np))
    obs_frame = torch.from_numpy(np.concatenate([piece[1:] for _, _, piece in pieces]) if count else np.zeros(0, dtype=np.int64))
    order = torch.from_numpy(np.lexsort((obs_track.numpy(), obs_frame.numpy())))
    obs_track, obs_frame = obs_track[order], obs_frame[order]

    true_reference = images.pixels[reference_frame, track_landmark]
    true_pixels = images.pixels[obs_frame, track_landmark[obs_track]]
    reference_pixels = true_reference + pixel_noise_px * torch.randn(true_reference.shape, generator=gen, dtype=f64)
    pixels = true_pixels + pixel_noise_px * torch.randn(true_pixels.shape, generator=gen, dtype=f64)
    outlier = torch.zeros(len(obs_track), dtype=torch.bool)
    outliers = round(outlier_fraction * len(obs_track))
    if outliers:
        chosen = torch.randperm(len(obs_track), generator=gen)[:outliers]
        outlier[chosen] = True
        width, height = rig.camera.resolution
        pixels[chosen] = torch.rand(outliers, 2, generator=gen, dtype=f64) * torch.tensor([width, height], dtype=f64)
    observations = FeatureTracks(
        t_cam_s=t_cam[obs_frame],
        pixels=pixels,
        landmark=obs_track,
        reference_t_cam_s=t_cam[reference_frame],
        reference_pixels=reference_pixels,
    )
    return TracksScenario(
        trajectory,
        rig,
        imu,
        points,
        t_cam,
        imu_data,
        observations,
        track_landmark,
        obs_frame,
        reference_frame,
        true_pixels,
        true_reference,
        outlier,
        float(pixel_noise_px),
    )


def write_tracks_scenario(scenario: TracksScenario, folder, *, start_ns: int = 1_600_000_000_000_000_000) -> list:
    """Write a feature-track scenario in the ``torchspline fuse`` input formats, plus its truth.

    Files: ``imu0.csv`` (EuRoC layout), ``tracks.csv`` (``#timestamp [ns],track_id,u,v``, rows by time then
    track id; track ``l`` of the scenario has id ``l``), ``camchain.yaml`` (Kalibr layout with the true
    ``T_cam_imu``, ``timeshift_cam_imu`` and ``line_delay``: the fusion's known calibration), ``imu.yaml``
    (Kalibr noise keys), and the truth: ``truth_trajectory.txt`` (TUM, ``T_world_imu`` at the IMU time of
    each frame's row 0, ``t_cam + timeshift``, stamped on the IMU clock), ``truth.yaml`` (calibration,
    biases, gravity, pixel noise), ``truth_landmarks.csv`` (``#track_id,landmark_id,x,y,z``: the world
    point, metres, each track follows), ``truth_outliers.csv`` (``#timestamp [ns],track_id``: the wrong
    matches, one row each) and ``truth_dense_trajectory.txt`` (TUM, the noise-free ``T_world_imu`` at
    :data:`~torchspline.sim.DENSE_TRUTH_RATE_HZ` on the IMU clock). Times are ``start_ns`` plus the
    scenario's seconds.

    Args:
        scenario: what :func:`tracks_scenario` made.
        folder: output folder (created if missing).
        start_ns: the nanosecond timestamp of time zero.

    Returns:
        The paths written, in the order above.
    """
    from pathlib import Path

    from .io import write_text_atomic, write_tum, write_yaml_atomic
    from .sim import _imu_csv_lines, _noise_mapping, write_dense_truth

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    obs = scenario.observations
    count = obs.reference_t_cam_s.shape[-1]
    t_s = torch.cat([obs.reference_t_cam_s, obs.t_cam_s])
    track = torch.cat([torch.arange(count), obs.landmark])
    pixels = torch.cat([obs.reference_pixels, obs.pixels])
    t_ns = (t_s * 1e9).round().to(torch.int64)
    order = np.lexsort((track.numpy(), t_ns.numpy()))
    rows = ["#timestamp [ns],track_id,u,v"]
    for t, n, (u, v) in zip((t_ns[order] + start_ns).tolist(), track[order].tolist(), pixels[order].tolist()):
        rows.append(f"{t},{n},{u:.6f},{v:.6f}")
    rig = scenario.rig
    camera = {**rig.camera.to_kalibr(), **rig.kalibr_fields()}
    truth = {
        "cam0": camera,
        "imu0": scenario.imu.bias_and_gravity_fields(),
        "tracks": {
            "pixel_noise_px": scenario.pixel_noise_px,
            "outliers": int(scenario.outlier.sum()),
            "tracks": count,
            "landmarks": int(scenario.landmarks_world.shape[0]),
        },
    }
    landmarks = ["#track_id,landmark_id,x [m],y [m],z [m]"]
    for n, landmark in enumerate(scenario.track_landmark.tolist()):
        x, y, z = scenario.landmarks_world[landmark].tolist()
        landmarks.append(f"{n},{landmark},{x:.9f},{y:.9f},{z:.9f}")
    t_imu = scenario.t_cam_s + rig.timeshift.detach()
    wrong = ["#timestamp [ns],track_id"]
    outlier_t_ns = (obs.t_cam_s[scenario.outlier] * 1e9).round().to(torch.int64) + start_ns
    wrong += [f"{t},{n}" for t, n in zip(outlier_t_ns.tolist(), obs.landmark[scenario.outlier].tolist())]
    paths = [folder / name for name in TRACKS_SCENARIO_FILES]
    write_text_atomic(paths[0], "\n".join(_imu_csv_lines(scenario.imu_data, start_ns)) + "\n")
    write_text_atomic(paths[1], "\n".join(rows) + "\n")
    write_yaml_atomic(paths[2], {"cam0": camera})
    write_yaml_atomic(paths[3], _noise_mapping(scenario.imu.noise))
    with torch.no_grad():
        write_tum(paths[4], t_imu, scenario.trajectory.evaluate(t_imu, derivatives=0).pose, start_ns=start_ns)
    write_yaml_atomic(paths[5], truth)
    write_text_atomic(paths[6], "\n".join(landmarks) + "\n")
    write_text_atomic(paths[7], "\n".join(wrong) + "\n")
    duration = float(scenario.imu_data.t_s[-1]) + 1.0 / scenario.imu.noise.update_rate
    write_dense_truth(paths[8], scenario.trajectory, duration, float(scenario.imu.timeshift.detach()), start_ns)
    return paths
