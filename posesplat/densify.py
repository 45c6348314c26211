"""Densification strategies: when and how splats are added, moved and removed.

Every strategy has the same hooks, which the refiner calls and never type-checks (after gsplat's
``strategy`` classes with their pre/post-backward steps):

- ``loss_term(splats)``: a term added to the loss before ``backward`` (or None);
- ``after_backward(splats, out, image_size)``: statistics of one rendered view, after ``backward``;
- ``densify(splats, optimizer, step, scene_scale)``: the structural change, every
  ``splats.densify_every`` steps in the densification window;
- ``restart(n)``: the splats were seeded afresh with n Gaussians;
- ``synchronize(world)``: before ``densify`` in a data-parallel run, the statistics of every
  rank's views combined, so that every rank makes the same edit;
- ``state_dict()`` / ``load_state_dict(state)``: what a checkpoint keeps (plain tensors, or None).

:func:`make_strategy` builds the one a config names (``splats.strategy``: 3dgs, mcmc or none).
"""

from __future__ import annotations

import math
from typing import Dict, Optional, Tuple

import torch

from .adam import Optimizer
from .gaussians import (
    PARAM_NAMES,
    Splats,
    edit_splats,
    quat_to_rotmat,
    reset_opacity,
    zero_optimizer_rows,
)
from .render_output import RenderOutput

__all__ = ["Strategy", "NoDensification", "Densifier", "MCMCDensifier", "make_strategy"]


class Strategy:
    """The hooks every densification strategy has; this one changes nothing."""

    def loss_term(self, splats: Splats) -> Optional[torch.Tensor]:
        return None

    def after_backward(self, splats: Splats, out: RenderOutput, image_size: Tuple[int, int]) -> None:
        pass

    def densify(self, splats: Splats, optimizer: Optional[Optimizer], step: int,
                scene_scale: float) -> Optional[Dict[str, int]]:
        return None

    def restart(self, n: int) -> None:
        pass

    def synchronize(self, world) -> None:
        pass

    def state_dict(self) -> Optional[dict]:
        return None

    def load_state_dict(self, state: Optional[dict]) -> None:
        pass


class NoDensification(Strategy):
    """``splats.strategy: none``: the seeded splats keep their count."""


