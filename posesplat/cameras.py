"""Learnable camera parameters: pose deltas and intrinsics deltas -> viewmats and intrinsics.

Pose. Each image ``i`` has a delta ``xi_i = (rho, theta)`` in se(3) (rho: translation in scene
units, theta: rotation vector in radians, both in the CAMERA frame), applied on the left:
``T_cw <- exp(xi) T_cw``. :func:`se3_exp` is the exact SE(3) exponential, computed in float64 with
a Taylor expansion near theta = 0, so it is autograd-friendly everywhere (gradcheck passes at 0).

Intrinsics. Each COLMAP camera ``c`` (images that share a camera share its intrinsics) has
log-focal deltas ``(dlog fx, dlog fy)`` and principal-point offsets in units of the image size:
``fx = fx0 exp(dlog fx)``, ``cx = cx0 + dcx W`` (W, H: the full-resolution size), and the same
for y. With ``tie_focal`` a camera uses ``dlog fx`` for both axes (the default for single-focal
COLMAP models: SIMPLE_PINHOLE, SIMPLE_RADIAL, RADIAL).

All parameters start at zero, and then :meth:`CameraParams.viewmat` and
:meth:`CameraParams.intrinsics` return the input EXACTLY (bit for bit).

Fixing things. ``learn_poses``, ``learn_focal``, ``learn_pp`` switch whole groups on and off (via
``requires_grad``: a group switched off keeps its current value, e.g. while the splats warm up).
``fixed_images`` / ``fixed_cameras`` hold individual images' poses / cameras' intrinsics at the
input value whatever their parameters hold (a mask in the forward pass: their gradients are zero).
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch

from .io import SINGLE_FOCAL_MODELS, all_observations
from .scene import downscaled_size

__all__ = ["se3_exp", "so3_hat", "rotation_angle_deg", "CameraParams", "conditioning_hints"]

_SMALL_THETA2 = 1e-4  # below this theta^2, Taylor series (error ~ theta^8 / 8!, i.e. < 1e-19)


def so3_hat(v: torch.Tensor) -> torch.Tensor:
    """[..., 3] -> [..., 3, 3] skew-symmetric matrix with hat(a) b = a x b."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*v.shape[:-1], 3, 3)


def _mm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a @ b`` for small matrices [..., n, k] x [..., k, m] as a product-sum: unlike BLAS, the
    same bits whatever the batch shape, so one image's pose equals its row of all the poses."""
    return (a[..., :, :, None] * b[..., None, :, :]).sum(-2)


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Exact SE(3) exponential of xi = (rho, theta) [..., 6] -> [..., 4, 4] (float64).

    ``R = I + A K + B K^2``, ``t = (I + B K + C K^2) rho`` with ``K = hat(theta)``,
    ``A = sin(th)/th``, ``B = (1 - cos th)/th^2``, ``C = (th - sin th)/th^3``; A, B, C switch to
    their Taylor series for small th (the other branch is fed a safe value, so no NaN gradients).
    """
    xi = xi.to(torch.float64)
    rho, theta = xi[..., :3], xi[..., 3:]
    th2 = (theta * theta).sum(-1)
    small = th2 < _SMALL_THETA2
    n_small = int(small.sum())
    if n_small < small.numel():  # the closed form (a safe value where small)
        th2_safe = torch.where(small, torch.ones_like(th2), th2)
        th = torch.sqrt(th2_safe)
        s = torch.sin(th)
        A = s / th
        half = torch.sin(0.5 * th)
        B = 2 * half * half / th2_safe
        C = (th - s) / (th2_safe * th)
    if n_small:  # the Taylor series; only where some angle is small (the same values and gradients)
        t2, t4, t6 = th2, th2 * th2, th2 * th2 * th2
        As = 1 - t2 / 6 + t4 / 120 - t6 / 5040
        Bs = 0.5 - t2 / 24 + t4 / 720 - t6 / 40320
        Cs = 1.0 / 6 - t2 / 120 + t4 / 5040 - t6 / 362880
        if n_small == small.numel():
            A, B, C = As, Bs, Cs
        else:
            A, B, C = torch.where(small, As, A), torch.where(small, Bs, B), torch.where(small, Cs, C)
    K = so3_hat(theta)
    K2 = _mm(K, K)
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand_as(K)
    R = eye + A[..., None, None] * K + B[..., None, None] * K2
    V = eye + B[..., None, None] * K + C[..., None, None] * K2
    t = _mm(V, rho[..., None])[..., 0]
    top = torch.cat([R, t[..., None]], dim=-1)
    bottom = torch.zeros(*xi.shape[:-1], 1, 4, dtype=xi.dtype, device=xi.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] rotation -> [..., 3] rotation vector (float64), for angles below pi."""
    R = R.to(torch.float64)
    w = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    cos = ((R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1) / 2).clamp(-1.0, 1.0)
    th = torch.acos(cos)
    small = th * th < _SMALL_THETA2
    # th / (2 sin th), its Taylor series for small angles
    k = torch.where(small, 0.5 + th * th / 12 + 7 * th ** 4 / 720, th / (2 * torch.sin(torch.where(small, torch.ones_like(th), th))))
    return k[..., None] * w


