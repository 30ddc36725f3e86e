"""Tests of torchspline.camera: closed forms, round trips, gradients, batches, invalid points and Kalibr entries.

The reference projections are written out here from the formulas (OpenCV's radtan, Kannala-Brandt's
equidistant), sharing no code with the module, which goes through kornia. The camera constants are EuRoC
MAV cam0 (``mav0/cam0/sensor.yaml`` of the EuRoC dataset, radtan) and a 512x512 equidistant fisheye whose
focal length and principal point are TUM-VI cam0's rounded to two decimals and whose coefficients come from
the specification of this module (chosen to bend noticeably, not a real calibration); its corners lie
beyond 90 degrees from the optical axis.
"""

from __future__ import annotations

import math

import pytest
import torch

from conftest import tolerance
from torchspline.camera import CameraModel, CameraModelError
from torchspline.errors import ShapeError, TorchsplineError

EUROC_CAM0 = {
    "camera_model": "pinhole",
    "intrinsics": [458.654, 457.296, 367.215, 248.375],
    "distortion_model": "radtan",
    "distortion_coeffs": [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05],
    "resolution": [752, 480],
}
FISHEYE = {
    "camera_model": "pinhole",
    "intrinsics": [190.98, 190.98, 254.93, 256.90],
    "distortion_model": "equidistant",
    "distortion_coeffs": [-0.0055, 0.0412, -0.0466, 0.0134],
    "resolution": [512, 512],
}
PINHOLE = {
    "camera_model": "pinhole",
    "intrinsics": [500.0, 490.0, 320.5, 240.25],
    "distortion_model": "none",
    "distortion_coeffs": [],
    "resolution": [640, 480],
}
ENTRIES = {"none": PINHOLE, "radtan": EUROC_CAM0, "equidistant": FISHEYE}
MODELS = list(ENTRIES)


def pixel_tolerance(dtype: torch.dtype) -> float:
    """A comparison tolerance for pixels (values of order 500) computed in ``dtype``.

    float32 rounds a pixel near 500 to 3e-5 px; the camera's float32 errors measured 7e-5 px at most.
    """
    return 1e-9 if dtype == torch.float64 else 2 * tolerance(dtype)


def camera(model: str, dtype: torch.dtype = torch.float64, **kwargs) -> CameraModel:
    return CameraModel.from_kalibr(ENTRIES[model], dtype=dtype, **kwargs)


def reference_project(model: str, points: torch.Tensor, intrinsics: torch.Tensor, coeffs: torch.Tensor) -> torch.Tensor:
    """The closed forms of the module docstring, written independently of torchspline and kornia."""
    x, y = points[..., 0] / points[..., 2], points[..., 1] / points[..., 2]
    if model == "radtan":
        k1, k2, p1, p2 = coeffs.tolist()
        r2 = x**2 + y**2
        radial = 1 + k1 * r2 + k2 * r2**2
        x, y = (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x**2), y * radial + p1 * (r2 + 2 * y**2) + 2 * p2 * x * y)
    elif model == "equidistant":
        k1, k2, k3, k4 = coeffs.tolist()
        r = torch.sqrt(x**2 + y**2)
        theta = torch.atan2(r, torch.ones_like(r))
        theta_d = theta * (1 + k1 * theta**2 + k2 * theta**4 + k3 * theta**6 + k4 * theta**8)
        # theta_d / r -> 1 on the axis
        scale = torch.where(r > 0, theta_d / torch.where(r > 0, r, 1.0), 1.0)
        x, y = scale * x, scale * y
    fu, fv, pu, pv = intrinsics.tolist()
    return torch.stack([fu * x + pu, fv * y + pv], dim=-1)


def random_points(n: int, max_normalized_radius: float, seed: int) -> torch.Tensor:
    """``(n, 3)`` float64 points with ``z`` in [0.5, 5] and ``|(x, y)| / z`` up to the given radius."""
    gen = torch.Generator().manual_seed(seed)
    angle = 2 * math.pi * torch.rand(n, generator=gen, dtype=torch.float64)
    radius = max_normalized_radius * torch.rand(n, generator=gen, dtype=torch.float64).sqrt()
    z = 0.5 + 4.5 * torch.rand(n, generator=gen, dtype=torch.float64)
    return torch.stack([radius * angle.cos() * z, radius * angle.sin() * z, z], dim=-1)


