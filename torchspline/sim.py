"""Simulated measurements from a known trajectory and sensor models.

Rolling-shutter images are simulated by solving each observation's exposure row as a fixed point,
``t = t_cam + timeshift + line_delay * v(t)``, with plain fixed-point iteration to convergence — a
different route from the Newton solver of :mod:`torchspline.rig`, so tests compare two methods.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ._validation import check_count, check_non_negative, check_positive
from .errors import TorchsplineError
from .imu import ImuModel
from .records import ImuMeasurements, TargetObservations
from .rig import CameraRig
from .spline import SE3Spline, SplitSpline

__all__ = [
    "grid_target",
    "simulate_imu",
    "simulate_target_observations",
    "Scenario",
    "camera_imu_scenario",
    "MocapScenario",
    "mocap_scenario",
    "write_scenario",
    "write_mocap_scenario",
]


# The shortest recording the scenarios make: below it a 20 Hz camera has too few frames for anything.
MIN_DURATION_S = 0.5

# The dense noise-free truth trajectory the writers add: its sample rate, Hz (fine enough for finite
# differences of the poses to give velocities and accelerations).
DENSE_TRUTH_RATE_HZ = 1000.0


# The files each writer writes into its folder.
SCENARIO_FILES = ("imu0.csv", "cam0_corners.csv", "camchain.yaml", "imu.yaml", "truth.yaml", "truth_dense_trajectory.txt")
MOCAP_SCENARIO_FILES = ("imu0.csv", "poses.txt", "poses.csv", "imu.yaml", "truth.yaml", "truth_dense_trajectory.txt")  # one of the poses


def check_duration(duration_s: object) -> float:
    """``duration_s`` as a float, or a :class:`~torchspline.errors.TorchsplineError` unless it is a finite
    number of at least :data:`MIN_DURATION_S` seconds."""
    duration = check_positive(duration_s, "duration_s", " of seconds", TorchsplineError)
    if duration < MIN_DURATION_S:
        raise TorchsplineError(
            f"duration_s must be at least {MIN_DURATION_S} s (a recording with frames and IMU samples), got {duration_s!r}"
        )
    return duration


def write_dense_truth(path, trajectory: SE3Spline | SplitSpline, duration_s: float, shift_s: float, start_ns: int):
    """Write ``trajectory``'s noise-free poses as TUM at :data:`DENSE_TRUTH_RATE_HZ` on a file clock that
    reads spline time plus ``shift_s``: the stamps ``start_ns`` + ``t`` for ``t`` in ``[0, duration_s)`` where
    the spline exists."""
    from .io import write_tum

    start, end = trajectory.time_range
    t = torch.arange(0.0, duration_s, 1.0 / DENSE_TRUTH_RATE_HZ, dtype=torch.float64)
    t = t[(t - shift_s >= start) & (t - shift_s <= end)]
    with torch.no_grad():
        write_tum(path, t, trajectory.evaluate(t - shift_s, derivatives=0).pose, start_ns=start_ns)


def grid_target(rows: int = 6, cols: int = 6, spacing_m: float = 0.1, *, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """Corner points of a planar calibration grid in its own frame (z = 0), ``(rows * cols, 3)`` metres.

    Example:
        >>> grid_target(2, 3, 0.5).tolist()[:2]
        [[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]]
    """
    y, x = torch.meshgrid(torch.arange(rows, dtype=dtype), torch.arange(cols, dtype=dtype), indexing="ij")
    return torch.stack([x.flatten() * spacing_m, y.flatten() * spacing_m, torch.zeros(rows * cols, dtype=dtype)], -1)


@torch.no_grad()
def simulate_imu(
    trajectory: SE3Spline | SplitSpline,
    imu: ImuModel,
    t_imu: torch.Tensor,
    *,
    noise: bool = False,
    generator: torch.Generator | None = None,
) -> ImuMeasurements:
    """IMU samples the model predicts, with white noise of the model's discrete sigmas if ``noise``.

    Args:
        trajectory: ``T_world_body``.
        imu: the IMU model (biases, gravity, extrinsic, clock).
        t_imu: IMU timestamps, float64 s, ``(M,)``.
        noise: add Gaussian white noise (rad/s and m/s² sigmas of ``imu.noise``).
        generator: for the noise; drawn from with or without ``noise``, so that a noise-free twin of a
            simulation makes every later draw as the noisy one does (the same recording, less its noise).

    Returns:
        The raw readings as :class:`~torchspline.records.ImuMeasurements` (intrinsics, if set, undone).
    """
    pred = imu.predict(trajectory, t_imu)
    gyro = pred.angular_velocity_imu + imu.gyroscope_bias(t_imu)
    accel = pred.specific_force_imu + imu.accelerometer_bias(t_imu)
    if imu.intrinsics is not None:
        gyro = torch.linalg.solve(imu.intrinsics.gyroscope_matrix().unsqueeze(-3), gyro.unsqueeze(-1)).squeeze(-1)
        accel = torch.linalg.solve(imu.intrinsics.accelerometer_matrix().unsqueeze(-3), accel.unsqueeze(-1)).squeeze(-1)
    if noise or generator is not None:
        scale = 1.0 if noise else 0.0
        gyro = gyro + scale * imu.noise.gyroscope_sigma * torch.randn(gyro.shape, generator=generator, dtype=gyro.dtype)
        accel = accel + scale * imu.noise.accelerometer_sigma * torch.randn(accel.shape, generator=generator, dtype=accel.dtype)
    return ImuMeasurements(t_imu, gyro, accel)


@torch.no_grad()
def simulate_target_observations(
    trajectory: SE3Spline | SplitSpline,
    rig: CameraRig,
    points_target: torch.Tensor,
    t_cam: torch.Tensor,
    *,
    pixel_noise: float = 0.0,
    iterations: int = 30,
    generator: torch.Generator | None = None,
) -> TargetObservations:
    """Images of target points (world frame = target frame) by a rolling-shutter camera.

    Args:
        trajectory: ``T_world_imu`` in IMU time.
        rig: camera, extrinsic, time shift and line delay.
        points_target: ``(N, 3)`` metres.
        t_cam: frame timestamps on the camera clock, float64 s, ``(F,)``.
        pixel_noise: sigma (px) of Gaussian noise added to the pixels (after the row times are solved), >= 0.
        iterations: fixed-point iterations for the exposure rows, >= 1.
        generator: for the noise; drawn from at any ``pixel_noise`` (as :func:`simulate_imu`).

    Returns:
        :class:`~torchspline.records.TargetObservations` with ``mask`` marking points in front of the
        camera, inside the image, and at times the trajectory covers.

    Raises:
        TorchsplineError: ``pixel_noise`` negative or not finite, or ``iterations`` not an int >= 1.
    """
    pixel_noise = check_non_negative(pixel_noise, "pixel_noise", " of pixels", TorchsplineError)
    iterations = check_count(iterations, "iterations", 1, TorchsplineError)
    frames, points = t_cam.shape[-1], points_target.shape[-2]
    flat_t = t_cam.unsqueeze(-1).expand(frames, points).flatten()
    world = points_target.expand(frames, points, 3).flatten(0, 1)
    start, end = trajectory.time_range
    width, height = rig.camera.resolution
    rows = torch.full_like(flat_t, height / 2.0)
    for _ in range(iterations):
        t = rig.exposure_time(flat_t, rows).clamp(start, end)
        pixels, valid = _project_at(trajectory, rig, t, world)
        rows = torch.where(valid, pixels[..., 1].to(torch.float64), rows).clamp(0.0, float(height))
    t = rig.exposure_time(flat_t, rows)
    inside_time = (t >= start) & (t <= end)
    pixels, valid = _project_at(trajectory, rig, t.clamp(start, end), world)
    inside = (pixels[..., 0] >= 0) & (pixels[..., 0] <= width) & (pixels[..., 1] >= 0) & (pixels[..., 1] <= height)
    mask = valid & inside & inside_time
    if pixel_noise > 0 or generator is not None:
        pixels = pixels + pixel_noise * torch.randn(pixels.shape, generator=generator, dtype=pixels.dtype)
    return TargetObservations(
        t_cam.clone(),
        pixels.unflatten(0, (frames, points)),
        world.unflatten(0, (frames, points)).clone(),
        mask.unflatten(0, (frames, points)),
    )


def _project_at(trajectory, rig: CameraRig, t: torch.Tensor, world: torch.Tensor):
    world_imu = trajectory.evaluate(t, derivatives=0).pose
    cam_world = rig.T_cam_imu().to(world_imu.dtype) @ torch.linalg.inv(world_imu)
    points_cam = (cam_world[..., :3, :3] @ world.unsqueeze(-1)).squeeze(-1) + cam_world[..., :3, 3]
    return rig.camera.project(points_cam)


@dataclass
class Scenario:
    """A simulated camera-IMU recording and its truth (see :func:`camera_imu_scenario`).

    Attributes:
        trajectory: the true ``T_world_imu`` (world = target frame), IMU time.
        rig: the true camera rig (intrinsics, ``T_cam_imu``, time shift, line delay).
        imu: the true IMU model (noise, biases, gravity).
        target: the target's corner points, ``(N, 3)``.
        imu_data: the simulated IMU samples (IMU clock).
        observations: the simulated corner detections (camera clock).
    """

    trajectory: SE3Spline
    rig: CameraRig
    imu: ImuModel
    target: torch.Tensor
    imu_data: ImuMeasurements
    observations: TargetObservations


def sway_waves(knots: int, dt: float, generator: torch.Generator) -> torch.Tensor:
    """Six sines of random frequency (0.8-2 rad/s) and phase at ``knots`` knots ``dt`` apart, ``(knots, 6)``:
    the motion of every simulated trajectory (positions from the first three, rotations from the rest)."""
    f64 = torch.float64
    t = torch.arange(knots, dtype=f64) * dt
    freq = 0.4 + 0.6 * torch.rand(6, generator=generator, dtype=f64)
    phase = 2 * torch.pi * torch.rand(6, generator=generator, dtype=f64)
    return torch.sin(freq * t.unsqueeze(-1) * 2.0 + phase)


def euroc_like_rig(rolling_shutter: bool) -> CameraRig:
    """The simulated camera: EuRoC cam0's radtan intrinsics (752 x 480), ``T_cam_imu`` turned ~90° about
    z with a 7 cm lever arm, a 7 ms clock offset and a 30 µs/row rolling shutter (or a global one)."""
    from .camera import CameraModel
    from .lie import exp_se3

    f64 = torch.float64
    camera = CameraModel(
        torch.tensor([458.654, 457.296, 367.215, 248.375], dtype=f64),
        "radtan",
        torch.tensor([-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05], dtype=f64),
        (752, 480),
    )
    T_cam_imu = exp_se3(torch.tensor([0.065, -0.02, 0.01, 0.02, -0.01, 1.57], dtype=f64))
    return CameraRig(camera, T_cam_imu, timeshift_cam_imu=0.007, line_delay=3e-5 if rolling_shutter else 0.0)


def euroc_like_imu(gravity_world: torch.Tensor) -> ImuModel:
    """The simulated IMU: EuRoC's noise densities at 200 Hz and constant biases, gravity ``(3,)`` as given."""
    from .imu import ConstantBias, Gravity, ImuNoise

    f64 = torch.float64
    return ImuModel(
        ImuNoise(2.0e-3, 3.0e-3, 1.7e-4, 2.0e-5, 200.0),
        gravity=Gravity(gravity_world),
        gyroscope_bias=ConstantBias(torch.tensor([0.004, -0.006, 0.003], dtype=f64)),
        accelerometer_bias=ConstantBias(torch.tensor([-0.05, 0.08, 0.1], dtype=f64)),
    )


