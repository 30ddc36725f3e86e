"""The ``torchspline`` command line: a thin shell over the Python API.

::

    torchspline calibrate --imu IMU.csv --corners CORNERS.csv --camera CAMCHAIN.yaml --imu-config IMU.yaml
                          --output OUT.yaml [--rolling-shutter] [--knot-spacing SECONDS] [--report REPORT.png]
                          [--max-offset SECONDS]
    torchspline mocap --imu IMU.csv --poses POSES [--imu IMU2.csv --poses POSES2 ...] --imu-config IMU.yaml
                      --output OUT.yaml [--sequential] [--knot-spacing SECONDS] [--max-offset SECONDS]
    torchspline fuse --imu IMU.csv --tracks TRACKS.csv --camera CAMCHAIN.yaml --imu-config IMU.yaml
                     --output TRAJECTORY.txt [--rolling-shutter] [--refine-calibration] [--calibration-output OUT.yaml]
                     [--sigma-px PX] [--knot-spacing SECONDS] [--truth TRUTH.txt] [--plot PLOT.png]
    torchspline simulate --output DIR [--rolling-shutter] [--mocap | --tracks] [--duration SECONDS] [--seed N]
                         [--noise-free] [--outlier-fraction F] [--landmarks N]
    torchspline demo [--output DIR]

Bad input ends with exit status 2 and one line on stderr that names the file (and line); outputs are
written to a temporary file and renamed, so an existing output is never left half-written. The outputs
are checked before any input is read (their folders exist, none is an input or another output, a figure
has an image suffix or none, which means PNG), and every check that can fail runs before the first output
is written, so a run that exits 2 has replaced nothing.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

import torch

from . import _allocator, io
from .errors import TorchsplineError

__all__ = ["main"]


def _positive_number(text: str) -> float:
    """An argparse type: a positive finite number (NaN and inf refused, which ``<= 0`` lets through)."""
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive finite number, got {text!r}")
    return value


def _seed(text: str) -> int:
    """An argparse type: a random seed in [0, 2^63) (torch's generators take no larger one: 1e20 had
    ended in an overflow from deep inside)."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value < 2**63:
        raise argparse.ArgumentTypeError(f"expected an integer seed in [0, 2^63), got {text!r}")
    return value


def _knot_spacing(text: str) -> float:
    """An argparse type: a knot spacing of at least 1 ms (finer knots than a 1 kHz IMU's samples only ask
    for memory: 1e-9 s tried to allocate terabytes)."""
    value = _positive_number(text)
    if value < 1e-3:
        raise argparse.ArgumentTypeError(f"expected a knot spacing of at least 0.001 s, got {text!r}")
    return value


# The longest simulated recording: it is made in memory (the truth at 1 kHz, every sample and corner),
# and --duration 1e9 had ended in an out-of-memory traceback. A simulated 600 s mocap recording holds
# about 0.6 GB while it is fitted. (Durations that give no recording, 0, inf or NaN, the simulators refuse.)
_MAX_SIMULATED_S = 3600.0


def _check_outputs(
    inputs: Sequence[str | Path | None], outputs: Sequence[str | Path | None], figures: Sequence[str | Path | None] = ()
) -> None:
    """Before any long work: every output (and figure) can be created and is none of the inputs nor
    another output; figures have a format matplotlib writes. A ValueError naming the path otherwise."""
    from ._figures import figure_format

    written: dict[Path, str] = {}
    for path in [p for p in (*outputs, *figures) if p is not None]:
        # As the writers see it: the name in its folder (a symbolic link is replaced, not followed).
        resolved = Path(os.path.abspath(path))
        if resolved.is_dir():
            raise ValueError(f"{path}: is a folder; expected the name of an output file")
        if (resolved.exists() and not resolved.is_file()) or resolved.is_relative_to("/dev"):
            raise ValueError(f"{path}: is a device or another special file; expected the name of a regular output file")
        if not resolved.parent.is_dir():
            raise ValueError(f"{path}: the folder {Path(path).parent} does not exist")
        if not os.access(resolved.parent, os.W_OK):
            raise ValueError(f"{path}: the folder {Path(path).parent} is not writable")
        for source in [p for p in inputs if p is not None]:
            if resolved == Path(os.path.abspath(source)) or (
                resolved.exists() and os.path.exists(source) and os.path.samefile(resolved, source)
            ):
                raise ValueError(f"{path}: is also an input ({source}); expected an output that does not replace an input")
        if resolved in written:
            raise ValueError(f"{path}: names the same file as {written[resolved]}; expected a file of its own for each output")
        written[resolved] = str(path)
    for path in [p for p in figures if p is not None]:
        try:
            figure_format(path)
        except ImportError:  # no matplotlib: no figure is written
            pass


