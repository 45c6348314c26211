"""posesplat.cameras: SE(3) exponential, CameraParams, conditioning hints."""

from __future__ import annotations

import math

import numpy as np
import pytest
from shared_data import FOX, SACRE, needs
import scipy.linalg
import torch

from posesplat.cameras import CameraParams, conditioning_hints, rotation_angle_deg, se3_exp, so3_hat
from posesplat.scene import Scene, all_observations

needs_data = needs(FOX / "sparse" / "0", SACRE / "sparse" / "0")


@pytest.fixture(scope="module")
def fox():
    return Scene.load(FOX / "sparse" / "0", FOX / "images")


@pytest.fixture(scope="module")
def sacre3():
    return Scene.load(SACRE / "sparse" / "0", SACRE / "images", downscale=3)


def twist_matrix(xi: np.ndarray) -> np.ndarray:
    m = np.zeros((4, 4))
    m[:3, :3] = so3_hat(torch.from_numpy(xi[3:])).numpy()
    m[:3, 3] = xi[:3]
    return m


# ---------------------------------------------------------------------------------------------
# SE(3) exponential


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-7, 3e-3, 9.99e-3, 1.001e-2, 0.3, 1.5, 3.0])
def test_se3_exp_matches_matrix_exponential(angle):
    rng = np.random.default_rng(int(angle * 1e6) + 1)
    for _ in range(5):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        xi = np.concatenate([rng.normal(size=3), angle * axis])
        got = se3_exp(torch.from_numpy(xi)).numpy()
        np.testing.assert_allclose(got, scipy.linalg.expm(twist_matrix(xi)), atol=1e-14, rtol=0)


def test_hat_and_rotation_independent_of_so3_hat():
    rng = np.random.default_rng(5)
    from scipy.spatial.transform import Rotation

    for _ in range(5):
        a, b = rng.normal(size=3), rng.normal(size=3)
        np.testing.assert_allclose(so3_hat(torch.from_numpy(a)).numpy() @ b, np.cross(a, b), atol=1e-14)
        xi = np.concatenate([rng.normal(size=3), rng.normal(size=3)])
        R = se3_exp(torch.from_numpy(xi))[:3, :3].numpy()
        np.testing.assert_allclose(R, Rotation.from_rotvec(xi[3:]).as_matrix(), atol=1e-14)


def test_se3_exp_batched_and_exact_at_zero():
    xi = torch.randn(4, 3, 6, dtype=torch.float64)
    T = se3_exp(xi)
    assert T.shape == (4, 3, 4, 4)
    assert torch.allclose(T[2, 1], se3_exp(xi[2, 1]))
    assert torch.equal(se3_exp(torch.zeros(6)), torch.eye(4, dtype=torch.float64))
    R = T[..., :3, :3]
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand_as(R), atol=1e-14)
    assert torch.allclose(torch.linalg.det(R), torch.ones(4, 3, dtype=torch.float64))


def test_se3_exp_continuous_across_taylor_switch():
    axis = torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64)
    axis = axis / axis.norm()
    rho = torch.tensor([0.2, 0.1, -0.4], dtype=torch.float64)
    a = se3_exp(torch.cat([rho, axis * (1e-2 * (1 - 1e-9))]))
    b = se3_exp(torch.cat([rho, axis * (1e-2 * (1 + 1e-9))]))
    assert (a - b).abs().max() < 1e-10


@pytest.mark.parametrize("scale", [0.0, 1e-6, 0.00999, 0.0101, 0.7, 2.5])
def test_se3_exp_gradcheck(scale):
    torch.manual_seed(0)
    xi = torch.randn(2, 6, dtype=torch.float64)
    xi[:, 3:] = xi[:, 3:] / xi[:, 3:].norm(dim=-1, keepdim=True) * scale
    xi.requires_grad_(True)
    assert torch.autograd.gradcheck(se3_exp, (xi,), eps=1e-7, atol=1e-7)
    assert torch.autograd.gradgradcheck(se3_exp, (xi,), eps=1e-6, atol=1e-5)


