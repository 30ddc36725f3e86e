r"""Truth-free starting points of target-free visual-inertial fusion: gravity, attitude and landmarks.

Without a calibration target the world frame is free up to a translation and a yaw about gravity (the
gauge of visual-inertial estimation). These pieces fix it and give the joint refinement
(:class:`~torchspline.residuals.SplineFusionObjective` with an
:class:`~torchspline.residuals.InverseDepthReprojectionResidual`) its starting point:

1. :func:`gravity_in_imu`: gravity in the IMU frame at the start of the recording, from the
   accelerometer averaged over a window, each sample first rotated into the window's first IMU frame
   by the integrated gyroscope. With specific force :math:`f = R_{wi}^\top (a_w - g_w)` the average is

   .. math::

      \bar f_0 = \frac{1}{M}\sum_k R_{0k} f_k = R_{w0}^\top \left(\bar a_w - g_w\right),
      \qquad \bar a_w \approx \frac{v_w(t_M) - v_w(t_0)}{t_M - t_0},

   so :math:`-\bar f_0` is gravity, exactly when the rig is static and otherwise up to the window's mean
   acceleration (for the handheld motion of :func:`~torchspline.sim_tracks.tracks_scenario`, 1-2 m/s²
   over a second: 5-10 degrees, which the joint refinement then removes).
2. :func:`attitude_from_gravity`: the rotation ``R_world_imu`` of a z-up world in which that gravity is
   :math:`(0, 0, -|g|)`, with the yaw of the smallest such rotation (yaw is not observable).
3. :func:`consistent_observations`: a gate against gross tracking outliers before anything is
   estimated: consecutive observations of a track, the earlier one's ray turned by the gyroscope's
   rotation, land within a few pixels of each other (translation between frames moves a point little),
   a wrong match anywhere in the image; :func:`track_jumps` and :func:`split_tracks` find where a track
   jumps to another feature (a reused id) and make the stretch after it a track of its own.
4. :func:`triangulate_tracks`: each track's landmark from its rays, given a trajectory guess and the
   rig, by the midpoint method (the point nearest all rays in the least-squares sense; Hartley and
   Sturm, "Triangulation", CVIU 1997), and its inverse depth along its reference ray as
   :class:`~torchspline.residuals.InverseDepthReprojectionResidual` parametrises it.

The modules, each building on the ones before it: :mod:`~torchspline.fusion.gravity` (1, 2),
:mod:`~torchspline.fusion.outliers` (3), :mod:`~torchspline.fusion.triangulation` (4),
:mod:`~torchspline.fusion.window` (one window in closed form, :func:`closed_form_initialisation`) and
:mod:`~torchspline.fusion.recording` (a whole recording, :func:`initialise_recording`).
"""

from __future__ import annotations

from .gravity import FusionInitialisationError, attitude_from_gravity, gravity_in_imu
from .outliers import consistent_observations, split_tracks, track_jumps
from .recording import RecordingInitialisation, initialise_recording
from .triangulation import Triangulation, triangulate_tracks
from .window import WindowInitialisation, closed_form_initialisation

__all__ = [
    "FusionInitialisationError",
    "gravity_in_imu",
    "attitude_from_gravity",
    "Triangulation",
    "triangulate_tracks",
    "WindowInitialisation",
    "closed_form_initialisation",
    "RecordingInitialisation",
    "initialise_recording",
    "consistent_observations",
    "split_tracks",
    "track_jumps",
]