# Normalized radii inside each camera's field of view (the equidistant one reaches 80 degrees).
MAX_RADIUS = {"none": 0.8, "radtan": 0.9, "equidistant": math.tan(math.radians(80))}


def image_grid(resolution: list[int], steps: tuple[int, int]) -> torch.Tensor:
    """``(M, 2)`` float64 pixels on a grid over the whole image, corners and borders included."""
    width, height = resolution
    u, v = torch.meshgrid(
        torch.linspace(0, width - 1, steps[0], dtype=torch.float64),
        torch.linspace(0, height - 1, steps[1], dtype=torch.float64),
        indexing="xy",
    )
    return torch.stack([u, v], dim=-1).reshape(-1, 2)


def in_field_of_view(model: str, pixels: torch.Tensor) -> torch.Tensor:
    """Pixels that are the image of a ray in front of the camera (all, except a fisheye's corners)."""
    if model != "equidistant":
        return torch.ones(pixels.shape[:-1], dtype=torch.bool)
    fu, fv, pu, pv = FISHEYE["intrinsics"]
    k1, k2, k3, k4 = FISHEYE["distortion_coeffs"]
    theta = math.pi / 2 - 1e-3
    theta_d_max = theta * (1 + k1 * theta**2 + k2 * theta**4 + k3 * theta**6 + k4 * theta**8)
    theta_d = torch.hypot((pixels[..., 0] - pu) / fu, (pixels[..., 1] - pv) / fv)
    return theta_d < theta_d_max


@pytest.mark.parametrize("model", MODELS)
def test_project_matches_closed_form(model, dtype):
    cam = camera(model, dtype)
    points = random_points(200, MAX_RADIUS[model], seed=1)
    points[0] = torch.tensor([0.0, 0.0, 2.0], dtype=torch.float64)
    points[1] = torch.tensor([1e-7, -2e-7, 1.0], dtype=torch.float64)
    pixels, valid = cam.project(points.to(dtype))
    expected = reference_project(model, points, cam.intrinsics.double(), cam.distortion_coeffs.double())
    assert pixels.shape == (200, 2) and valid.shape == (200,) and pixels.dtype == dtype
    assert valid.all()
    assert torch.allclose(pixels.double(), expected, atol=pixel_tolerance(dtype), rtol=0)


def test_pinhole_is_plain_division():
    cam = CameraModel(torch.tensor([500.0, 490.0, 320.5, 240.25], dtype=torch.float64), resolution=(640, 480))
    pixels, valid = cam.project(torch.tensor([[0.3, -0.2, 2.0]], dtype=torch.float64))
    assert torch.equal(pixels, torch.tensor([[500.0 * 0.15 + 320.5, 490.0 * -0.1 + 240.25]], dtype=torch.float64))
    assert valid.item()
    assert torch.allclose(cam.unproject(pixels), torch.tensor([[0.15, -0.1, 1.0]], dtype=torch.float64), atol=1e-15)


@pytest.mark.parametrize("model", MODELS)
def test_project_unproject_round_trip_over_the_image(model):
    cam = camera(model)
    pixels = image_grid(ENTRIES[model]["resolution"], (151, 101))
    seen = in_field_of_view(model, pixels)
    # Only a fisheye's corners, beyond 90 degrees from the axis, have no point on the z = 1 plane.
    assert seen.double().mean() > 0.9 if model == "equidistant" else seen.all()
    pixels = pixels[seen]
    points = cam.unproject(pixels)
    assert points.shape == (len(pixels), 3)
    assert torch.equal(points[:, 2], torch.ones_like(points[:, 2]))
    back, valid = cam.project(points)
    assert valid.all()
    assert (back - pixels).norm(dim=-1).max() < 1e-9


@pytest.mark.parametrize("model", MODELS)
def test_unproject_project_round_trip(model, dtype):
    cam = camera(model, dtype)
    points = random_points(300, MAX_RADIUS[model], seed=2)
    pixels, valid = cam.project(points.to(dtype))
    assert valid.all()
    rays = cam.unproject(pixels)
    back, _ = cam.project(rays)
    assert (back - pixels).norm(dim=-1).max() < pixel_tolerance(dtype)
    if dtype == torch.float64:
        normalized = points[:, :2] / points[:, 2:]
        assert torch.allclose(rays[:, :2], normalized, rtol=1e-11, atol=1e-11)


