"""Trainable Gaussian splats, their editing with the optimiser, and their PLY files (densification:
:mod:`posesplat.densify`).

The parameterisation is the usual 3DGS one (what the optimiser sees):

========================  ==========  =================================================
parameter                 shape       meaning (what ``posesplat.render`` gets)
========================  ==========  =================================================
``means``                 [N,3]       world positions (as they are)
``log_scales``            [N,3]       log of the linear standard deviations (``exp``)
``quats``                 [N,4]       rotation (w, x, y, z), any norm (the renderer normalises)
``opacity_logits``        [N]         logit of the opacity (``sigmoid``)
``sh0``                   [N,1,3]     SH DC coefficient per channel
``shN``                   [N,K-1,3]   higher SH coefficients, K = (degree+1)^2, degree 0..3
========================  ==========  =================================================

A training step, 3DGS style::

    splats = Splats.from_points(xyz, rgb)
    optimizer = torch.optim.Adam(splats.param_groups(None, scene_scale), eps=1e-15)
    densifier = Densifier(generator=torch.Generator().manual_seed(0))  # posesplat.densify
    for step in range(n_steps):
        out = posesplat.render(*splats.render_args(), viewmat, K, W, H,
                               sh_degree=active_sh_degree(step, 1000, splats.sh_degree))
        loss = (out.image - target).abs().mean()
        loss.backward()
        densifier.update(out)              # reads out.means2d.grad and out.radii
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        if 500 <= step < 15000 and step % 100 == 0:
            densifier.step(splats, optimizer, scene_scale, prune_screen=step > 3000)
        if step % 3000 == 0 and step > 0:
            densifier.reset_opacity(splats, optimizer)

Whenever Gaussians are added or removed the ``nn.Parameter`` objects of ``splats`` are replaced
(``edit_splats``): the optimiser's param groups are pointed at the new tensors and its per-row
state (Adam's ``exp_avg``, ``exp_avg_sq``, ``max_exp_avg_sq``) follows the kept Gaussians while the
new Gaussians' rows start at zero; Adam's ``step`` counter is kept (as 3DGS does). Keep no other
references to the old parameters across a densification step.
"""

from __future__ import annotations

import math
import os
from typing import Dict, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import plyfile
import torch
from torch import nn

from .adam import Optimizer
from .atomic import atomic_file
from .conventions import SH_C0
from .geometry import quat_to_rotmat  # noqa: F401  (re-exported: posesplat.gaussians.quat_to_rotmat)

__all__ = [
    "PARAM_NAMES",
    "DEFAULT_LRS",
    "Splats",
    "edit_splats",
    "zero_optimizer_rows",
    "reset_opacity",
    "active_sh_degree",
    "exponential_lr",
    "rgb_to_sh0",
    "sh0_to_rgb",
    "quat_to_rotmat",
    "ply_field_names",
    "save_ply",
    "load_ply",
]

PARAM_NAMES: Tuple[str, ...] = ("means", "log_scales", "quats", "opacity_logits", "sh0", "shN")

#: Learning rates of 3DGS (``means`` is multiplied by the scene scale in ``param_groups``).
DEFAULT_LRS: Dict[str, float] = {
    "means": 1.6e-4,
    "log_scales": 5e-3,
    "quats": 1e-3,
    "opacity_logits": 5e-2,
    "sh0": 2.5e-3,
    "shN": 2.5e-3 / 20.0,
}

_MAX_SH_DEGREE = 3


def rgb_to_sh0(rgb: torch.Tensor) -> torch.Tensor:
    """RGB in [0, 1] -> SH DC coefficient (the renderer adds 0.5 back): ``(rgb - 0.5) / C0``."""
    return (rgb - 0.5) / SH_C0


def sh0_to_rgb(sh0: torch.Tensor) -> torch.Tensor:
    """SH DC coefficient -> the view-independent colour it encodes (before the renderer's max(0, .))."""
    return sh0 * SH_C0 + 0.5


def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


def _degree_of(k: int) -> int:
    d = int(round(math.sqrt(k))) - 1
    if (d + 1) ** 2 != k or not 0 <= d <= _MAX_SH_DEGREE:
        raise ValueError(f"SH needs K = 1, 4, 9 or 16 coefficients, got K = {k}")
    return d


