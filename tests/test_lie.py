"""Tests of torchspline.lie: round trips, an independent reference, gradients and singularities."""

from __future__ import annotations

import math

import pytest
import torch
from kornia.geometry.liegroup import Se3

from conftest import tolerance
from torchspline import lie
from torchspline.errors import ShapeError

BATCH_SHAPES = [(), (1,), (20,), (1, 2), (3, 4, 5)]


def random_axis(shape: tuple[int, ...], seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(torch.randn(*shape, 3, generator=gen, dtype=torch.float64), dim=-1)


def hat6(xi: torch.Tensor) -> torch.Tensor:
    m = torch.zeros(*xi.shape[:-1], 4, 4, dtype=xi.dtype)
    m[..., :3, :3] = lie.hat_so3(xi[..., 3:])
    m[..., :3, 3] = xi[..., :3]
    return m


@pytest.mark.parametrize("shape", BATCH_SHAPES)
def test_exp_matches_matrix_exponential(shape, dtype):
    xi = torch.randn(*shape, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    expected = torch.linalg.matrix_exp(hat6(xi))
    got = lie.exp_se3(xi.to(dtype))
    assert got.shape == (*shape, 4, 4)
    assert torch.allclose(got.double(), expected, atol=10 * tolerance(dtype))
    rot = lie.exp_so3(xi[..., 3:].to(dtype))
    assert torch.allclose(rot.double(), expected[..., :3, :3], atol=10 * tolerance(dtype))


@pytest.mark.parametrize("shape", BATCH_SHAPES)
def test_log_inverts_exp(shape, dtype):
    xi = torch.randn(*shape, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    xi[..., 3:] = torch.nn.functional.normalize(xi[..., 3:], dim=-1) * torch.rand(*shape, 1, dtype=torch.float64) * 3.0
    got = lie.log_se3(lie.exp_se3(xi.to(dtype)))
    assert got.shape == (*shape, 6)
    assert torch.allclose(got.double(), xi, atol=100 * tolerance(dtype))


def test_log_agrees_with_kornia():
    xi = torch.randn(50, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    pose = lie.exp_se3(xi)
    assert torch.allclose(lie.log_se3(pose), Se3.from_matrix(pose).log(), atol=1e-10)


@pytest.mark.parametrize("angle_offset", [0.0, 1e-9, 1e-6, 1e-3, 0.3])
def test_log_near_pi(angle_offset, dtype):
    axis = random_axis((30,), seed=4)
    omega = axis * (math.pi - angle_offset)
    rotation = lie.exp_so3(omega.to(dtype))
    got = lie.log_so3(rotation)
    assert torch.isfinite(got).all()
    # The rotation is recovered; at exactly pi the sign of the axis is free.
    assert torch.allclose(lie.exp_so3(got), rotation, atol=10 * tolerance(dtype))
    if angle_offset >= 1e-6 or dtype == torch.float64 and angle_offset > 0:
        assert torch.allclose(got.double(), omega, atol=1e3 * tolerance(dtype))


@pytest.mark.parametrize("scale", [0.0, 1e-12, 1e-6, 1e-3])
def test_small_angles_are_accurate(scale, dtype):
    omega = random_axis((10,), seed=5) * scale
    rotation = lie.exp_so3(omega.to(dtype))
    expected = torch.eye(3, dtype=torch.float64) + lie.hat_so3(omega) + 0.5 * lie.hat_so3(omega) @ lie.hat_so3(omega)
    assert torch.allclose(rotation.double(), expected, atol=tolerance(dtype))
    assert torch.allclose(lie.log_so3(rotation).double(), omega, atol=tolerance(dtype) * max(scale, 1e-3))


@pytest.mark.grad
@pytest.mark.parametrize("scale", [1.0, 1e-6])
def test_gradcheck_exp_and_log(scale):
    xi = (scale * torch.randn(4, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(6))).requires_grad_()
    assert torch.autograd.gradcheck(lie.exp_se3, (xi,))
    assert torch.autograd.gradcheck(lie.exp_so3, (xi[:, 3:].detach().requires_grad_(),))
    pose = lie.exp_se3(xi.detach()).requires_grad_()
    # Differentiate log through a pose parametrised by its tangent, so the perturbation stays on SE(3).
    assert torch.autograd.gradcheck(lambda d: lie.log_se3(lie.exp_se3(d) @ pose.detach()), (torch.zeros_like(xi, requires_grad=True),))
    rot = pose.detach()[:, :3, :3]
    assert torch.autograd.gradcheck(
        lambda d: lie.log_so3(lie.exp_so3(d) @ rot), (torch.zeros(4, 3, dtype=torch.float64, requires_grad=True),)
    )


@pytest.mark.grad
def test_gradcheck_log_near_pi():
    omega = random_axis((4,), seed=7) * (math.pi - 1e-4)
    rot = lie.exp_so3(omega)
    delta = torch.zeros(4, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda d: lie.log_so3(lie.exp_so3(d) @ rot), (delta,), eps=1e-7, atol=1e-5)


@pytest.mark.grad
@pytest.mark.parametrize("where", ["zero", "tiny", "pi", "near_pi"])
def test_gradients_are_finite_at_singularities(where, dtype):
    axis = random_axis((8,), seed=8).to(dtype)
    angle = {"zero": 0.0, "tiny": 1e-6, "pi": math.pi, "near_pi": math.pi - 1e-6}[where]
    omega = (axis * angle).requires_grad_()
    rot = lie.exp_so3(omega)
    (rot.sum() + lie.log_so3(rot).sum()).backward()
    assert torch.isfinite(omega.grad).all()
    xi = torch.cat([axis, axis * angle], dim=-1).requires_grad_()
    pose = lie.exp_se3(xi)
    lie.log_se3(pose).sum().backward()
    assert torch.isfinite(xi.grad).all()


def test_adjoint_and_bracket():
    gen = torch.Generator().manual_seed(9)
    pose = lie.exp_se3(torch.randn(5, 6, dtype=torch.float64, generator=gen))
    xi = torch.randn(5, 6, dtype=torch.float64, generator=gen)
    # exp(Ad_T xi) = T exp(xi) T^-1
    lhs = lie.exp_se3((lie.adjoint_se3(pose) @ xi.unsqueeze(-1)).squeeze(-1))
    rhs = pose @ lie.exp_se3(xi) @ lie.inverse_se3(pose)
    assert torch.allclose(lhs, rhs, atol=1e-12)
    # [a, b] = d/dh Ad_{exp(h a)} b at h = 0 (central difference)
    a, b, h = xi, torch.randn(5, 6, dtype=torch.float64, generator=gen), 1e-6
    ad = lambda s: (lie.adjoint_se3(lie.exp_se3(s * a)) @ b.unsqueeze(-1)).squeeze(-1)  # noqa: E731
    assert torch.allclose((ad(h) - ad(-h)) / (2 * h), lie.bracket_se3(a, b), atol=1e-8)


def test_ad_matrix_is_the_bracket():
    gen = torch.Generator().manual_seed(10)
    a, b = torch.randn(2, 7, 6, dtype=torch.float64, generator=gen)
    assert torch.allclose((lie.ad_se3(a) @ b.unsqueeze(-1)).squeeze(-1), lie.bracket_se3(a, b), atol=1e-15)


@pytest.mark.parametrize("angle", [0.0, 1e-8, 1e-4, 2e-3, 4e-3, 0.05, 0.0999, 0.1001, 0.5, 2.0, 3.1])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_right_jacobian_se3_against_autodiff(angle, dtype):
    # exp(xi + d) = exp(xi) exp(J_r d): the Jacobian of log(exp(xi)^-1 exp(xi + d)) at d = 0, by
    # forward mode through exp and log; on both sides of the series' switch (theta^2 = 1e-2).
    gen = torch.Generator().manual_seed(11)
    xi = torch.randn(50, 6, dtype=torch.float64, generator=gen)
    xi[:, 3:] = angle * torch.nn.functional.normalize(xi[:, 3:], dim=-1)
    zero = torch.zeros(50, 6, dtype=torch.float64)
    expected = torch.func.vmap(torch.func.jacfwd(lambda d, x: lie.log_se3(lie.inverse_se3(lie.exp_se3(x)) @ lie.exp_se3(x + d))))(zero, xi)
    got = lie.right_jacobian_se3(xi.to(dtype)).double()
    assert (got - expected).abs().max() < (1e-13 if dtype == torch.float64 else 2e-6)


def test_inverse_and_compose():
    gen = torch.Generator().manual_seed(10)
    a = lie.exp_se3(torch.randn(3, 6, dtype=torch.float64, generator=gen))
    b = lie.exp_se3(torch.randn(3, 6, dtype=torch.float64, generator=gen))
    assert torch.allclose(lie.inverse_se3(a), torch.linalg.inv(a), atol=1e-12)
    assert torch.allclose(lie.compose_se3(a, b), a @ b, atol=1e-12)


def test_hat_vee():
    w = torch.randn(7, 3, dtype=torch.float64)
    v = torch.randn(7, 3, dtype=torch.float64)
    assert torch.allclose(lie.vee_so3(lie.hat_so3(w)), w)
    assert torch.allclose((lie.hat_so3(w) @ v.unsqueeze(-1)).squeeze(-1), torch.linalg.cross(w, v))


def test_bad_shapes_raise_value_errors():
    with pytest.raises(ShapeError, match=r"xi must have shape \(\.\.\., 6\), got \(4, 3\)"):
        lie.exp_se3(torch.zeros(4, 3))
    with pytest.raises(ValueError, match=r"rotation must have shape \(\.\.\., 3, 3\)"):
        lie.log_so3(torch.zeros(3, 4))
    with pytest.raises(ValueError, match="floating-point"):
        lie.exp_so3(torch.zeros(3, dtype=torch.int64))


@pytest.mark.parametrize("leading", [(), (1,), (4, 16), (65,), (3, 70)])
def test_small_matrix_products_equal_torch_matmul_on_both_paths(leading):
    # matvec, mat_t_vec and matmul3 use torch.matmul up to _FEW_PRODUCTS products and elementwise
    # components beyond: both give the products, with broadcasting of the leading dims.
    gen = torch.Generator().manual_seed(len(leading) + sum(leading))
    a = torch.randn(*leading, 3, 3, generator=gen, dtype=torch.float64)
    b = torch.randn(*leading, 3, 3, generator=gen, dtype=torch.float64)
    v = torch.randn(3, generator=gen, dtype=torch.float64)  # broadcast against every leading dim
    assert torch.allclose(lie.matvec(a, v), torch.einsum("...ij,j->...i", a, v), atol=1e-14)
    assert torch.allclose(lie.mat_t_vec(a, v), torch.einsum("...ji,j->...i", a, v), atol=1e-14)
    first = b[..., :1, :, :] if len(leading) == 2 else b  # broadcast along a leading dim
    assert torch.allclose(lie.matmul3(a, first), torch.matmul(a, first), atol=1e-14)
    assert lie.matvec(a, v).shape == (*leading, 3) and lie.matmul3(a, first).shape == (*leading, 3, 3)


@pytest.mark.grad
@pytest.mark.parametrize("broadcast", [False, True])
def test_products_inside_jacfwd_equal_torch_with_a_constant_operand(broadcast):
    # Inside torch.func transforms matvec, mat_t_vec, matmul3 and cross3 take torch's own products
    # where no operand is broadcast, elementwise components otherwise: both give the products and their
    # forward-mode derivatives, here with one constant operand (the case the torch path is for).
    gen = torch.Generator().manual_seed(11 + broadcast)
    n = 100  # above _FEW_PRODUCTS
    constant = torch.randn(1 if broadcast else n, 3, 3, generator=gen, dtype=torch.float64)
    base = torch.randn(n, 3, 3, generator=gen, dtype=torch.float64)
    directions = torch.randn(5, 9, generator=gen, dtype=torch.float64)

    def products(x, ours):
        moving = base + (x @ directions).reshape(3, 3)
        matvec, mat_t_vec, matmul3, cross3 = (
            (lie.matvec, lie.mat_t_vec, lie.matmul3, lie.cross3)
            if ours
            else (
                lambda m, v: (m @ v.unsqueeze(-1)).squeeze(-1),
                lambda m, v: (m.mT @ v.unsqueeze(-1)).squeeze(-1),
                torch.matmul,
                lambda a, b: torch.linalg.cross(*torch.broadcast_tensors(a, b)),
            )
        )
        return torch.cat(
            [
                matvec(constant, moving[..., 0]),
                mat_t_vec(constant, moving[..., 1]),
                matmul3(constant, moving).flatten(-2),
                matmul3(moving, constant).flatten(-2),
                cross3(constant[..., 0], moving[..., 2]),
            ],
            -1,
        )

    zero = torch.zeros(5, dtype=torch.float64)
    ours, reference = (torch.func.jacfwd(lambda x, o=o: products(x, o))(zero) for o in (True, False))
    assert ours.shape == (n, 27, 5)
    assert torch.allclose(ours, reference, atol=1e-13)
    assert torch.allclose(products(zero, True), products(zero, False), atol=1e-13)


def test_nearest_rotation_is_the_closest_proper_rotation():
    gen = torch.Generator().manual_seed(3)
    rotation = lie.exp_so3(torch.randn(5, 3, generator=gen, dtype=torch.float64))
    noisy = rotation + 0.05 * torch.randn(5, 3, 3, generator=gen, dtype=torch.float64)
    nearest = lie.nearest_rotation(noisy)
    eye = torch.eye(3, dtype=torch.float64)
    assert torch.allclose(nearest.mT @ nearest, eye.expand(5, 3, 3), atol=1e-12)
    assert torch.allclose(torch.linalg.det(nearest), torch.ones(5, dtype=torch.float64), atol=1e-12)
    # A rotation and any positive multiple of it come back as the rotation.
    assert torch.allclose(lie.nearest_rotation(2.5 * rotation), rotation, atol=1e-12)
    # Closer to the matrix than rotations near it: small perturbations of the answer only move away.
    distance = (nearest - noisy).flatten(-2).norm(dim=-1)
    for _ in range(20):
        moved = lie.exp_so3(1e-3 * torch.randn(5, 3, generator=gen, dtype=torch.float64)) @ nearest
        assert bool(((moved - noisy).flatten(-2).norm(dim=-1) > distance).all())
    # A reflection's nearest proper rotation: det +1, not the reflection itself.
    reflection = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)) @ rotation[0]
    assert float(torch.linalg.det(lie.nearest_rotation(reflection))) == pytest.approx(1.0)
    with pytest.raises(ShapeError, match=r"matrix must have shape \(\.\.\., 3, 3\)"):
        lie.nearest_rotation(torch.zeros(3, 4, dtype=torch.float64))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_exp_and_right_jacobian_so3(dtype):
    # The exponential equals exp_so3's; the Jacobian equals forward mode of log(exp(w)^T exp(w + d)) at
    # d = 0 (float64) and kornia's So3.right_jacobian, over angles from 1e-8 rad through both sides of
    # the series threshold (theta^2 = 1e-5) to near pi; and batch shapes pass through.
    from kornia.geometry.liegroup import So3

    gen = torch.Generator().manual_seed(6)
    axes = torch.nn.functional.normalize(torch.randn(9, 3, generator=gen, dtype=torch.float64), dim=-1)
    angles = torch.tensor([1e-8, 1e-4, 3.1e-3, 3.2e-3, 0.05, 0.54, 1.5, 3.0, 3.1], dtype=torch.float64)
    omega = angles[:, None] * axes
    zero = torch.zeros(3, dtype=torch.float64)
    expected = torch.stack([torch.func.jacfwd(lambda d, w=w: lie.log_so3(lie.exp_so3(w).mT @ lie.exp_so3(w + d)))(zero) for w in omega])
    rotation, jacobian = lie.exp_and_right_jacobian_so3(omega.to(dtype))
    atol = 1e-12 if dtype == torch.float64 else 2e-6
    assert (rotation.double() - lie.exp_so3(omega)).abs().max() <= atol
    assert (jacobian.double() - expected).abs().max() <= (1e-11 if dtype == torch.float64 else 2e-5)
    assert (jacobian.double() - So3.right_jacobian(omega)).abs().max() <= atol
    assert [x.shape for x in lie.exp_and_right_jacobian_so3(torch.zeros(2, 5, 3, dtype=dtype))] == [(2, 5, 3, 3)] * 2
    with pytest.raises(ShapeError):
        lie.exp_and_right_jacobian_so3(torch.zeros(4, dtype=dtype))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_right_jacobian_inverse_so3(dtype):
    # Against forward mode of log(exp(w) exp(d)) at d = 0 (float64), over angles from 1e-8 rad through
    # both sides of the series threshold to near pi; and the inverse of the right Jacobian (SE(3)'s
    # rotation block) at every angle.
    gen = torch.Generator().manual_seed(4)
    axes = torch.nn.functional.normalize(torch.randn(9, 3, generator=gen, dtype=torch.float64), dim=-1)
    angles = torch.tensor([1e-8, 1e-4, 0.05, 0.0999, 0.1001, 0.54, 0.56, 1.5, 3.1], dtype=torch.float64)
    omega = angles[:, None] * axes
    expected = torch.stack(
        [torch.func.jacfwd(lambda d, w=w: lie.log_so3(lie.exp_so3(w) @ lie.exp_so3(d)))(torch.zeros(3, dtype=torch.float64)) for w in omega]
    )
    got = lie.right_jacobian_inverse_so3(omega.to(dtype)).to(torch.float64)
    atol = 1e-12 if dtype == torch.float64 else 2e-5
    assert (got - expected).abs().max() <= atol
    jacobian = lie.right_jacobian_se3(torch.cat([torch.zeros_like(omega), omega], -1))[..., 3:, 3:]
    assert (got @ jacobian - torch.eye(3, dtype=torch.float64)).abs().max() <= atol
    assert lie.right_jacobian_inverse_so3(torch.zeros(2, 5, 3, dtype=dtype)).shape == (2, 5, 3, 3)
    with pytest.raises(ShapeError):
        lie.right_jacobian_inverse_so3(torch.zeros(4, dtype=dtype))


@pytest.mark.grad
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_right_jacobian_inverse_se3(dtype):
    # Against forward mode of log(exp(xi) exp(d)) at d = 0 (float64), over rotation angles from 1e-8 rad
    # through both sides of the series threshold to near pi, with translations of up to 2 m; and the
    # product with the right Jacobian is the identity.
    gen = torch.Generator().manual_seed(5)
    axes = torch.nn.functional.normalize(torch.randn(9, 3, generator=gen, dtype=torch.float64), dim=-1)
    angles = torch.tensor([1e-8, 1e-4, 0.05, 0.0999, 0.1001, 0.54, 0.56, 1.5, 3.1], dtype=torch.float64)
    xi = torch.cat([2.0 * torch.randn(9, 3, generator=gen, dtype=torch.float64), angles[:, None] * axes], -1)
    expected = torch.stack(
        [torch.func.jacfwd(lambda d, x=x: lie.log_se3(lie.exp_se3(x) @ lie.exp_se3(d)))(torch.zeros(6, dtype=torch.float64)) for x in xi]
    )
    got = lie.right_jacobian_inverse_se3(xi.to(dtype)).to(torch.float64)
    atol = 1e-11 if dtype == torch.float64 else 1e-4
    assert (got - expected).abs().max() <= atol
    assert (got @ lie.right_jacobian_se3(xi) - torch.eye(6, dtype=torch.float64)).abs().max() <= atol
    assert lie.right_jacobian_inverse_se3(torch.zeros(2, 5, 6, dtype=dtype)).shape == (2, 5, 6, 6)
    with pytest.raises(ShapeError):
        lie.right_jacobian_inverse_se3(torch.zeros(3, dtype=dtype))


@pytest.mark.parametrize("case", ["rotation", "identity", "scaled identity", "reflection", "random batch"])
def test_nearest_rotation_gradients_where_singular_values_repeat(case):
    # The SVD's backward divides by s_i^2 - s_j^2: NaN for an exact rotation, whose singular values are
    # all 1, and 2e-3 off with 1e-12 of noise. The polar factor's own derivative divides by s_i + s_j.
    from torchspline.lie import nearest_rotation

    rotation = lie.exp_so3(torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64))
    generator = torch.Generator().manual_seed(0)
    matrix = {
        "rotation": rotation,
        "identity": torch.eye(3, dtype=torch.float64),
        "scaled identity": 2 * torch.eye(3, dtype=torch.float64),
        "reflection": torch.diag(torch.tensor([3.0, 2.0, -1.0], dtype=torch.float64)) @ rotation,  # the Kabsch sign
        "random batch": torch.randn(5, 3, 3, generator=generator, dtype=torch.float64),
    }[case].requires_grad_()
    assert torch.autograd.gradcheck(nearest_rotation, (matrix,))
    assert torch.autograd.gradcheck(nearest_rotation, (matrix,), check_forward_ad=True, check_backward_ad=False, check_undefined_grad=False)
    nearly = (rotation + 1e-12 * torch.randn(3, 3, generator=generator, dtype=torch.float64)).requires_grad_()
    direction = torch.randn(3, 3, generator=generator, dtype=torch.float64)
    (gradient,) = torch.autograd.grad((nearest_rotation(nearly) * direction).sum(), nearly)
    step = 1e-6 * torch.randn(3, 3, generator=generator, dtype=torch.float64)
    with torch.no_grad():
        central = ((nearest_rotation(nearly + step) - nearest_rotation(nearly - step)) * direction).sum() / 2
    assert abs(float((gradient * step).sum() - central)) < 1e-9 * float(step.norm())
    batch = torch.randn(4, 3, 3, generator=generator, dtype=torch.float64)
    forward = torch.func.vmap(torch.func.jacfwd(nearest_rotation))(batch)
    assert torch.allclose(forward, torch.func.vmap(torch.func.jacrev(nearest_rotation))(batch), atol=1e-12)


def test_products_promote_mixed_dtypes_whatever_their_number():
    # torch's own products (a few matrices) refused a float32 times float64 product that the
    # elementwise code (many) promoted: the same call failed or not with the amount of data.
    for n in (1, 10, 100):
        a32 = torch.eye(4).repeat(n, 1, 1)
        b64 = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
        assert lie.compose_se3(a32, b64).dtype == torch.float64
        rotation, _ = lie.left_perturb_parts(torch.zeros(n, 6, dtype=torch.float64), torch.eye(4).expand(n, 4, 4))
        assert rotation.dtype == torch.float64
        assert lie.cross3(torch.ones(n, 3), torch.ones(n, 3, dtype=torch.float64)).dtype == torch.float64


def test_parts_broadcast_and_bad_shapes_are_shape_errors():
    eye = torch.eye(3, dtype=torch.float64)
    translations = torch.arange(15, dtype=torch.float64).reshape(5, 3)
    assert lie.pose_from_parts(eye, translations).shape == (5, 4, 4)
    assert torch.equal(lie.pose_from_parts(eye, translations)[:, :3, 3], translations)
    assert lie.log_se3_parts(eye, translations).shape == (5, 6)
    assert torch.allclose(lie.log_se3_parts(eye, translations)[:, :3], translations)
    assert lie.adjoint_se3_parts(eye, translations).shape == (5, 6, 6)
    for call in (
        lambda: lie.pose_from_parts(eye, torch.zeros(4, dtype=torch.float64)),
        lambda: lie.log_se3_parts(eye.expand(2, 3, 3), translations),
        lambda: lie.adjoint_se3_parts(eye, torch.zeros(5, 2, dtype=torch.float64)),
    ):
        with pytest.raises(ShapeError):
            call()
