"""posesplat.lm: Levenberg-Marquardt with central-difference Jacobians and Huber weights."""

from __future__ import annotations

import numpy as np
import torch

from posesplat.lm import huber_cost, huber_weights, levenberg_marquardt, robust_scale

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
