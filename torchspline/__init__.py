"""torchspline: continuous-time visual-inertial estimation with cumulative B-splines in PyTorch."""

from . import io, lie
from .calibration import CameraImuCalibration, calibrate_camera_imu
from .camera import CameraModel, CameraModelError
from .errors import ShapeError, TimeRangeError, TorchsplineError
from .imu import ConstantBias, Gravity, ImuConfigError, ImuIntrinsics, ImuModel, ImuNoise, SplineBias
from .mocap import MocapCalibration, calibrate_imu_to_mocap
from .records import FeatureTracks, ImuMeasurements, MocapSequence, TargetObservations
from .residuals import (
    Cauchy,
    Huber,
    ImuResidual,
    InverseDepthReprojectionResidual,
    ReprojectionResidual,
    SplineFusionObjective,
)
from .rig import CameraRig
from .spline import RdEvaluation, RdSpline, SE3Spline, SplineEvaluation, SplitSpline, compiled_kernels

__version__ = "0.1.0"

__all__ = [
    "SE3Spline",
    "SplitSpline",
    "RdSpline",
    "SplineEvaluation",
    "RdEvaluation",
    "compiled_kernels",
    "CameraModel",
    "CameraRig",
    "ImuNoise",
    "ImuModel",
    "Gravity",
    "ConstantBias",
    "SplineBias",
    "ImuIntrinsics",
    "ImuMeasurements",
    "TargetObservations",
    "FeatureTracks",
    "ImuResidual",
    "ReprojectionResidual",
    "InverseDepthReprojectionResidual",
    "SplineFusionObjective",
    "Huber",
    "Cauchy",
    "calibrate_camera_imu",
    "CameraImuCalibration",
    "MocapSequence",
    "calibrate_imu_to_mocap",
    "MocapCalibration",
    "io",
    "lie",
    "CameraModelError",
    "ImuConfigError",
    "TorchsplineError",
    "ShapeError",
    "TimeRangeError",
]