class Splats(nn.Module):
    """The trainable parameters of N Gaussians (see the module docstring for the layout)."""

    means: nn.Parameter
    log_scales: nn.Parameter
    quats: nn.Parameter
    opacity_logits: nn.Parameter
    sh0: nn.Parameter
    shN: nn.Parameter

    def __init__(self, means: torch.Tensor, log_scales: torch.Tensor, quats: torch.Tensor,
                 opacity_logits: torch.Tensor, sh0: torch.Tensor, shN: torch.Tensor):
        super().__init__()
        n = means.shape[0]
        shapes = {"means": (n, 3), "log_scales": (n, 3), "quats": (n, 4), "opacity_logits": (n,)}
        values = dict(means=means, log_scales=log_scales, quats=quats,
                      opacity_logits=opacity_logits, sh0=sh0, shN=shN)
        for name, shape in shapes.items():
            if tuple(values[name].shape) != shape:
                raise ValueError(f"{name}: expected shape {list(shape)}, got {list(values[name].shape)}")
        if tuple(sh0.shape) != (n, 1, 3):
            raise ValueError(f"sh0: expected shape [{n},1,3], got {list(sh0.shape)}")
        if shN.dim() != 3 or shN.shape[0] != n or shN.shape[2] != 3:
            raise ValueError(f"shN: expected shape [{n},K-1,3], got {list(shN.shape)}")
        _degree_of(shN.shape[1] + 1)
        dtype = means.dtype
        for name in PARAM_NAMES:
            t = values[name]
            if t.dtype != dtype:
                raise TypeError(f"{name}: dtype {t.dtype} differs from means' {dtype}")
            setattr(self, name, nn.Parameter(t.detach().clone().contiguous()))

    # ---------------------------------------------------------------- construction
    @classmethod
    def from_points(cls, xyz, rgb, sh_degree: int = 3, init_opacity: float = 0.1, knn: int = 3,
                    dtype: torch.dtype = torch.float32, init_scale: float = 1.0) -> "Splats":
        """One isotropic Gaussian per point (e.g. a COLMAP sparse cloud).

        Args:
            xyz: [P,3] points (tensor or array).
            rgb: [P,3] colours in [0, 1].
            sh_degree: 0..3; the higher coefficients start at zero.
            init_opacity: opacity of every Gaussian, in (0, 1).
            knn: the scale is the mean Euclidean distance to the ``knn`` nearest other points
                (scipy cKDTree; duplicates count, at distance 0), floored at 1e-7. With fewer
                than ``knn + 1`` points the available neighbours are used; a lone point gets 0.01.
            dtype: float32 (default) or float64.
            init_scale: factor on that scale, a lone point's too (gsplat's ``init_scale``), > 0.
        """
        from scipy.spatial import cKDTree

        pts = np.ascontiguousarray(np.asarray(_to_numpy(xyz), dtype=np.float64))
        col = np.asarray(_to_numpy(rgb), dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"xyz: expected shape [P,3], got {list(pts.shape)}")
        if col.shape != pts.shape:
            raise ValueError(f"rgb: expected shape {list(pts.shape)}, got {list(col.shape)}")
        if not 0 <= int(sh_degree) <= _MAX_SH_DEGREE:
            raise ValueError(f"sh_degree must be in 0..3, got {sh_degree}")
        if not 0.0 < init_opacity < 1.0:
            raise ValueError(f"init_opacity must be in (0, 1), got {init_opacity}")
        if int(knn) < 1:
            raise ValueError(f"knn must be >= 1, got {knn}")
        if not (init_scale > 0 and math.isfinite(init_scale)):
            raise ValueError(f"init_scale must be a positive finite number, got {init_scale}")
        if not np.isfinite(pts).all():
            raise ValueError("xyz must be finite")
        p = pts.shape[0]
        k = min(int(knn), p - 1)
        if k >= 1:
            dist, _ = cKDTree(pts).query(pts, k=k + 1)
            scale = dist[:, 1:].mean(axis=1)  # column 0: the point itself (or a duplicate, at 0)
        else:
            scale = np.full(p, 0.01)
        scale = np.maximum(scale * float(init_scale), 1e-7)
        n_rest = (int(sh_degree) + 1) ** 2 - 1
        means = torch.from_numpy(pts).to(dtype)
        log_scales = torch.from_numpy(np.log(scale)).to(dtype)[:, None].repeat(1, 3)
        quats = torch.zeros(p, 4, dtype=dtype)
        quats[:, 0] = 1.0
        logits = torch.full((p,), _logit(float(init_opacity)), dtype=dtype)
        sh0 = rgb_to_sh0(torch.from_numpy(col)).to(dtype)[:, None, :]
        shN = torch.zeros(p, n_rest, 3, dtype=dtype)
        return cls(means, log_scales, quats, logits, sh0, shN)

    @classmethod
    def empty(cls, n: int = 0, sh_degree: int = 3, dtype: torch.dtype = torch.float32) -> "Splats":
        """N Gaussians at the origin, unit scale, identity rotation, opacity 0.5, grey."""
        quats = torch.zeros(n, 4, dtype=dtype)
        quats[:, 0] = 1.0
        return cls(torch.zeros(n, 3, dtype=dtype), torch.zeros(n, 3, dtype=dtype), quats,
                   torch.zeros(n, dtype=dtype), torch.zeros(n, 1, 3, dtype=dtype),
                   torch.zeros(n, (sh_degree + 1) ** 2 - 1, 3, dtype=dtype))

    # ---------------------------------------------------------------- views
    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def num_gaussians(self) -> int:
        return len(self)

    @property
    def sh_degree(self) -> int:
        """The SH degree the coefficients allow (0..3)."""
        return _degree_of(self.shN.shape[1] + 1)

    @property
    def scales(self) -> torch.Tensor:
        return torch.exp(self.log_scales)

    @property
    def opacities(self) -> torch.Tensor:
        return torch.sigmoid(self.opacity_logits)

    @property
    def colors(self) -> torch.Tensor:
        """[N,K,3] SH coefficients, DC first."""
        return torch.cat([self.sh0, self.shN], dim=1)

    def params(self) -> Dict[str, nn.Parameter]:
        return {name: getattr(self, name) for name in PARAM_NAMES}

    def render_args(self) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(means, quats, scales, opacities, colors), differentiable, contiguous, for ``posesplat.render``.

        scales = exp(log_scales), opacities = sigmoid(opacity_logits), colors = cat(sh0, shN) [N,K,3].
        Use it as ``render(*splats.render_args(), viewmat, intrinsics, W, H, sh_degree=...)``.
        """
        return (self.means.contiguous(), self.quats.contiguous(), self.scales.contiguous(),
                self.opacities.contiguous(), self.colors.contiguous())

    def param_groups(self, lrs: Optional[Mapping[str, float]] = None,
                     scene_scale: float = 1.0) -> list:
        """Param groups for ``torch.optim.Adam``: one group per parameter, tagged with ``name``.

        ``lrs`` overrides entries of ``DEFAULT_LRS`` (keys from ``PARAM_NAMES``); the means'
        learning rate is multiplied by ``scene_scale`` (3DGS's ``spatial_lr_scale``, e.g. 1.1 x the
        radius of the camera centres), so it is in scene units per step. 3DGS uses Adam's eps=1e-15.
        """
        lrs = dict(lrs or {})
        unknown = set(lrs) - set(PARAM_NAMES)
        if unknown:
            raise KeyError(f"unknown learning-rate keys {sorted(unknown)}; expected {list(PARAM_NAMES)}")
        if not (scene_scale > 0 and math.isfinite(scene_scale)):
            raise ValueError(f"scene_scale must be positive, got {scene_scale}")
        groups = []
        for name in PARAM_NAMES:
            lr = float(lrs.get(name, DEFAULT_LRS[name]))
            if name == "means":
                lr *= float(scene_scale)
            groups.append({"params": [getattr(self, name)], "lr": lr, "name": name})
        return groups

    def extra_repr(self) -> str:
        return f"n={len(self)}, sh_degree={self.sh_degree}, dtype={self.means.dtype}"


def _to_numpy(a) -> np.ndarray:
    if isinstance(a, torch.Tensor):
        return a.detach().cpu().numpy()
    return np.asarray(a)


# -------------------------------------------------------------------- schedules
def active_sh_degree(step: int, every: int, max_degree: int) -> int:
    """SH degree to render with at ``step`` (from 0): one more every ``every`` steps, up to max_degree.

    3DGS: ``active_sh_degree(step, 1000, 3)`` -> 0 for steps 0..999, 1 for 1000..1999, ...
    """
    if every <= 0:
        raise ValueError(f"every must be positive, got {every}")
    if not 0 <= max_degree <= _MAX_SH_DEGREE:
        raise ValueError(f"max_degree must be in 0..3, got {max_degree}")
    return int(min(max_degree, max(0, int(step)) // int(every)))


def exponential_lr(step: int, lr_init: float, lr_final: float, max_steps: int) -> float:
    """Log-linear decay from lr_init (step 0) to lr_final (step >= max_steps), 3DGS's means schedule."""
    t = min(max(step / max(max_steps, 1), 0.0), 1.0)
    return float(math.exp(math.log(lr_init) * (1 - t) + math.log(lr_final) * t))


