"""Small linear algebra and the SO(3)/SE(3) exponentials on components ("structure of arrays").

A 3-vector is a tuple of 3 tensors and a 3x3 matrix a row-major tuple of 9 tensors, all of one shape.
Every operation is then elementwise, which is what lets torch.compile fuse a whole spline evaluation
into one loop with no intermediate buffers (measured in ``benchmarks/spline_eval.py``: the same
arithmetic on ``(..., 3, 3)`` tensors with ``torch.stack``/``torch.cat`` compiles to a kernel several
times slower). :mod:`torchspline.lie` wraps these functions for ``(..., 3)`` and ``(..., 3, 3)`` tensors,
so there is one implementation of each formula.
"""

from __future__ import annotations

import torch

Vec3 = tuple[torch.Tensor, torch.Tensor, torch.Tensor]
Mat3 = tuple[torch.Tensor, ...]  # 9 entries, row-major


# Products, quotients and sums with Python numbers in the exponential and logarithm, through the Scalar
# overloads of the aten operators. Python's operators reach the Tensor overloads with the number wrapped
# in a tensor, which inside forward mode (the solvers' jacfwd through a term: an extrinsic's exponential,
# a pose residual's logarithm) gets a zero tangent whose shape torch 2.13 computes through Python meta
# functions, 100-200 us an operation against 6 us this way (benchmarks/linearisation.py (a)). The same
# values to the last bit: the same operations in the same order.
_times = torch.ops.aten.mul.Scalar
_over = torch.ops.aten.div.Scalar
_plus = torch.ops.aten.add.Scalar


def small_angle_threshold(dtype: torch.dtype) -> float:
    """theta**2 below which Taylor series replace closed forms.

    The series are kept to the theta**4 term, so their truncation error is about theta**6 / 5040:
    1e-20 at the float64 threshold and 1e-13 at the float32 one, below either dtype's resolution.
    """
    return 1e-5 if dtype == torch.float64 else 1e-3


def dot(a: Vec3, b: Vec3) -> torch.Tensor:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def add(a: Vec3, b: Vec3) -> Vec3:
    return a[0] + b[0], a[1] + b[1], a[2] + b[2]


def sub(a: Vec3, b: Vec3) -> Vec3:
    return a[0] - b[0], a[1] - b[1], a[2] - b[2]


def scale(k: torch.Tensor, a: Vec3) -> Vec3:
    return k * a[0], k * a[1], k * a[2]


def axpy(k: torch.Tensor, a: Vec3, b: Vec3) -> Vec3:
    """``k * a + b``."""
    return k * a[0] + b[0], k * a[1] + b[1], k * a[2] + b[2]


def cross(a: Vec3, b: Vec3) -> Vec3:
    return a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]


def matvec(m: Mat3, v: Vec3) -> Vec3:
    return tuple(m[3 * i] * v[0] + m[3 * i + 1] * v[1] + m[3 * i + 2] * v[2] for i in range(3))  # type: ignore[return-value]


def mat_t_vec(m: Mat3, v: Vec3) -> Vec3:
    return tuple(m[i] * v[0] + m[3 + i] * v[1] + m[6 + i] * v[2] for i in range(3))  # type: ignore[return-value]


def matmul(a: Mat3, b: Mat3) -> Mat3:
    return tuple(a[3 * i] * b[j] + a[3 * i + 1] * b[3 + j] + a[3 * i + 2] * b[6 + j] for i in range(3) for j in range(3))