def camera_imu_scenario(
    *, duration_s: float = 20.0, rolling_shutter: bool = True, pixel_noise: float = 0.3, imu_noise: bool = True, seed: int = 0
) -> Scenario:
    """A camera-IMU calibration recording: an IMU-camera rig swaying and turning about all three axes
    0.6-1.4 m in front of a 6x7 grid of 0.06 m squares, a 20 Hz camera with EuRoC cam0's intrinsics
    (global or rolling shutter, 30 µs/row), a 200 Hz IMU with EuRoC's noise densities, constant
    biases, a tilted gravity and a 7 ms clock offset.

    Args:
        duration_s: length of the recording.
        rolling_shutter: line delay 30 µs/row, else 0.
        pixel_noise: corner noise, px.
        imu_noise: add white IMU noise.
        seed: random seed of the motion and the noise.

    Returns:
        A :class:`Scenario`.

    Raises:
        TorchsplineError: a duration under :data:`MIN_DURATION_S` or not finite; ``pixel_noise``
            negative or not finite.
    """
    from .imu import STANDARD_GRAVITY
    from .lie import exp_so3

    duration_s = check_duration(duration_s)
    pixel_noise = check_non_negative(pixel_noise, "pixel_noise", " of pixels", TorchsplineError)
    gen = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    dt = 0.1
    k = int(duration_s / dt) + 8
    wave = sway_waves(k, dt, gen)
    position = torch.tensor([0.18, 0.21, -1.0], dtype=f64) + wave[:, :3] * torch.tensor([0.25, 0.2, 0.3], dtype=f64)
    attitude = exp_so3(wave[:, 3:] * torch.tensor([0.35, 0.35, 0.6], dtype=f64))
    world_cam = torch.eye(4, dtype=f64).repeat(k, 1, 1)
    world_cam[:, :3, :3], world_cam[:, :3, 3] = attitude, position
    rig = euroc_like_rig(rolling_shutter)
    T_cam_imu = rig.T_cam_imu().detach()
    trajectory = SE3Spline.from_poses(world_cam @ T_cam_imu, dt=dt, t0=-4 * dt)
    gravity = exp_so3(torch.tensor([0.15, -0.1, 0.0], dtype=f64)) @ torch.tensor([0.0, 0.0, -STANDARD_GRAVITY], dtype=f64)
    imu = euroc_like_imu(gravity)
    noise = imu.noise
    imu_data = simulate_imu(
        trajectory, imu, torch.arange(0.0, duration_s, 1 / noise.update_rate, dtype=f64), noise=imu_noise, generator=gen
    )
    target = grid_target(6, 7, 0.06)
    frames = torch.arange(0.05, duration_s - 0.05, 0.05, dtype=f64)
    observations = simulate_target_observations(trajectory, rig, target, frames, pixel_noise=pixel_noise, generator=gen)
    return Scenario(trajectory, rig, imu, target, imu_data, observations)


