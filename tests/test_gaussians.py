"""Splat parameters, 3DGS densification with the optimiser state, PLY files, a short fit."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch

import posesplat
from posesplat.conventions import SH_C0, SH_C1
from posesplat.densify import Densifier, MCMCDensifier
from posesplat.gaussians import (
    DEFAULT_LRS, PARAM_NAMES, Splats, active_sh_degree, edit_splats,
    load_ply, ply_field_names, reset_opacity, save_ply, sh0_to_rgb,
)
from posesplat.render_output import RenderOutput


def _random_splats(seed: int, n: int, sh_degree: int = 3) -> Splats:
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g)
    return Splats(r(n, 3), r(n, 3) - 2, r(n, 4), r(n), r(n, 1, 3), r(n, (sh_degree + 1) ** 2 - 1, 3))


# -------------------------------------------------------------------- from_points, render_args
def test_from_points_scale_is_knn_mean_distance():
    g = torch.Generator().manual_seed(0)
    xyz = torch.rand(300, 3, generator=g, dtype=torch.float64) * torch.tensor([4.0, 1.0, 0.3], dtype=torch.float64)
    xyz[7] = xyz[3]  # a duplicate point: its nearest neighbour is at distance 0
    rgb = torch.rand(300, 3, generator=g, dtype=torch.float64)
    s = Splats.from_points(xyz, rgb)

    d = torch.cdist(xyz, xyz)
    d.fill_diagonal_(float("inf"))
    want = d.topk(3, dim=1, largest=False).values.mean(1)
    assert torch.allclose(s.scales.detach().double(), want[:, None].expand(-1, 3), rtol=1e-6, atol=1e-7)
    assert float(want[3]) > 0 and torch.allclose(s.scales[3].double(), want[3], rtol=1e-6)

    assert s.means.dtype == torch.float32 and torch.equal(s.means.detach(), xyz.float())
    assert torch.equal(s.quats.detach(), torch.tensor([1.0, 0, 0, 0]).expand(300, 4))
    assert torch.allclose(s.opacities.detach(), torch.full((300,), 0.1), atol=1e-7)
    assert s.sh0.shape == (300, 1, 3) and s.shN.shape == (300, 15, 3) and s.sh_degree == 3
    assert torch.allclose(s.sh0[:, 0].detach().double(), (rgb - 0.5) / SH_C0, atol=1e-6)
    assert torch.allclose(sh0_to_rgb(s.sh0[:, 0].detach()).double(), rgb, atol=1e-6)
    assert torch.count_nonzero(s.shN) == 0
    s2 = Splats.from_points(xyz, rgb)
    assert all(torch.equal(a, b) for a, b in zip(s.parameters(), s2.parameters()))
    s0 = Splats.from_points(xyz.numpy(), rgb.numpy(), sh_degree=0, init_opacity=0.5, knn=1)
    assert s0.shN.shape == (300, 0, 3) and s0.sh_degree == 0
    assert torch.allclose(s0.scales[:, 0].double(), d.min(1).values.clamp_min(1e-7), rtol=1e-6)
    assert torch.allclose(s0.opacities.detach(), torch.full((300,), 0.5))


def test_from_points_init_scale_multiplies_the_knn_scale():
    g = torch.Generator().manual_seed(1)
    xyz, rgb = torch.rand(50, 3, generator=g), torch.rand(50, 3, generator=g)
    base, small = Splats.from_points(xyz, rgb), Splats.from_points(xyz, rgb, init_scale=0.1)
    assert torch.allclose(small.scales.detach(), 0.1 * base.scales.detach(), rtol=1e-6)
    assert torch.equal(small.means, base.means) and torch.equal(small.sh0, base.sh0)
    lone = Splats.from_points(xyz[:1], rgb[:1], init_scale=0.5)
    assert torch.allclose(lone.scales.detach(), torch.full((1, 3), 0.005))
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="init_scale"):
            Splats.from_points(xyz, rgb, init_scale=bad)


def test_render_args_and_the_colour_of_one_big_gaussian():
    rgb = torch.tensor([[0.2, 0.6, 0.9]])
    s = Splats.from_points(torch.tensor([[0.0, 0.0, 2.0]]), rgb, sh_degree=3, init_opacity=0.7)
    with torch.no_grad():
        s.log_scales.fill_(math.log(0.5))
    means, quats, scales, opacities, colors = s.render_args()
    assert all(t.is_contiguous() for t in (means, quats, scales, opacities, colors))
    assert colors.shape == (1, 16, 3) and torch.equal(colors[:, 0], s.sh0[:, 0])
    assert torch.allclose(scales, torch.full((1, 3), 0.5)) and torch.allclose(opacities, torch.tensor([0.7]))

    W, H = 32, 24
    K = torch.tensor([20.0, 20.0, 16.5, 12.5])  # the mean projects onto pixel (16, 12)'s centre
    view = torch.eye(4)
    out = posesplat.render(*s.render_args(), view, K, W, H)
    assert torch.allclose(out.image[12, 16], 0.7 * rgb[0], atol=1e-5)
    assert abs(float(out.alpha[12, 16].detach()) - 0.7) < 1e-5
    # off the centre the alpha falls off with the 2D Gaussian: sigma_2d^2 = (20 * 0.5 / 2)^2 + 0.3
    var = (20 * 0.5 / 2) ** 2 + 0.3
    assert torch.allclose(out.image[12, 20], 0.7 * math.exp(-0.5 * 16 / var) * rgb[0], atol=1e-5)

    # the SH order: shN[:, 1] (k = 2, the z coefficient) adds C1 * coeff at the view direction +z
    with torch.no_grad():
        s.shN[0, 1] = torch.tensor([0.1, -0.2, 0.05])
    out = posesplat.render(*s.render_args(), view, K, W, H)
    assert torch.allclose(out.image[12, 16], 0.7 * (rgb[0] + SH_C1 * torch.tensor([0.1, -0.2, 0.05])), atol=1e-5)
    out.image.sum().backward()
    for name in PARAM_NAMES:
        grad = getattr(s, name).grad
        assert grad is not None and torch.isfinite(grad).all(), name
    assert float(s.log_scales.grad.abs().sum()) > 0 and float(s.opacity_logits.grad.abs().sum()) > 0


def test_param_groups_and_sh_schedule():
    s = _random_splats(0, 5)
    groups = s.param_groups({"sh0": 0.01}, scene_scale=3.0)
    assert [gr["name"] for gr in groups] == list(PARAM_NAMES)
    lr = {gr["name"]: gr["lr"] for gr in groups}
    assert lr["means"] == pytest.approx(DEFAULT_LRS["means"] * 3.0) and lr["sh0"] == 0.01
    assert lr["shN"] == pytest.approx(DEFAULT_LRS["shN"])
    assert all(gr["params"][0] is getattr(s, gr["name"]) for gr in groups)
    with pytest.raises(KeyError):
        s.param_groups({"opacity": 0.1})
    torch.optim.Adam(groups, eps=1e-15)
    assert [active_sh_degree(k, 1000, 3) for k in (0, 999, 1000, 2500, 3000, 10**6)] == [0, 0, 1, 2, 3, 3]
    assert active_sh_degree(5000, 1000, 1) == 1


# -------------------------------------------------------------------- PLY
def _header_and_data(path):
    with open(path, "rb") as f:
        raw = f.read()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    return raw[:end].decode("ascii"), raw[end:]


def test_ply_layout_is_3dgs_and_round_trip_is_exact(tmp_path):
    n = 37
    s = _random_splats(1, n, sh_degree=3)
    path = tmp_path / "point_cloud.ply"
    path.write_bytes(b"old contents")
    save_ply(s, path)
    assert sorted(os.listdir(tmp_path)) == ["point_cloud.ply"]  # replaced, no temporary left

    names = ply_field_names(3)
    assert len(names) == 62
    assert names[:9] == ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    assert names[9:54] == [f"f_rest_{i}" for i in range(45)]
    assert names[54:] == ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    header, body = _header_and_data(path)
    assert header == ("ply\nformat binary_little_endian 1.0\nelement vertex 37\n"
                      + "".join(f"property float {x}\n" for x in names) + "end_header\n")
    assert len(body) == n * 62 * 4
    data = np.frombuffer(body, dtype="<f4").reshape(n, 62)
    t = lambda a: a.detach().numpy()
    assert np.array_equal(data[:, 0:3], t(s.means)) and not data[:, 3:6].any()
    assert np.array_equal(data[:, 6:9], t(s.sh0[:, 0]))
    for c in range(3):  # channel-major: all of R's 15 rest coefficients, then G's, then B's
        assert np.array_equal(data[:, 9 + 15 * c: 24 + 15 * c], t(s.shN[:, :, c]))
    assert np.array_equal(data[:, 54], t(s.opacity_logits))
    assert np.array_equal(data[:, 55:58], t(s.log_scales)) and np.array_equal(data[:, 58:62], t(s.quats))

    back = load_ply(path)
    assert back.sh_degree == 3 and len(back) == n
    for name in PARAM_NAMES:
        assert torch.equal(getattr(back, name), getattr(s, name)), name

    s0 = _random_splats(2, 4, sh_degree=0)
    save_ply(s0, tmp_path / "d0.ply")
    header, body = _header_and_data(tmp_path / "d0.ply")
    assert "f_rest" not in header and len(body) == 4 * 17 * 4
    back0 = load_ply(tmp_path / "d0.ply")
    assert all(torch.equal(getattr(back0, k), getattr(s0, k)) for k in PARAM_NAMES)

    (tmp_path / "cut.ply").write_bytes((tmp_path / "d0.ply").read_bytes()[:-3])
    with pytest.raises(ValueError, match="cut.ply: not a readable PLY file: .*early end-of-file"):
        load_ply(tmp_path / "cut.ply")
    # other writers' PLYs: ASCII, or big endian, load to the same splats (float32 both ways)
    import plyfile

    binary = plyfile.PlyData.read(str(path))
    for name, kw in (("ascii.ply", {"text": True}), ("big.ply", {"byte_order": ">"})):
        plyfile.PlyData(binary.elements, **kw).write(str(tmp_path / name))
        other = load_ply(tmp_path / name)
        assert all(torch.equal(getattr(other, k), getattr(s, k)) for k in PARAM_NAMES), name


# -------------------------------------------------------------------- densification
def _fake_out(grads, radii, width=40, height=30):
    m = torch.zeros(len(grads), 2, requires_grad=True)
    m.grad = torch.as_tensor(grads, dtype=torch.float32)
    return RenderOutput(image=torch.zeros(height, width, 3), alpha=torch.zeros(height, width),
                        radii=torch.as_tensor(radii, dtype=torch.int32), means2d=m, depths=torch.ones(len(grads)))


def _constructed_case():
    """7 Gaussians, scene scale 1: clone below max scale 0.01, split above; threshold 2e-5."""
    #            0 clone  1 split  2 faint  3 huge   4 keep   5 screen  6 clone (seen once)
    scale = [0.005, 0.05, 0.05, 0.2, 0.05, 0.05, 0.008]
    opac = [0.5, 0.6, 0.001, 0.5, 0.5, 0.5, 0.4]
    g = torch.Generator().manual_seed(3)
    n = len(scale)
    s = Splats(torch.randn(n, 3, generator=g), torch.log(torch.tensor(scale))[:, None].repeat(1, 3),
               torch.randn(n, 4, generator=g), torch.logit(torch.tensor(opac)), torch.randn(n, 1, 3, generator=g),
               torch.randn(n, 15, 3, generator=g))
    with torch.no_grad():
        s.log_scales[1] += torch.tensor([0.0, -0.5, -1.0])  # anisotropic, to check the rotated samples
    opt = torch.optim.Adam(s.param_groups(None, 1.0), eps=1e-15)
    for _ in range(2):  # distinct Adam state per row
        for p in s.parameters():
            p.grad = torch.randn(p.shape, generator=g)
        opt.step()
    d = Densifier(grad_threshold=2e-5, generator=torch.Generator().manual_seed(0))
    hi, hi2, lo = [3e-5, 4e-5], [6e-5, -8e-5], [1e-6, 0.0]
    # view 1: everything visible; 4 and 6 have a gradient norm of 3e-5
    d.update(_fake_out([hi, hi2, lo, lo, [3e-5, 0], lo, [0, 3e-5]], [3, 4, 2, 9, 4, 30, 2]))
    # view 2: 6 is not seen (its mean stays 3e-5); 4 is seen with no gradient (its mean drops to 1.5e-5)
    d.update(_fake_out([hi, hi2, lo, lo, [0, 0], lo, [1.0, 1.0]], [3, 4, 2, 9, 4, 5, 0]))
    return s, opt, d


def test_densify_clones_splits_prunes_and_adam_state_follows():
    s, opt, d = _constructed_case()
    old = {k: v.detach().clone() for k, v in s.params().items()}
    old_state = {k: {sk: sv.clone() for sk, sv in opt.state[getattr(s, k)].items()} for k in PARAM_NAMES}
    assert torch.allclose(d.mean_grads()[[0, 1, 4, 6]].float(), torch.tensor([5e-5, 1e-4, 1.5e-5, 3e-5]), rtol=1e-5)

    stats = d.step(s, opt, scene_scale=1.0)
    assert stats == {"before": 7, "cloned": 2, "split": 1, "pruned": 3, "after": 7}
    kept, cloned = [0, 4, 6], [0, 6]
    for name in PARAM_NAMES:
        p = getattr(s, name)
        assert p.shape[0] == 7 and isinstance(p, torch.nn.Parameter)
        assert torch.equal(p[:3], old[name][kept]), name
        assert torch.equal(p[3:5], old[name][cloned]), name
        st = opt.state[p]
        assert torch.equal(st["exp_avg"][:3], old_state[name]["exp_avg"][kept]), name
        assert torch.equal(st["exp_avg_sq"][:3], old_state[name]["exp_avg_sq"][kept]), name
        assert torch.count_nonzero(st["exp_avg"][3:]) == 0 and torch.count_nonzero(st["exp_avg_sq"][3:]) == 0
        assert torch.equal(st["step"], old_state[name]["step"])
        group = next(gr for gr in opt.param_groups if gr["name"] == name)
        assert group["params"] == [p]
    assert len(opt.state) == len(PARAM_NAMES)
    # the two children of Gaussian 1
    for name in ("quats", "opacity_logits", "sh0", "shN"):
        assert torch.equal(getattr(s, name)[5:], old[name][[1, 1]]), name
    assert torch.allclose(s.log_scales[5:], old["log_scales"][[1, 1]] - math.log(1.6), atol=1e-6)
    from posesplat.gaussians import quat_to_rotmat
    R = quat_to_rotmat(old["quats"][1:2])[0]
    local = (s.means[5:].detach() - old["means"][1]) @ R / torch.exp(old["log_scales"][1])  # in parent sigmas
    assert float(local.abs().max()) < 5 and float(local.abs().max()) > 1e-3
    assert not torch.equal(s.means[5], s.means[6])
    assert d.grad_accum.shape == (7,) and float(d.grad_accum.abs().sum()) == 0  # statistics reset

    # the optimiser keeps working on the new tensors
    for p in s.parameters():
        p.grad = torch.ones_like(p)
    opt.step()
    assert not torch.equal(s.means[3:5], old["means"][cloned])


def test_split_children_are_sampled_from_the_parent_gaussian():
    n = 1000
    q = torch.tensor([0.8, 0.3, -0.4, 0.2])
    sc = torch.tensor([0.5, 0.05, 0.01])
    s = Splats(torch.ones(n, 3), torch.log(sc).repeat(n, 1), q.repeat(n, 1), torch.zeros(n),
               torch.zeros(n, 1, 3), torch.zeros(n, 0, 3))
    d = Densifier(grad_threshold=1e-3, max_screen_radius=None, generator=torch.Generator().manual_seed(1))
    d.update(_fake_out(torch.ones(n, 2), torch.ones(n)))
    assert d.step(s, None, scene_scale=10.0) == {"before": n, "cloned": 0, "split": n, "pruned": 0, "after": 2 * n}
    from posesplat.gaussians import quat_to_rotmat
    R = quat_to_rotmat(q[None])[0].double()
    offsets = s.means.detach().double() - 1.0
    cov = offsets.T @ offsets / (2 * n)
    want = R @ torch.diag(sc.double() ** 2) @ R.T
    assert float((cov - want).abs().max()) < 0.1 * float(sc[0]) ** 2
    local = offsets @ R  # in the parent's axes: independent, with the parent's sigmas
    assert torch.allclose(local.std(0), sc.double(), rtol=0.1)
    assert torch.allclose(torch.exp(s.log_scales[0]), sc / 1.6, rtol=1e-6)


def test_densify_cap_takes_the_largest_gradients_and_screen_prune_is_optional():
    s, opt, d = _constructed_case()
    d.max_gaussians = 8  # room for one more: the split of 1 (largest mean gradient, 1e-4) costs one
    stats = d.step(s, opt, scene_scale=1.0, prune_screen=False)
    assert stats == {"before": 7, "cloned": 0, "split": 1, "pruned": 2, "after": 6}  # 5 kept: no screen pruning
    assert len(s) <= 8

    s, opt, d = _constructed_case()
    d.max_gaussians = 7
    stats = d.step(s, opt, scene_scale=1.0)
    assert stats == {"before": 7, "cloned": 0, "split": 0, "pruned": 3, "after": 4}

    d = Densifier()  # the default threshold is 3DGS's 0.0002 NDC units, in pixels of the render
    d.update(_fake_out([[0.0, 0.0]], [1], width=800, height=600))
    assert d.threshold() == pytest.approx(0.0002 / 400)


def test_reset_opacity_and_edit():
    s, opt, d = _constructed_case()
    before = s.opacities.detach().clone()
    p = s.opacity_logits
    reset_opacity(s, opt, 0.01)
    assert s.opacity_logits is p
    assert torch.allclose(s.opacities.detach(), torch.minimum(before, torch.tensor(0.01)), atol=1e-7)
    assert torch.count_nonzero(opt.state[p]["exp_avg"]) == 0
    assert torch.count_nonzero(opt.state[s.means]["exp_avg"]) > 0
    means = s.means.detach().clone()
    edit_splats(s, opt, torch.tensor([4, 4, 0]))
    assert torch.equal(s.means, means[[4, 4, 0]]) and opt.state[s.means]["exp_avg"].shape == (3, 3)
    edit_splats(s, None, torch.ones(3, dtype=torch.bool))
    assert len(s) == 3


# -------------------------------------------------------------------- a short fit
W, H = 32, 24
_K = torch.tensor([30.0, 30.0, 16.0, 12.0])
_VIEW = torch.eye(4)


def _target() -> torch.Tensor:
    g = torch.Generator().manual_seed(1)
    n = 30
    z = 3 + torch.rand(n, generator=g)
    xy = (torch.rand(n, 2, generator=g) - 0.5) * torch.tensor([W / 30, H / 30]) * z[:, None] * 1.1
    means = torch.cat([xy, z[:, None]], 1)
    out = posesplat.render(means, torch.randn(n, 4, generator=g), 0.05 + 0.25 * torch.rand(n, 3, generator=g),
                           0.5 + 0.5 * torch.rand(n, generator=g), torch.rand(n, 3, generator=g),
                           _VIEW, _K, W, H)
    return out.image


def _fit(seed: int, steps: int, densify: bool = True):
    target = _target()
    g = torch.Generator().manual_seed(seed)
    z = 3 + torch.rand(20, generator=g)
    xy = (torch.rand(20, 2, generator=g) - 0.5) * torch.tensor([W / 30, H / 30]) * z[:, None]
    s = Splats.from_points(torch.cat([xy, z[:, None]], 1), torch.full((20, 3), 0.5), sh_degree=1, init_opacity=0.3)
    lrs = {"means": 1e-2, "log_scales": 2e-2, "sh0": 2e-2, "opacity_logits": 5e-2}
    opt = torch.optim.Adam(s.param_groups(lrs, scene_scale=1.0), eps=1e-15)
    d = Densifier(max_screen_radius=None, max_gaussians=400, generator=torch.Generator().manual_seed(seed))
    losses = []
    for it in range(steps):
        out = posesplat.render(*s.render_args(), _VIEW, _K, W, H, sh_degree=active_sh_degree(it, 50, 1))
        loss = (out.image - target).abs().mean()
        loss.backward()
        losses.append(float(loss.detach()))
        d.update(out)
        opt.step()
        opt.zero_grad(set_to_none=True)
        if densify and it % 25 == 0 and 0 < it <= 100:
            d.step(s, opt, scene_scale=4.0)
    with torch.no_grad():
        final = float((posesplat.render(*s.render_args(), _VIEW, _K, W, H).image - target).abs().mean())
    return losses[0], final, s


def test_short_fit_with_densification_lowers_the_loss():
    first, final, s = _fit(0, 150)
    _, final_fixed, s_fixed = _fit(0, 150, densify=False)
    assert len(s_fixed) == 20 and 20 < len(s) <= 400
    assert final < first / 15, (first, final)
    assert final < final_fixed / 3, (final, final_fixed)


def test_same_seed_same_bits():
    _, _, a = _fit(3, 60)
    _, _, b = _fit(3, 60)
    _, _, c = _fit(4, 60)
    assert len(a) == len(b) > 20
    for name in PARAM_NAMES:
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert len(a) != len(c) or not torch.equal(a.means, c.means)


# -------------------------------------------------------------------- MCMC
def test_mcmc_relocates_dead_and_grows_to_the_cap():
    s = _random_splats(5, 40, sh_degree=1)
    with torch.no_grad():
        s.opacity_logits[:10] = -10.0  # dead
    opt = torch.optim.Adam(s.param_groups(None, 1.0))
    for p in s.parameters():
        p.grad = torch.ones_like(p)
    opt.step()
    m = MCMCDensifier(cap_max=41, generator=torch.Generator().manual_seed(0))
    stats = m.step(s, opt)
    assert stats == {"before": 40, "relocated": 10, "added": 1, "after": 41}
    assert float(s.opacities.detach().min()) > m.min_opacity
    assert torch.count_nonzero(opt.state[s.means]["exp_avg"][:10]) == 0
    assert torch.count_nonzero(opt.state[s.means]["exp_avg"][40:]) == 0
    assert m.step(s, opt)["after"] == 41  # at the cap the count stays
    # relocation keeps the peak opacity: n copies of opacity o' composite to o
    o = torch.tensor([0.3, 0.9, 0.6])
    new_o, new_s = m._relocation(o, torch.ones(3, 3), torch.tensor([1, 2, 5]))
    assert torch.allclose(1 - (1 - new_o) ** torch.tensor([1.0, 2, 5]), o, atol=1e-6)
    assert torch.allclose(new_s[0], torch.ones(3)) and bool((new_s[1:] > 0).all())
    # the noise is gated by opacity: a faint Gaussian moves, opaque ones (practically) do not
    with torch.no_grad():
        s.opacity_logits[0] = torch.logit(torch.tensor(0.002))
        s.opacity_logits[1:] = torch.logit(torch.tensor(0.6))
    means = s.means.detach().clone()
    m.inject_noise(s, lr_means=1e-4)
    moved = (s.means.detach() - means).norm(dim=1)
    assert float(moved[0]) > 1e-4 and float(moved[1:].max()) < 1e-6