def exp_coefficients(theta2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    r""":math:`a = \sin\theta/\theta`, :math:`b = (1-\cos\theta)/\theta^2`, :math:`c = (\theta-\sin\theta)/\theta^3`
    from :math:`\theta^2`, with Taylor series below :func:`small_angle_threshold` and a safe argument
    in the unused branch (``torch.where`` differentiates both)."""
    small = theta2 < small_angle_threshold(theta2.dtype)
    safe2 = torch.where(small, torch.ones_like(theta2), theta2)
    theta = safe2.sqrt()
    sin = theta.sin()
    half_theta = _times(theta, 0.5)
    half_sinc = torch.sin(half_theta) / half_theta  # b = half_sinc**2 / 2 has no cancellation
    t4 = theta2 * theta2
    a = torch.where(small, 1.0 - _over(theta2, 6.0) + _over(t4, 120.0), sin / theta)
    b = torch.where(small, 0.5 - _over(theta2, 24.0) + _over(t4, 720.0), _times(half_sinc, 0.5) * half_sinc)
    c = torch.where(small, 1.0 / 6.0 - _over(theta2, 120.0) + _over(t4, 5040.0), (theta - sin) / (safe2 * theta))
    return a, b, c


def rotation_from_coefficients(w: Vec3, a: torch.Tensor, b: torch.Tensor, theta2: torch.Tensor) -> Mat3:
    """Rodrigues: ``R = cos(theta) I + a [w]x + b w w^T`` with ``cos(theta) = 1 - b theta^2``."""
    x, y, z = w
    cos = 1.0 - b * theta2
    ax, ay, az = a * x, a * y, a * z
    bx, by = b * x, b * y
    bxy, bxz, byz = bx * y, bx * z, by * z
    return (
        cos + bx * x, bxy - az, bxz + ay,
        bxy + az, cos + by * y, byz - ax,
        bxz - ay, byz + ax, cos + b * z * z,
    )  # fmt: skip


def exp_so3(w: Vec3) -> Mat3:
    theta2 = dot(w, w)
    a, b, _ = exp_coefficients(theta2)
    return rotation_from_coefficients(w, a, b, theta2)


def exp_se3(upsilon: Vec3, w: Vec3) -> tuple[Mat3, Vec3]:
    """``exp([upsilon, w])`` as rotation and translation ``V upsilon``."""
    theta2 = dot(w, w)
    a, b, c = exp_coefficients(theta2)
    w_x_u = cross(w, upsilon)
    translation = add(upsilon, add(scale(b, w_x_u), scale(c, cross(w, w_x_u))))
    return rotation_from_coefficients(w, a, b, theta2), translation


def log_so3(m: Mat3) -> Vec3:
    """Rotation vector of a rotation matrix, angle in [0, pi] (see :func:`torchspline.lie.log_so3`)."""
    dtype = m[0].dtype
    tiny = torch.finfo(dtype).tiny
    v = (_times(m[7] - m[5], 0.5), _times(m[2] - m[6], 0.5), _times(m[3] - m[1], 0.5))
    cos = _times(_plus(m[0] + m[4] + m[8], -1.0), 0.5)
    s2 = dot(v, v)
    sin = s2.clamp_min(tiny).sqrt()  # clamped: finite gradient even at exactly 0 or pi
    theta = torch.atan2(sin, cos)
    # Regular and small-angle branch: w = v theta / sin(theta), with asin(s)/s = 1 + s^2/6 + 3 s^4/40.
    small = (s2 < small_angle_threshold(dtype)) & (cos > 0)
    ratio = torch.where(small, _plus(_over(s2, 6.0), 1.0) + _times(s2, 0.075) * s2, theta / torch.where(small, torch.ones_like(sin), sin))
    # Near-pi branch: a a^T = (sym(R) - cos I) / (1 - cos); the axis is the column with the largest
    # diagonal entry (>= 1/3) over its square root, signed by v.
    near_pi = cos < -0.5
    inv = torch.where(near_pi, 1.0 - cos, torch.ones_like(cos)).reciprocal()
    b00, b11, b22 = (m[0] - cos) * inv, (m[4] - cos) * inv, (m[8] - cos) * inv
    b01, b02, b12 = _times(m[1] + m[3], 0.5) * inv, _times(m[2] + m[6], 0.5) * inv, _times(m[5] + m[7], 0.5) * inv
    use0 = (b00 >= b11) & (b00 >= b22)
    use1 = ~use0 & (b11 >= b22)
    pivot = torch.where(use0, b00, torch.where(use1, b11, b22)).clamp_min(tiny).sqrt()
    axis = tuple(
        torch.where(use0, c0, torch.where(use1, c1, c2)) / pivot for c0, c1, c2 in ((b00, b01, b02), (b01, b11, b12), (b02, b12, b22))
    )
    sign = torch.where(dot(axis, v) < 0, -theta, theta)  # type: ignore[arg-type]
    return tuple(torch.where(near_pi, sign * a, ratio * vi) for a, vi in zip(axis, v))  # type: ignore[return-value]


def log_se3(m: Mat3, t: Vec3) -> tuple[Vec3, Vec3]:
    """``[upsilon, w]`` of a rigid transform (see :func:`torchspline.lie.log_se3_parts`)."""
    w = log_so3(m)
    theta2 = dot(w, w)
    small = theta2 < small_angle_threshold(theta2.dtype)
    safe2 = torch.where(small, torch.ones_like(theta2), theta2)
    half = 0.5 * safe2.sqrt()
    e = torch.where(
        small,
        1.0 / 12.0 + theta2 / 720.0 + theta2 * theta2 / 30240.0,
        (1.0 - half * torch.cos(half) / torch.sin(half)) / safe2,
    )
    w_x_t = cross(w, t)
    upsilon = add(axpy(torch.full_like(theta2, -0.5), w_x_t, t), scale(e, cross(w, w_x_t)))
    return upsilon, w


def unbind_vec(x: torch.Tensor) -> Vec3:
    """``(..., 3)`` tensor to components."""
    return x.unbind(-1)  # type: ignore[return-value]


def unbind_mat(x: torch.Tensor) -> Mat3:
    """``(..., 3, 3)`` tensor to row-major components."""
    return x.flatten(-2).unbind(-1)


def stack_vec(v: Vec3) -> torch.Tensor:
    return torch.stack(v, dim=-1)


def stack_mat(m: Mat3) -> torch.Tensor:
    return torch.stack(m, dim=-1).unflatten(-1, (3, 3))