def test_se3_exp_gradient_at_zero_is_generator():
    """d exp(xi) / d xi_k at 0 is the k-th se(3) generator (no NaN from the sqrt)."""
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    J = torch.autograd.functional.jacobian(se3_exp, xi)
    for k in range(6):
        e = np.zeros(6)
        e[k] = 1
        np.testing.assert_allclose(J[..., k].numpy(), twist_matrix(e), atol=1e-15)


def test_rotation_angle_deg():
    for ang in [0.0, 1e-9, 0.01, 1.0, 3.1]:
        R = se3_exp(torch.tensor([0, 0, 0, 0.0, ang, 0.0], dtype=torch.float64))[:3, :3]
        assert float(rotation_angle_deg(R)) == pytest.approx(math.degrees(ang), rel=1e-9, abs=1e-12)


# ---------------------------------------------------------------------------------------------
# CameraParams


@needs_data
def test_zero_params_reproduce_input_exactly(fox, sacre3):
    for scene in (fox, sacre3):
        cp = CameraParams.from_scene(scene)
        assert torch.equal(cp.viewmats(), scene.viewmats())
        for i in range(len(scene)):
            assert torch.equal(cp.viewmat(i), scene.images[i].viewmat)
            cam = scene.camera_of(i)
            assert torch.equal(cp.intrinsics(i), torch.tensor(cam.full_intrinsics, dtype=torch.float64))
            assert torch.equal(cp.intrinsics(i, scene.downscale), scene.intrinsics(i))
            assert cp.intrinsics(i, scene.downscale).tolist() == list(cam.intrinsics())
        vm = cp.export_viewmats()
        assert all(np.array_equal(vm[im.image_id], im.viewmat.numpy()) for im in scene.images)
        assert cp.export_intrinsics() == {cid: c.full_intrinsics for cid, c in scene.cameras.items()}
        assert all(c["rotation_deg"] == 0 and c["center_shift"] == 0 for c in cp.corrections())


@needs_data
def test_left_update_in_camera_frame(fox):
    cp = CameraParams.from_scene(fox)
    T0 = fox.images[2].viewmat
    theta = torch.tensor([0.01, -0.02, 0.03], dtype=torch.float64)
    rho = torch.tensor([0.1, 0.2, -0.05], dtype=torch.float64)
    with torch.no_grad():
        cp.pose_delta[2] = torch.cat([rho, theta])
    T = cp.viewmat(2).detach()
    D = torch.from_numpy(scipy.linalg.expm(twist_matrix(torch.cat([rho, theta]).numpy())))
    assert torch.allclose(T, D @ T0, atol=1e-14)
    # a world point's camera coordinates move by the delta: x_c' = exp(xi) x_c
    X = torch.tensor([0.3, -0.2, 1.0, 1.0], dtype=torch.float64)
    assert torch.allclose(T @ X, D @ (T0 @ X), atol=1e-14)
    # pure translation: t' = t + rho, camera centre moves by -R^T rho
    with torch.no_grad():
        cp.pose_delta[2] = torch.cat([rho, torch.zeros(3, dtype=torch.float64)])
    T = cp.viewmat(2).detach()
    assert torch.allclose(T[:3, 3], T0[:3, 3] + rho, atol=1e-15)
    corr = cp.corrections()[2]
    assert corr["translation"] == pytest.approx(float(rho.norm()))
    assert corr["center_shift"] == pytest.approx(float(rho.norm()))  # R orthonormal
    assert corr["rotation_deg"] == 0
    with torch.no_grad():
        cp.pose_delta[2] = torch.tensor([0, 0, 0, 0, math.radians(2.0), 0], dtype=torch.float64)
    assert cp.corrections()[2]["rotation_deg"] == pytest.approx(2.0, rel=1e-12)