@pytest.mark.grad
@pytest.mark.parametrize("model", MODELS)
def test_gradcheck_project(model):
    entry = ENTRIES[model]
    points = random_points(6, MAX_RADIUS[model], seed=3)
    # one point on the optical axis and one at radius 1e-6
    points[0] = torch.tensor([0.0, 0.0, 1.5], dtype=torch.float64)
    points[1] = torch.tensor([1e-6, 0.0, 1.0], dtype=torch.float64)
    intrinsics = torch.tensor(entry["intrinsics"], dtype=torch.float64)
    coeffs = torch.tensor(entry["distortion_coeffs"], dtype=torch.float64)
    inputs = (points.requires_grad_(), intrinsics.requires_grad_())
    if model != "none":
        inputs = (*inputs, coeffs.requires_grad_())

    def pixels(p, k, d=coeffs):
        return CameraModel(k, model, d).project(p)[0]

    assert torch.autograd.gradcheck(pixels, inputs)


@pytest.mark.grad
@pytest.mark.parametrize("model", MODELS)
def test_fixed_camera_projection_has_kornias_derivatives(model):
    # With constant intrinsics, project() forms value + Jacobian x deviation (one Jacobian per point
    # instead of one pass of the distortion model per tangent direction): check both AD modes.
    cam = camera(model)
    points = random_points(7, MAX_RADIUS[model], seed=5)
    points[0] = torch.tensor([0.0, 0.0, 1.5], dtype=torch.float64)
    assert cam._parameters_fixed()

    def kornia_pixels(p):
        return cam._project_safe(p, cam.intrinsics.unsqueeze(-2), cam.distortion_coeffs.unsqueeze(-2))

    assert torch.allclose(cam.project(points)[0], kornia_pixels(points), atol=1e-12)
    inside = []

    def pixels(p):
        inside.append(cam._parameters_fixed())
        return cam.project(p)[0]

    forward = torch.func.jacfwd(pixels)(points)
    reverse = torch.func.jacrev(pixels)(points)
    assert inside == [True, True]  # torch.func transforms nest the linearised projection
    reference = torch.func.jacfwd(kornia_pixels)(points)
    assert torch.allclose(forward, reference, atol=1e-9) and torch.allclose(reverse, reference, atol=1e-9)
    assert torch.autograd.gradcheck(lambda p: cam.project(p)[0], (points.clone().requires_grad_(),), check_forward_ad=True)


@pytest.mark.grad
@pytest.mark.parametrize("model", MODELS)
def test_projection_without_derivatives_skips_the_jacobian_only(model):
    # Where nothing can differentiate (no_grad, no transform, no dual level) project() leaves out the
    # per-point Jacobians: the same pixels to the bit; under no_grad, torch.func.jacfwd (the solvers'
    # forward mode) and forward-mode dual numbers still get kornia's derivatives.
    cam = camera(model)
    points = random_points(7, MAX_RADIUS[model], seed=7)
    with torch.no_grad():
        plain = cam.project(points)
    assert torch.equal(plain[0], cam.project(points)[0].detach()) and torch.equal(plain[1], cam.project(points)[1])

    def kornia_pixels(p):
        return cam._project_safe(p, cam.intrinsics.unsqueeze(-2), cam.distortion_coeffs.unsqueeze(-2))

    reference = torch.func.jacfwd(kornia_pixels)(points)
    with torch.no_grad():
        forward = torch.func.jacfwd(lambda p: cam.project(p)[0])(points)
        tangent = torch.randn(points.shape, dtype=torch.float64)
        with torch.autograd.forward_ad.dual_level():
            dual = cam.project(torch.autograd.forward_ad.make_dual(points, tangent))[0]
            pushed = torch.autograd.forward_ad.unpack_dual(dual).tangent
    assert torch.allclose(forward, reference, atol=1e-9)
    per_point = torch.stack([reference[n, :, n] for n in range(points.shape[0])])  # (N, 2, 3)
    assert pushed is not None and torch.allclose(pushed, torch.einsum("nij,nj->ni", per_point, tangent), atol=1e-9)