# -------------------------------------------------------------------- editing with the optimiser
def _find_in_optimizer(optimizer: Optimizer, param: torch.Tensor):
    for group in optimizer.param_groups:
        for i, p in enumerate(group["params"]):
            if p is param:
                return group, i
    return None, None


def edit_splats(splats: Splats, optimizer: Optional[Optimizer],
                keep: torch.Tensor, new: Optional[Mapping[str, torch.Tensor]] = None) -> None:
    """Replace every parameter ``p`` by ``cat(p[keep], new[name])``, carrying the optimiser state.

    Args:
        splats: edited in place (its ``nn.Parameter`` objects are replaced).
        optimizer: any optimiser over (some of) the splat parameters, posesplat.adam.Adam or torch.optim.Adam, or None.
            Each replaced parameter takes the old one's slot in its param group; state tensors
            shaped like the parameter (``exp_avg``, ``exp_avg_sq``, ``max_exp_avg_sq``) keep the rows
            ``keep`` and get zero rows for the new Gaussians; other state (``step``) is kept.
        keep: bool mask [N] or int64 indices of the Gaussians kept, in the order given.
        new: rows appended after the kept ones, one tensor per name in ``PARAM_NAMES`` (all or none).
    """
    n = len(splats)
    keep = torch.as_tensor(keep)
    if keep.dtype == torch.bool:
        if keep.shape != (n,):
            raise ValueError(f"keep: bool mask must have shape [{n}], got {list(keep.shape)}")
        keep = torch.nonzero(keep, as_tuple=False).flatten()
    keep = keep.to(torch.long)
    if new is not None and set(new) != set(PARAM_NAMES):
        raise KeyError(f"new needs exactly the keys {list(PARAM_NAMES)}, got {sorted(new)}")
    n_new = 0 if new is None else int(new["means"].shape[0])
    for name in PARAM_NAMES:
        old = getattr(splats, name)
        with torch.no_grad():
            value = old.detach()[keep]
            if n_new:
                add = new[name].detach().to(old.dtype)
                if tuple(add.shape[1:]) != tuple(old.shape[1:]) or add.shape[0] != n_new:
                    raise ValueError(f"new[{name!r}]: expected shape [{n_new},{','.join(map(str, old.shape[1:]))}], "
                                     f"got {list(add.shape)}")
                value = torch.cat([value, add], dim=0)
        param = nn.Parameter(value.contiguous(), requires_grad=old.requires_grad)
        if optimizer is not None:
            group, i = _find_in_optimizer(optimizer, old)
            if group is not None:
                group["params"][i] = param
                state = optimizer.state.pop(old, None)
                if state:
                    for key, v in list(state.items()):
                        if isinstance(v, torch.Tensor) and v.shape == old.shape:
                            rows = v[keep]
                            if n_new:
                                rows = torch.cat([rows, v.new_zeros((n_new, *v.shape[1:]))], dim=0)
                            state[key] = rows.contiguous()
                    optimizer.state[param] = state
        setattr(splats, name, param)