@needs_data
def test_intrinsics_parametrisation(sacre3):
    cp = CameraParams.from_scene(sacre3, tie_focal=False)
    with torch.no_grad():
        cp.log_focal_delta[0] = torch.tensor([math.log(1.05), math.log(0.98)], dtype=torch.float64)
        cp.pp_delta[0] = torch.tensor([0.01, -0.02], dtype=torch.float64)
    i = next(im.index for im in sacre3.images if im.camera_id == 1)
    cam = sacre3.cameras[1]
    K = cp.intrinsics(i).detach()
    exp = [cam.fx * 1.05, cam.fy * 0.98, cam.cx + 0.01 * cam.width, cam.cy - 0.02 * cam.height]
    np.testing.assert_allclose(K.numpy(), exp, rtol=1e-14)
    sx, sy = cam.render_width / cam.width, cam.render_height / cam.height
    np.testing.assert_allclose(cp.intrinsics(i, 3.0).detach().numpy(), np.array(exp) * [sx, sy, sx, sy], rtol=1e-14)
    np.testing.assert_allclose(cp.intrinsics(i, size=(100, 50)).detach().numpy(),
                               np.array(exp) * ([100 / cam.width, 50 / cam.height] * 2), rtol=1e-14)
    c = cp.camera_corrections()[0]
    assert c["fx_pct"] == pytest.approx(5.0) and c["fy_pct"] == pytest.approx(-2.0)
    assert c["cx_px"] == pytest.approx(0.01 * cam.width) and c["cy_px"] == pytest.approx(-0.02 * cam.height)


@needs_data
def test_tie_focal(sacre3, fox):
    cp = CameraParams.from_scene(sacre3)  # SIMPLE_RADIAL: tied by default
    assert bool(cp.tie_focal.all())
    assert not bool(CameraParams.from_scene(fox).tie_focal.any())  # OPENCV: free
    with torch.no_grad():
        cp.log_focal_delta[:] = torch.tensor([0.1, -0.3], dtype=torch.float64)
    K = cp.camera_intrinsics()
    np.testing.assert_allclose((K[:, 0] / cp.intrinsics0[:, 0]).detach().numpy(), math.exp(0.1), rtol=1e-14)
    np.testing.assert_allclose((K[:, 1] / cp.intrinsics0[:, 1]).detach().numpy(), math.exp(0.1), rtol=1e-14)
    cp.camera_intrinsics()[:, 1].sum().backward()
    assert torch.all(cp.log_focal_delta.grad[:, 1] == 0) and torch.all(cp.log_focal_delta.grad[:, 0] != 0)


@needs_data
def test_fixed_and_learnable_flags(fox):
    cp = CameraParams.from_scene(fox, fixed_images=[0, 3], learn_pp=False)
    assert [g["name"] for g in cp.param_groups()] == ["pose", "focal"]
    assert not cp.pp_delta.requires_grad
    with torch.no_grad():
        cp.pose_delta.fill_(0.01)
    V = cp.viewmats()
    assert torch.equal(V[0], fox.images[0].viewmat) and torch.equal(V[3], fox.images[3].viewmat)
    assert torch.equal(cp.viewmat(3), fox.images[3].viewmat) and torch.equal(cp.viewmat(1), V[1])
    assert not torch.allclose(V[1], fox.images[1].viewmat)
    V.sum().backward()
    g = cp.pose_delta.grad
    assert torch.all(g[[0, 3]] == 0) and torch.all(g[1].abs() > 0)
    cp.set_learnable(poses=False, pp=True)
    assert [g["name"] for g in cp.param_groups()] == ["focal", "pp"]
    assert torch.equal(cp.viewmat(1).detach(), V[1].detach())  # frozen groups keep their value
    cp.set_fixed_images([])
    assert not torch.equal(cp.viewmat(0).detach(), fox.images[0].viewmat)
    cp.set_fixed_cameras([0])
    with torch.no_grad():
        cp.log_focal_delta.fill_(0.2)
    assert torch.equal(cp.intrinsics(0).detach(), cp.intrinsics0[0])