@pytest.mark.parametrize("model", MODELS)
def test_project_with_jacobian_gives_the_pixels_and_their_jacobian(model):
    # The closed-form terms' projection: project()'s pixels and validity, and the Jacobian of
    # kornia's model (one point behind the camera: its Jacobian is taken at depth 1, its pixel invalid).
    cam = camera(model)
    points = random_points(9, MAX_RADIUS[model], seed=6)
    points[0] = torch.tensor([0.0, 0.0, 1.5], dtype=torch.float64)
    points[1, 2] = -0.5
    pixels, valid, jacobian = cam.project_with_jacobian(points)
    expected_pixels, expected_valid = cam.project(points)
    assert torch.equal(pixels, expected_pixels) and torch.equal(valid, expected_valid) and not bool(valid[1])
    assert jacobian.shape == (9, 2, 3)

    def kornia_pixels(p):
        return cam._project_safe(p, cam.intrinsics.unsqueeze(-2), cam.distortion_coeffs.unsqueeze(-2))

    reference = torch.func.vmap(torch.func.jacfwd(lambda p: kornia_pixels(p.unsqueeze(0))[0]))(points[valid])
    assert torch.allclose(jacobian[valid], reference, rtol=1e-10, atol=1e-10)
    estimated = camera(model)
    estimated.intrinsics.requires_grad_(True)
    assert estimated.project_with_jacobian(points) is None


@pytest.mark.grad
@pytest.mark.parametrize("radius", [0.0, 1e-6])
@pytest.mark.parametrize("model", MODELS)
def test_gradients_finite_on_optical_axis(model, radius, dtype):
    entry = ENTRIES[model]
    intrinsics = torch.tensor(entry["intrinsics"], dtype=dtype, requires_grad=True)
    coeffs = torch.tensor(entry["distortion_coeffs"], dtype=dtype, requires_grad=True)
    points = torch.tensor(
        [[radius, 0.0, 1.0], [0.0, radius, 2.0], [radius / math.sqrt(2), -radius / math.sqrt(2), 0.5]],
        dtype=dtype,
        requires_grad=True,
    )
    pixels, valid = CameraModel(intrinsics, model, coeffs).project(points)
    assert valid.all()
    pixels.sum().backward()
    for grad in (points.grad, intrinsics.grad) + ((coeffs.grad,) if model != "none" else ()):
        assert torch.isfinite(grad).all()
    at = points.detach().double()
    if radius == 0:
        # On the axis every model is the pinhole to first order: d(u + v)/d(x, y, z) = (fu, fv, 0) / z.
        fu, fv = entry["intrinsics"][:2]
        expected = torch.stack([fu / at[:, 2], fv / at[:, 2], torch.zeros_like(at[:, 2])], dim=-1)
    else:
        k, d = (torch.tensor(entry[key], dtype=torch.float64) for key in ("intrinsics", "distortion_coeffs"))
        expected = torch.autograd.grad(reference_project(model, at.requires_grad_(), k, d).sum(), at)[0]
    rtol, atol = (1e-9, 1e-12) if dtype == torch.float64 else (1e-5, 1e-5)
    assert torch.allclose(points.grad.double(), expected, rtol=rtol, atol=atol)


@pytest.mark.grad
@pytest.mark.parametrize("model", MODELS)
def test_unproject_gradient_inverts_projection_jacobian(model):
    cam = camera(model)
    rays = random_points(5, MAX_RADIUS[model], seed=4)
    rays = rays / rays[:, 2:]
    pixels, _ = cam.project(rays)
    project_xy = lambda xy: cam.project(torch.cat([xy, torch.ones_like(xy[..., :1])], dim=-1))[0]  # noqa: E731
    unproject_xy = lambda px: cam.unproject(px)[..., :2]  # noqa: E731
    for ray, pixel in zip(rays, pixels):
        forward = torch.autograd.functional.jacobian(project_xy, ray[None, :2])[0, :, 0, :]
        inverse = torch.autograd.functional.jacobian(unproject_xy, pixel[None])[0, :, 0, :]
        assert torch.allclose(inverse @ forward, torch.eye(2, dtype=torch.float64), atol=1e-10)