@dataclass
class MocapScenario:
    """A simulated motion-capture recording and its truth (see :func:`mocap_scenario`).

    Attributes:
        trajectory: the true ``T_world_body`` of the mocap body, pose time.
        imu: the true IMU model (``T_body_imu``, ``timeshift`` = ``timeshift_poses_imu``, biases, gravity).
        imu_data: the simulated IMU samples (IMU clock).
        t_poses_s: the mocap timestamps, ``(P,)``.
        T_world_body: the mocap poses (with their noise), ``(P, 4, 4)``.
    """

    trajectory: SE3Spline
    imu: ImuModel
    imu_data: ImuMeasurements
    t_poses_s: torch.Tensor
    T_world_body: torch.Tensor


@torch.no_grad()
def mocap_scenario(
    *,
    duration_s: float = 20.0,
    pose_rate_hz: float = 100.0,
    position_noise_m: float = 5e-4,
    rotation_noise_rad: float = 2e-3,
    imu_noise: bool = True,
    seed: int = 0,
) -> MocapScenario:
    """An IMU on a rigid body tracked by motion capture: the body sways and turns about all three axes, a
    200 Hz IMU with EuRoC's noise densities sits 4-8 cm from the body's origin, turned, with a clock
    offset of a few ms, constant biases and a tilted gravity; mocap poses at ``pose_rate_hz`` with white
    position and rotation noise. The seed changes the motion, the extrinsic, the offset and the biases.

    Returns:
        A :class:`MocapScenario`; pose and IMU times both start at 0 (IMU samples where the trajectory
        exists).

    Raises:
        TorchsplineError: a duration under :data:`MIN_DURATION_S` or not finite; ``pose_rate_hz`` not a
            positive number; ``position_noise_m`` or ``rotation_noise_rad`` negative or not finite.
    """
    from .imu import STANDARD_GRAVITY, ConstantBias, Gravity, ImuNoise
    from .lie import exp_se3, exp_so3

    duration_s = check_duration(duration_s)
    pose_rate_hz = check_positive(pose_rate_hz, "pose_rate_hz", " of hertz", TorchsplineError)
    position_noise_m = check_non_negative(position_noise_m, "position_noise_m", " of metres", TorchsplineError)
    rotation_noise_rad = check_non_negative(rotation_noise_rad, "rotation_noise_rad", " of radians", TorchsplineError)
    gen = torch.Generator().manual_seed(seed)
    f64 = torch.float64

    def uniform(*shape: int) -> torch.Tensor:
        return 2 * torch.rand(*shape, generator=gen, dtype=f64) - 1

    dt = 0.1
    k = int(duration_s / dt) + 8
    wave = sway_waves(k, dt, gen)
    world_body = torch.eye(4, dtype=f64).repeat(k, 1, 1)
    world_body[:, :3, :3] = exp_so3(wave[:, 3:] * torch.tensor([0.5, 0.5, 0.9], dtype=f64))
    world_body[:, :3, 3] = torch.tensor([0.0, 0.0, 1.5], dtype=f64) + wave[:, :3] * torch.tensor([0.4, 0.4, 0.3], dtype=f64)
    trajectory = SE3Spline.from_poses(world_body, dt=dt, t0=-4 * dt)
    lever = uniform(3)
    lever = lever / lever.norm() * (0.04 + 0.04 * torch.rand((), generator=gen, dtype=f64))
    body_imu = exp_se3(torch.cat([lever, 0.3 * uniform(3)]))
    noise = ImuNoise(2.0e-3, 3.0e-3, 1.7e-4, 2.0e-5, 200.0)
    gravity = exp_so3(0.02 * uniform(3)) @ torch.tensor([0.0, 0.0, -STANDARD_GRAVITY], dtype=f64)
    timeshift = float(0.01 * uniform(()))
    imu = ImuModel(
        noise,
        gravity=Gravity(gravity),
        gyroscope_bias=ConstantBias(0.01 * uniform(3)),
        accelerometer_bias=ConstantBias(0.1 * uniform(3)),
        T_body_imu=body_imu,
        timeshift_spline_imu=timeshift,
    )
    t_imu = torch.arange(0.0, duration_s, 1 / noise.update_rate, dtype=f64)
    # The samples from pose time 0 on, up to the trajectory's end (a negative offset moves the last ones
    # past it, which int(duration / dt) can leave at the duration itself).
    pose_time = t_imu - timeshift
    imu_data = simulate_imu(
        trajectory, imu, t_imu[(pose_time >= 0) & (pose_time <= trajectory.time_range[1])], noise=imu_noise, generator=gen
    )
    t_poses = torch.arange(0.0, duration_s, 1 / pose_rate_hz, dtype=f64)
    poses = trajectory.evaluate(t_poses, derivatives=0).pose
    perturbation = torch.cat(
        [
            position_noise_m * torch.randn(len(t_poses), 3, generator=gen, dtype=f64),
            rotation_noise_rad * torch.randn(len(t_poses), 3, generator=gen, dtype=f64),
        ],
        -1,
    )
    rotation = exp_so3(perturbation[:, 3:]) @ poses[:, :3, :3]
    noisy = poses.clone()
    noisy[:, :3, :3], noisy[:, :3, 3] = rotation, poses[:, :3, 3] + perturbation[:, :3]
    return MocapScenario(trajectory, imu, imu_data, t_poses, noisy)