# -------------------------------------------------------------------- 3DGS densification
class Densifier(Strategy):
    """3DGS adaptive density control: clone, split, prune.

    Call ``update(out)`` after every ``loss.backward()`` (once per rendered view) and
    ``step(splats, optimizer, scene_scale)`` every ``densify_every`` steps; ``step`` resets the
    statistics.

    Args:
        grad_threshold: densify a Gaussian when its mean 2D-mean gradient norm over the views that
            saw it, ``|d loss / d means2d|`` (units: loss per pixel), is >= this. None (default): the
            3DGS threshold, 0.0002 in NDC units, converted to pixels for the rendered image size,
            ``0.0002 / (0.5 * max(W, H))`` (NDC spans 2 units over W pixels, so a gradient per NDC
            unit is the pixel gradient times W/2; W, H: the largest render size seen since the last
            step). Note the direction of the conversion: a threshold of 0.0002 * 0.5 * max(W, H)
            would be the NDC threshold multiplied, not divided, by the pixels-per-NDC-unit factor.
            Like 3DGS, it assumes a loss averaged over pixels (L1/SSIM means); a loss summed over
            pixels has gradients W*H times larger. Before any ``update`` nothing is densified.
        percent_dense: Gaussians whose largest scale is <= percent_dense * scene_scale are cloned,
            larger ones are split (3DGS: 0.01).
        n_split: children per split Gaussian (3DGS: 2), sampled from the parent's Gaussian.
        split_scale_factor: a child's scales are the parent's / this (3DGS: 0.8 * n_split = 1.6).
        prune_opacity: prune Gaussians with opacity < this (3DGS: 0.005).
        max_world_scale: prune Gaussians whose largest scale is > this * scene_scale (3DGS: 0.1).
        max_screen_radius: prune Gaussians whose largest screen radius (``out.radii``, pixels of the
            rendered image) since the last step is > this (3DGS: 20); None: never.
        max_gaussians: ``step`` never makes more than this many (densification candidates are
            taken by decreasing gradient until the cap is reached).
        opacity_reset_every: ``densify`` at a step that is a multiple of this also resets the
            opacities (3DGS: 3000); 0: never.
        generator: torch.Generator for the split samples (determinism); default seeded with 0.
    """

    def __init__(self, grad_threshold: Optional[float] = None, *, percent_dense: float = 0.01,
                 n_split: int = 2, split_scale_factor: float = 1.6, prune_opacity: float = 0.005,
                 max_world_scale: float = 0.1, max_screen_radius: Optional[float] = 20.0,
                 max_gaussians: int = 3_000_000, opacity_reset_every: int = 0,
                 generator: Optional[torch.Generator] = None):
        if grad_threshold is not None and not grad_threshold > 0:
            raise ValueError(f"grad_threshold must be positive, got {grad_threshold}")
        if n_split < 2:
            raise ValueError(f"n_split must be >= 2, got {n_split}")
        if not split_scale_factor > 0:
            raise ValueError(f"split_scale_factor must be positive, got {split_scale_factor}")
        if max_gaussians < 0:
            raise ValueError(f"max_gaussians must be >= 0, got {max_gaussians}")
        self.grad_threshold = grad_threshold
        self.percent_dense = float(percent_dense)
        self.n_split = int(n_split)
        self.split_scale_factor = float(split_scale_factor)
        self.prune_opacity = float(prune_opacity)
        self.max_world_scale = float(max_world_scale)
        self.max_screen_radius = max_screen_radius
        self.max_gaussians = int(max_gaussians)
        self.opacity_reset_every = int(opacity_reset_every)
        self.generator = generator if generator is not None else torch.Generator().manual_seed(0)
        self.grad_accum: Optional[torch.Tensor] = None  # [N] float64, sum of |grad| over views seen
        self.count: Optional[torch.Tensor] = None       # [N] int64, views that saw each Gaussian
        self.max_radii: Optional[torch.Tensor] = None   # [N] int32, largest screen radius (px)
        self.image_size: Optional[Tuple[int, int]] = None  # (W, H) of the last update

    # ---------------------------------------------------------------- statistics
    def reset_stats(self, n: int) -> None:
        self.grad_accum = torch.zeros(n, dtype=torch.float64)
        self.count = torch.zeros(n, dtype=torch.int64)
        self.max_radii = torch.zeros(n, dtype=torch.int32)

    def update(self, out: RenderOutput, grad_scale: float = 1.0) -> None:
        """Accumulate one view's statistics, after ``backward`` (needs ``out.means2d.grad``).

        ``grad_scale`` multiplies the gradient norms first, e.g. ``0.5 * max(W, H)`` to accumulate
        them in NDC units (then give ``grad_threshold`` in NDC units too) when views are rendered
        at several sizes (coarse-to-fine).
        """
        grad = out.means2d.grad
        if grad is None:
            raise RuntimeError("out.means2d.grad is None: call loss.backward() before Densifier.update, "
                               "and render with parameters that require grad")
        n = grad.shape[0]
        if self.grad_accum is None:
            self.reset_stats(n)
        elif self.grad_accum.shape[0] != n:
            raise ValueError(f"the render has {n} Gaussians but the statistics have {self.grad_accum.shape[0]}: "
                             "edit the splats only through Densifier.step (or call reset_stats)")
        with torch.no_grad():
            # the visible rows found once (three boolean-mask indexings each searched them again);
            # each row gets one addition either way, so the sums are the same bits
            vis = torch.nonzero(out.radii > 0).squeeze(1)
            norms = grad.detach().index_select(0, vis).to(torch.float64).norm(dim=-1) * float(grad_scale)
            self.grad_accum.index_add_(0, vis, norms)
            self.count.index_add_(0, vis, torch.ones_like(vis))
            self.max_radii = torch.maximum(self.max_radii, out.radii.to(torch.int32))
        h, w = int(out.image.shape[0]), int(out.image.shape[1])
        self.image_size = (w, h) if self.image_size is None else (max(w, self.image_size[0]),
                                                                  max(h, self.image_size[1]))

    def threshold(self) -> Optional[float]:
        """The gradient threshold in loss per pixel (None before any update with the default)."""
        if self.grad_threshold is not None:
            return float(self.grad_threshold)
        if self.image_size is None:
            return None
        return 0.0002 / (0.5 * max(self.image_size))

    def mean_grads(self) -> torch.Tensor:
        return self.grad_accum / self.count.clamp_min(1).to(torch.float64)

    # ---------------------------------------------------------------- the step
    def step(self, splats: Splats, optimizer: Optional[Optimizer], scene_scale: float,
             *, densify: bool = True, prune_screen: bool = True) -> Dict[str, int]:
        """Clone, split and prune, then reset the statistics. Returns counts of what happened.

        Order of the result: the kept original Gaussians (in their order), then the clones (in
        the order of their sources), then the split children (first children, then second ...).
        Pruning, as in 3DGS, applies to the clones and children too (by opacity and world size;
        they have no screen radius yet).
        """
        n = len(splats)
        if self.grad_accum is None or self.grad_accum.shape[0] != n:
            if self.grad_accum is not None:
                raise ValueError(f"the splats have {n} Gaussians but the statistics have "
                                 f"{self.grad_accum.shape[0]}")
            self.reset_stats(n)
        if not (scene_scale > 0 and math.isfinite(scene_scale)):
            raise ValueError(f"scene_scale must be positive, got {scene_scale}")
        with torch.no_grad():
            p = {k: v.detach() for k, v in splats.params().items()}
            max_scale = torch.exp(p["log_scales"]).amax(dim=-1)
            grads = self.mean_grads()
            thr = self.threshold()
            if densify and thr is not None and n > 0:
                cand = grads >= thr
            else:
                cand = torch.zeros(n, dtype=torch.bool)
            small = max_scale <= self.percent_dense * scene_scale
            # the cap: candidates by decreasing gradient (stable) while they fit
            cost = torch.where(small, 1, self.n_split - 1).to(torch.int64)
            budget = max(0, self.max_gaussians - n)
            idx = torch.nonzero(cand).flatten()
            if idx.numel():
                order = torch.sort(grads[idx], descending=True, stable=True).indices
                idx = idx[order]
                fits = torch.cumsum(cost[idx], 0) <= budget
                idx = idx[fits]
                cand = torch.zeros(n, dtype=torch.bool)
                cand[idx] = True
            clone = cand & small
            split = cand & ~small
            clone_idx = torch.nonzero(clone).flatten()
            split_idx = torch.nonzero(split).flatten()

            new_parts = []
            if clone_idx.numel():
                new_parts.append({k: v[clone_idx] for k, v in p.items()})
            if split_idx.numel():
                m = self.n_split
                scales = torch.exp(p["log_scales"][split_idx]).repeat(m, 1)
                samples = torch.randn(scales.shape, generator=self.generator, dtype=torch.float64)
                samples = samples.to(scales.dtype) * scales
                rot = quat_to_rotmat(p["quats"][split_idx]).repeat(m, 1, 1)
                child = {k: v[split_idx].repeat(m, *([1] * (v.dim() - 1))) for k, v in p.items()}
                child["means"] = child["means"] + torch.einsum("nij,nj->ni", rot, samples)
                child["log_scales"] = torch.log(scales / self.split_scale_factor)
                new_parts.append(child)
            new = ({k: torch.cat([part[k] for part in new_parts], 0) for k in PARAM_NAMES}
                   if new_parts else None)

            def prune_mask(logits, log_scales):
                op = torch.sigmoid(logits)
                bad = op < self.prune_opacity
                bad |= torch.exp(log_scales).amax(dim=-1) > self.max_world_scale * scene_scale
                return bad

            bad = prune_mask(p["opacity_logits"], p["log_scales"])
            if prune_screen and self.max_screen_radius is not None:
                bad |= self.max_radii.to(torch.float64) > float(self.max_screen_radius)
            keep = ~(bad | split)
            if new is not None:
                keep_new = ~prune_mask(new["opacity_logits"], new["log_scales"])
                new = {k: v[keep_new] for k, v in new.items()} if bool(keep_new.any()) else None
            n_new = 0 if new is None else int(new["means"].shape[0])
            edit_splats(splats, optimizer, keep, new)
            stats = {"before": n, "cloned": int(clone_idx.numel()), "split": int(split_idx.numel()),
                     "pruned": int(n + clone_idx.numel() + self.n_split * split_idx.numel()
                                   - split_idx.numel() - len(splats)),
                     "after": len(splats)}
            assert stats["after"] == int(keep.sum()) + n_new
        self.reset_stats(len(splats))
        return stats

    # ---------------------------------------------------------------- the strategy hooks
    def after_backward(self, splats: Splats, out: RenderOutput, image_size: Tuple[int, int]) -> None:
        self.update(out, grad_scale=0.5 * max(image_size))  # NDC units, as 3DGS

    def densify(self, splats: Splats, optimizer: Optional[Optimizer], step: int,
                scene_scale: float) -> Dict[str, int]:
        stats = self.step(splats, optimizer, scene_scale)
        if self.opacity_reset_every and step % self.opacity_reset_every == 0:
            self.reset_opacity(splats, optimizer)
        return stats

    def restart(self, n: int) -> None:
        self.reset_stats(n)

    def synchronize(self, world) -> None:
        if world.size > 1 and self.grad_accum is not None:
            world.sum_(self.grad_accum)
            world.sum_(self.count)
            world.max_(self.max_radii)
            size = torch.tensor(list(self.image_size or (0, 0)), dtype=torch.int64)
            w, h = world.max_(size).tolist()
            self.image_size = (w, h) if w else None

    def state_dict(self) -> Optional[dict]:
        if self.grad_accum is None:
            return None
        return {"grad_accum": self.grad_accum, "count": self.count, "max_radii": self.max_radii,
                "image_size": list(self.image_size) if self.image_size else None}

    def load_state_dict(self, state: Optional[dict]) -> None:
        if state is None:
            return
        self.grad_accum, self.count = state["grad_accum"], state["count"]
        self.max_radii = state["max_radii"]
        self.image_size = tuple(state["image_size"]) if state["image_size"] else None

    def prune(self, splats: Splats, optimizer: Optional[Optimizer], scene_scale: float,
              *, prune_screen: bool = True) -> Dict[str, int]:
        """Only the pruning part of ``step``."""
        return self.step(splats, optimizer, scene_scale, densify=False, prune_screen=prune_screen)

    def reset_opacity(self, splats: Splats, optimizer: Optional[Optimizer],
                      value: float = 0.01) -> None:
        """opacity = min(opacity, value) and the logits' Adam state zeroed (3DGS, every 3000 steps)."""
        reset_opacity(splats, optimizer, value)