@pytest.mark.parametrize("model", MODELS)
def test_batch_shapes(model):
    entry = ENTRIES[model]
    gen = torch.Generator().manual_seed(5)
    batch = 3
    intrinsics = torch.tensor(entry["intrinsics"], dtype=torch.float64)
    intrinsics = intrinsics * (1 + 0.05 * torch.rand(batch, 4, generator=gen, dtype=torch.float64))
    coeffs = torch.tensor(entry["distortion_coeffs"], dtype=torch.float64)
    coeffs = coeffs * (1 + 0.1 * torch.rand(batch, coeffs.shape[0], generator=gen, dtype=torch.float64))
    points = random_points(batch * 7, MAX_RADIUS[model], seed=6).reshape(batch, 7, 3)

    single = CameraModel(intrinsics[0], model, coeffs[0])
    pixels, valid = single.project(points[0])
    assert pixels.shape == (7, 2) and valid.shape == (7,)
    assert single.unproject(pixels).shape == (7, 3)

    batched = CameraModel(intrinsics, model, coeffs)
    pixels, valid = batched.project(points)
    assert pixels.shape == (batch, 7, 2) and valid.shape == (batch, 7)
    rays = batched.unproject(pixels)
    for b in range(batch):
        looped = CameraModel(intrinsics[b], model, coeffs[b])
        assert torch.allclose(pixels[b], looped.project(points[b])[0], atol=1e-12, rtol=0)
        assert torch.allclose(rays[b], looped.unproject(pixels[b]), atol=1e-12, rtol=0)

    grid = points[:2].repeat(3, 1, 1).reshape(2, 3, 7, 3)
    pixels, valid = single.project(grid)
    assert pixels.shape == (2, 3, 7, 2) and valid.shape == (2, 3, 7)
    assert torch.allclose(pixels[1, 2], single.project(grid[1, 2])[0], atol=1e-12, rtol=0)
    assert single.unproject(pixels).shape == (2, 3, 7, 3)

    # One set of points seen by every camera of the batch.
    pixels, _ = batched.project(points[0])
    assert pixels.shape == (batch, 7, 2)
    assert torch.allclose(pixels[2], CameraModel(intrinsics[2], model, coeffs[2]).project(points[0])[0], atol=1e-12)


def test_leading_dims_must_broadcast():
    cam = CameraModel(torch.tensor(EUROC_CAM0["intrinsics"], dtype=torch.float64).repeat(2, 1))
    with pytest.raises(ShapeError, match=r"points_cam must have shape \(\.\.\., N, 3\).*\(2,\).*\(3, 5, 3\)"):
        cam.project(torch.ones(3, 5, 3, dtype=torch.float64))
    with pytest.raises(ShapeError, match=r"pixels must have shape \(\.\.\., N, 2\)"):
        cam.unproject(torch.ones(3, 5, 2, dtype=torch.float64))
    with pytest.raises(ShapeError, match=r"points_cam must have shape \(\.\.\., N, 3\), got \(5, 2\)"):
        cam.project(torch.ones(5, 2, dtype=torch.float64))
    with pytest.raises(ShapeError, match=r"points_cam must have shape \(\.\.\., N, 3\), got \(3,\)"):
        cam.project(torch.ones(3, dtype=torch.float64))


@pytest.mark.grad
@pytest.mark.parametrize("model", MODELS)
def test_invalid_points_have_finite_pixels_and_gradients(model, dtype):
    entry = ENTRIES[model]
    intrinsics = torch.tensor(entry["intrinsics"], dtype=dtype, requires_grad=True)
    coeffs = torch.tensor(entry["distortion_coeffs"], dtype=dtype, requires_grad=True)
    points = torch.tensor(
        [
            [0.1, -0.2, 1.0],  # valid
            [0.3, 0.1, 0.0],  # z = 0 exactly
            [0.0, 0.0, 0.0],  # the camera centre
            [0.2, 0.2, -0.0],
            [0.4, -0.3, -1.0],  # behind
            [0.5, 0.5, 1e-7],  # in front but closer than min_depth = 1e-6
            [1e-3, 0.0, 2e-6],  # just beyond min_depth
        ],
        dtype=dtype,
        requires_grad=True,
    )
    pixels, valid = CameraModel(intrinsics, model, coeffs).project(points)
    assert valid.tolist() == [True, False, False, False, False, False, True]
    assert torch.isfinite(pixels).all()
    target = torch.full_like(pixels, 100.0)
    residual = torch.where(valid[:, None], pixels - target, torch.zeros_like(pixels))
    (residual**2).sum().backward()
    for grad in (points.grad, intrinsics.grad) + ((coeffs.grad,) if model != "none" else ()):
        assert torch.isfinite(grad).all()
    assert (points.grad[~valid] == 0).all()


