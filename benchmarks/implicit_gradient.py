"""What a gradient through the fit costs: the solve against the implicit and unrolled backward passes.

Work: IMU-to-mocap problems (``torchspline.sim.mocap_scenario``, 200 Hz IMU, 100 Hz poses, 0.05 s
knots; spline, ``T_body_imu``, time shift, biases and gravity unknown) of 2 s and 10 s. The inputs are
four log noise weights; the loss a sum of fitted quantities (as in tests/test_implicit.py). Timed once
each (seconds-long calls): the Levenberg-Marquardt solve from the pose-fit start; the implicit backward
with the exact Hessian (CG, Gauss-Newton preconditioned) and with the Gauss-Newton Hessian; three
unrolled Gauss-Newton steps forward and backward.

Run: ``python benchmarks/implicit_gradient.py [duration_s ...]`` (default 2 10).
"""

from __future__ import annotations

import copy
import sys

import torch
from common import cpu_name, timed
from torch import nn

from torchspline import ConstantBias, Gravity, ImuModel
from torchspline.fit import fit_pose_spline
from torchspline.lie import log_so3
from torchspline.sim import mocap_scenario
from torchspline.solvers import call_with_parameters, levenberg_marquardt, unrolled_gauss_newton

F64 = torch.float64


class Objective(nn.Module):
    def __init__(self, trajectory, imu) -> None:
        super().__init__()
        self.trajectory = trajectory
        self.imu = imu


def problem(duration_s: float, device: torch.device | str = "cpu"):
    """``(make_objective, terms_of_phi, rows, knots)`` of a ``duration_s`` problem on ``device``."""
    scenario = mocap_scenario(duration_s=duration_s, seed=3)
    spline, _ = fit_pose_spline(scenario.t_poses_s, scenario.T_world_body, dt=0.05)
    spline = spline.to(device)
    lo, hi = spline.time_range
    keep = (scenario.imu_data.t_s > lo + 0.05) & (scenario.imu_data.t_s < hi - 0.05)
    data = scenario.imu_data
    t_imu, gyroscope, accelerometer = (x[keep].to(device) for x in (data.t_s, data.gyroscope, data.accelerometer))
    t_poses, measured = scenario.t_poses_s.to(device), scenario.T_world_body.to(device)

    def make():
        imu = ImuModel(
            scenario.imu.noise,
            gravity=Gravity(torch.tensor([0.0, 0.0, -9.80665], dtype=F64)),
            gyroscope_bias=ConstantBias(torch.zeros(3, dtype=F64)),
            accelerometer_bias=ConstantBias(torch.zeros(3, dtype=F64)),
            T_body_imu=torch.eye(4, dtype=F64),
            estimate_extrinsic=True,
            estimate_timeshift=True,
        )
        return Objective(copy.deepcopy(spline), imu.to(device))

    def terms(phi):
        def pose_term(obj, trajectory):
            pose = trajectory.evaluate(t_poses, derivatives=0).pose
            position = (pose[..., :3, 3] - measured[:, :3, 3]) / 5e-4 * phi[0].exp()
            rotation = log_so3(measured[:, :3, :3].mT @ pose[..., :3, :3]) / 2e-3 * phi[1].exp()
            return torch.cat([position, rotation], -1)

        def imu_term(obj, trajectory):
            r_gyroscope, r_accelerometer = obj.imu.residuals(trajectory, t_imu, gyroscope, accelerometer)
            return torch.cat([r_gyroscope * phi[2].exp(), r_accelerometer * phi[3].exp()], -1)

        return [pose_term, imu_term]

    return make, terms, len(t_imu) + len(scenario.t_poses_s), spline.num_knots


def loss(objective, parameters):
    def of(obj):
        position = obj.trajectory.evaluate(torch.tensor([0.7, 1.3], dtype=F64), derivatives=0).pose[..., :3, 3]
        return position.sum() + 10 * obj.imu.gyroscope_bias.value.sum()

    return call_with_parameters(objective, parameters, of)


def main(durations: list[float]) -> None:
    print(f"{cpu_name()}, {torch.get_num_threads()} threads, torch {torch.__version__}")
    print("| recording | rows | knots | solve (s) | iterations | implicit bwd, exact (s) | Gauss-Newton (s) | 3 unrolled, fwd + bwd (s) |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for duration in durations:
        make, terms, rows, knots = problem(duration)
        phi = torch.zeros(4, dtype=F64, requires_grad=True)
        objective = make()
        t_solve, result = timed(
            lambda: levenberg_marquardt(objective, objective.trajectory, terms(phi), max_iterations=40, tolerance=1e-12)
        )
        backward = {}
        for hessian in ("exact", "gauss-newton"):
            solved = copy.deepcopy(objective)

            def implicit(solved=solved, hessian=hessian):
                from torchspline.solvers import implicit_parameters

                parameters = implicit_parameters(solved, solved.trajectory, terms(phi), hessian=hessian)
                return torch.autograd.grad(loss(solved, parameters), phi)

            backward[hessian], _ = timed(implicit)
        fresh = make()

        def unrolled():
            out = unrolled_gauss_newton(fresh, fresh.trajectory, terms(phi), iterations=3)
            return torch.autograd.grad(loss(fresh, out.parameters), phi)

        t_unrolled, _ = timed(unrolled)
        print(
            f"| {duration:.0f} s | {rows} | {knots} | {t_solve:.2f} | {result.iterations} | {backward['exact']:.2f} | "
            f"{backward['gauss-newton']:.2f} | {t_unrolled:.2f} |"
        )


if __name__ == "__main__":
    main([float(a) for a in sys.argv[1:]] or [2.0, 10.0])