# -------------------------------------------------------------------- 3DGS-MCMC
class MCMCDensifier(Strategy):
    """3DGS as MCMC (Kheradmand et al. 2024): relocate dead Gaussians, grow to a cap, noise means.

    Call ``step(splats, optimizer)`` every 100 steps (3DGS-MCMC: from 500 to 25000) and
    ``inject_noise(splats, lr_means)`` after every optimiser step. The paper also adds
    ``opacity_reg * opacities.mean() + scale_reg * scales.mean()`` (0.01 each) to the loss:
    ``regularizer(splats)``.

    Args:
        cap_max: the count grows by ``grow_rate`` per step until this.
        min_opacity: Gaussians with opacity <= this are dead and relocated (0.005).
        grow_rate: the count is multiplied by (1 + grow_rate) per step (0.05).
        noise_lr: means noise scale relative to the means' learning rate (5e5).
        generator: torch.Generator for the sampling and the noise.
    """

    N_MAX = 51  # most copies one source is split into (the binomial table's size)

    def __init__(self, cap_max: int = 1_000_000, *, min_opacity: float = 0.005, grow_rate: float = 0.05,
                 noise_lr: float = 5e5, opacity_reg: float = 0.01, scale_reg: float = 0.01,
                 generator: Optional[torch.Generator] = None):
        self.cap_max = int(cap_max)
        self.min_opacity = float(min_opacity)
        self.grow_rate = float(grow_rate)
        self.noise_lr = float(noise_lr)
        self.opacity_reg = float(opacity_reg)
        self.scale_reg = float(scale_reg)
        self.generator = generator if generator is not None else torch.Generator().manual_seed(0)
        nm = self.N_MAX
        self._binoms = torch.tensor([[math.comb(i, k) if k <= i else 0 for k in range(nm)]
                                     for i in range(nm)], dtype=torch.float64)

    def loss_term(self, splats: Splats) -> torch.Tensor:
        return self.regularizer(splats)

    def densify(self, splats: Splats, optimizer: Optional[Optimizer], step: int,
                scene_scale: float) -> Dict[str, int]:
        return self.step(splats, optimizer)

    def regularizer(self, splats: Splats) -> torch.Tensor:
        return (self.opacity_reg * splats.opacities.abs().mean()
                + self.scale_reg * splats.scales.abs().mean())

    def _relocation(self, opac: torch.Tensor, scales: torch.Tensor, ratio: torch.Tensor):
        """Opacities and scales of each of ``ratio`` copies so they render like the source (eq. 9)."""
        o = opac.to(torch.float64)
        r = ratio.clamp(1, self.N_MAX).to(torch.float64)
        new_o = 1.0 - torch.pow(1.0 - o, 1.0 / r)
        nm = self.N_MAX
        i = torch.arange(1, nm + 1, dtype=torch.float64)            # i = 1..n
        k = torch.arange(nm, dtype=torch.float64)                   # k = 0..i-1
        coeff = self._binoms[:nm, :nm] * ((-1.0) ** k) / torch.sqrt(k + 1)      # [i-1, k]
        valid = (k[None, :] <= (i[:, None] - 1))                                # [i, k]
        powk = torch.pow(new_o[:, None], k[None, :] + 1)                        # [M, k]
        per_i = (powk @ (coeff * valid).T)                                      # [M, i]
        use_i = i[None, :] <= r[:, None]
        denom = (per_i * use_i).sum(-1)
        new_s = (o / denom)[:, None] * scales.to(torch.float64)
        new_o = new_o.clamp(self.min_opacity, 1.0 - 1e-6)
        return new_o.to(opac.dtype), new_s.to(scales.dtype)

    def _sample(self, weights: torch.Tensor, n: int) -> torch.Tensor:
        w = weights.to(torch.float64)
        if not bool((w > 0).any()):
            w = torch.ones_like(w)
        return torch.multinomial(w, n, replacement=True, generator=self.generator)

    def _update_sources(self, splats, optimizer, src: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        n = len(splats)
        ratio = torch.bincount(src, minlength=n)[src] + 1
        with torch.no_grad():
            op, sc = self._relocation(splats.opacities.detach()[src], splats.scales.detach()[src], ratio)
            logits = torch.log(op) - torch.log1p(-op)
            log_s = torch.log(sc)
            splats.opacity_logits.data[src] = logits
            splats.log_scales.data[src] = log_s
        for name in PARAM_NAMES:
            zero_optimizer_rows(optimizer, getattr(splats, name), src)
        return logits, log_s

    def step(self, splats: Splats, optimizer: Optional[Optimizer]) -> Dict[str, int]:
        n = len(splats)
        with torch.no_grad():
            opac = splats.opacities.detach()
            dead = torch.nonzero(opac <= self.min_opacity).flatten()
            alive = opac > self.min_opacity
        n_reloc = 0
        if dead.numel() and bool(alive.any()):
            src = self._sample(torch.where(alive, opac, torch.zeros_like(opac)), int(dead.numel()))
            self._update_sources(splats, optimizer, src)
            with torch.no_grad():
                for name in PARAM_NAMES:
                    getattr(splats, name).data[dead] = getattr(splats, name).data[src]
            for name in PARAM_NAMES:
                zero_optimizer_rows(optimizer, getattr(splats, name), dead)
            n_reloc = int(dead.numel())
        n_target = min(self.cap_max, int((1.0 + self.grow_rate) * n))
        n_add = max(0, n_target - n)
        if n_add and n:
            with torch.no_grad():
                src = self._sample(splats.opacities.detach(), n_add)
            self._update_sources(splats, optimizer, src)
            new = {k: v.detach()[src].clone() for k, v in splats.params().items()}
            edit_splats(splats, optimizer, torch.arange(n), new)
        return {"before": n, "relocated": n_reloc, "added": n_add if n else 0, "after": len(splats)}

    def inject_noise(self, splats: Splats, lr_means: float) -> None:
        """means += lr * noise_lr * sigmoid(100 (1 - opacity - 0.995)) * Sigma eps, eps ~ N(0, I)."""
        with torch.no_grad():
            op = splats.opacities.detach()
            gate = torch.sigmoid(100.0 * ((1.0 - op) - (1.0 - self.min_opacity)))
            R = quat_to_rotmat(splats.quats.detach())
            s2 = torch.exp(2 * splats.log_scales.detach())
            cov = R @ torch.diag_embed(s2) @ R.transpose(-1, -2)
            eps = torch.randn(splats.means.shape, generator=self.generator, dtype=torch.float64)
            eps = eps.to(splats.means.dtype) * (gate * lr_means * self.noise_lr)[:, None]
            splats.means.add_(torch.einsum("nij,nj->ni", cov, eps))


def make_strategy(splats_cfg, generator: torch.Generator) -> Strategy:
    """The strategy ``splats_cfg.strategy`` names (a :class:`posesplat.config.SplatsConfig`)."""
    s = splats_cfg
    if s.strategy == "3dgs":
        return Densifier(s.grad_threshold_ndc, prune_opacity=s.prune_opacity, max_gaussians=s.max_gaussians,
                         opacity_reset_every=s.opacity_reset_every, generator=generator)
    if s.strategy == "mcmc":
        return MCMCDensifier(cap_max=s.max_gaussians, min_opacity=s.prune_opacity, generator=generator)
    return NoDensification()