def zero_optimizer_rows(optimizer: Optional[Optimizer], param: torch.Tensor,
                     rows: Optional[torch.Tensor] = None) -> None:
    if optimizer is None:
        return
    state = optimizer.state.get(param)
    if not state:
        return
    for key, v in state.items():
        if isinstance(v, torch.Tensor) and v.shape == param.shape:
            if rows is None:
                v.zero_()
            else:
                v[rows] = 0


def reset_opacity(splats: Splats, optimizer: Optional[Optimizer], value: float = 0.01) -> None:
    """3DGS's opacity reset: opacity = min(opacity, value); the logits' optimiser state is zeroed.

    The parameter is edited in place (same tensor object), so no optimiser surgery is needed.
    """
    if not 0.0 < value < 1.0:
        raise ValueError(f"value must be in (0, 1), got {value}")
    p = splats.opacity_logits
    with torch.no_grad():
        p.clamp_(max=_logit(float(value)))
    zero_optimizer_rows(optimizer, p)


# -------------------------------------------------------------------- PLY
def ply_field_names(sh_degree: int) -> list:
    """The 3DGS vertex properties, in order (62 for degree 3)."""
    n_rest = 3 * ((sh_degree + 1) ** 2 - 1)
    return (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
            + [f"f_rest_{i}" for i in range(n_rest)]
            + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])


