"""Reading and writing files: EuRoC CSVs, TUM trajectories and Kalibr YAML, into and out of typed records.

Data flows one way: :func:`read_imu_csv` and :func:`read_corners_csv` give int64-nanosecond samples,
whose ``to_measurements`` and ``to_observations`` give the float64-seconds records of
:mod:`torchspline.records`; :func:`read_camchain` and :func:`read_imu_yaml` give the sensor models'
configurations; :func:`read_poses` gives ground truth; :func:`write_yaml_atomic` and :func:`write_tum`
write results without ever leaving half a file.

Every reader accepts plain or gzip-compressed files (told apart by the gzip magic bytes, not the name)
and raises :class:`InputFileError`, naming the file and the 1-based line, on any bad input: a missing,
empty, binary or non-UTF-8 file, short rows, non-numeric or non-finite values, timestamps out of order,
broken YAML, missing keys. Camchain and ``imu.yaml`` values the sensor models reject raise
:class:`CameraFileError` and :class:`ImuConfigFileError`, which are also
:class:`~torchspline.CameraModelError` and :class:`~torchspline.ImuConfigError`.

=====================================  =================================================================
``read_imu_csv(path)``                 EuRoC IMU CSV -> ``ImuSamples(t_ns (M,), gyroscope (M, 3), accelerometer (M, 3))``
``read_corners_csv(path)``             target corners CSV -> ``CornerFrames`` padded ``(F, N, ...)`` with mask
``relative_seconds(t_ns, start)``      int64 ns -> float64 s since ``start`` (difference taken in int64)
``read_camchain(path, camera)``        Kalibr camchain entry -> ``CameraModel``
``read_camchain_entry(...)``           ... and ``T_cam_imu``, ``timeshift_cam_imu``, ``line_delay``, raw mapping
``read_transform(path, key)``          a 4x4 ``T_cam_imu`` from any YAML file (a reference calibration)
``read_imu_yaml(path)``                Kalibr imu.yaml (top level or ``imu0:``) -> ``ImuNoise``
``read_yaml(path)``                    any YAML mapping, with file and line in errors
``read_poses(path)``                   EuRoC ground truth or TUM -> ``Poses(t_ns (M,), T_world_body (M, 4, 4), format)``
``read_mocap_recording(imu, poses)``    IMU csv + poses -> ``(MocapSequence, start_ns)``
``read_tracks_csv(path)``              feature-track CSV -> ``TrackRows(t_ns (R,), track_id (R,), pixels (R, 2), line (R,))``
``read_tracks(path, t0_ns)``           feature-track CSV -> ``FeatureTracks`` (reference = first observation)
``read_fusion_recording(...)``         IMU csv + tracks csv + camchain + imu.yaml -> ``FusionRecording``
``write_tum(path, t_s, T, ...)``       poses -> TUM trajectory, atomically
``write_yaml_atomic(path, data)``      mapping (tensors included) -> YAML, atomically
=====================================  =================================================================
"""

from .errors import CameraFileError, ImuConfigFileError, InputFileError, OutputFileError
from .kalibr import CamchainEntry, read_camchain, read_camchain_entry, read_imu_yaml, read_transform, read_yaml
from .measurements import CornerFrames, ImuSamples, read_corners_csv, read_imu_csv, relative_seconds
from .output import to_plain, write_text_atomic, write_yaml_atomic
from .recording import CalibrationRecording, FusionRecording, read_calibration_recording, read_fusion_recording, read_mocap_recording
from .tracks import TrackRows, read_tracks, read_tracks_csv
from .trajectory import Poses, read_poses, write_tum

__all__ = [
    "InputFileError",
    "OutputFileError",
    "CameraFileError",
    "ImuConfigFileError",
    "ImuSamples",
    "CornerFrames",
    "read_imu_csv",
    "read_corners_csv",
    "relative_seconds",
    "CamchainEntry",
    "read_yaml",
    "read_camchain",
    "read_camchain_entry",
    "read_transform",
    "read_imu_yaml",
    "Poses",
    "read_poses",
    "write_tum",
    "write_yaml_atomic",
    "write_text_atomic",
    "to_plain",
    "CalibrationRecording",
    "read_calibration_recording",
    "read_mocap_recording",
    "FusionRecording",
    "read_fusion_recording",
    "TrackRows",
    "read_tracks_csv",
    "read_tracks",
]
