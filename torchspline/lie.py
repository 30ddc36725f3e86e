r"""Exponential and logarithm maps of SO(3) and SE(3), and the few group operations splines need.

Conventions (also in ``docs/conventions.rst``; every module of torchspline follows them):

* Tangent vectors of SE(3) are ordered :math:`\xi = [\upsilon, \omega]`, translation first, as in
  Sophus and kornia's ``Se3``. A rotation vector :math:`\omega` has angle :math:`|\omega|` (radians).
* Poses are ``(..., 4, 4)`` homogeneous matrices acting on column vectors; ``T_a_b`` maps points of
  frame ``b`` into frame ``a``. Rotations are ``(..., 3, 3)`` matrices. Quaternions appear only at file
  boundaries (the readers and writers of trajectory files), never here.
* ``exp`` is the matrix exponential of the hat of the tangent vector; ``log`` is its inverse with
  :math:`|\omega| \in [0, \pi]`. At exactly :math:`|\omega| = \pi` the two rotation vectors
  :math:`\pm\pi a` are equally valid; ``log`` returns the one whose axis has a non-negative dot
  product with :math:`\mathrm{vee}(R - R^\top)` (either may come back when that product is zero).
* Perturbations are applied on the left, :math:`T \leftarrow \exp(\delta)\,T`, wherever torchspline
  optimises a pose.

Numerics. Every coefficient with a removable singularity at :math:`\theta = 0` switches to its Taylor
series below a per-dtype threshold, and the unused branch of each ``torch.where`` is fed a safe
argument so that its gradient is finite too (``torch.where`` differentiates both branches). ``log``
has its own branch near :math:`\pi`, where :math:`\mathrm{vee}(R - R^\top) = 2 \sin\theta\, a` loses
the axis: there the axis comes from the symmetric part :math:`R + R^\top = 2\cos\theta\, I +
2(1 - \cos\theta)\, a a^\top`.

Why not kornia or pytorch-kinematics: measured by ``benchmarks/lie_maps.py`` (figures in
``docs/benchmarks.md``), these kernels are 2-3x faster than kornia's ``So3``/``Se3`` (which go through
unit quaternions and wrapper objects) for every map on 1M float32 inputs, and faster than
pytorch-kinematics' quaternion route; pytorch-kinematics' ``matrix_to_axis_angle`` also returns a
non-finite gradient at the identity. Being elementwise on components (``torchspline._soa``), they
also fuse under torch.compile, which the spline kernels rely on.
"""

from __future__ import annotations

import math

import torch

from . import _soa
from ._validation import broadcast_shapes, check_shape

__all__ = [
    "hat_so3",
    "vee_so3",
    "exp_so3",
    "exp_and_right_jacobian_so3",
    "log_so3",
    "exp_se3",
    "log_se3",
    "exp_se3_parts",
    "log_se3_parts",
    "pose_from_parts",
    "left_perturb_parts",
    "inverse_se3",
    "compose_se3",
    "ad_se3",
    "right_jacobian_se3",
    "right_jacobian_inverse_so3",
    "right_jacobian_inverse_se3",
    "adjoint_se3",
    "adjoint_se3_parts",
    "bracket_se3",
    "cross3",
    "matvec",
    "mat_t_vec",
    "matmul3",
    "nearest_rotation",
]


# At most this many products (the broadcast leading dims), matvec, mat_t_vec and matmul3 call
# torch.matmul: one operation instead of 15 or 45, which is what counts for a few matrices, above all
# inside forward-mode transforms (a calibration's extrinsic and gravity: one mocap linearisation of 47
# terms of 64 rows took 1089 ms with the elementwise products, 831 ms with this; of 2 terms of 4096
# rows 120 and 111 ms; the same normal equations to the last bit).
_FEW_PRODUCTS = 64