def test_min_depth_is_configurable():
    points = torch.tensor([[0.0, 0.0, 0.05], [0.0, 0.0, 0.2]], dtype=torch.float64)
    cam = CameraModel(torch.tensor(PINHOLE["intrinsics"], dtype=torch.float64), min_depth=0.1)
    assert cam.project(points)[1].tolist() == [False, True]


def test_non_finite_points_are_invalid():
    cam = camera("radtan")
    points = torch.tensor([[math.nan, 0.0, 1.0], [0.0, math.inf, 1.0], [0.1, 0.1, 1.0]], dtype=torch.float64)
    assert cam.project(points)[1].tolist() == [False, False, True]


@pytest.mark.parametrize("model", MODELS)
def test_kalibr_round_trip(model):
    extra = {"T_cam_imu": [[1.0, 0.0, 0.0, 0.0]] * 4, "rostopic": "/cam0/image_raw", "timeshift_cam_imu": 0.0}
    entry = {**ENTRIES[model], **extra}
    cam = CameraModel.from_kalibr(entry)
    assert cam.intrinsics.dtype == torch.float64 and cam.intrinsics.shape == (4,)
    assert cam.distortion_model == model and cam.resolution == tuple(entry["resolution"])
    written = cam.to_kalibr()
    assert written == ENTRIES[model]
    assert all(type(v) is float for v in written["intrinsics"] + written["distortion_coeffs"])
    assert all(type(v) is int for v in written["resolution"])
    assert type(written["camera_model"]) is str and type(written["distortion_model"]) is str
    again = CameraModel.from_kalibr(written, dtype=torch.float32)
    assert again.intrinsics.dtype == torch.float32 and again.to_kalibr()["resolution"] == entry["resolution"]


def test_kalibr_none_without_coefficients():
    entry = {k: v for k, v in PINHOLE.items() if k != "distortion_coeffs"}
    cam = CameraModel.from_kalibr(entry)
    assert cam.distortion_coeffs.shape == (0,)
    assert cam.to_kalibr()["distortion_coeffs"] == []


def _without(entry: dict, key: str) -> dict:
    return {k: v for k, v in entry.items() if k != key}


KALIBR_ERRORS = [
    (_without(EUROC_CAM0, "intrinsics"), "missing 'intrinsics'"),
    (_without(EUROC_CAM0, "resolution"), "missing 'resolution'"),
    (_without(EUROC_CAM0, "camera_model"), "missing 'camera_model'"),
    (_without(EUROC_CAM0, "distortion_model"), "missing 'distortion_model'"),
    (_without(EUROC_CAM0, "distortion_coeffs"), "missing 'distortion_coeffs'"),
    ({**EUROC_CAM0, "camera_model": "omni"}, "camera_model must be 'pinhole'.*'omni'"),
    ({**EUROC_CAM0, "camera_model": "ds"}, "camera_model must be 'pinhole'.*'ds'"),
    ({**EUROC_CAM0, "distortion_model": "fov"}, "distortion_model must be one of.*'radtan'.*got 'fov'"),
    ({**EUROC_CAM0, "distortion_model": "Radtan"}, "distortion_model must be one of.*got 'Radtan'"),
    (
        {**EUROC_CAM0, "distortion_coeffs": [0.1, 0.2, 0.0, 0.0, 0.01]},
        r"distortion_coeffs for 'radtan' must be a list of 4.*k1, k2, p1, p2.*got 5",
    ),
    ({**FISHEYE, "distortion_coeffs": [0.1, 0.2, 0.3]}, r"distortion_coeffs for 'equidistant' must be a list of 4.*k1, k2, k3, k4.*got 3"),
    ({**PINHOLE, "distortion_coeffs": [0.1]}, r"distortion_coeffs for 'none' must be an empty list, got 1"),
    ({**EUROC_CAM0, "distortion_coeffs": "0.1 0.2 0 0"}, "distortion_coeffs for 'radtan' must be a list"),
    ({**EUROC_CAM0, "intrinsics": [458.0, 457.0, 367.0]}, r"intrinsics must be a list of 4 numbers \[fu, fv, pu, pv\], got 3"),
    ({**EUROC_CAM0, "intrinsics": [1.0, 458.0, 457.0, 367.0, 248.0]}, "intrinsics must be a list of 4.*got 5"),
    ({**EUROC_CAM0, "intrinsics": ["458", 457.0, 367.0, 248.0]}, r"intrinsics must be a list of 4 numbers.*'458'"),
    ({**EUROC_CAM0, "intrinsics": [math.nan, 457.0, 367.0, 248.0]}, "intrinsics .*finite"),
    ({**EUROC_CAM0, "intrinsics": [0.0, 457.0, 367.0, 248.0]}, "fu, fv > 0, got"),
    ({**EUROC_CAM0, "intrinsics": [458.0, -457.0, 367.0, 248.0]}, "fu, fv > 0, got.*-457"),
    ({**EUROC_CAM0, "resolution": [0, 480]}, r"resolution must be two positive integers \[width, height\], got \[0, 480\]"),
    ({**EUROC_CAM0, "resolution": [752, -480]}, "resolution must be two positive integers.*-480"),
    ({**EUROC_CAM0, "resolution": [752]}, "resolution must be two positive integers.*752"),
    ({**EUROC_CAM0, "resolution": [752.5, 480]}, "resolution must be two positive integers.*752.5"),
    ({**EUROC_CAM0, "resolution": [True, 480]}, "resolution must be two positive integers"),
    ([1, 2, 3], "must be a mapping, got list"),
]


