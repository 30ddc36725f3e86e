"""The gate against gross tracking outliers before anything is estimated (:func:`consistent_observations`)."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from .._preintegration import (
    _queries,
    _rotations,
    _rotations_at,
    _samples,
)
from ..errors import ShapeError
from ..records import FeatureTracks, ImuMeasurements
from ..rig import CameraRig

__all__ = ["consistent_observations", "split_tracks", "track_jumps"]


@torch.no_grad()
def consistent_observations(
    imu: ImuMeasurements,
    tracks: FeatureTracks,
    rig: CameraRig,
    *,
    gate_factor: float = 8.0,
    min_gate_px: float = 15.0,
    references: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    r"""The observations consistent with their track's neighbours under the gyroscope's rotation.

    For consecutive rays :math:`a, b` of a track (references included, in time order) the pixel of
    :math:`a` moved by the rotation alone, :math:`\hat u_b = \pi(R_{ci} R_0(t_b)^\top R_0(t_a) R_{ic}\,
    \pi^{-1}(u_a))` with :math:`R_0` the integrated gyroscope at the rows' exposure times, differs from
    :math:`u_b` by the parallax of the translation between the frames (a few pixels at 20 Hz); a pair is
    inconsistent beyond ``max(min_gate_px, gate_factor × median)`` of these distances. An observation is
    rejected when both its pairs are inconsistent, or, at either end of its track, when its one pair is
    and its neighbour's other pair is not (then the end, not the neighbour, is the odd one; a track of
    two inconsistent rays loses its observation). A rejected reference rejects its whole track (the
    others are parametrised on it), unless ``references``. Rays whose exposure lies outside the IMU
    samples are kept.

    Args:
        imu: unbatched IMU samples (the gyroscope; its bias matters little over a frame interval); those
            its mask marks absent are left out.
        tracks: unbatched feature tracks.
        rig: the camera rig (intrinsics, ``T_cam_imu``, time shift, line delay).
        gate_factor: the gate in medians of the pair distances.
        min_gate_px: the smallest gate, px.
        references: return the references' verdicts apart, and the observations' own.

    Returns:
        bool ``(O,)``: True for the observations kept (``tracks.mask`` is not consulted); with
        ``references``, ``(observations (O,), references (L,))``, each observation judged on its own
        pairs only (a caller can anchor a track whose reference failed on another of its rays).

    Raises:
        ShapeError: batched tracks.
    """
    pairs = _Pairs.of(imu, tracks, rig, gate_factor, min_gate_px)
    bad_prev, bad_next, has_prev, has_next = pairs.bad_prev, pairs.bad_next, pairs.has_prev, pairs.has_next
    successor, predecessor, count = pairs.successor, pairs.predecessor, pairs.count
    # The neighbour's other pair: consistent (False) or inconsistent, and missing (a two-ray track) counts as inconsistent.
    next_other_bad = torch.where(has_next, bad_next[successor.clamp(min=0)] | ~has_next[successor.clamp(min=0)], torch.ones_like(has_next))
    prev_other_bad = torch.where(
        has_prev, bad_prev[predecessor.clamp(min=0)] | ~has_prev[predecessor.clamp(min=0)], torch.ones_like(has_prev)
    )
    rejected = (bad_prev & bad_next) | (bad_next & ~has_prev & ~next_other_bad) | (bad_prev & ~has_next & ~prev_other_bad)
    # A two-ray track whose pair is inconsistent: neither end can be blamed, so its observation goes.
    rejected |= bad_prev & ~has_next & prev_other_bad & ~has_prev[predecessor.clamp(min=0)]
    reference_rejected = rejected[:count]
    if references:
        return ~rejected[count:], ~reference_rejected
    return ~rejected[count:] & ~reference_rejected[tracks.landmark]


class _Pairs(NamedTuple):
    """The gyroscope-rotation test of consecutive rays of each track (:func:`consistent_observations`),
    per ray ``(R,)``, the references first (``count`` of them), then the observations: its pair with its
    predecessor (``bad_prev``) or successor (``bad_next``) inconsistent, whether it has them, their
    indices (-1: none), and its pair with its predecessor's distance over the gate times the frame
    intervals between them (``prev_over_gate``; 0 for a first ray or one outside the IMU's samples)."""

    bad_prev: torch.Tensor
    bad_next: torch.Tensor
    has_prev: torch.Tensor
    has_next: torch.Tensor
    predecessor: torch.Tensor
    successor: torch.Tensor
    count: int
    prev_over_gate: torch.Tensor

    @staticmethod
    def of(imu: ImuMeasurements, tracks: FeatureTracks, rig: CameraRig, gate_factor: float, min_gate_px: float) -> _Pairs:
        if tracks.t_cam_s.ndim != 1:
            raise ShapeError(f"tracks.t_cam_s must have shape (O,) (unbatched tracks), got {tuple(tracks.t_cam_s.shape)}")
        f64 = torch.float64
        count = tracks.reference_t_cam_s.shape[-1]
        pixels = torch.cat([tracks.reference_pixels, tracks.pixels]).to(f64)
        track = torch.cat([torch.arange(count, device=tracks.landmark.device), tracks.landmark])
        t_ray = rig.exposure_time(torch.cat([tracks.reference_t_cam_s, tracks.t_cam_s]), pixels[:, 1]).detach()
        imu = imu.present()
        t = imu.t_s
        gyroscope = imu.gyroscope.to(f64)
        covered = (t_ray >= t[0]) & (t_ray <= t[-1])
        rotation_ray = _rotations_at(_queries(t, t_ray.clamp(t[0], t[-1])), gyroscope, _rotations(_samples(t), gyroscope))
        cam_imu = rig.T_cam_imu().detach().to(f64)
        rotation_ci = cam_imu[:3, :3]
        ray_start = rotation_ray @ (rotation_ci.T @ rig.camera.unproject(pixels).detach().to(f64).unsqueeze(-1))  # (R, 3, 1)

        # Rays by track, then time; pairs of neighbours within a track.
        by_time = torch.argsort(t_ray, stable=True)
        order = by_time[torch.argsort(track[by_time], stable=True)]
        same = track[order[1:]] == track[order[:-1]]
        a, b = order[:-1][same], order[1:][same]
        moved = rotation_ci @ rotation_ray[b].mT @ ray_start[a]
        predicted, valid = rig.camera.project(moved.squeeze(-1))
        distance = torch.where(valid, (predicted.detach() - pixels[b]).norm(dim=-1), torch.full_like(t_ray[b], math.inf))
        both_covered = covered[a] & covered[b]
        if bool(both_covered.any()):
            gate = max(min_gate_px, gate_factor * float(distance[both_covered & torch.isfinite(distance)].median()))
        else:
            gate = math.inf
        bad = (distance > gate) & both_covered  # (P,)

        rays = len(t_ray)
        bad_next = torch.zeros(rays, dtype=torch.bool, device=t_ray.device)  # pair (ray, its successor) inconsistent
        bad_prev = torch.zeros(rays, dtype=torch.bool, device=t_ray.device)
        has_next = torch.zeros(rays, dtype=torch.bool, device=t_ray.device)
        has_prev = torch.zeros(rays, dtype=torch.bool, device=t_ray.device)
        bad_next[a], bad_prev[b], has_next[a], has_prev[b] = bad, bad, True, True
        successor = torch.full((rays,), -1, dtype=torch.int64, device=t_ray.device)
        predecessor = torch.full((rays,), -1, dtype=torch.int64, device=t_ray.device)
        successor[a], predecessor[b] = b, a
        # Each ray's pair with its predecessor in gates scaled by its frame intervals: the translation's
        # parallax grows with the time between the two rays, over a track's gap too.
        interval = (t_ray[b] - t_ray[a]).median().clamp_min(1e-9) if len(a) else t_ray.new_ones(())
        over = torch.zeros(rays, dtype=distance.dtype, device=t_ray.device)
        over[b] = torch.where(both_covered, distance / (gate * ((t_ray[b] - t_ray[a]) / interval).clamp_min(1.0)), 0.0)
        return _Pairs(bad_prev, bad_next, has_prev, has_next, predecessor, successor, count, over)


# A jump lies this many (scaled) gates away: EuRoC imu_april's corners moved up to 1.06 gates between
# consecutive frames in its fastest motion (at 1 gate 14 of its tracks split at 52-72 s, 12 of them in
# one frame; ATE 8.4 -> 8.6 mm, the landmarks 2.4 -> 2.7 mm from the grid); at 3 none is, and 415 of the
# review's 489 reused ids are found (438 at 1). Simulated 10 s with 30 % wrong matches (seeds 0-2) sit
# on a knife's edge either way: 2.4 m, 7.0 mm (its windows failed), 8.2 mm at 3; 2.0 m, 4.8, 6.8 mm at 1;
# 2.4 m, 4.9, 8.2 mm unsplit.
_JUMP_GATES = 3.0


@torch.no_grad()
def track_jumps(
    imu: ImuMeasurements, tracks: FeatureTracks, rig: CameraRig, *, gate_factor: float = 8.0, min_gate_px: float = 15.0
) -> torch.Tensor:
    """The observations where a track jumps to another feature: its pair with the previous ray lies
    beyond three of :func:`consistent_observations`' gates (``_JUMP_GATES``), multiplied by the frame
    intervals between the two, as a track that comes back after a gap has moved by more parallax, while that
    ray's pair before it and this observation's pair after it are consistent, so two stretches of the
    track agree within themselves and not with each other (a tracker that gives an ended track's id to
    a new feature, or a track that slides onto another one), not one odd observation between two good
    ones.

    Returns:
        bool ``(O,)``: True for the first observation of each stretch after a jump (:func:`split_tracks`
        makes it the reference of a new track).
    """
    pairs = _Pairs.of(imu, tracks, rig, gate_factor, min_gate_px)
    before = pairs.predecessor.clamp(min=0)
    jumped = pairs.prev_over_gate > _JUMP_GATES
    jump = jumped & pairs.has_prev & pairs.has_prev[before] & ~pairs.bad_prev[before] & pairs.has_next & ~pairs.bad_next
    return jump[pairs.count :]


def split_tracks(tracks: FeatureTracks, starts: torch.Tensor) -> tuple[FeatureTracks, torch.Tensor, torch.Tensor]:
    """Unbatched ``tracks`` with each observation of ``starts`` (bool ``(O,)``) made the reference of a new
    track (landmark ``L``, ``L + 1``, ... in observation order), which takes the later observations of
    its track up to the next start.

    Returns:
        ``(tracks, kept, origin)``: the new tracks; which of the input's observations are its
        observations, int64 ``(O - starts.sum(),)`` (the starts are references now); and the input's
        track each of its tracks comes from, int64 ``(L + starts.sum(),)``.
    """
    count = tracks.reference_t_cam_s.shape[-1]
    observations = len(tracks.t_cam_s)
    first = starts.nonzero().squeeze(-1)
    if first.numel() == 0:
        return tracks, torch.arange(observations, device=tracks.landmark.device), torch.arange(count, device=tracks.landmark.device)
    order = torch.argsort(tracks.t_cam_s, stable=True)
    order = order[torch.argsort(tracks.landmark[order], stable=True)]  # by track, then time
    new_id = torch.full((observations,), -1, dtype=torch.int64, device=tracks.landmark.device)
    new_id[first] = count + torch.arange(first.numel(), device=first.device)
    # Along each track in time order, the id of its latest start so far (-1 before the first).
    ids = new_id[order]
    position = torch.arange(observations, device=ids.device)
    latest = torch.where(ids >= 0, position, torch.full_like(position, -1)).cummax(0).values
    track_start = torch.ones(observations, dtype=torch.bool, device=ids.device)
    track_start[1:] = tracks.landmark[order[1:]] != tracks.landmark[order[:-1]]
    begins = torch.where(track_start, position, torch.zeros_like(position)).cummax(0).values  # the track's first position
    inside = latest >= begins
    landmark = tracks.landmark.clone()
    landmark[order] = torch.where(inside, ids[latest.clamp(min=0)], tracks.landmark[order])
    kept = (~starts).nonzero().squeeze(-1)
    split = FeatureTracks(
        tracks.t_cam_s[kept],
        tracks.pixels[kept],
        landmark[kept],
        torch.cat([tracks.reference_t_cam_s, tracks.t_cam_s[first]]),
        torch.cat([tracks.reference_pixels, tracks.pixels[first]]),
        None if tracks.mask is None else tracks.mask[kept],
    )
    origin = torch.cat([torch.arange(count, device=first.device), tracks.landmark[first]])
    return split, kept, origin