def _calibration_yaml(result, camera_entry: dict, rolling_shutter: bool) -> dict:
    cam = dict(camera_entry)
    cam["T_cam_imu"] = result.T_cam_imu.tolist()
    cam["timeshift_cam_imu"] = result.timeshift_cam_imu
    if rolling_shutter:
        cam["line_delay"] = result.line_delay
    else:
        cam.pop("line_delay", None)
    return {
        "cam0": cam,
        "imu0": {
            "gyroscope_bias": result.gyroscope_bias.tolist(),
            "accelerometer_bias": result.accelerometer_bias.tolist(),
            "gravity_world": result.gravity_world.tolist(),
        },
        "residuals": {
            "reprojection_rms_px": result.reprojection_rms_px,
            "gyroscope_rms_rad_s": result.gyroscope_rms,
            "accelerometer_rms_m_s2": result.accelerometer_rms,
            "corners": result.corners_used,
            "imu_samples": result.imu_samples_used,
        },
        "solver": {
            "iterations": result.solver.iterations,
            "converged": result.solver.converged,
            "reason": result.solver.reason,
            # The formal standard deviations (CameraImuCalibration.standard_deviations), SI units.
            "standard_deviations": _plain_sigmas(result.standard_deviations),
        },
    }


class _Progress:
    """A tqdm bar over the solver's accepted iterations on stderr (at most ``total``), the cost as its
    postfix; shown from the first iteration on, so that the initialisation before it (half a fusion's
    time) does not sit under a bar at 0 with a made-up remaining time."""

    def __init__(self, total: int, description: str) -> None:
        self.total, self.description, self.bar = total, description, None
        print(f"{description}: initialising", file=sys.stderr)

    def __call__(self, iteration: int, cost: float) -> None:
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=self.total, desc=self.description, unit="it", file=sys.stderr, leave=True, dynamic_ncols=True)
        self.bar.update(1)  # one accepted iteration (solvers that run in rounds restart their counts)
        self.bar.set_postfix_str(f"cost {cost:.6g}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def calibrate(args: argparse.Namespace) -> int:
    from .calibration import calibrate_camera_imu

    report_path = Path(args.report) if args.report else Path(args.output).with_name(Path(args.output).stem + "-report.png")
    _check_outputs([args.imu, args.corners, args.camera, args.imu_config], [args.output], [report_path])
    start = time.perf_counter()
    recording = io.read_calibration_recording(args.imu, args.corners, args.camera, args.imu_config)
    print(
        f"read {recording.imu_samples} IMU samples and {recording.corners} corners in {len(recording.observations.t_cam_s)} frames "
        f"in {time.perf_counter() - start:.1f} s",
        file=sys.stderr,
    )
    start = time.perf_counter()  # the final line's time: the calibration, without the reading
    entry = recording.camera
    progress = _Progress(20, "calibrate")
    try:
        result = calibrate_camera_imu(
            recording.imu,
            recording.observations,
            entry.camera,
            recording.noise,
            rolling_shutter=args.rolling_shutter,
            knot_spacing_s=args.knot_spacing,
            max_offset_s=args.max_offset,
            max_iterations=20,
            progress=progress,
        )
    finally:
        progress.close()
    io.write_yaml_atomic(args.output, _calibration_yaml(result, entry.to_kalibr(), args.rolling_shutter))  # rostopic etc. kept
    from .report import write_calibration_report

    report = write_calibration_report(
        result, recording.imu, recording.observations, report_path, title=f"torchspline calibrate: {args.output}"
    )
    if report is not None:
        print(f"wrote the report {report}", file=sys.stderr)
    for warning in result.warnings:
        print(f"torchspline calibrate: warning: {warning}", file=sys.stderr)
    print(f"formal standard deviations: {result.standard_deviations_summary()}", file=sys.stderr)
    print(
        f"calibrated in {time.perf_counter() - start:.1f} s: reprojection RMS {result.reprojection_rms_px:.3f} px, "
        f"timeshift {result.timeshift_cam_imu * 1e3:.3f} ms; wrote {args.output}",
        file=sys.stderr,
    )
    return 0


def _mocap_yaml(result) -> dict:
    return {
        "imu0": {
            "T_body_imu": result.T_body_imu.tolist(),
            "timeshift_poses_imu": result.timeshift_poses_imu,
            "gyroscope_bias": result.gyroscope_bias.tolist(),
            "accelerometer_bias": result.accelerometer_bias.tolist(),
            "gravity_world": result.gravity_world.tolist(),
        },
        "residuals": {
            "gyroscope_rms_rad_s": result.gyroscope_rms,
            "accelerometer_rms_m_s2": result.accelerometer_rms,
            "position_rms_m": result.position_rms_m,
            "rotation_rms_rad": result.rotation_rms_rad,
            "imu_samples": result.imu_samples_used,
            "poses": result.poses_used,
            "noise_inflation": result.noise_inflation,
        },
        "solver": {
            "iterations": result.solver.iterations,
            "converged": result.solver.converged,
            "reason": result.solver.reason,
            # The formal standard deviations (MocapCalibration.standard_deviations), SI units.
            "standard_deviations": _plain_sigmas(result.standard_deviations),
        },
    }


def _device(name: str) -> torch.device:
    """The torch device ``name`` names, checked to be usable here."""
    try:
        device = torch.device(name)
        torch.empty(0, device=device)
        if device.type == "meta":  # no data: the fit reads its values (Tensor.item() raised a traceback)
            raise RuntimeError("meta tensors hold no data")
    # torch raises AssertionError for CUDA in a CPU build, ModuleNotFoundError for hpu, a page of
    # dispatcher text for mps: the message's first line only.
    except (RuntimeError, AssertionError, ImportError, AttributeError) as error:
        reason = (str(error).strip().splitlines() or [type(error).__name__])[0]
        raise ValueError(f"--device {name}: expected a device this machine has (cpu, or cuda where a GPU is), got: {reason}") from None
    return device


def mocap(args: argparse.Namespace) -> int:
    from .mocap import calibrate_imu_to_mocap, progress_total

    start = time.perf_counter()
    if len(args.imu) != len(args.poses):
        raise ValueError(
            f"expected as many --poses as --imu (one pair per sequence), got {len(args.imu)} --imu and {len(args.poses)} --poses"
        )
    _check_outputs([*args.imu, *args.poses, args.imu_config], [args.output])
    device = _device(args.device)
    noise = io.read_imu_yaml(args.imu_config)
    sequences = [io.read_mocap_recording(imu, poses)[0].to(device) for imu, poses in zip(args.imu, args.poses)]
    print(
        f"read {len(sequences)} sequence(s) in {time.perf_counter() - start:.1f} s: "
        + ", ".join(f"{len(s.imu.t_s)} IMU samples and {len(s.t_poses_s)} poses" for s in sequences),
        file=sys.stderr,
    )
    start = time.perf_counter()  # the final line's time: the fit, without the reading
    iterations = 20
    progress = _Progress(progress_total(sequences, not args.sequential, iterations), "mocap")
    try:
        results = calibrate_imu_to_mocap(
            sequences,
            noise,
            knot_spacing_s=args.knot_spacing,
            batched=not args.sequential,
            max_iterations=iterations,
            progress=progress,
            max_offset_s=args.max_offset,
        )
    finally:
        progress.close()
    documents = [_mocap_yaml(result) for result in results]
    io.write_yaml_atomic(args.output, documents[0] if len(documents) == 1 else {"sequences": documents})
    for index, result in enumerate(results):
        print(
            f"sequence {index}: gyroscope RMS {result.gyroscope_rms:.4g} rad/s, accelerometer RMS {result.accelerometer_rms:.4g} m/s^2, "
            f"timeshift {result.timeshift_poses_imu * 1e3:.3f} ms (formal standard deviation "
            f"{float(result.standard_deviations['timeshift_poses_imu_s']) * 1e3:.3f} ms)",
            file=sys.stderr,
        )
        for warning in result.warnings:
            print(f"torchspline mocap: warning: sequence {index}: {warning}", file=sys.stderr)
    print(f"fitted in {time.perf_counter() - start:.1f} s; wrote {args.output}", file=sys.stderr)
    return 0


def _fusion_yaml(result, entry, rolling_shutter: bool) -> dict:
    cam = {**entry.to_kalibr(), **result.rig.kalibr_fields()}
    if not rolling_shutter:
        cam.pop("line_delay", None)
    return {
        "cam0": cam,
        "imu0": result.imu.bias_and_gravity_fields(),
        "residuals": {
            "reprojection_rms_px": result.reprojection_rms_px,
            "pixel_sigma_px": result.sigma_px,
            "gyroscope_rms_rad_s": result.gyroscope_rms,
            "accelerometer_rms_m_s2": result.accelerometer_rms,
            "observations": int(result.inlier.numel()),
            "observations_rejected": int((~result.inlier).sum()),
            "tracks": int(result.inverse_depth.numel()),
            "tracks_split": result.tracks_split,  # where a track jumped to another feature (TrackFusion.tracks_split)
            "imu_samples": result.imu_samples_used,
        },
        "solver": [{"iterations": s.iterations, "converged": s.converged, "reason": s.reason} for s in result.solves],
        # With --refine-calibration, the formal standard deviations (TrackFusion.standard_deviations), SI units.
        **({} if result.standard_deviations is None else {"standard_deviations": _plain_sigmas(result.standard_deviations)}),
    }


def _plain_sigmas(sigma: dict) -> dict:
    """The standard deviations as lists of numbers, null where not finite (the results' warnings say so)."""

    def plain(value):
        if isinstance(value, list):
            return [plain(item) for item in value]
        return value if math.isfinite(value) else None

    return {name: plain(value.tolist()) for name, value in sigma.items()}


def fuse(args: argparse.Namespace) -> int:
    from .fuse import frame_poses, fuse_tracks
    from .rig import CameraRig

    calibration = (
        Path(args.calibration_output)
        if args.calibration_output
        else Path(args.output).with_name(Path(args.output).stem + "-calibration.yaml")
    )
    _check_outputs([args.imu, args.tracks, args.camera, args.imu_config, args.truth], [args.output, calibration], [args.plot])
    start = time.perf_counter()
    recording = io.read_fusion_recording(args.imu, args.tracks, args.camera, args.imu_config)
    poses_true = io.read_poses(args.truth) if args.truth else None  # a bad truth file fails before the fusion
    entry = recording.camera
    if entry.T_cam_imu is None:
        raise ValueError(f"{args.camera}: cam0 needs a T_cam_imu to start from (target-free fusion refines it at most)")
    if args.rolling_shutter and entry.line_delay is None and not args.refine_calibration:
        raise ValueError(f"{args.camera}: --rolling-shutter needs cam0's line_delay, or --refine-calibration to estimate it from 0")
    tracks = recording.tracks
    print(
        f"read {len(recording.imu.t_s)} IMU samples and {len(tracks.t_cam_s) + len(tracks.reference_t_cam_s)} observations "
        f"of {len(tracks.reference_t_cam_s)} tracks in {len(recording.frame_t_cam_s)} frames in {time.perf_counter() - start:.1f} s",
        file=sys.stderr,
    )
    start = time.perf_counter()  # the final line's time: the fusion, without the reading
    rig = CameraRig(
        entry.camera,
        entry.T_cam_imu,
        timeshift_cam_imu=entry.timeshift_cam_imu or 0.0,
        line_delay=entry.line_delay or 0.0,
        estimate_extrinsic=False,
    )
    progress = _Progress(40, "fuse")  # at most 20 iterations in each of 2 solves
    try:
        result = fuse_tracks(
            recording.imu,
            tracks,
            rig,
            recording.noise,
            rolling_shutter=args.rolling_shutter,
            refine_calibration=args.refine_calibration,
            knot_spacing_s=args.knot_spacing,
            sigma_px=args.sigma_px,
            progress=progress,
        )
    finally:
        progress.close()
    t_imu, poses = frame_poses(result, recording.frame_t_cam_s)
    if poses_true is not None:  # associated before anything is written: a truth that misses the estimate fails first
        from .metrics import associate

        stamps = recording.start_ns + torch.round(t_imu * 1e9).to(torch.int64)
        mine, theirs = associate(stamps, poses_true.t_ns)
        if len(mine) < 3:
            raise ValueError(f"{args.truth}: expected at least 3 poses within 10 ms of the estimate's frames, got {len(mine)}")
    document = io.to_plain(_fusion_yaml(result, entry, args.rolling_shutter), calibration)  # fails before either is written
    io.write_tum(args.output, t_imu, poses, start_ns=recording.start_ns)
    io.write_yaml_atomic(calibration, document)
    print(
        f"fused in {time.perf_counter() - start:.1f} s: {len(t_imu)} frames, reprojection RMS {result.reprojection_rms_px:.3f} px, "
        f"{int((~result.inlier).sum())} of {result.inlier.numel()} observations rejected; wrote {args.output} and {calibration}",
        file=sys.stderr,
    )
    if result.tracks_split:
        print(
            f"split {result.tracks_split} tracks where they jump to another feature (a track id given to a new one?): "
            "each stretch after a jump is a track of its own",
            file=sys.stderr,
        )
    if result.standard_deviations is not None:
        from .calibration import standard_deviations_summary

        summary = standard_deviations_summary(result.standard_deviations)
        print(f"refined calibration's formal standard deviations: {summary}", file=sys.stderr)
    for warning in result.warnings:
        print(f"torchspline fuse: warning: {warning}", file=sys.stderr)
    truth = None
    if poses_true is not None:
        from .metrics import align_positions

        alignment = align_positions(poses[mine, :3, 3], poses_true.T_world_body[theirs, :3, 3].to(poses.dtype))
        print(f"ATE after SE(3) alignment: {alignment.rms_m * 1e3:.2f} mm over {len(mine)} frames (truth {args.truth})", file=sys.stderr)
        t_imu, poses, truth = t_imu[mine], poses[mine], poses_true.T_world_body[theirs, :3, 3].to(poses.dtype)
    if args.plot:
        from .trajectory_plot import write_trajectory_plot

        plot = write_trajectory_plot(args.plot, t_imu, poses[:, :3, 3], truth, title=f"torchspline fuse: {args.output}")
        print(f"wrote the plot {plot}" if plot else "no plot: matplotlib is not installed", file=sys.stderr)
    return 0


def _check_simulation_folder(folder: Path, kind: str) -> None:
    """A ValueError where ``folder`` holds files of another kind of simulated recording, which a new one
    would leave beside its own (a fuse of its imu0.csv with an old tracks.csv runs, on nonsense)."""
    from .sim import MOCAP_SCENARIO_FILES, SCENARIO_FILES
    from .sim_tracks import TRACKS_SCENARIO_FILES

    kinds = {"camera": SCENARIO_FILES, "mocap": MOCAP_SCENARIO_FILES, "tracks": TRACKS_SCENARIO_FILES}
    others = sorted({name for files in kinds.values() for name in files} - set(kinds[kind]))
    stale = [name for name in others if (folder / name).exists()]
    if stale:
        raise ValueError(
            f"{folder}: holds {', '.join(stale)} of another kind of simulated recording, which this one would leave beside "
            "its own files; expected a new folder (or one with a recording of the same kind, which is replaced)"
        )


def simulate(args: argparse.Namespace) -> int:
    from .sim import camera_imu_scenario, mocap_scenario, write_mocap_scenario, write_scenario

    # Options of one kind of recording given for another would change nothing: refused, not ignored.
    if args.mocap and args.rolling_shutter:
        raise ValueError("--rolling-shutter simulates a camera: a --mocap recording has none")
    if not args.tracks and (args.landmarks is not None or args.outlier_fraction is not None):
        raise ValueError("--landmarks and --outlier-fraction shape feature tracks: they need --tracks")
    if math.isfinite(args.duration) and args.duration > _MAX_SIMULATED_S:
        raise ValueError(f"--duration: expected a duration of at most {_MAX_SIMULATED_S:g} s (an hour), got {args.duration:g}")
    _check_simulation_folder(Path(args.output), "mocap" if args.mocap else "tracks" if args.tracks else "camera")
    noisy = not args.noise_free
    if args.mocap:
        scenario = mocap_scenario(
            duration_s=args.duration,
            seed=args.seed,
            imu_noise=noisy,
            **({} if noisy else {"position_noise_m": 0.0, "rotation_noise_rad": 0.0}),
        )
        paths = write_mocap_scenario(scenario, Path(args.output))
    elif args.tracks:
        from .sim_tracks import tracks_scenario, write_tracks_scenario

        scenario = tracks_scenario(
            duration_s=args.duration,
            rolling_shutter=args.rolling_shutter,
            seed=args.seed,
            outlier_fraction=args.outlier_fraction or 0.0,
            landmarks=500 if args.landmarks is None else args.landmarks,
            imu_noise=noisy,
            **({} if noisy else {"pixel_noise_px": 0.0}),
        )
        paths = write_tracks_scenario(scenario, Path(args.output))
    else:
        scenario = camera_imu_scenario(
            duration_s=args.duration,
            rolling_shutter=args.rolling_shutter,
            seed=args.seed,
            imu_noise=noisy,
            **({} if noisy else {"pixel_noise": 0.0}),
        )
        paths = write_scenario(scenario, Path(args.output))
    print(f"wrote {', '.join(str(p) for p in paths)}", file=sys.stderr)
    return 0


def demo(args: argparse.Namespace) -> int:
    from .demo import run_demo

    return run_demo(Path(args.output))


class _OneLineErrors(argparse.ArgumentParser):
    """Bad options end as every bad input does: exit status 2 and one line (``--help`` has the usage)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _parser() -> argparse.ArgumentParser:
    parser = _OneLineErrors(prog="torchspline", description="Continuous-time visual-inertial calibration (Spline Fusion).")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_OneLineErrors)
    cal = sub.add_parser("calibrate", help="calibrate a camera to an IMU from target corners and IMU readings")
    cal.add_argument("--imu", required=True, help="IMU csv, EuRoC layout (plain or gzip)")
    cal.add_argument("--corners", required=True, help="target corner csv (plain or gzip)")
    cal.add_argument("--camera", required=True, help="Kalibr camchain yaml with cam0's intrinsics")
    cal.add_argument("--imu-config", required=True, help="Kalibr imu.yaml with the noise densities")
    cal.add_argument("--output", required=True, help="output yaml (Kalibr camchain-imucam layout)")
    cal.add_argument("--rolling-shutter", action="store_true", help="estimate the line delay")
    cal.add_argument("--knot-spacing", type=_knot_spacing, default=0.1, help="spline knot spacing in seconds (default 0.1)")
    cal.add_argument("--max-offset", type=_positive_number, default=0.5, help="largest camera-IMU clock offset searched, s (default 0.5)")
    cal.add_argument("--report", help="PNG report of the fit (default: OUT-report.png beside the output yaml)")
    cal.set_defaults(run=calibrate)
    moc = sub.add_parser("mocap", help="calibrate an IMU against a motion-capture trajectory of its body")
    moc.add_argument("--imu", required=True, action="append", help="IMU csv, EuRoC layout (plain or gzip); repeat for several sequences")
    moc.add_argument("--poses", required=True, action="append", help="EuRoC ground-truth csv or TUM trajectory, one per --imu")
    moc.add_argument("--imu-config", required=True, help="Kalibr imu.yaml with the noise densities")
    moc.add_argument("--output", required=True, help="output yaml (imu0:, or sequences: for several pairs)")
    moc.add_argument("--sequential", action="store_true", help="fit the sequences one after another instead of batched")
    moc.add_argument("--knot-spacing", type=_knot_spacing, default=0.05, help="spline knot spacing in seconds (default 0.05)")
    moc.add_argument("--max-offset", type=_positive_number, default=0.5, help="largest IMU-poses clock offset searched, s (default 0.5)")
    moc.add_argument("--device", default="cpu", help="torch device of the fit, e.g. cuda or cuda:1 (default cpu)")
    moc.set_defaults(run=mocap)
    fus = sub.add_parser("fuse", help="estimate the trajectory from feature tracks and an IMU, without a calibration target")
    fus.add_argument("--imu", required=True, help="IMU csv, EuRoC layout (plain or gzip)")
    fus.add_argument("--tracks", required=True, help="feature-track csv: #timestamp [ns],track_id,u,v")
    fus.add_argument("--camera", required=True, help="Kalibr camchain yaml: cam0's intrinsics, T_cam_imu, timeshift_cam_imu, line_delay")
    fus.add_argument("--imu-config", required=True, help="Kalibr imu.yaml with the noise densities")
    fus.add_argument("--output", required=True, help="output TUM trajectory of the IMU at the camera frames")
    fus.add_argument("--rolling-shutter", action="store_true", help="model the rows' exposure times with the camchain's line_delay")
    fus.add_argument("--refine-calibration", action="store_true", help="also estimate T_cam_imu, timeshift_cam_imu and the line delay")
    fus.add_argument("--calibration-output", help="output yaml of the calibration and biases (default: TRAJECTORY-calibration.yaml)")
    fus.add_argument(
        "--sigma-px", type=_positive_number, default=1.0, help="pixel noise of the first solve, px (re-estimated for the second; default 1)"
    )
    fus.add_argument("--knot-spacing", type=_knot_spacing, default=0.1, help="spline knot spacing in seconds (default 0.1)")
    fus.add_argument("--truth", help="true trajectory (TUM or EuRoC ground truth): report the ATE after SE(3) alignment")
    fus.add_argument("--plot", help="PNG of the estimated trajectory (against --truth where given)")
    fus.set_defaults(run=fuse)
    sim = sub.add_parser("simulate", help="write a simulated camera-IMU recording and its truth")
    sim.add_argument("--output", required=True, help="output folder")
    sim.add_argument("--rolling-shutter", action="store_true", help="simulate a 30 us/row rolling shutter")
    sim.add_argument("--duration", type=float, default=20.0, help="seconds, at most 3600 (default 20)")
    sim.add_argument("--seed", type=_seed, default=0)
    sim.add_argument("--noise-free", action="store_true", help="no pixel, IMU or mocap pose noise (the biases stay)")
    sim.add_argument("--outlier-fraction", type=float, help="with --tracks: fraction of observations replaced by random pixels (default 0)")
    sim.add_argument("--landmarks", type=int, help="with --tracks: landmarks in the room (default 500)")
    kind = sim.add_mutually_exclusive_group()
    kind.add_argument("--mocap", action="store_true", help="an IMU against motion-capture poses (the inputs of `mocap`) instead")
    kind.add_argument("--tracks", action="store_true", help="feature tracks of landmarks and an IMU (the inputs of `fuse`) instead")
    sim.set_defaults(run=simulate)
    dem = sub.add_parser("demo", help="simulate a rolling-shutter recording, calibrate it, compare with the truth")
    dem.add_argument("--output", default="out/demo", help="folder for the simulated recording and the plots (default out/demo)")
    dem.set_defaults(run=demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``torchspline`` console script; returns the exit status."""
    args = _parser().parse_args(argv)  # bad option values exit 2 here (argparse), naming the option
    _allocator.keep_freed_memory()  # page faults of large temporaries (torchspline/_allocator.py)
    try:
        return args.run(args)
    except (TorchsplineError, ValueError, OSError) as error:
        print(f"torchspline {args.command}: {error}", file=sys.stderr)
        return 2
    except torch.linalg.LinAlgError as error:
        print(f"torchspline {args.command}: the problem is degenerate ({error})", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
