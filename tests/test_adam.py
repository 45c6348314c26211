"""posesplat.adam.Adam against torch.optim.Adam: the same bits, and each other's state dicts."""

import copy

import pytest
import torch

from posesplat.adam import Adam
from posesplat.gaussians import edit_splats, Splats


def _params(seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.nn.Parameter(torch.randn(50, 3, generator=g)), torch.nn.Parameter(torch.randn(7, generator=g)),
            torch.nn.Parameter(torch.randn(4, 2, dtype=torch.float64, generator=g))]


def _groups(ps):
    return [{"params": [ps[0]], "lr": 0.01, "name": "a"},
            {"params": [ps[1]], "lr": 0.3, "betas": (0.5, 0.99), "name": "b"},
            {"params": [ps[2]], "lr": 1e-3, "eps": 1e-15, "name": "c"}]


def _run(opt, ps, steps, seed=1):
    g = torch.Generator().manual_seed(seed)
    for k in range(steps):
        for i, p in enumerate(ps):
            # a parameter without a gradient now and then: it must not step
            p.grad = None if (k + i) % 5 == 3 else torch.randn(p.shape, generator=g, dtype=p.dtype) * 10 ** (i - 1)
        for group in opt.param_groups:
            group["lr"] *= 0.97  # as the refiner's schedules change them in place
        opt.step()
        opt.zero_grad(set_to_none=True)


def test_steps_are_torchs_bit_for_bit():
    ours, theirs = _params(), _params()
    _run(Adam(_groups(ours)), ours, 40)
    _run(torch.optim.Adam(_groups(theirs)), theirs, 40)
    for a, b in zip(ours, theirs):
        assert torch.equal(a, b)


def test_state_dicts_load_into_each_other():
    ps = _params()
    ours = Adam(_groups(ps))
    _run(ours, ps, 10)
    # ours -> torch, then both go on from the same state
    qs = [p.detach().clone().requires_grad_() for p in ps]
    theirs = torch.optim.Adam(_groups(qs))
    theirs.load_state_dict(copy.deepcopy(ours.state_dict()))  # torch keeps the tensors it is given
    _run(ours, ps, 10, seed=2)
    _run(theirs, qs, 10, seed=2)
    for a, b in zip(ps, qs):
        assert torch.equal(a, b)
    # torch -> ours
    rs = [p.detach().clone().requires_grad_() for p in qs]
    back = Adam(_groups(rs))
    back.load_state_dict(theirs.state_dict())
    assert [g["lr"] for g in back.param_groups] == [g["lr"] for g in theirs.param_groups]
    _run(back, rs, 5, seed=3)
    _run(theirs, qs, 5, seed=3)
    for a, b in zip(rs, qs):
        assert torch.equal(a, b)


def test_load_refuses_other_groups():
    ps = _params()
    opt = Adam(_groups(ps))
    with pytest.raises(ValueError, match="different number"):
        Adam([{"params": ps[:2]}]).load_state_dict(opt.state_dict())


def test_densification_edits_carry_its_state():
    g = torch.Generator().manual_seed(5)
    xyz, rgb = torch.rand(20, 3, generator=g), torch.rand(20, 3, generator=g)
    splats, twin = Splats.from_points(xyz, rgb), Splats.from_points(xyz, rgb)
    ours = Adam(splats.param_groups(None, 1.0), eps=1e-15)
    theirs = torch.optim.Adam(twin.param_groups(None, 1.0), eps=1e-15)
    for s, opt in ((splats, ours), (twin, theirs)):
        g = torch.Generator().manual_seed(4)
        for step in range(6):
            for p in s.parameters():
                p.grad = torch.randn(p.shape, generator=g)
            opt.step()
            if step == 2:
                edit_splats(s, opt, torch.arange(20) % 3 != 0)
    for a, b in zip(splats.parameters(), twin.parameters()):
        assert torch.equal(a, b)
    assert all(p in ours.state for p in splats.parameters())