def _left_jacobian(theta: torch.Tensor) -> torch.Tensor:
    """[..., 3] -> [..., 3, 3] the V of :func:`se3_exp` (t = V rho), column by column."""
    basis = torch.eye(3, dtype=torch.float64)
    cols = [se3_exp(torch.cat([basis[j].expand_as(theta), theta], -1))[..., :3, 3] for j in range(3)]
    return torch.stack(cols, -1)


def rotation_angle_deg(R) -> np.ndarray:
    """Rotation angle(s) in degrees of rotation matrices [...,3,3] (robust for small angles)."""
    R = R.detach().cpu().double().numpy() if isinstance(R, torch.Tensor) else np.asarray(R, dtype=np.float64)
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin = 0.5 * np.linalg.norm(w, axis=-1)
    cos = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    return np.degrees(np.arctan2(sin, cos))


def _as_index_mask(n: int, sel, what: str) -> torch.Tensor:
    mask = torch.zeros(n, dtype=torch.bool)
    if sel is None:
        return mask
    sel = torch.as_tensor(sel)
    if sel.dtype == torch.bool:
        if sel.shape != (n,):
            raise ValueError(f"{what} mask must have shape ({n},)")
        return sel.clone()
    mask[sel.long()] = True
    return mask


class CameraParams(torch.nn.Module):
    """Per-image pose deltas and per-camera intrinsics deltas (see the module docstring).

    Args:
        viewmats: [N,4,4] input T_cw of the N images.
        intrinsics: [C,4] input (fx, fy, cx, cy) of the C cameras at full resolution.
        sizes: [C,2] full-resolution (W, H) of the cameras.
        camera_index: [N] row in ``intrinsics`` of each image's camera.
        image_ids, camera_ids: the COLMAP ids of the rows (for export); default 0..N-1, 0..C-1.
        tie_focal: bool for all cameras, or a [C] sequence of bools.
        learn_poses, learn_focal, learn_pp: which groups are learnable.
        fixed_images: image indices (or an [N] bool mask) whose pose is held at the input.
        fixed_cameras: camera rows (or a [C] bool mask) whose intrinsics are held at the input.
    """

    def __init__(
        self,
        viewmats: torch.Tensor,
        intrinsics: torch.Tensor,
        sizes,
        camera_index,
        image_ids: Sequence[int] | None = None,
        camera_ids: Sequence[int] | None = None,
        image_names: Sequence[str] | None = None,
        tie_focal: bool | Sequence[bool] = False,
        learn_poses: bool = True,
        learn_focal: bool = True,
        learn_pp: bool = True,
        fixed_images=None,
        fixed_cameras=None,
    ):
        super().__init__()
        viewmats = torch.as_tensor(viewmats, dtype=torch.float64)
        intrinsics = torch.as_tensor(intrinsics, dtype=torch.float64).reshape(-1, 4)
        n, c = viewmats.shape[0], intrinsics.shape[0]
        if viewmats.shape != (n, 4, 4):
            raise ValueError("viewmats must be [N,4,4]")
        self.register_buffer("viewmats0", viewmats.clone())
        self.register_buffer("intrinsics0", intrinsics.clone())
        self.register_buffer("sizes", torch.as_tensor(sizes, dtype=torch.float64).reshape(c, 2).clone())
        cam_idx = torch.as_tensor(camera_index, dtype=torch.long).reshape(n)
        if n and (cam_idx.min() < 0 or cam_idx.max() >= c):
            raise ValueError("camera_index out of range")
        self.register_buffer("camera_index", cam_idx.clone())
        tie = torch.full((c,), bool(tie_focal)) if isinstance(tie_focal, bool) else torch.as_tensor(tie_focal, dtype=torch.bool)
        self.register_buffer("tie_focal", tie.reshape(c).clone())
        self.register_buffer("pose_free", (~_as_index_mask(n, fixed_images, "fixed_images")).to(torch.float64)[:, None])
        self.register_buffer("intr_free", (~_as_index_mask(c, fixed_cameras, "fixed_cameras")).to(torch.float64)[:, None])

        self.image_ids = list(image_ids) if image_ids is not None else list(range(n))
        self.camera_ids = list(camera_ids) if camera_ids is not None else list(range(c))
        self.image_names = list(image_names) if image_names is not None else [str(i) for i in self.image_ids]

        # Parameter units (preconditioning): the delta applied is parameter * unit, so that an
        # optimiser step of the same size moves projected points by similar pixels in every group.
        self.register_buffer("pose_unit", torch.ones(6, dtype=torch.float64))
        self.register_buffer("focal_unit", torch.ones(2, dtype=torch.float64))
        self.register_buffer("pp_unit", torch.ones(2, dtype=torch.float64))
        self.pose_delta = torch.nn.Parameter(torch.zeros(n, 6, dtype=torch.float64))  # (rho, theta)
        self.log_focal_delta = torch.nn.Parameter(torch.zeros(c, 2, dtype=torch.float64))
        self.pp_delta = torch.nn.Parameter(torch.zeros(c, 2, dtype=torch.float64))  # in units of (W, H)
        self.set_learnable(poses=learn_poses, focal=learn_focal, pp=learn_pp)

    # --- construction ---------------------------------------------------------------------
    @classmethod
    def from_scene(cls, scene, tie_focal: bool | None = None, **kwargs) -> "CameraParams":
        """From a :class:`posesplat.scene.Scene`. ``tie_focal=None`` ties single-focal models."""
        cam_ids = sorted(scene.cameras)
        row = {cid: k for k, cid in enumerate(cam_ids)}
        cams = [scene.cameras[cid] for cid in cam_ids]
        if tie_focal is None:
            tie_focal = [cam.model in SINGLE_FOCAL_MODELS for cam in cams]
        return cls(
            viewmats=scene.viewmats(),
            intrinsics=torch.tensor([cam.full_intrinsics for cam in cams], dtype=torch.float64),
            sizes=[(cam.width, cam.height) for cam in cams],
            camera_index=[row[im.camera_id] for im in scene.images],
            image_ids=[im.image_id for im in scene.images],
            camera_ids=cam_ids,
            image_names=[im.name for im in scene.images],
            tie_focal=tie_focal,
            **kwargs,
        )

    @property
    def num_images(self) -> int:
        return self.viewmats0.shape[0]

    @property
    def num_cameras(self) -> int:
        return self.intrinsics0.shape[0]

    # --- flags ----------------------------------------------------------------------------
    def set_learnable(self, poses: bool | None = None, focal: bool | None = None, pp: bool | None = None) -> None:
        """Switch groups on/off (None: leave as is). A group switched off keeps its current value."""
        if poses is not None:
            self.pose_delta.requires_grad_(bool(poses))
        if focal is not None:
            self.log_focal_delta.requires_grad_(bool(focal))
        if pp is not None:
            self.pp_delta.requires_grad_(bool(pp))

    def set_units(self, pose=None, focal=None, pp=None) -> None:
        """Units of the parameters: pose [6] (rho, theta), focal [2] (log fx, log fy), pp [2]
        (fractions of W, H); the delta applied is parameter * unit. Changes what the current
        parameters mean, so set them before optimising."""
        for buf, val in ((self.pose_unit, pose), (self.focal_unit, focal), (self.pp_unit, pp)):
            if val is not None:
                buf.copy_(torch.as_tensor(val, dtype=torch.float64).reshape(buf.shape))

    def set_fixed_images(self, fixed) -> None:
        """Hold these image indices (or [N] bool mask) at their input pose; the others are free."""
        self.pose_free.copy_((~_as_index_mask(self.num_images, fixed, "fixed_images")).to(torch.float64)[:, None])

    def set_fixed_cameras(self, fixed) -> None:
        """Hold these camera rows (or [C] bool mask) at their input intrinsics."""
        self.intr_free.copy_((~_as_index_mask(self.num_cameras, fixed, "fixed_cameras")).to(torch.float64)[:, None])

    @torch.no_grad()
    def set_viewmats(self, viewmats: torch.Tensor) -> None:
        """Make the free images' refined T_cw equal ``viewmats`` [N,4,4] (fixed images are left):
        the inverse of the SE(3) parametrisation, so :meth:`viewmats` gives them back to ~1e-12."""
        V = torch.as_tensor(viewmats, dtype=torch.float64)
        V0 = self.viewmats0
        R = _mm(V[:, :3, :3], V0[:, :3, :3].transpose(1, 2))  # delta D = V V0^-1
        t = V[:, :3, 3] - _mm(R, V0[:, :3, 3:])[..., 0]
        theta = so3_log(R)
        rho = torch.linalg.solve(_left_jacobian(theta), t[..., None])[..., 0]
        xi = torch.cat([rho, theta], -1) / self.pose_unit
        free = self.pose_free.bool()[:, 0]
        self.pose_delta[free] = xi[free]

    @torch.no_grad()
    def set_focal(self, focal: torch.Tensor) -> None:
        """Make the free cameras' refined (fx, fy) [C,2] (full resolution) equal ``focal``; a tied
        camera takes their geometric mean."""
        lf = torch.log(torch.as_tensor(focal, dtype=torch.float64) / self.intrinsics0[:, :2])
        lf = torch.where(self.tie_focal[:, None], lf.mean(-1, keepdim=True).expand(-1, 2), lf)
        free = self.intr_free.bool()[:, 0]
        self.log_focal_delta[free] = (lf / self.focal_unit)[free]

    def set_principal_point(self, pp: torch.Tensor, which: torch.Tensor | None = None) -> None:
        """Make the free cameras' refined (cx, cy) [C,2] (full resolution) equal ``pp``, only in the
        rows where ``which`` ([C] bool) is true if given."""
        d = (torch.as_tensor(pp, dtype=torch.float64) - self.intrinsics0[:, 2:]) / self.sizes / self.pp_unit
        free = self.intr_free.bool()[:, 0]
        if which is not None:
            free = free & torch.as_tensor(which, dtype=torch.bool)
        self.pp_delta[free] = d[free]

    def param_groups(self) -> list[dict]:
        """Optimiser groups ``{"name", "params"}`` of the learnable groups ("pose", "focal", "pp")."""
        groups = [("pose", self.pose_delta), ("focal", self.log_focal_delta), ("pp", self.pp_delta)]
        return [{"name": name, "params": [p]} for name, p in groups if p.requires_grad]

    # --- outputs --------------------------------------------------------------------------
    def _delta(self, index) -> torch.Tensor:
        return self.pose_delta[index] * self.pose_unit * self.pose_free[index]

    def forward(self, image_index: int, downscale: float = 1.0, size: Sequence[int] | None = None):
        """(viewmat [4,4], intrinsics [4]) of image ``image_index``, as :meth:`viewmat` and
        :meth:`intrinsics`."""
        return self.viewmat(image_index), self.intrinsics(image_index, downscale, size)

    def viewmat(self, image_index: int) -> torch.Tensor:
        """[4,4] float64 refined T_cw of image ``image_index``."""
        return _mm(se3_exp(self._delta(image_index)), self.viewmats0[image_index])

    def viewmat_jacobian(self, image_index: int) -> torch.Tensor:
        """[6,4,4] float64 d :meth:`viewmat` / d ``pose_delta[image_index]`` at its current value
        (per unit of the conditioned parameter; zero for a held image).

        d/de exp(A + e E) is the upper-right block of exp([[A, E], [0, A]]) (Van Loan), so one
        batched 8x8 matrix exponential gives all 6 directions exactly (to rounding)."""
        scale = self.pose_unit * self.pose_free[image_index]  # [6]
        xi = (self.pose_delta[image_index].detach() * scale).to(torch.float64)

        def hat4(v: torch.Tensor) -> torch.Tensor:  # [..., 6] (rho, theta) -> [..., 4, 4]
            top = torch.cat([so3_hat(v[..., 3:]), v[..., :3, None]], -1)
            return torch.cat([top, torch.zeros(*v.shape[:-1], 1, 4, dtype=v.dtype)], -2)

        A = hat4(xi).expand(6, 4, 4)
        E = hat4(torch.diag(scale.to(torch.float64)))
        M = torch.zeros(6, 8, 8, dtype=torch.float64)
        M[:, :4, :4], M[:, :4, 4:], M[:, 4:, 4:] = A, E, A
        return _mm(torch.linalg.matrix_exp(M)[:, :4, 4:], self.viewmats0[image_index].expand(6, 4, 4))

    def viewmats(self) -> torch.Tensor:
        """[N,4,4] float64 refined T_cw of all images (bit for bit those :meth:`viewmat` renders with)."""
        return _mm(se3_exp(self.pose_delta * self.pose_unit * self.pose_free), self.viewmats0)

    def camera_intrinsics(self) -> torch.Tensor:
        """[C,4] float64 refined (fx, fy, cx, cy) of all cameras at FULL resolution."""
        lf = self.log_focal_delta * self.focal_unit * self.intr_free
        lf = torch.where(self.tie_focal[:, None], lf[:, :1].expand(-1, 2), lf)
        pp = self.pp_delta * self.pp_unit * self.intr_free
        f = self.intrinsics0[:, :2] * torch.exp(lf)
        c = self.intrinsics0[:, 2:] + pp * self.sizes
        return torch.cat([f, c], dim=-1)

    def intrinsics(self, image_index: int, downscale: float = 1.0, size: Sequence[int] | None = None) -> torch.Tensor:
        """[4] float64 (fx, fy, cx, cy) of image ``image_index`` at ``downscale`` (or at an explicit
        render ``size`` (w, h), e.g. a pyramid level). Scaled by the exact size ratio per axis, as
        :func:`posesplat.scene.scale_intrinsics` does, so it agrees with the images the scene loads."""
        row = self.camera_index[image_index]
        K = self.camera_intrinsics()[row]
        W, H = (int(v) for v in self.sizes[row].tolist())
        if size is None:
            if downscale == 1.0:
                return K
            size = downscaled_size(W, H, downscale)
        sx, sy = size[0] / W, size[1] / H
        if sx == 1.0 and sy == 1.0:
            return K
        return K * torch.tensor([sx, sy, sx, sy], dtype=K.dtype, device=K.device)

    def intrinsics_jacobian(self, image_index: int, size: Sequence[int] | None = None) -> torch.Tensor:
        """[4,4] float64 d :meth:`intrinsics` (fx, fy, cx, cy at ``size``, columns) / d its
        camera's (log_focal_delta[0], log_focal_delta[1], pp_delta[0], pp_delta[1]) (rows), at their
        current values (zero rows for a held camera, and for log_focal_delta[1] where the focal is tied)."""
        row = int(self.camera_index[image_index])
        K = self.camera_intrinsics()[row].detach()
        W, H = (float(v) for v in self.sizes[row].tolist())
        free = float(self.intr_free[row, 0])
        fu, pu = self.focal_unit * free, self.pp_unit * free
        J = torch.zeros(4, 4, dtype=torch.float64)
        J[0, 0] = K[0] * fu[0]
        if bool(self.tie_focal[row]):
            J[0, 1] = K[1] * fu[0]
        else:
            J[1, 1] = K[1] * fu[1]
        J[2, 2], J[3, 3] = pu[0] * W, pu[1] * H
        if size is not None:
            sx, sy = size[0] / W, size[1] / H
            J = J * torch.tensor([sx, sy, sx, sy], dtype=torch.float64)
        return J

    # --- export ---------------------------------------------------------------------------
    @torch.no_grad()
    def export_viewmats(self) -> dict[int, np.ndarray]:
        """image id -> refined T_cw (4x4 numpy float64), for ``write_refined_model``."""
        V = self.viewmats().cpu().numpy()
        return {iid: V[k] for k, iid in enumerate(self.image_ids)}

    @torch.no_grad()
    def export_intrinsics(self) -> dict[int, tuple[float, float, float, float]]:
        """camera id -> refined (fx, fy, cx, cy) at full resolution, for ``write_refined_model``."""
        K = self.camera_intrinsics().cpu().numpy()
        return {cid: tuple(float(v) for v in K[k]) for k, cid in enumerate(self.camera_ids)}

    @torch.no_grad()
    def corrections(self) -> list[dict]:
        """Per image, the correction applied to the input pose:

        ``rotation_deg`` (angle of the delta rotation), ``translation`` (norm of the delta's
        translation, camera frame, scene units) and ``center_shift`` (distance the camera centre
        moved, scene units).
        """
        D = se3_exp(self.pose_delta * self.pose_unit * self.pose_free)
        V0 = self.viewmats0
        V1 = D @ V0
        c0 = -(V0[:, :3, :3].transpose(1, 2) @ V0[:, :3, 3:])[..., 0]
        c1 = -(V1[:, :3, :3].transpose(1, 2) @ V1[:, :3, 3:])[..., 0]
        rot = rotation_angle_deg(D[:, :3, :3])
        trans = torch.linalg.norm(D[:, :3, 3], dim=-1).numpy()
        shift = torch.linalg.norm(c1 - c0, dim=-1).numpy()
        return [
            {"image_id": int(iid), "name": self.image_names[k], "rotation_deg": float(rot[k]),
             "translation": float(trans[k]), "center_shift": float(shift[k])}
            for k, iid in enumerate(self.image_ids)
        ]

    @torch.no_grad()
    def camera_corrections(self) -> list[dict]:
        """Per camera: focal changes in % and principal-point shifts in full-resolution pixels."""
        K0, K1 = self.intrinsics0, self.camera_intrinsics()
        out = []
        for k, cid in enumerate(self.camera_ids):
            out.append({
                "camera_id": int(cid),
                "fx_pct": float(100 * (K1[k, 0] / K0[k, 0] - 1)),
                "fy_pct": float(100 * (K1[k, 1] / K0[k, 1] - 1)),
                "cx_px": float(K1[k, 2] - K0[k, 2]),
                "cy_px": float(K1[k, 3] - K0[k, 3]),
            })
        return out