def _imu_csv_lines(imu: ImuMeasurements, start_ns: int) -> list[str]:
    t_imu = (imu.t_s * 1e9).round().to(torch.int64) + start_ns
    lines = ["#timestamp [ns],w_x,w_y,w_z,a_x,a_y,a_z"]
    for t, w, a in zip(t_imu.tolist(), imu.gyroscope.tolist(), imu.accelerometer.tolist()):
        lines.append(f"{t},{w[0]:.12g},{w[1]:.12g},{w[2]:.12g},{a[0]:.12g},{a[1]:.12g},{a[2]:.12g}")
    return lines


def _noise_mapping(noise) -> dict:
    keys = ("accelerometer_noise_density", "accelerometer_random_walk", "gyroscope_noise_density", "gyroscope_random_walk", "update_rate")
    return {key: getattr(noise, key) for key in keys}


def write_scenario(scenario: Scenario, folder, *, start_ns: int = 1_600_000_000_000_000_000) -> list:
    """Write a scenario in the calibration input formats, plus its truth.

    Files: ``imu0.csv`` (EuRoC layout), ``cam0_corners.csv``, ``camchain.yaml`` (intrinsics only),
    ``imu.yaml`` (Kalibr noise keys), ``truth.yaml`` (the camchain-imucam layout of ``torchspline
    calibrate`` with the true values) and ``truth_dense_trajectory.txt`` (TUM, the noise-free ``T_world_imu``
    at :data:`DENSE_TRUTH_RATE_HZ` on the IMU clock, from which every corner and IMU sample can be
    predicted). Times are ``start_ns`` plus the scenario's seconds.

    Args:
        scenario: what :func:`camera_imu_scenario` made.
        folder: output folder (created if missing).
        start_ns: the nanosecond timestamp of time zero.

    Returns:
        The paths written.
    """
    from pathlib import Path

    from .io import write_text_atomic, write_yaml_atomic

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    lines = _imu_csv_lines(scenario.imu_data, start_ns)
    obs = scenario.observations
    t_cam = ((obs.t_cam_s * 1e9).round().to(torch.int64) + start_ns).tolist()
    corners = ["#timestamp [ns],tag_id,corner_idx,u,v,target_x,target_y,target_z"]
    for f, t in enumerate(t_cam):
        for n in torch.nonzero(obs.mask[f]).flatten().tolist():
            u, v = obs.pixels[f, n].tolist()
            x, y, z = obs.points_target[f, n].tolist()
            corners.append(f"{t},{n},0,{u:.6f},{v:.6f},{x:.6f},{y:.6f},{z:.6f}")
    camera = scenario.rig.camera.to_kalibr()
    noise = scenario.imu.noise
    truth = {"cam0": {**camera, **scenario.rig.kalibr_fields()}, "imu0": scenario.imu.bias_and_gravity_fields()}
    paths = [folder / name for name in SCENARIO_FILES]
    write_text_atomic(paths[0], "\n".join(lines) + "\n")
    write_text_atomic(paths[1], "\n".join(corners) + "\n")
    write_yaml_atomic(paths[2], {"cam0": camera})
    write_yaml_atomic(paths[3], _noise_mapping(noise))
    write_yaml_atomic(paths[4], truth)
    duration = float(scenario.imu_data.t_s[-1]) + 1.0 / noise.update_rate
    write_dense_truth(paths[5], scenario.trajectory, duration, float(scenario.imu.timeshift.detach()), start_ns)
    return paths