def _few(*leading: torch.Size) -> bool:
    """Whether to call torch's own product: for a few products, and inside a torch.func transform
    where no operand is broadcast.

    Inside forward mode (the solvers' ``jacfwd``), each elementwise operation that mixes a tangent-carrying
    operand with a constant one (a recorded rotation, a fixed extrinsic) gives the constant a zero
    tangent whose shape torch 2.13 computes through Python meta functions, 100-200 us an operation;
    ``torch.matmul`` or ``torch.linalg.cross`` pays that once instead of 9 to 45 times. Where a matrix is
    broadcast (a frame's rotation against its corners), torch.matmul copies it once per product, which
    costs more than it saves: with broadcast operands included, EuRoC imu_april's calibration took
    11.4-11.8 -> 13.2-13.9 s. Measured as it is, the two versions alternating in one process:
    ``torchspline demo``'s calibration 3.48-3.57 -> 3.28-3.31 s, imu_april 11.5-11.6 -> 11.5-12.1 s, one
    linearisation of benchmarks/linearisation.py's mocap problem 101-105 -> 98 ms at B = 1 and 639-672
    -> 632-648 ms at B = 8. Under torch.compile (no transform) the elementwise code stays.
    """
    products = math.prod(broadcast_shapes(*leading))
    if products <= _FEW_PRODUCTS:
        return True
    return torch._C._functorch.peek_interpreter_stack() is not None and all(math.prod(shape) == products for shape in leading)


