"""Shared test helpers: random trajectories, pose distances and independent reference splines.

The references share no code with torchspline: the basis comes from the Cox-de Boor recursion, the
exponential from a plain Taylor series with scaling and squaring, and the logarithm from kornia's ``Se3``/``So3``.
"""

from __future__ import annotations

import math

import torch
from kornia.geometry.liegroup import Se3, So3

from torchspline.lie import exp_se3, log_se3
from torchspline.records import ImuMeasurements
from torchspline.solvers._system import _global_parameters, _linearise


def random_walk_poses(
    k: int, *, step: float = 0.3, seed: int = 0, batch: tuple[int, ...] = (), dtype: torch.dtype = torch.float64
) -> torch.Tensor:
    """``(*batch, k, 4, 4)`` poses whose consecutive relative motions are random of size ~step."""
    gen = torch.Generator().manual_seed(seed)
    steps = step * torch.randn(*batch, k, 6, generator=gen, dtype=torch.float64)
    poses = [exp_se3(steps[..., 0, :] * 5.0)]
    for i in range(1, k):
        poses.append(poses[-1] @ exp_se3(steps[..., i, :]))
    return torch.stack(poses, dim=-3).to(dtype)


def motion_poses(k: int, motion: str, *, batch: tuple[int, ...] = (), seed: int = 0) -> torch.Tensor:
    """``(*batch, k, 4, 4)`` float64 control poses for the spline tests' three motions: ``"random"``
    (:func:`random_walk_poses`, step 0.6), ``"still"`` (all the same pose: every relative vector zero,
    the small-angle branches) and ``"near_pi"`` (3 rad about x and 0.2 along it between neighbours)."""
    if motion == "random":
        return random_walk_poses(k, step=0.6, seed=seed, batch=batch)
    if motion == "still":
        return exp_se3(torch.tensor([0.3, -0.2, 0.1, 0.4, 0.5, -0.6], dtype=torch.float64)).expand(*batch, k, 4, 4)
    if motion != "near_pi":
        raise ValueError(f"expected motion 'random', 'still' or 'near_pi', got {motion!r}")
    turns = torch.zeros(*batch, k, 6, dtype=torch.float64)
    turns[..., 3] = 3.0 * torch.arange(k, dtype=torch.float64)
    turns[..., 0] = 0.2 * torch.arange(k, dtype=torch.float64)
    return exp_se3(turns)