def save_ply(splats: Splats, path: Union[str, os.PathLike]) -> None:
    """Write the 3DGS PLY (binary little endian, float32 vertex properties), atomically.

    Layout as the original 3DGS exporter: x y z, nx ny nz (zeros), f_dc_0..2, f_rest_* channel-major
    (all of R's higher coefficients, then G's, then B's), opacity (the logit), scale_0..2 (log),
    rot_0..3 (w, x, y, z, as stored). It is written through :func:`posesplat.atomic.atomic_file`: a reader never sees a
    partial file.
    """
    path = os.fspath(path)
    n = len(splats)
    with torch.no_grad():
        f_dc = splats.sh0.detach().transpose(1, 2).reshape(n, 3)
        f_rest = splats.shN.detach().transpose(1, 2).reshape(n, 3 * splats.shN.shape[1])
        cols = [splats.means.detach(), torch.zeros(n, 3, dtype=splats.means.dtype), f_dc, f_rest,
                splats.opacity_logits.detach()[:, None], splats.log_scales.detach(), splats.quats.detach()]
        data = torch.cat([c.to(torch.float32) for c in cols], 1).numpy().astype("<f4", copy=False)
    names = ply_field_names(splats.sh_degree)
    assert data.shape[1] == len(names)
    vertex = np.ascontiguousarray(data).view(np.dtype([(name, "<f4") for name in names])).reshape(n)
    ply = plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex")], text=False, byte_order="<")
    with atomic_file(path) as f:
        ply.write(f)


def load_ply(path: Union[str, os.PathLike], dtype: torch.dtype = torch.float32) -> Splats:
    """Read a 3DGS PLY (through plyfile: binary of either byte order, or ASCII; the vertex element
    first, scalar properties).

    Properties are found by name, so files with extra properties or other orders load too; the SH
    degree follows from the number of f_rest_* properties (0, 9, 24 or 45). Normals are ignored.
    """
    try:
        ply = plyfile.PlyData.read(os.fspath(path))
    except (plyfile.PlyParseError, ValueError, UnicodeDecodeError) as e:  # plyfile's messages say where
        raise ValueError(f"{path}: not a readable PLY file: {e}") from None
    if not ply.elements or ply.elements[0].name != "vertex":
        raise ValueError(f"{path}: the first element must be 'vertex'")
    vertex = ply.elements[0]
    if any(isinstance(p, plyfile.PlyListProperty) for p in vertex.properties):
        raise ValueError(f"{path}: list properties are not supported")
    v, n = vertex.data, vertex.count
    have = set(v.dtype.names or ())
    n_rest = sum(1 for name in have if name.startswith("f_rest_"))
    if n_rest % 3 != 0:
        raise ValueError(f"{path}: {n_rest} f_rest properties is not a multiple of 3")
    degree = _degree_of(n_rest // 3 + 1)
    need = [x for x in ply_field_names(degree) if x not in ("nx", "ny", "nz")]
    missing = [x for x in need if x not in have]
    if missing:
        raise ValueError(f"{path}: missing properties {missing}")

    def cols(names: Sequence[str]) -> torch.Tensor:
        arr = np.stack([np.asarray(v[name], dtype=np.float64) for name in names], -1) if names \
            else np.zeros((n, 0))
        return torch.from_numpy(arr.reshape(n, len(names))).to(dtype)

    k1 = n_rest // 3
    means = cols(["x", "y", "z"])
    sh0 = cols(["f_dc_0", "f_dc_1", "f_dc_2"]).reshape(n, 1, 3)
    shN = cols([f"f_rest_{i}" for i in range(n_rest)]).reshape(n, 3, k1).transpose(1, 2)
    logits = cols(["opacity"]).reshape(n)
    log_scales = cols(["scale_0", "scale_1", "scale_2"])
    quats = cols(["rot_0", "rot_1", "rot_2", "rot_3"])
    return Splats(means, log_scales, quats, logits, sh0, shN.contiguous())
