"""posesplat.lm: Levenberg-Marquardt with central-difference Jacobians and Huber weights."""

from __future__ import annotations

import numpy as np
import torch

from posesplat.lm import block_levenberg_marquardt, huber_cost, huber_weights, levenberg_marquardt, robust_scale

T = torch.linspace(0, 2, 40, dtype=torch.float64)


def _exp_residual(y):
    return lambda x: x[0] * torch.exp(x[1] * T) - y


def test_it_finds_the_minimiser_of_a_noise_free_nonlinear_fit():
    y = 1.5 * torch.exp(-0.7 * T)
    x, before, after = levenberg_marquardt(_exp_residual(y), torch.tensor([1.0, 0.0], dtype=torch.float64),
                                           iterations=30, fd_step=1e-4)
    assert torch.allclose(x, torch.tensor([1.5, -0.7], dtype=torch.float64), atol=1e-6), x
    assert after < 1e-12 < before


def test_the_huber_weights_keep_gross_outliers_from_dragging_the_fit():
    rng = np.random.default_rng(0)
    y = 1.5 * torch.exp(-0.7 * T) + torch.from_numpy(rng.normal(0, 1e-3, len(T)))
    y[::8] += 2.0  # 5 of 40 samples grossly wrong
    x, _, _ = levenberg_marquardt(_exp_residual(y), torch.tensor([1.0, 0.0], dtype=torch.float64),
                                  iterations=30, fd_step=1e-4)
    # plain least squares on the same data is pulled far off: the robust fit must beat it by far
    X = torch.stack([torch.ones_like(T), T], 1)
    plain = torch.linalg.lstsq(X, torch.log(y.clamp_min(1e-6))[:, None]).solution[:, 0]
    robust_err = abs(float(x[1]) + 0.7)
    assert robust_err < 0.05, x
    assert robust_err < 0.2 * abs(float(plain[1]) + 0.7)
    r = _exp_residual(y)(torch.tensor([1.5, -0.7], dtype=torch.float64))
    c = 2 * robust_scale(r)
    w = huber_weights(r, c)
    assert float(w[::8].max()) < 0.1 and float(w[1:8].min()) == 1.0
    assert huber_cost(r, c) < float((0.5 * r * r).mean())


def test_an_unacceptable_point_is_never_returned():
    y = 1.5 * torch.exp(-0.7 * T)
    base = _exp_residual(y)
    bound = 1.2  # the optimum (1.5) lies beyond what the residual accepts

    def residual(x):
        return None if float(x[0]) > bound else base(x)

    x, before, after = levenberg_marquardt(residual, torch.tensor([1.0, 0.0], dtype=torch.float64),
                                           iterations=20, fd_step=1e-4)
    assert float(x[0]) <= bound
    assert after <= before


def test_no_lower_cost_leaves_the_start_as_it_was():
    x0 = torch.tensor([1.5, -0.7], dtype=torch.float64)
    x, before, after = levenberg_marquardt(_exp_residual(1.5 * torch.exp(-0.7 * T)), x0, iterations=3)
    assert torch.equal(x, x0) and before == after == 0.0
    x, before, after = levenberg_marquardt(lambda x: None, x0)
    assert torch.equal(x, x0) and np.isnan(before)


def _block_problem(seed=0, n=6, groups=(0, 0, 1, 1, 1, 0)):
    """Blocks i with x_i = (rate, offset) and groups g with y_g = (scale, slope):
    r_i(t) = y0 exp(x0 t) + x1 + y1 t - data_i(t)."""
    g = torch.Generator().manual_seed(seed)
    xt = torch.stack([-0.5 - torch.rand(n, generator=g, dtype=torch.float64),
                      torch.randn(n, generator=g, dtype=torch.float64)], 1)
    yt = torch.tensor([[1.5, 0.3], [0.8, -0.2]], dtype=torch.float64)
    data = [yt[groups[i], 0] * torch.exp(xt[i, 0] * T) + xt[i, 1] + yt[groups[i], 1] * T for i in range(n)]

    def residual(i, x, y):
        return y[0] * torch.exp(x[0] * T) + x[1] + y[1] * T - data[i]

    def jacobian(i, x, y):
        e = torch.exp(x[0] * T)
        return torch.stack([y[0] * T * e, torch.ones_like(T)], 1), torch.stack([e, T], 1)

    return xt, yt, residual, jacobian, list(groups)


def test_block_lm_recovers_the_shared_and_the_own_parameters():
    xt, yt, residual, jacobian, groups = _block_problem()
    x0 = xt + torch.tensor([0.2, -0.3], dtype=torch.float64)
    y0 = yt * torch.tensor([1.3, 0.0], dtype=torch.float64)
    x, y, before, after = block_levenberg_marquardt(groups, x0, y0, residual, jacobian, iterations=40)
    assert torch.allclose(x, xt, atol=1e-6) and torch.allclose(y, yt, atol=1e-6), (x - xt, y - yt)
    assert after < 1e-12 < before


def test_block_lm_holds_the_inactive_group_parameters():
    xt, yt, residual, jacobian, groups = _block_problem(1)
    y0 = yt.clone()
    y0[1, 1] = 0.5  # wrong, but held
    active = torch.ones(2, 2, dtype=torch.bool)
    active[1, 1] = False
    x, y, before, after = block_levenberg_marquardt(groups, xt + 0.1, y0, residual, jacobian, y_active=active,
                                                    iterations=20)
    assert float(y[1, 1]) == 0.5
    assert after < before
    assert torch.allclose(y[0], yt[0], atol=1e-6), "group 0 has all it needs"


def test_block_lm_an_unacceptable_start_comes_back_unchanged():
    xt, yt, residual, jacobian, groups = _block_problem(2)
    bad = lambda i, x, y: None if i == 3 else residual(i, x, y)
    x, y, before, after = block_levenberg_marquardt(groups, xt, yt, bad, jacobian)
    assert torch.equal(x, xt) and torch.equal(y, yt) and before != before and after != after