def pose_error(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Largest ``|log(a^-1 b)|`` over all leading dims, in float64."""
    a, b = a.to(torch.float64), b.to(torch.float64)
    return log_se3(torch.linalg.inv(a) @ b).abs().max()


def cox_de_boor(t: float, k: int, order: int, t0: float, dt: float) -> float:
    """Basis function of control point ``k`` at time ``t`` (knots ``t0 + (i - order + 1) dt``)."""
    knots = [t0 + (i - order + 1) * dt for i in range(k + order + 1)]

    def rec(i: int, p: int) -> float:
        if p == 1:
            return 1.0 if knots[i] <= t < knots[i + 1] else 0.0
        left = (t - knots[i]) / (knots[i + p - 1] - knots[i]) * rec(i, p - 1)
        right = (knots[i + p] - t) / (knots[i + p] - knots[i + 1]) * rec(i + 1, p - 1)
        return left + right

    return rec(k, order)


def _hat6(xi: torch.Tensor) -> torch.Tensor:
    w = [float(x) for x in xi[3:]]
    m = torch.zeros(4, 4, dtype=torch.float64)
    m[:3, :3] = torch.tensor([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]], dtype=torch.float64)
    m[:3, 3] = xi[:3].detach()
    return m


def expm(a: torch.Tensor) -> torch.Tensor:
    """Matrix exponential by scaling and squaring of a 30-term Taylor series.

    Written here instead of ``torch.linalg.matrix_exp``, whose float64 result was measured off by
    1e-10 (determinant 1 - 8e-12) for some rotation generators of norm below 1.
    """
    squarings = max(0, math.ceil(math.log2(max(a.abs().sum().item(), 1e-300) / 0.01)))
    x = a / 2**squarings
    term = torch.eye(a.shape[-1], dtype=a.dtype)
    total = term.clone()
    for n in range(1, 30):
        term = term @ x / n
        total = total + term
    for _ in range(squarings):
        total = total @ total
    return total


def reference_pose(poses: torch.Tensor, t: float, order: int, t0: float, dt: float, split: bool) -> torch.Tensor:
    """The pose of a cumulative spline through control ``poses`` (K, 4, 4) at time ``t``, naively."""
    poses = poses.to(torch.float64)
    k_total = poses.shape[0]
    s = int((t - t0) // dt)
    weights = [cox_de_boor(t, k, order, t0, dt) for k in range(k_total)]
    cumulative = [sum(weights[k:]) for k in range(k_total)]
    rotation = poses[s, :3, :3].clone()
    pose = poses[s].clone()
    for j in range(1, order):
        a, b = poses[s + j - 1], poses[s + j]
        lam = cumulative[s + j]
        if split:
            omega = So3.from_matrix(a[:3, :3].T @ b[:3, :3]).log().detach()
            rotation = rotation @ expm(_hat6(torch.cat([torch.zeros(3, dtype=omega.dtype), lam * omega]))[:3, :3])
        else:
            xi = Se3.from_matrix(torch.linalg.inv(a) @ b).log().detach()
            pose = pose @ expm(_hat6(lam * xi))
    if split:
        pose = torch.eye(4, dtype=torch.float64)
        pose[:3, :3] = rotation
        pose[:3, 3] = sum(weights[k] * poses[k, :3, 3] for k in range(k_total))
    return pose


# EuRoC's sensors, shared by the sensor tests: the ADIS16448's noise densities and cam0's calibration.
EUROC_IMU_NOISE = dict(
    accelerometer_noise_density=2.0e-3,
    accelerometer_random_walk=3.0e-3,
    gyroscope_noise_density=1.7e-4,
    gyroscope_random_walk=2.0e-5,
    update_rate=200.0,
)
EUROC_CAM0 = dict(intrinsics=[458.654, 457.296, 367.215, 248.375], coeffs=[-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05])


def masked_garbage(imu: ImuMeasurements, every: int = 7) -> tuple[ImuMeasurements, ImuMeasurements]:
    """``imu`` with every ``every``-th sample replaced by nonsense (30 rad/s, 300 m/s²) and masked absent,
    and ``imu`` without those samples: a function that honours the mask gives the same answer on both."""
    absent = torch.zeros_like(imu.t_s, dtype=torch.bool)
    absent[every // 2 :: every] = True
    gyroscope, accelerometer = imu.gyroscope.clone(), imu.accelerometer.clone()
    gyroscope[absent], accelerometer[absent] = 30.0, 300.0
    removed = ImuMeasurements(imu.t_s[~absent], imu.gyroscope[~absent], imu.accelerometer[~absent])
    return ImuMeasurements(imu.t_s, gyroscope, accelerometer, ~absent), removed


def assert_same_systems(objective, spline, closed, forward, tolerance: float = 1e-12):
    """The Gauss-Newton systems of the solver terms ``closed`` (a closed-form linearisation) and
    ``forward`` (the same residuals by forward mode) agree to ``tolerance`` of each part's largest entry."""
    globals_ = _global_parameters(objective, spline)
    with torch.no_grad():
        got = _linearise(objective, spline, [closed], globals_)
        expected = _linearise(objective, spline, [forward], globals_)
    assert got[5] == expected[5]
    for a, b in zip((got[0].band, *got[1:5]), (expected[0].band, *expected[1:5])):
        assert (a - b).abs().max() <= tolerance * b.abs().max()


def reweighted_by_kernel(module, kernel, evaluate):
    """``evaluate()`` (a residual module's residuals ``(..., d)``) with ``module.kernel`` off, weighted
    by ``sqrt(rho')`` of ``kernel`` at their value, the weight held constant: forward mode through it
    gives ``RobustKernel.linearised``'s rows for kernels with ``rho'' <= 0`` (Huber, Cauchy); with no
    kernel, the residuals themselves."""
    module.kernel = None
    try:
        plain = evaluate()
    finally:
        module.kernel = kernel
    if kernel is None:
        return plain
    return plain * kernel.derivatives(plain.detach().square().sum(-1, keepdim=True))[0].sqrt()


class _NoLibrary:
    """Stands in for ``torchspline._native._library``: any C function looked up fails the test."""

    def __getattr__(self, name):
        raise AssertionError(f"the C loop {name} ran")


def torch_code_only(monkeypatch) -> None:
    """Switch the C loops off (``TORCHSPLINE_NATIVE=0``), with a library stub that fails the test if one
    runs anyway: what follows runs the torch code that a CUDA device runs."""
    monkeypatch.setenv("TORCHSPLINE_NATIVE", "0")
    from torchspline import _native

    monkeypatch.setattr(_native, "_library", _NoLibrary())


class CountingLibrary:
    """A compiled library (``torchspline._native._library``) that counts the calls of each C function,
    in ``calls``: for tests that must see which C loops ran."""

    def __init__(self, library):
        self.library, self.calls = library, []

    def __getattr__(self, name):
        self.calls.append(name)
        return getattr(self.library, name)