def _promoted(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``a`` and ``b`` in their promoted dtype, for torch's own products, which refuse mixed dtypes
    where the elementwise code promotes: the same dtype for a few products as for many."""
    if a.dtype == b.dtype:
        return a, b
    dtype = torch.promote_types(a.dtype, b.dtype)
    return a.to(dtype), b.to(dtype)


def matvec(mat: torch.Tensor, vec: torch.Tensor) -> torch.Tensor:
    """``mat @ vec`` for ``(..., 3, 3)`` and ``(..., 3)``, leading dims broadcast.

    Elementwise on components (``torchspline._soa``) instead of ``torch.matmul``: batched 3x3
    products are dominated by per-matrix overhead on CPU, and torch.compile fuses elementwise code;
    ``torch.matmul`` for a few products (``_FEW_PRODUCTS``) and inside torch.func transforms (:func:`_few`).
    """
    if _few(mat.shape[:-2], vec.shape[:-1]):
        mat, vec = _promoted(mat, vec)
        return (mat @ vec.unsqueeze(-1)).squeeze(-1)
    return _soa.stack_vec(_soa.matvec(_soa.unbind_mat(mat), _soa.unbind_vec(vec)))


def mat_t_vec(mat: torch.Tensor, vec: torch.Tensor) -> torch.Tensor:
    """``mat.mT @ vec`` for ``(..., 3, 3)`` and ``(..., 3)``, leading dims broadcast (see :func:`matvec`)."""
    if _few(mat.shape[:-2], vec.shape[:-1]):
        mat, vec = _promoted(mat, vec)
        return (mat.mT @ vec.unsqueeze(-1)).squeeze(-1)
    return _soa.stack_vec(_soa.mat_t_vec(_soa.unbind_mat(mat), _soa.unbind_vec(vec)))


def matmul3(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a @ b`` for ``(..., 3, 3)`` matrices, leading dims broadcast (see :func:`matvec`)."""
    if _few(a.shape[:-2], b.shape[:-2]):
        a, b = _promoted(a, b)
        return a @ b
    return _soa.stack_mat(_soa.matmul(_soa.unbind_mat(a), _soa.unbind_mat(b)))


def cross3(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cross product of ``(..., 3)`` vectors, leading dims broadcast (``torch.linalg.cross`` where :func:`_few` says so)."""
    if _few(a.shape[:-1], b.shape[:-1]):
        return torch.linalg.cross(*torch.broadcast_tensors(*_promoted(a, b)))
    return _soa.stack_vec(_soa.cross(_soa.unbind_vec(a), _soa.unbind_vec(b)))


def hat_so3(omega: torch.Tensor) -> torch.Tensor:
    r"""Skew-symmetric matrix :math:`[\omega]_\times` of a rotation vector.

    Args:
        omega: rotation vectors, shape ``(..., 3)``.

    Returns:
        Skew-symmetric matrices, shape ``(..., 3, 3)``, with ``hat_so3(a) @ b == cross(a, b)``.

    Example:
        >>> hat_so3(torch.tensor([1.0, 2.0, 3.0]))
        tensor([[ 0., -3.,  2.],
                [ 3.,  0., -1.],
                [-2.,  1.,  0.]])
    """
    check_shape(omega, "omega", ("...", 3))
    x, y, z = omega.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).unflatten(-1, (3, 3))


def vee_so3(matrix: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`hat_so3`: the vector of the skew-symmetric part of ``matrix``.

    Args:
        matrix: shape ``(..., 3, 3)``; only its skew-symmetric part is read.

    Returns:
        Vectors, shape ``(..., 3)``, with ``vee_so3(hat_so3(w)) == w``.
    """
    check_shape(matrix, "matrix", ("...", 3, 3))
    return 0.5 * torch.stack(
        [
            matrix[..., 2, 1] - matrix[..., 1, 2],
            matrix[..., 0, 2] - matrix[..., 2, 0],
            matrix[..., 1, 0] - matrix[..., 0, 1],
        ],
        dim=-1,
    )


def exp_so3(omega: torch.Tensor) -> torch.Tensor:
    r"""Exponential map of SO(3) (Rodrigues' formula).

    .. math:: \exp([\omega]_\times) = I + \frac{\sin\theta}{\theta}[\omega]_\times
              + \frac{1-\cos\theta}{\theta^2}[\omega]_\times^2, \qquad \theta = |\omega|

    Args:
        omega: rotation vectors in radians, shape ``(..., 3)``; any angle.

    Returns:
        Rotation matrices, shape ``(..., 3, 3)``.

    Example:
        >>> R = exp_so3(torch.tensor([0.0, 0.0, torch.pi / 2], dtype=torch.float64))
        >>> R.round(decimals=6) + 0.0
        tensor([[ 0., -1.,  0.],
                [ 1.,  0.,  0.],
                [ 0.,  0.,  1.]], dtype=torch.float64)
    """
    check_shape(omega, "omega", ("...", 3))
    return _soa.stack_mat(_soa.exp_so3(_soa.unbind_vec(omega)))


def exp_and_right_jacobian_so3(omega: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    r"""The exponential of SO(3) and its right Jacobian, :math:`\exp(\omega + \delta) \approx \exp(\omega) \exp(J_r(\omega)\,\delta)`,
    from one set of coefficients:

    .. math:: \exp = I + a [\omega]_\times + b [\omega]_\times^2, \qquad
              J_r = I - b [\omega]_\times + c [\omega]_\times^2,

    :math:`a = \sin\theta/\theta`, :math:`b = (1-\cos\theta)/\theta^2`, :math:`c = (\theta-\sin\theta)/\theta^3`
    (Taylor series below the small-angle threshold, as :func:`exp_so3`). kornia's ``So3.right_jacobian``
    gives the same Jacobian; for 3,000 vectors (a window's rays in the truth-free initialisation) it took
    1.51-1.55 ms and :func:`exp_so3` 0.67-0.68 ms, both together here 0.93-1.01 ms (float64, 2-core CI VM, 2026-12-24).

    Args:
        omega: rotation vectors in radians, shape ``(..., 3)``.

    Returns:
        ``(exp, right_jacobian)``, each of shape ``(..., 3, 3)``.

    Example:
        >>> omega = torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)
        >>> delta = 1e-7 * torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
        >>> rotation, jacobian = exp_and_right_jacobian_so3(omega)
        >>> bool(torch.allclose(log_so3(rotation.mT @ exp_so3(omega + delta)), jacobian @ delta, atol=1e-13))
        True
    """
    check_shape(omega, "omega", ("...", 3))
    w = _soa.unbind_vec(omega)
    theta2 = _soa.dot(w, w)
    a, b, c = _soa.exp_coefficients(theta2)
    # J_r = (1 - c θ²) I - b [w]x + c w wᵀ: Rodrigues' form with (a, b) -> (-b, c).
    rotation = _soa.rotation_from_coefficients(w, a, b, theta2)
    return _soa.stack_mat(rotation), _soa.stack_mat(_soa.rotation_from_coefficients(w, -b, c, theta2))


def log_so3(rotation: torch.Tensor) -> torch.Tensor:
    r"""Logarithm map of SO(3): the rotation vector with angle in :math:`[0, \pi]`.

    .. math:: \theta = \operatorname{atan2}(|v|, (\operatorname{tr}R - 1)/2), \qquad
              \omega = \frac{\theta}{\sin\theta} v, \qquad v = \mathrm{vee}(R - R^\top)/2

    with the series :math:`\arcsin(s)/s = 1 + s^2/6 + 3s^4/40` for small angles, and the axis from the
    symmetric part of ``R`` where :math:`\cos\theta < -1/2` (near :math:`\pi`).

    Args:
        rotation: rotation matrices, shape ``(..., 3, 3)``. Orthogonality is not checked.

    Returns:
        Rotation vectors, shape ``(..., 3)``, with ``|omega| <= pi``.

    Example:
        >>> log_so3(exp_so3(torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)))
        tensor([ 0.1000, -0.2000,  0.3000], dtype=torch.float64)
    """
    check_shape(rotation, "rotation", ("...", 3, 3))
    return _soa.stack_vec(_soa.log_so3(_soa.unbind_mat(rotation)))


def exp_se3_parts(xi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    r"""Exponential map of SE(3), returned as rotation and translation.

    .. math:: \exp(\xi) = \begin{bmatrix} \exp([\omega]_\times) & V\upsilon \\ 0 & 1 \end{bmatrix},
              \qquad V = I + \frac{1-\cos\theta}{\theta^2}[\omega]_\times
              + \frac{\theta-\sin\theta}{\theta^3}[\omega]_\times^2

    Args:
        xi: tangent vectors ``[upsilon, omega]``, shape ``(..., 6)``.

    Returns:
        ``(rotation, translation)`` of shapes ``(..., 3, 3)`` and ``(..., 3)``.
    """
    check_shape(xi, "xi", ("...", 6))
    components = xi.unbind(-1)
    rotation, translation = _soa.exp_se3(components[:3], components[3:])
    return _soa.stack_mat(rotation), _soa.stack_vec(translation)


def log_se3_parts(rotation: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    r"""Logarithm map of SE(3) from rotation and translation.

    .. math:: \upsilon = V^{-1} t, \qquad V^{-1} = I - \tfrac12 [\omega]_\times
              + \frac{1 - (\theta/2)\cot(\theta/2)}{\theta^2} [\omega]_\times^2

    Args:
        rotation: shape ``(..., 3, 3)``.
        translation: shape ``(..., 3)``; leading dims broadcast with ``rotation``'s.

    Returns:
        Tangent vectors ``[upsilon, omega]``, shape ``(..., 6)``, with ``|omega| <= pi``.
    """
    rotation, translation = _broadcast_parts(rotation, translation)
    upsilon, omega = _soa.log_se3(_soa.unbind_mat(rotation), _soa.unbind_vec(translation))
    return torch.cat([_soa.stack_vec(upsilon), _soa.stack_vec(omega)], dim=-1)


def _broadcast_parts(rotation: torch.Tensor, translation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotations ``(..., 3, 3)`` and translations ``(..., 3)`` checked and expanded to their broadcast leading dims.

    Raises:
        ShapeError: other trailing dims, or leading dims that do not broadcast.
    """
    check_shape(rotation, "rotation", ("...", 3, 3))
    check_shape(translation, "translation", ("...", 3))
    batch = broadcast_shapes(rotation.shape[:-2], translation.shape[:-1])
    return rotation.expand(*batch, 3, 3), translation.expand(*batch, 3)


def pose_from_parts(rotation: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """``(..., 4, 4)`` homogeneous matrices from rotations ``(..., 3, 3)`` and translations ``(..., 3)``,
    leading dims broadcast."""
    rotation, translation = _broadcast_parts(rotation, translation)
    top = torch.cat([rotation, translation.unsqueeze(-1)], dim=-1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def exp_se3(xi: torch.Tensor) -> torch.Tensor:
    """Exponential map of SE(3) (see :func:`exp_se3_parts`).

    Args:
        xi: tangent vectors ``[upsilon, omega]``, shape ``(..., 6)``.

    Returns:
        Poses, shape ``(..., 4, 4)``.

    Example:
        >>> T = exp_se3(torch.tensor([1.0, 2.0, 3.0, 0.0, 0.0, 0.0]))
        >>> T[:3, 3]
        tensor([1., 2., 3.])
    """
    return pose_from_parts(*exp_se3_parts(xi))


def log_se3(pose: torch.Tensor) -> torch.Tensor:
    """Logarithm map of SE(3) (see :func:`log_se3_parts`).

    Args:
        pose: shape ``(..., 4, 4)``; the last row is not read.

    Returns:
        Tangent vectors ``[upsilon, omega]``, shape ``(..., 6)``.

    Example:
        >>> xi = torch.tensor([0.3, -0.1, 0.2, 0.5, 1.0, -2.0], dtype=torch.float64)
        >>> torch.allclose(log_se3(exp_se3(xi)), xi)
        True
    """
    check_shape(pose, "pose", ("...", 4, 4))
    return log_se3_parts(pose[..., :3, :3], pose[..., :3, 3])


def left_perturb_parts(tangent: torch.Tensor, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``exp(tangent) @ pose`` as rotation and translation: ``R = R_d R``, ``p = R_d p + t_d``.

    The one place torchspline applies its left-perturbation convention to a pose parameter.

    Args:
        tangent: ``[upsilon, omega]``, ``(..., 6)``.
        pose: ``(..., 4, 4)``; leading dims broadcast with ``tangent``'s.

    Returns:
        ``(rotation (..., 3, 3), translation (..., 3))``.
    """
    check_shape(pose, "pose", ("...", 4, 4))
    rot_d, trans_d = exp_se3_parts(tangent)
    return matmul3(rot_d, pose[..., :3, :3]), matvec(rot_d, pose[..., :3, 3]) + trans_d


def inverse_se3(pose: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms, ``T_b_a`` from ``T_a_b``.

    Args:
        pose: shape ``(..., 4, 4)``.

    Returns:
        shape ``(..., 4, 4)``.
    """
    check_shape(pose, "pose", ("...", 4, 4))
    rotation_t = pose[..., :3, :3].mT
    return pose_from_parts(rotation_t, -matvec(rotation_t, pose[..., :3, 3]))


def compose_se3(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Product ``a @ b`` of rigid transforms; leading dims broadcast.

    Args:
        a: shape ``(..., 4, 4)``.
        b: shape ``(..., 4, 4)``.

    Returns:
        shape ``(..., 4, 4)``.
    """
    check_shape(a, "a", ("...", 4, 4))
    check_shape(b, "b", ("...", 4, 4))
    ra, rb = a[..., :3, :3], b[..., :3, :3]
    return pose_from_parts(matmul3(ra, rb), matvec(ra, b[..., :3, 3]) + a[..., :3, 3])


def nearest_rotation(matrix: torch.Tensor) -> torch.Tensor:
    r"""The rotation nearest ``matrix`` in the Frobenius norm: :math:`U \mathrm{diag}(1, 1, \det(UV^\top)) V^\top`
    of the SVD :math:`U S V^\top`, so that a reflection's nearest proper rotation comes back, not the
    reflection (the Kabsch fix).

    Args:
        matrix: shape ``(..., 3, 3)``.

    Returns:
        Rotations (orthonormal, determinant +1), shape ``(..., 3, 3)``.

    Example:
        >>> rotation = exp_so3(torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64))
        >>> bool(torch.allclose(nearest_rotation(1.5 * rotation), rotation))
        True
    """
    check_shape(matrix, "matrix", ("...", 3, 3))
    return _NearestRotation.apply(matrix)[0]


class _NearestRotation(torch.autograd.Function):
    r""":func:`nearest_rotation` with the polar factor's own derivative instead of the SVD's.

    With :math:`M = U' S' V^\top`, :math:`U' = U D` and :math:`S' = D S` (the Kabsch sign folded in) and
    :math:`R = U' V^\top`: :math:`dR = U' W V^\top`, :math:`W_{ij} = (A_{ij} - A_{ji}) / (s'_i + s'_j)`,
    :math:`A = U'^\top dM\, V`. The SVD's backward divides by :math:`s_i^2 - s_j^2` instead, which is
    zero for a rotation (all singular values 1): torch's gradient of an exact rotation's nearest
    rotation was NaN, and 2e-3 off with 1e-12 of noise. Only once differentiable in reverse mode.
    """

    generate_vmap_rule = True

    @staticmethod
    def forward(matrix: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        u, singular, vh = torch.linalg.svd(matrix)
        sign = torch.linalg.det(u @ vh)
        signs = torch.stack([torch.ones_like(sign), torch.ones_like(sign), sign], -1)
        u_signed = u * signs.unsqueeze(-2)
        return u_signed @ vh, u_signed, singular * signs, vh

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        _, u_signed, singular_signed, vh = output
        ctx.mark_non_differentiable(u_signed, singular_signed, vh)
        ctx.save_for_backward(u_signed, singular_signed, vh)
        ctx.save_for_forward(u_signed, singular_signed, vh)

    @staticmethod
    def _rotation_change(u_signed: torch.Tensor, singular_signed: torch.Tensor, vh: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """``U' ((a - a^T) / (s'_i + s'_j)) V^T``, 0 on the diagonal."""
        total = singular_signed.unsqueeze(-1) + singular_signed.unsqueeze(-2)
        off = ~torch.eye(3, dtype=torch.bool, device=a.device)
        w = torch.where(off, (a - a.mT) / torch.where(off, total, torch.ones_like(total)), torch.zeros_like(a))
        return u_signed @ w @ vh

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor, *_: torch.Tensor) -> torch.Tensor:
        u_signed, singular_signed, vh = ctx.saved_tensors
        if grad is None:
            return None
        return _NearestRotation._rotation_change(u_signed, singular_signed, vh, u_signed.mT @ grad @ vh.mT)

    @staticmethod
    def jvp(ctx, tangent: torch.Tensor) -> tuple[torch.Tensor, None, None, None]:
        u_signed, singular_signed, vh = ctx.saved_tensors
        return _NearestRotation._rotation_change(u_signed, singular_signed, vh, u_signed.mT @ tangent @ vh.mT), None, None, None


def adjoint_se3(pose: torch.Tensor) -> torch.Tensor:
    r"""Adjoint matrix of SE(3) in ``[upsilon, omega]`` order.

    .. math:: \mathrm{Ad}_T = \begin{bmatrix} R & [t]_\times R \\ 0 & R \end{bmatrix},
              \qquad \exp(\mathrm{Ad}_T\,\xi) = T \exp(\xi) T^{-1}

    Args:
        pose: shape ``(..., 4, 4)``.

    Returns:
        shape ``(..., 6, 6)``.
    """
    check_shape(pose, "pose", ("...", 4, 4))
    return adjoint_se3_parts(pose[..., :3, :3], pose[..., :3, 3])


def adjoint_se3_parts(rotation: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """:func:`adjoint_se3` of the pose with ``rotation`` ``(..., 3, 3)`` and ``translation`` ``(..., 3)``,
    leading dims broadcast."""
    rotation, translation = _broadcast_parts(rotation, translation)
    upper = torch.cat([rotation, hat_so3(translation) @ rotation], dim=-1)
    lower = torch.cat([torch.zeros_like(rotation), rotation], dim=-1)
    return torch.cat([upper, lower], dim=-2)


def bracket_se3(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    r"""Lie bracket of se(3) in ``[upsilon, omega]`` order.

    .. math:: [a, b] = \mathrm{ad}_a b = (\omega_a \times \upsilon_b + \upsilon_a \times \omega_b,\;
              \omega_a \times \omega_b)

    Args:
        a: shape ``(..., 6)``.
        b: shape ``(..., 6)``.

    Returns:
        shape ``(..., 6)``.
    """
    check_shape(a, "a", ("...", 6))
    check_shape(b, "b", ("...", 6))
    ua, wa = a[..., :3], a[..., 3:]
    ub, wb = b[..., :3], b[..., 3:]
    return torch.cat([cross3(wa, ub) + cross3(ua, wb), cross3(wa, wb)], dim=-1)


def ad_se3(xi: torch.Tensor) -> torch.Tensor:
    r"""The matrix of :func:`bracket_se3`, ``ad_xi b == bracket_se3(xi, b)``, in ``[upsilon, omega]`` order.

    .. math:: \mathrm{ad}_\xi = \begin{bmatrix} [\omega]_\times & [\upsilon]_\times \\ 0 & [\omega]_\times \end{bmatrix}

    Args:
        xi: shape ``(..., 6)``.

    Returns:
        shape ``(..., 6, 6)``.
    """
    check_shape(xi, "xi", ("...", 6))
    w_hat, v_hat = hat_so3(xi[..., 3:]), hat_so3(xi[..., :3])
    return torch.cat([torch.cat([w_hat, v_hat], -1), torch.cat([torch.zeros_like(w_hat), w_hat], -1)], -2)


def right_jacobian_se3(xi: torch.Tensor) -> torch.Tensor:
    r"""Right Jacobian of SE(3): :math:`\exp(\xi + \delta) = \exp(\xi) \exp(J_r(\xi)\,\delta)` to first order.

    :math:`J_r(\xi) = \sum_k (-\mathrm{ad}_\xi)^k / (k+1)!`, summed in closed form with the minimal
    polynomial :math:`\mathrm{ad}_\xi (\mathrm{ad}_\xi^2 + \theta^2)^2 = 0`, :math:`\theta = |\omega|`
    (Barfoot, "State Estimation for Robotics", 2017, sec. 7.1.5):
    :math:`J_r = I - c_1 A + c_2 A^2 - c_3 A^3 + c_4 A^4` with :math:`A = \mathrm{ad}_\xi` and

    .. math:: c_1 = \frac{4 - \theta\sin\theta - 4\cos\theta}{2\theta^2},\;
              c_2 = \frac{4\theta - 5\sin\theta + \theta\cos\theta}{2\theta^3},\;
              c_3 = \frac{2 - \theta\sin\theta - 2\cos\theta}{2\theta^4},\;
              c_4 = \frac{2\theta - 3\sin\theta + \theta\cos\theta}{2\theta^5},

    their Taylor series to :math:`\theta^6` below :math:`\theta^2 = 10^{-2}` (float64; 0.3 in float32),
    where the closed forms' cancellation (an error of about :math:`\epsilon/\theta^4` in :math:`c_3`)
    would show: measured against forward-mode autodiff of the exponential, 2e-11 at
    :math:`\theta = 4\cdot10^{-3}` with the generic small-angle threshold, at most 4e-14 with this one
    over angles from 1e-8 to 3 rad (tests/test_lie.py).
    (kornia's liegroup has SO(3)'s Jacobians only.)

    Args:
        xi: ``[upsilon, omega]``, shape ``(..., 6)``.

    Returns:
        shape ``(..., 6, 6)``.

    Example:
        >>> xi = torch.tensor([0.1, 0.2, -0.3, 0.4, -0.5, 0.6], dtype=torch.float64)
        >>> delta = 1e-7 * torch.tensor([1.0, -2.0, 0.5, 0.3, 0.2, -1.0], dtype=torch.float64)
        >>> exact = log_se3(inverse_se3(exp_se3(xi)) @ exp_se3(xi + delta))
        >>> bool(torch.allclose(exact, right_jacobian_se3(xi) @ delta, atol=1e-13))
        True
    """
    check_shape(xi, "xi", ("...", 6))
    theta2 = xi[..., 3:].square().sum(-1)
    small = theta2 < (1e-2 if xi.dtype == torch.float64 else 0.3)
    safe2 = torch.where(small, torch.ones_like(theta2), theta2)
    theta = safe2.sqrt()
    sin, cos = theta.sin(), theta.cos()
    t4, t6 = theta2 * theta2, theta2 * theta2 * theta2
    c1 = torch.where(small, 0.5 - t4 / 720.0 + t6 / 20160.0, (4.0 - theta * sin - 4.0 * cos) / (2.0 * safe2))
    c2 = torch.where(small, 1.0 / 6.0 - t4 / 5040.0 + t6 / 181440.0, (4.0 * theta - 5.0 * sin + theta * cos) / (2.0 * safe2 * theta))
    c3 = torch.where(
        small,
        1.0 / 24.0 - theta2 / 360.0 + t4 / 13440.0 - t6 / 907200.0,
        (2.0 - theta * sin - 2.0 * cos) / (2.0 * safe2 * safe2),
    )
    c4 = torch.where(
        small,
        1.0 / 120.0 - theta2 / 2520.0 + t4 / 120960.0 - t6 / 9979200.0,
        (2.0 * theta - 3.0 * sin + theta * cos) / (2.0 * safe2 * safe2 * theta),
    )
    a1 = ad_se3(xi)
    a2 = a1 @ a1
    a3 = a2 @ a1
    eye = torch.eye(6, dtype=xi.dtype, device=xi.device)
    coefficient = [c.unsqueeze(-1).unsqueeze(-1) for c in (c1, c2, c3, c4)]
    return eye - coefficient[0] * a1 + coefficient[1] * a2 - coefficient[2] * a3 + coefficient[3] * (a2 @ a2)


def right_jacobian_inverse_so3(omega: torch.Tensor) -> torch.Tensor:
    r"""Inverse of SO(3)'s right Jacobian: :math:`\log(\exp(\omega) \exp(\delta)) = \omega + J_r^{-1}(\omega)\,\delta`
    to first order, the derivative of a rotation residual ``log(R_a^T R)`` in a body-frame error of ``R``.

    .. math:: J_r^{-1} = I + \tfrac12 [\omega]_\times + c\,[\omega]_\times^2, \qquad
              c = \frac{1}{\theta^2} - \frac{\cot(\theta/2)}{2\theta}
              = \frac{1}{12} + \frac{\theta^2}{720} + \frac{\theta^4}{30240} + \frac{\theta^6}{1209600} + \dots

    with the series below :math:`\theta^2 = 10^{-2}` (float64; 0.3 in float32), where the closed form
    cancels; finite up to :math:`\theta = \pi` and beyond (``c = 1/\pi^2`` there; singular at :math:`2\pi`).
    (kornia's ``So3`` has the right Jacobian, not its inverse.)

    Args:
        omega: rotation vectors, shape ``(..., 3)``.

    Returns:
        shape ``(..., 3, 3)``.

    Example:
        >>> omega = torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)
        >>> delta = 1e-7 * torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
        >>> exact = log_so3(exp_so3(omega) @ exp_so3(delta)) - omega
        >>> bool(torch.allclose(exact, right_jacobian_inverse_so3(omega) @ delta, atol=1e-13))
        True
    """
    check_shape(omega, "omega", ("...", 3))
    theta2 = omega.square().sum(-1)
    small = theta2 < (1e-2 if omega.dtype == torch.float64 else 0.3)
    safe2 = torch.where(small, torch.ones_like(theta2), theta2)
    theta = safe2.sqrt()
    half = 0.5 * theta
    series = 1.0 / 12.0 + theta2 / 720.0 + theta2 * theta2 / 30240.0 + theta2 * theta2 * theta2 / 1209600.0
    c = torch.where(small, series, 1.0 / safe2 - half.cos() / (2.0 * theta * half.sin()))
    hat = hat_so3(omega)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device)
    return eye + 0.5 * hat + c[..., None, None] * (hat @ hat)


def right_jacobian_inverse_se3(xi: torch.Tensor) -> torch.Tensor:
    r"""Inverse of SE(3)'s right Jacobian: :math:`\log(\exp(\xi) \exp(\delta)) = \xi + J_r^{-1}(\xi)\,\delta`
    to first order, in ``[upsilon, omega]`` order.

    :func:`right_jacobian_se3` is block upper-triangular, :math:`\begin{bmatrix} J & Q \\ 0 & J \end{bmatrix}`
    with :math:`J` SO(3)'s right Jacobian of :math:`\omega`, so its inverse is
    :math:`\begin{bmatrix} J^{-1} & -J^{-1} Q J^{-1} \\ 0 & J^{-1} \end{bmatrix}`, with :math:`J^{-1}` from
    :func:`right_jacobian_inverse_so3` (its series below :math:`\theta^2 = 10^{-2}`, finite up to and beyond
    :math:`\theta = \pi`; singular at :math:`2\pi`).

    Args:
        xi: ``[upsilon, omega]``, shape ``(..., 6)``.

    Returns:
        shape ``(..., 6, 6)``.

    Example:
        >>> xi = torch.tensor([0.1, 0.2, -0.3, 0.4, -0.5, 0.6], dtype=torch.float64)
        >>> delta = 1e-7 * torch.tensor([1.0, -2.0, 0.5, 0.3, 0.2, -1.0], dtype=torch.float64)
        >>> exact = log_se3(exp_se3(xi) @ exp_se3(delta)) - xi
        >>> bool(torch.allclose(exact, right_jacobian_inverse_se3(xi) @ delta, atol=1e-13))
        True
    """
    check_shape(xi, "xi", ("...", 6))
    inverse = right_jacobian_inverse_so3(xi[..., 3:])
    coupling = -inverse @ right_jacobian_se3(xi)[..., :3, 3:] @ inverse
    upper = torch.cat([inverse, coupling], dim=-1)
    lower = torch.cat([torch.zeros_like(inverse), inverse], dim=-1)
    return torch.cat([upper, lower], dim=-2)