@pytest.mark.parametrize(("entry", "message"), KALIBR_ERRORS)
def test_from_kalibr_rejects(entry, message):
    with pytest.raises(CameraModelError, match=message) as info:
        CameraModel.from_kalibr(entry)
    assert isinstance(info.value, ValueError) and isinstance(info.value, TorchsplineError)


CONSTRUCTOR_ERRORS = [
    (dict(distortion_model="fisheye"), CameraModelError, "distortion_model must be one of.*got 'fisheye'"),
    (dict(distortion_model="radtan"), CameraModelError, r"needs distortion_coeffs of shape \(\.\.\., 4\).*got None"),
    (
        dict(distortion_model="radtan", distortion_coeffs=torch.zeros(5, dtype=torch.float64)),
        ShapeError,
        r"distortion_coeffs for distortion_model 'radtan' must have shape \(\.\.\., 4\).*got \(5,\)",
    ),
    (
        dict(distortion_model="none", distortion_coeffs=torch.zeros(4, dtype=torch.float64)),
        ShapeError,
        r"must have shape \(\.\.\., 0\), got \(4,\)",
    ),
    (
        dict(distortion_model="equidistant", distortion_coeffs=torch.zeros(4)),
        CameraModelError,
        "dtype and device of intrinsics.*got torch.float32",
    ),
    (dict(distortion_model="equidistant", distortion_coeffs=torch.zeros(3, 4, dtype=torch.float64)), ShapeError, "must broadcast"),
    (dict(distortion_model="equidistant", distortion_coeffs=torch.zeros(4, dtype=torch.int64)), ShapeError, "floating-point"),
    (dict(resolution=(640, 0)), CameraModelError, r"resolution must be two positive integers.*\(640, 0\)"),
    (dict(min_depth=0.0), CameraModelError, "min_depth must be a positive number of metres, got 0.0"),
]


@pytest.mark.parametrize(("kwargs", "error", "message"), CONSTRUCTOR_ERRORS)
def test_constructor_rejects(kwargs, error, message):
    intrinsics = torch.tensor(PINHOLE["intrinsics"], dtype=torch.float64).repeat(2, 1)
    with pytest.raises(error, match=message):
        CameraModel(intrinsics, **kwargs)


def test_constructor_rejects_bad_intrinsics():
    with pytest.raises(ShapeError, match=r"intrinsics must have shape \(\.\.\., 4\), got \(3,\)"):
        CameraModel(torch.ones(3, dtype=torch.float64))
    with pytest.raises(CameraModelError, match="fu, fv > 0"):
        CameraModel(torch.tensor([[500.0, 500.0, 320.0, 240.0], [500.0, -1.0, 320.0, 240.0]]))
    with pytest.raises(CameraModelError, match="finite"):
        CameraModel(torch.tensor([500.0, 500.0, math.inf, 240.0]))


def test_to_kalibr_needs_one_camera_and_a_resolution():
    batched = CameraModel(torch.tensor(PINHOLE["intrinsics"]).repeat(2, 1), resolution=(640, 480))
    with pytest.raises(CameraModelError, match=r"intrinsics must have shape \(4,\).*got \(2, 4\)"):
        batched.to_kalibr()
    with pytest.raises(CameraModelError, match="needs the resolution"):
        CameraModel(torch.tensor(PINHOLE["intrinsics"])).to_kalibr()


