"""Adam, bit for bit ``torch.optim.Adam``'s default (single-tensor) path, without torch.optim.

Why not torch.optim: its first call imports ``torch._dynamo`` (1.3 s, 4 % of the demo's run, more
of a short one) and each step passes through hooks and wrappers a loop of a few thousand steps
does not need. This class does the same tensor operations in the same order, so every parameter
comes out in the same bits (``tests/test_adam.py`` checks it against torch.optim.Adam), and its
``state_dict`` has torch's layout, so checkpoints load in either.

What the rest of posesplat relies on, as with torch's: ``param_groups`` (dicts with ``params``,
``lr``, ``betas``, ``eps`` and any extra key such as ``name``), ``state`` (per parameter:
``step``, ``exp_avg``, ``exp_avg_sq``; densification edits it), ``step()``, ``zero_grad()``,
``state_dict()`` and ``load_state_dict()``. No weight decay, amsgrad or closures.

>>> import torch
>>> p = torch.nn.Parameter(torch.ones(2))
>>> opt = Adam([{"params": [p], "lr": 0.1, "name": "x"}])
>>> p.grad = torch.tensor([1.0, -1.0])
>>> opt.step()
>>> [round(v, 6) for v in p.detach().tolist()]  # the first step moves each entry by lr
[0.9, 1.1]
"""

from __future__ import annotations

import copy
from typing import Iterable, Union

import torch

__all__ = ["Adam", "Optimizer"]

# torch.optim.Adam's group defaults (the keys its state_dict holds), so that a state saved by
# either loads in the other
_TORCH_DEFAULTS = {"weight_decay": 0, "amsgrad": False, "maximize": False, "foreach": None,
                   "capturable": False, "differentiable": False, "fused": None, "decoupled_weight_decay": False}


class Adam:
    """Adam over ``params`` (tensors, or dicts of param groups); ``lr``, ``betas`` and ``eps`` are
    the defaults a group may override."""

    def __init__(self, params: Iterable, lr: float = 1e-3, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8):
        self.defaults = {"lr": lr, "betas": tuple(betas), "eps": eps, **_TORCH_DEFAULTS}
        params = list(params)
        if params and not isinstance(params[0], dict):
            params = [{"params": params}]
        self.param_groups: list[dict] = []
        self.state: dict[torch.Tensor, dict] = {}
        for group in params:
            group = dict(group)
            group["params"] = list(group["params"])
            for key, value in self.defaults.items():
                group.setdefault(key, value)
            self.param_groups.append(group)

    @torch.no_grad()
    def step(self) -> None:
        """One Adam step of every parameter that has a gradient (torch's ``_single_tensor_adam``
        with weight decay 0: the same operations, in the same order)."""
        for group in self.param_groups:
            beta1, beta2 = group["betas"]
            lr, eps = group["lr"], group["eps"]
            for p in group["params"]:
                grad = p.grad
                if grad is None:
                    continue
                state = self.state.get(p)
                if not state:
                    state = self.state[p] = {"step": torch.tensor(0.0), "exp_avg": torch.zeros_like(p),
                                             "exp_avg_sq": torch.zeros_like(p)}
                step_t, exp_avg, exp_avg_sq = state["step"], state["exp_avg"], state["exp_avg_sq"]
                step_t += 1
                exp_avg.lerp_(grad, 1 - beta1)
                exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
                step = step_t.item()
                bias_correction1 = 1 - beta1 ** step
                bias_correction2 = 1 - beta2 ** step
                step_size = lr / bias_correction1
                denom = (exp_avg_sq.sqrt() / bias_correction2 ** 0.5).add_(eps)
                p.addcdiv_(exp_avg, denom, value=-step_size)

    def zero_grad(self, set_to_none: bool = True) -> None:
        for group in self.param_groups:
            for p in group["params"]:
                if p.grad is None:
                    continue
                if set_to_none:
                    p.grad = None
                else:
                    p.grad.detach_().zero_()

    def state_dict(self) -> dict:
        """torch.optim's layout: ``state`` keyed by each parameter's index in the groups' order,
        ``param_groups`` with those indices in place of the tensors."""
        index: dict[int, int] = {}
        groups = []
        for group in self.param_groups:
            ids = []
            for p in group["params"]:
                index.setdefault(id(p), len(index))
                ids.append(index[id(p)])
            groups.append({**{k: v for k, v in group.items() if k != "params"}, "params": ids})
        state = {index[id(p)]: dict(s) for p, s in self.state.items() if id(p) in index}
        return {"state": state, "param_groups": groups}

    def load_state_dict(self, state_dict: dict) -> None:
        """Load a state (this class's or torch.optim.Adam's) over parameters grouped the same way."""
        saved = state_dict["param_groups"]
        if len(saved) != len(self.param_groups) or any(len(s["params"]) != len(g["params"])
                                                       for s, g in zip(saved, self.param_groups)):
            raise ValueError("loaded state dict has a different number of parameter groups or parameters")
        state_dict = copy.deepcopy(state_dict)
        by_index = {i: p for s, g in zip(saved, self.param_groups) for i, p in zip(s["params"], g["params"])}
        self.state = {}
        for i, s in state_dict["state"].items():
            p = by_index[int(i)]
            self.state[p] = {k: (v if k == "step" or not isinstance(v, torch.Tensor) else v.to(dtype=p.dtype))
                             for k, v in s.items()}
        for s, g in zip(state_dict["param_groups"], self.param_groups):
            g.update({k: (tuple(v) if k == "betas" else v) for k, v in s.items() if k != "params"})


# what densification edits: this Adam or a torch.optim one (param_groups and per-parameter state)
Optimizer = Union[Adam, torch.optim.Optimizer]