def _small_params(n=3, c=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    V = se3_exp(torch.randn(n, 6, generator=g, dtype=torch.float64))
    K = torch.tensor([[500.0, 510.0, 320.0, 240.0], [800.0, 800.0, 400.0, 300.0]], dtype=torch.float64)[:c]
    cp = CameraParams(V, K, sizes=[(640, 480), (800, 600)][:c], camera_index=[0, 1, 0][:n], tie_focal=[False, True][:c])
    with torch.no_grad():
        for p in (cp.pose_delta, cp.log_focal_delta, cp.pp_delta):
            p.copy_(0.1 * torch.randn(p.shape, generator=g, dtype=torch.float64))
    return cp


def test_gradcheck_camera_params():
    from torch.func import functional_call

    cp = _small_params()
    inputs = tuple(p.detach().clone().requires_grad_(True) for p in (cp.pose_delta, cp.log_focal_delta, cp.pp_delta))

    def g(pose, lf, pp):
        params = {"pose_delta": pose, "log_focal_delta": lf, "pp_delta": pp}
        outs = [functional_call(cp, params, (i, ds)) for i, ds in ((0, 1.0), (1, 3.0), (2, 2.0))]
        return torch.cat([torch.cat([V.reshape(-1), K]) for V, K in outs])

    assert torch.autograd.gradcheck(g, inputs, eps=1e-7, atol=1e-6)
    V, K = cp(1, 3.0)
    assert torch.equal(V, cp.viewmat(1)) and torch.equal(K, cp.intrinsics(1, 3.0))


def test_viewmat_jacobian_matches_central_differences_and_respects_held_images():
    cp = _small_params()
    with torch.no_grad():
        cp.pose_delta[1] = torch.tensor([0.02, -0.01, 0.03, 0.1, -0.2, 0.05], dtype=torch.float64)
        cp.pose_unit[:] = torch.tensor([0.5, 0.5, 0.5, 0.01, 0.01, 0.01], dtype=torch.float64)
    J = cp.viewmat_jacobian(1)
    x0 = cp.pose_delta[1].detach().clone()
    for k in range(6):
        e = torch.zeros(6, dtype=torch.float64)
        e[k] = 1e-6
        with torch.no_grad():
            cp.pose_delta[1] = x0 + e
            Vp = cp.viewmat(1)
            cp.pose_delta[1] = x0 - e
            Vm = cp.viewmat(1)
            cp.pose_delta[1] = x0
        assert torch.allclose(J[k], (Vp - Vm) / 2e-6, atol=1e-8), k
        assert float(J[k].abs().max()) > 1e-3
    cp.set_fixed_images([1])
    assert torch.equal(cp.viewmat_jacobian(1), torch.zeros(6, 4, 4, dtype=torch.float64))


@pytest.mark.parametrize("tie", [False, True])
def test_intrinsics_jacobian_matches_autograd(tie):
    cp = _small_params()
    with torch.no_grad():
        cp.tie_focal[:] = tie
        cp.log_focal_delta[:] = torch.tensor([0.01, -0.02], dtype=torch.float64)
        cp.pp_delta[:] = torch.tensor([0.003, -0.001], dtype=torch.float64)
        cp.focal_unit[:] = torch.tensor([0.002, 0.003], dtype=torch.float64)
        cp.pp_unit[:] = torch.tensor([0.004, 0.005], dtype=torch.float64)
    for i, size in ((0, None), (1, (37, 23))):
        row = int(cp.camera_index[i])
        lf0, pp0 = cp.log_focal_delta.detach().clone(), cp.pp_delta.detach().clone()

        def K(p):
            lf, pp = lf0.clone(), pp0.clone()
            lf[row], pp[row] = p[:2], p[2:]
            return torch.func.functional_call(cp, {"log_focal_delta": lf, "pp_delta": pp}, (i, 1.0, size))[1]

        want = torch.autograd.functional.jacobian(K, torch.cat([lf0[row], pp0[row]])).T
        assert torch.allclose(cp.intrinsics_jacobian(i, size), want, atol=1e-12), (i, tie)
    cp.set_fixed_cameras([int(cp.camera_index[0])])
    assert torch.equal(cp.intrinsics_jacobian(0), torch.zeros(4, 4, dtype=torch.float64))


def _project(cp: CameraParams, i: int, X: torch.Tensor) -> torch.Tensor:
    T = cp.viewmat(i)
    K = cp.intrinsics(i)
    pc = X @ T[:3, :3].T + T[:3, 3]
    return torch.stack([K[0] * pc[:, 0] / pc[:, 2] + K[2], K[1] * pc[:, 1] / pc[:, 2] + K[3]], -1)


def test_recovers_known_pose_and_intrinsics_from_projections():
    """Fitting the deltas to projections of a perturbed camera recovers the perturbation."""
    g = torch.Generator().manual_seed(3)
    X = torch.randn(100, 3, generator=g, dtype=torch.float64) + torch.tensor([0, 0, 6.0], dtype=torch.float64)
    V0 = torch.eye(4, dtype=torch.float64)[None]
    K0 = torch.tensor([[600.0, 600.0, 320.0, 240.0]], dtype=torch.float64)
    truth = CameraParams(V0, K0, sizes=[(640, 480)], camera_index=[0])
    xi = torch.tensor([0.05, -0.03, 0.1, 0.02, -0.01, 0.015], dtype=torch.float64)
    with torch.no_grad():
        truth.pose_delta[0] = xi
        truth.log_focal_delta[0] = torch.tensor([0.02, 0.02], dtype=torch.float64)
        truth.pp_delta[0] = torch.tensor([0.005, -0.004], dtype=torch.float64)
    target = _project(truth, 0, X).detach()
    cp = CameraParams(V0, K0, sizes=[(640, 480)], camera_index=[0], tie_focal=True)
    opt = torch.optim.LBFGS(list(cp.parameters()), max_iter=200, tolerance_grad=1e-14, tolerance_change=1e-16,
                            line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = ((_project(cp, 0, X) - target) ** 2).mean()
        loss.backward()
        return loss

    for _ in range(3):
        opt.step(closure)
    assert torch.allclose(cp.pose_delta[0].detach(), xi, atol=1e-6)
    assert torch.allclose(cp.log_focal_delta[0, 0].detach(), torch.tensor(0.02, dtype=torch.float64), atol=1e-7)
    assert torch.allclose(cp.pp_delta[0].detach(), truth.pp_delta[0].detach(), atol=1e-7)


# ---------------------------------------------------------------------------------------------
# conditioning hints


@needs_data
def test_conditioning_hints_match_finite_differences(fox):
    hints = conditioning_hints(fox, max_points=10**9)
    for g in ("translation", "rotation", "focal", "principal_point"):
        assert hints[g] > 0 and math.isfinite(hints[g]) and len(hints["per_image"][g]) == len(fox)
    cam = fox.cameras[1]
    assert hints["principal_point"] == pytest.approx(math.sqrt((cam.width**2 + cam.height**2) / 2))
    # finite differences of the real projection for one image: RMS pixel motion per unit step
    i = 4
    X = torch.from_numpy(all_observations(fox.reconstruction)[fox.images[i].image_id][0])
    cp = CameraParams.from_scene(fox)
    base = _project(cp, i, X).detach()
    h = 1e-6

    def rms(param, cols, row):
        sq = []
        for k in cols:
            with torch.no_grad():
                param.zero_()
                param[row, k] = h
            d = (_project(cp, i, X).detach() - base) / h
            sq.append((d**2).sum(-1))
        with torch.no_grad():
            param.zero_()
        return float(torch.sqrt(torch.stack(sq).mean()))

    per = hints["per_image"]
    assert rms(cp.pose_delta, range(3), i) == pytest.approx(per["translation"][i], rel=1e-4)
    assert rms(cp.pose_delta, range(3, 6), i) == pytest.approx(per["rotation"][i], rel=1e-4)
    assert rms(cp.log_focal_delta, range(2), 0) == pytest.approx(per["focal"][i], rel=1e-4)
    assert rms(cp.pp_delta, range(2), 0) == pytest.approx(per["principal_point"][i], rel=1e-4)
    half = conditioning_hints(fox, downscale=2.0)
    assert half["principal_point"] == pytest.approx(hints["principal_point"] / 2)
    assert half["rotation"] == pytest.approx(hints["rotation"] / 2, rel=0.05)  # subsampled points


@pytest.mark.parametrize("angle", [1e-4, 0.01, 0.5, 3.0])
def test_so3_log_inverts_the_exponential(angle):
    from posesplat.cameras import so3_log

    axis = torch.tensor([0.3, -0.5, 0.81], dtype=torch.float64)
    theta = axis / axis.norm() * angle
    R = se3_exp(torch.cat([torch.zeros(3, dtype=torch.float64), theta]))[:3, :3]
    torch.testing.assert_close(so3_log(R), theta, rtol=0, atol=1e-10)


def test_set_viewmats_and_focal_are_the_parametrisation_inverted():
    """Arbitrary targets in, the same T_cw and (fx, fy) out of :meth:`viewmats` and
    :meth:`camera_intrinsics`, whatever the units; fixed images and cameras keep their input."""
    g = torch.Generator().manual_seed(0)
    n = 5
    V0 = se3_exp(torch.randn(n, 6, generator=g, dtype=torch.float64))
    K0 = torch.tensor([[100.0, 110, 50, 40], [90.0, 90, 45, 35]], dtype=torch.float64)
    cams = CameraParams(V0, K0, [[100, 80], [90, 70]], [0, 0, 1, 1, 1], tie_focal=[False, True],
                        fixed_images=[2], fixed_cameras=None)
    cams.set_units(pose=[0.1, 0.2, 0.3, 0.01, 0.02, 0.03], focal=[0.01, 0.02])
    target = se3_exp(0.05 * torch.randn(n, 6, generator=g, dtype=torch.float64)) @ V0
    cams.set_viewmats(target)
    V = cams.viewmats().detach()
    free = [0, 1, 3, 4]
    torch.testing.assert_close(V[free], target[free], rtol=0, atol=1e-12)
    torch.testing.assert_close(V[2], V0[2], rtol=0, atol=0)
    cams.set_focal(torch.tensor([[103.0, 108.0], [92.0, 94.0]], dtype=torch.float64))
    K = cams.camera_intrinsics().detach()
    torch.testing.assert_close(K[0, :2], torch.tensor([103.0, 108.0], dtype=torch.float64), rtol=1e-14, atol=0)
    tied = math.sqrt(92.0 * 94.0)  # one focal length: their geometric mean
    torch.testing.assert_close(K[1, :2], torch.tensor([tied, tied], dtype=torch.float64), rtol=1e-14, atol=0)
    torch.testing.assert_close(K[:, 2:], K0[:, 2:], rtol=0, atol=0)
    cams.set_fixed_cameras([0])
    before = cams.camera_intrinsics().detach().clone()
    cams.set_focal(torch.tensor([[1.0, 1.0], [92.0, 94.0]], dtype=torch.float64))
    # a fixed camera shows its input; set_focal leaves its parameter as it was
    torch.testing.assert_close(cams.camera_intrinsics().detach()[0], K0[0], rtol=0, atol=0)
    torch.testing.assert_close(cams.camera_intrinsics().detach()[1], before[1], rtol=0, atol=0)


@pytest.mark.parametrize("angle", [0.0, 0.3, 1.5, 3.0, 3.14159, 3.14159265358979])
def test_rotmat_to_quat_inverts_quat_to_rotmat_at_every_angle(angle):
    """Shepperd's method: 180 degrees included (the old gauge conversion divided by w ~ 0 there)."""
    from posesplat.geometry import quat_to_rotmat, rotmat_to_quat

    g = torch.Generator().manual_seed(int(angle * 1000))
    for _ in range(20):
        axis = torch.randn(3, generator=g, dtype=torch.float64)
        axis /= axis.norm()
        q = torch.cat([torch.tensor([math.cos(angle / 2)], dtype=torch.float64), math.sin(angle / 2) * axis])
        R = quat_to_rotmat(q[None])[0]
        got = rotmat_to_quat(R)
        assert torch.allclose(quat_to_rotmat(got[None])[0], R, atol=1e-10), (angle, q, got)
        assert abs(float(got.norm()) - 1) < 1e-12 and float(got[0]) >= 0