@pytest.mark.parametrize("model", MODELS)
def test_estimate_intrinsics_toggles_parameters(model):
    fixed = camera(model)
    assert dict(fixed.named_parameters()) == {}
    assert set(dict(fixed.named_buffers())) == {"intrinsics", "distortion_coeffs"}
    free = camera(model, estimate_intrinsics=True)
    params = dict(free.named_parameters())
    assert set(params) == {"intrinsics", "distortion_coeffs"} and dict(free.named_buffers()) == {}
    assert all(isinstance(p, torch.nn.Parameter) for p in params.values())
    pixels, _ = free.project(random_points(4, MAX_RADIUS[model], seed=7))
    pixels.sum().backward()
    assert free.intrinsics.grad is not None and torch.isfinite(free.intrinsics.grad).all()
    assert set(fixed.state_dict()) == set(free.state_dict()) == {"intrinsics", "distortion_coeffs"}


def test_buffers_keep_the_graph_and_parameters_copy():
    upstream = torch.tensor(EUROC_CAM0["intrinsics"], dtype=torch.float64, requires_grad=True)
    coeffs = torch.tensor(EUROC_CAM0["distortion_coeffs"], dtype=torch.float64)
    cam = CameraModel(upstream * 1.0, "radtan", coeffs)
    cam.project(torch.tensor([[0.1, 0.2, 1.0]], dtype=torch.float64))[0].sum().backward()
    assert upstream.grad is not None and upstream.grad[0] != 0
    free = CameraModel(upstream, "radtan", coeffs, estimate_intrinsics=True)
    with torch.no_grad():
        free.intrinsics[0] = 1.0
    assert upstream[0].item() == EUROC_CAM0["intrinsics"][0]


def test_keeps_dtype_and_device(dtype, device):
    cam = CameraModel(
        torch.tensor(FISHEYE["intrinsics"], dtype=dtype, device=device),
        "equidistant",
        torch.tensor(FISHEYE["distortion_coeffs"], dtype=dtype, device=device),
    )
    pixels, valid = cam.project(torch.tensor([[0.1, 0.2, 1.0]], dtype=dtype, device=device))
    assert cam.intrinsics.dtype == dtype and pixels.dtype == dtype and pixels.device.type == device.type
    assert valid.device.type == device.type and cam.unproject(pixels).dtype == dtype


@pytest.mark.parametrize("model", MODELS)
def test_second_derivatives_of_a_fixed_camera_inside_the_context(model):
    # A fixed camera projects as its value plus a detached first-order Jacobian: exact gradients, zero
    # curvature, which made the implicit gradients' "exact" Hessian of reprojection costs no better than
    # Gauss-Newton's. Inside second_derivatives() the projection's own second derivatives.
    from torchspline.camera import second_derivatives

    cam = camera(model)
    points = torch.tensor([[0.3, -0.2, 1.5], [0.1, 0.4, 2.0], [-0.5, 0.2, 1.1]], dtype=torch.float64, requires_grad=True)

    def pixels(p: torch.Tensor) -> torch.Tensor:
        return cam.project(p)[0]

    with second_derivatives():
        assert torch.autograd.gradgradcheck(pixels, (points,))
    assert not torch.autograd.gradgradcheck(pixels, (points,), raise_exception=False)  # outside: flat
    with second_derivatives():
        closed = reference_project(model, points.detach(), cam.intrinsics, cam.distortion_coeffs)
        assert torch.allclose(pixels(points), closed, atol=1e-9)


def test_second_derivatives_is_per_thread():
    # The switch is a ContextVar: another thread's open block leaves this thread's projection on its
    # fast, first-order path (a module-wide counter had turned it off for every thread).
    import threading

    from torchspline.camera import second_derivatives

    cam = camera("radtan")
    points = torch.tensor([[0.3, -0.2, 1.5], [0.1, 0.4, 2.0]], dtype=torch.float64, requires_grad=True)
    opened, release = threading.Event(), threading.Event()

    def hold() -> None:
        with second_derivatives():
            opened.set()
            release.wait(10.0)

    thread = threading.Thread(target=hold)
    thread.start()
    try:
        assert opened.wait(10.0)
        flat = not torch.autograd.gradgradcheck(lambda p: cam.project(p)[0], (points,), raise_exception=False)
    finally:
        release.set()
        thread.join()
    assert flat