def write_mocap_scenario(scenario: MocapScenario, folder, *, start_ns: int = 1_600_000_000_000_000_000, poses_format: str = "tum") -> list:
    """Write a mocap scenario in the ``torchspline mocap`` input formats, plus its truth.

    Files: ``imu0.csv`` (EuRoC layout), ``poses.txt`` (TUM, seconds) or ``poses.csv`` (EuRoC ground-truth
    layout, nanoseconds), ``imu.yaml``, ``truth.yaml`` (the ``imu0:`` layout of ``torchspline mocap``) and
    ``truth_dense_trajectory.txt`` (TUM, the noise-free ``T_world_body`` at :data:`DENSE_TRUTH_RATE_HZ` on the
    pose clock).

    Args:
        scenario: what :func:`mocap_scenario` made.
        folder: output folder (created if missing).
        start_ns: the nanosecond timestamp of time zero.
        poses_format: ``"tum"`` or ``"euroc"``.

    Returns:
        The paths written: IMU, poses, imu.yaml, truth.yaml, truth_dense_trajectory.txt.
    """
    from pathlib import Path

    from ._pytorch_kinematics import rotation_conversions
    from .io import write_text_atomic, write_tum, write_yaml_atomic

    if poses_format not in ("tum", "euroc"):
        raise ValueError(f"poses_format must be 'tum' or 'euroc', got {poses_format!r}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = [
        folder / "imu0.csv",
        folder / ("poses.txt" if poses_format == "tum" else "poses.csv"),
        folder / "imu.yaml",
        folder / "truth.yaml",
        folder / "truth_dense_trajectory.txt",
    ]
    write_text_atomic(paths[0], "\n".join(_imu_csv_lines(scenario.imu_data, start_ns)) + "\n")
    if poses_format == "tum":
        write_tum(paths[1], scenario.t_poses_s, scenario.T_world_body, start_ns=start_ns)
    else:
        t_ns = ((scenario.t_poses_s * 1e9).round().to(torch.int64) + start_ns).tolist()
        quaternion = rotation_conversions().matrix_to_quaternion(scenario.T_world_body[:, :3, :3]).tolist()  # w, x, y, z
        rows = ["#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z []"]
        for t, p, q in zip(t_ns, scenario.T_world_body[:, :3, 3].tolist(), quaternion):
            rows.append(f"{t},{p[0]:.9f},{p[1]:.9f},{p[2]:.9f},{q[0]:.12f},{q[1]:.12f},{q[2]:.12f},{q[3]:.12f}")
        write_text_atomic(paths[1], "\n".join(rows) + "\n")
    write_yaml_atomic(paths[2], _noise_mapping(scenario.imu.noise))
    imu = scenario.imu
    truth = {
        "imu0": {
            "T_body_imu": imu.T_body_imu().detach().tolist(),
            "timeshift_poses_imu": imu.timeshift.detach().item(),
            **imu.bias_and_gravity_fields(),
        }
    }
    write_yaml_atomic(paths[3], truth)
    duration = max(float(scenario.t_poses_s[-1]), float(scenario.imu_data.t_s[-1])) + 1e-3
    write_dense_truth(paths[4], scenario.trajectory, duration, 0.0, start_ns)
    return paths