@torch.no_grad()
def conditioning_hints(scene, params: CameraParams | None = None, max_points: int = 2000,
                       downscale: float = 1.0, seed: int = 0) -> dict:
    """CamP-style conditioning hints: pixels moved by a unit step of each parameter group.

    For each image, take (up to ``max_points``) model points it observes, in its camera frame
    ``p = (x, y, z)`` (z > 0), and the Jacobian of their projections ``u = fx x/z + cx`` with
    respect to each parameter of a group. The hint of the group for that image is the RMS, over
    points and over the group's parameters, of the pixel displacement a unit step causes:

    - ``"translation"`` (rho, scene units): ``J_proj``, ``J_proj = [[fx/z, 0, -fx x/z^2], [0, fy/z, -fy y/z^2]]``;
    - ``"rotation"`` (theta, radians): ``J_proj @ -hat(p)`` (left update in the camera frame);
    - ``"focal"`` (dlog fx, dlog fy): ``fx x / z`` and ``fy y / z``;
    - ``"principal_point"`` (units of the image size): exactly ``W`` and ``H`` pixels.

    Returns ``{group: median over images}`` plus ``"per_image"`` (lists in image index order),
    all in pixels at ``downscale`` (full resolution by default). An optimiser can set a group's
    learning rate to ``step_px / hint`` so that a step moves points by about ``step_px`` pixels in
    every group (this is a per-group scalar version of CamP's preconditioner, not the full matrix).
    """
    rng = np.random.default_rng(seed)
    obs = all_observations(scene.reconstruction, [im.image_id for im in scene.images])
    per = {"translation": [], "rotation": [], "focal": [], "principal_point": []}
    for k, info in enumerate(scene.images):
        T = (params.viewmat(k) if params is not None else info.viewmat).double()
        K = (params.intrinsics(k) if params is not None else torch.tensor(scene.cameras[info.camera_id].full_intrinsics,
                                                                             dtype=torch.float64))
        cam = scene.cameras[info.camera_id]
        w, h = downscaled_size(cam.width, cam.height, downscale)
        sx, sy = w / cam.width, h / cam.height
        fx, fy = float(K[0]) * sx, float(K[1]) * sy
        xyz = obs[info.image_id][0]
        if len(xyz) > max_points:
            xyz = xyz[rng.choice(len(xyz), max_points, replace=False)]
        p = (torch.from_numpy(xyz) @ T[:3, :3].T + T[:3, 3]) if len(xyz) else torch.zeros(0, 3, dtype=torch.float64)
        p = p[p[:, 2] > 1e-9]
        per["principal_point"].append(math.sqrt(0.5 * (w**2 + h**2)))
        if len(p) == 0:
            for g in ("translation", "rotation", "focal"):
                per[g].append(float("nan"))
            continue
        x, y, z = p.unbind(-1)
        zero = torch.zeros_like(z)
        J = torch.stack([
            torch.stack([fx / z, zero, -fx * x / z**2], -1),
            torch.stack([zero, fy / z, -fy * y / z**2], -1),
        ], -2)  # [P,2,3]
        Jr = J @ (-so3_hat(p))
        per["translation"].append(float(torch.sqrt((J**2).sum((-1, -2)).mean() / 3)))
        per["rotation"].append(float(torch.sqrt((Jr**2).sum((-1, -2)).mean() / 3)))
        per["focal"].append(float(torch.sqrt(((fx * x / z) ** 2 + (fy * y / z) ** 2).mean() / 2)))
    out = {g: float(np.nanmedian(v)) if len(v) and not np.all(np.isnan(v)) else float("nan") for g, v in per.items()}
    out["per_image"] = per
    return out
