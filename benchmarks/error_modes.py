#!/usr/bin/env python3
"""Where a model's camera error lies among its feature tracks' weak directions; prints JSON.

The tracks' bundle adjustment pins some camera directions well and others hardly at all. This
takes a model's Gauss-Newton reprojection Hessian over poses, intrinsics and points, eliminates the
points (the Schur complement onto the cameras, as a bundle adjuster's reduced camera system), and
splits the model's error against the truth over that matrix's eigen-directions:

- each image's pose is a left step (rotation vector, then translation: R <- exp(w) R,
  t <- exp(w) t + dt), the one shared camera's intrinsics its model's parameters (PINHOLE fx, fy,
  cx, cy; SIMPLE_PINHOLE f, cx, cy; SIMPLE_RADIAL f, cx, cy, k);
- every parameter is scaled so that its own curvature is 1 (Jacobi), then the eigen-directions are
  sorted by curvature; the lowest 7 are the gauge (a similarity of the whole model: nothing sees it);
- the error is the step from the model's cameras to the truth's, the truth mapped into the model's
  frame by the similarity of the camera centres (``refine-cameras eval``'s alignment);
- ``chi2_per_dof``: the error's cost e^T S e in units of the tracks' own noise (the residuals' rms),
  per non-gauge parameter. About 1 where the error is what the keypoints' noise explains; the share
  in the weakest directions says whether one or two of them hold it (a search along them could
  remove it) or it is spread over many (it cannot).

``--run RUN --images DIR`` adds the photometric side: a finished ``refine-cameras`` run's splats are
displaced with the points its cameras' step to the truth moves (the points' Gauss-Newton response,
interpolated to each splat from its 8 nearest points), and the L1 + SSIM loss over all images is
evaluated at fractions ``beta`` of that step (0: the run's cameras, 1: the truth; the distortion held,
so the photos stay as undistorted). Where the minimum lies near 0, the photos with splats that only
move do not prefer the truth; the evidence that they do needs splats grown afresh.

usage: python benchmarks/error_modes.py --truth TRUTH --models M [M ...] [--run RUN --images DIR]
           [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the checkout this script lies in, not another installed copy

import pycolmap  # noqa: E402

from posesplat.cameras import so3_hat, so3_log  # noqa: E402
from posesplat.environment import describe, print_results  # noqa: E402
from posesplat.io import image_pose, set_image_pose  # noqa: E402
from posesplat.metrics import align_sim3, camera_centers, pose_errors  # noqa: E402

GAUGE = 7  # a similarity of cameras and points together: rotation 3, translation 3, scale 1
SHARES = (1, 2, 3, 5, 10, 20)
MODELS = {"PINHOLE": 4, "SIMPLE_PINHOLE": 3, "SIMPLE_RADIAL": 4}


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """[...,3] rotation vectors -> [...,3,3] (float64). Not posesplat.cameras.se3_exp: that one
    branches on how many angles are small, which torch.func's vmap and jacrev cannot trace."""
    th = w.norm(dim=-1)[..., None, None]
    K = so3_hat(w)
    small = th < 1e-8
    a = torch.where(small, 1 - th ** 2 / 6, torch.sin(th) / th.clamp_min(1e-8))
    b = torch.where(small, 0.5 - th ** 2 / 24, (1 - torch.cos(th)) / th.clamp_min(1e-8) ** 2)
    return torch.eye(3, dtype=w.dtype) + a * K + b * K @ K


def _project(kin: torch.Tensor, model: str, pc: torch.Tensor) -> torch.Tensor:
    u, v = pc[..., 0] / pc[..., 2], pc[..., 1] / pc[..., 2]
    if model == "PINHOLE":
        return torch.stack([kin[0] * u + kin[2], kin[1] * v + kin[3]], -1)
    d = 1 + kin[3] * (u * u + v * v) if model == "SIMPLE_RADIAL" else torch.ones_like(u)
    return torch.stack([kin[0] * u * d + kin[1], kin[0] * v * d + kin[2]], -1)


class Tracks:
    """A one-camera model's poses R [N,3,3], t [N,3], intrinsics, points X [P,3] and observations
    (image index, point index, keypoint xy in pixels), float64."""

    def __init__(self, rec: pycolmap.Reconstruction):
        if len(rec.cameras) != 1:
            raise SystemExit(f"error_modes: needs a model with one camera, got {len(rec.cameras)}")
        cam = next(iter(rec.cameras.values()))
        if cam.model.name not in MODELS:
            raise SystemExit(f"error_modes: camera model {cam.model.name} not handled ({', '.join(MODELS)})")
        self.model = cam.model.name
        self.ids = sorted(rec.reg_image_ids())
        index = {i: n for n, i in enumerate(self.ids)}
        T = np.stack([image_pose(rec, i) for i in self.ids])
        self.R, self.t = torch.tensor(T[:, :3, :3]), torch.tensor(T[:, :3, 3])
        self.kin = torch.tensor(np.asarray(cam.params, dtype=np.float64))
        pids = sorted(rec.points3D)
        self.X = torch.tensor(np.array([rec.points3D[p].xyz for p in pids]).reshape(-1, 3))
        img, pt, xy = [], [], []
        for j, p in enumerate(pids):
            for el in rec.points3D[p].track.elements:
                if el.image_id in index:
                    img.append(index[el.image_id])
                    pt.append(j)
                    xy.append(rec.image(el.image_id).points2D[el.point2D_idx].xy)
        self.img, self.pt = torch.tensor(img), torch.tensor(pt)
        self.xy = torch.tensor(np.array(xy, dtype=np.float64).reshape(-1, 2))

    @property
    def num_params(self) -> int:
        return 6 * len(self.ids) + MODELS[self.model]

    def residual(self, dpose, kin, X, R, t, xy):
        """One observation's reprojection residual [2] after the pose step dpose [6]."""
        E = so3_exp(dpose[:3])
        return _project(kin, self.model, E @ (R @ X + t) + dpose[3:]) - xy

    def schur(self) -> tuple[np.ndarray, torch.Tensor, torch.Tensor, float]:
        """(S [C,C] the reduced camera Hessian, Hcp [P,C,3], Hpp^-1 [P,3,3], the residuals' rms
        per coordinate)."""
        n_obs, n_img, n_pts, C = len(self.img), len(self.ids), len(self.X), self.num_params
        jac = torch.func.vmap(torch.func.jacrev(self.residual, argnums=(0, 1, 2)), in_dims=(None, None, 0, 0, 0, 0))
        res = torch.func.vmap(self.residual, in_dims=(None, None, 0, 0, 0, 0))
        Hcc = torch.zeros(C, C, dtype=torch.float64)
        Hpp = torch.zeros(n_pts, 3, 3, dtype=torch.float64)
        Hcp = torch.zeros(n_pts, C, 3, dtype=torch.float64)
        sq = 0.0
        zero = torch.zeros(6, dtype=torch.float64)
        for s in range(0, n_obs, 20000):  # chunks: a [chunk,2,C] camera Jacobian stays small
            i, j = self.img[s:s + 20000], self.pt[s:s + 20000]
            args = (zero, self.kin, self.X[j], self.R[i], self.t[i], self.xy[s:s + 20000])
            Jp, Jk, Jx = jac(*args)
            sq += float(res(*args).pow(2).sum())
            Jc = torch.zeros(len(i), 2, C, dtype=torch.float64)
            Jc.scatter_(2, (i[:, None] * 6 + torch.arange(6))[:, None, :].expand(-1, 2, 6), Jp)
            Jc[:, :, 6 * n_img:] = Jk
            Hcc += torch.einsum("oac,oad->cd", Jc, Jc)
            Hpp.index_add_(0, j, torch.einsum("oai,oaj->oij", Jx, Jx))
            Hcp.index_add_(0, j, torch.einsum("oac,oaj->ocj", Jc, Jx))
        Hinv = torch.linalg.inv(Hpp + 1e-12 * torch.eye(3, dtype=torch.float64))
        S = Hcc - torch.einsum("pca,pab,pdb->cd", Hcp, Hinv, Hcp)
        dof = max(2 * n_obs - C - 3 * n_pts, 1)
        return S.numpy(), Hcp, Hinv, math.sqrt(sq / dof)


def error_vector(tr: Tracks, rec: pycolmap.Reconstruction, truth: pycolmap.Reconstruction) -> np.ndarray:
    """[C] the step from ``rec``'s cameras to ``truth``'s (in ``rec``'s frame), in :class:`Tracks`' parameters."""
    by_name = {im.name: i for i, im in truth.images.items()}
    tids = [by_name[rec.image(i).name] for i in tr.ids]
    sim = align_sim3(camera_centers(truth, tids), camera_centers(rec, tr.ids))  # truth -> rec's frame
    e = []
    for n, ti in enumerate(tids):
        T = image_pose(truth, ti)
        C = -T[:3, :3].T @ T[:3, 3]
        R1 = T[:3, :3] @ sim.rotation.T
        t1 = -R1 @ (sim.scale * sim.rotation @ C + sim.translation)
        w = so3_log(torch.from_numpy(R1 @ tr.R[n].numpy().T)).numpy()
        e += [*w, *(t1 - so3_exp(torch.tensor(w)).numpy() @ tr.t[n].numpy())]
    tcam = next(iter(truth.cameras.values()))
    fi, pi = list(tcam.focal_length_idxs()), list(tcam.principal_point_idxs())
    fx = float(tcam.params[fi[0]])
    fy = float(tcam.params[fi[1]]) if len(fi) > 1 else fx
    cx, cy = float(tcam.params[pi[0]]), float(tcam.params[pi[1]])
    if tr.model == "PINHOLE":
        true_k = [fx, fy, cx, cy]
    else:
        true_k = [(fx + fy) / 2, cx, cy] + ([0.0] if tr.model == "SIMPLE_RADIAL" else [])
    return np.array(e + [a - b for a, b in zip(true_k, tr.kin.tolist())])


def modes(S: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(eigenvalues ascending, eigenvectors [C,C] as columns, the Jacobi scale d [C]) of S scaled
    to unit diagonal: a raw step is ``V[:, k] / d``."""
    d = np.sqrt(np.maximum(np.diag(S), 1e-300))
    w, V = np.linalg.eigh(S / d[:, None] / d[None])
    return w, V, d


def analyse(rec: pycolmap.Reconstruction, truth: pycolmap.Reconstruction) -> dict:
    """The error's spread over ``rec``'s own tracks' weak directions (see the module's docstring)."""
    tr = Tracks(rec)
    S, _, _, sigma = tr.schur()
    w, V, d = modes(S)
    e = error_vector(tr, rec, truth) * d
    coef = V.T @ e
    c2 = coef ** 2
    rest = c2[GAUGE:]
    total = float(rest.sum())
    z = coef[GAUGE:] * np.sqrt(np.maximum(w[GAUGE:], 0)) / sigma  # each direction's error in its own sigmas
    scores = pose_errors(rec, truth)
    return {
        "images": len(tr.ids), "points": len(tr.X), "observations": len(tr.img), "parameters": tr.num_params,
        "reprojection_rms_px": sigma,
        "errors": {k: scores[k]["median"] for k in ("rotation_deg", "translation_rel", "focal_pct", "pp_px")},
        "gauge_eigenvalues_max": float(np.abs(w[:GAUGE]).max()),
        "weakest_eigenvalues": [float(x) for x in w[GAUGE:GAUGE + 10]],
        "chi2_per_dof": float((z ** 2).sum() / len(z)),
        "share_in_weakest": {str(k): float(rest[:k].sum() / total) for k in SHARES if k <= len(rest)},
        "sigmas_in_weakest": [float(x) for x in z[:10]],
    }


def photometric_line(run: Path, images: Path, truth: pycolmap.Reconstruction, betas, threads: int) -> list[dict]:
    """The L1 + SSIM loss (0.8, 0.2) and PSNR over all images of ``run`` at each ``beta`` of the
    step to the truth, the splats displaced with the points (the distortion held)."""
    from posesplat.gaussians import load_ply
    from posesplat.render import render, set_num_threads
    from posesplat.scene import Scene, auto_downscale
    from posesplat.ssim import ssim_map

    set_num_threads(threads)
    rec = pycolmap.Reconstruction(str(run / "sparse" / "0"))
    background = torch.tensor(json.loads((run / "report.json").read_text())["background"], dtype=torch.float32)
    splats = load_ply(run / "splats.ply")
    tr = Tracks(rec)
    S, Hcp, Hinv, _ = tr.schur()
    step = error_vector(tr, rec, truth)
    if tr.model == "SIMPLE_RADIAL":
        step[-1] = 0.0  # the photos stay undistorted with the run's k
    dX = -torch.einsum("pab,pcb,c->pa", Hinv, Hcp, torch.tensor(step))  # the points' response to the step
    means = splats.means.detach().double()
    disp = torch.zeros_like(means)
    for s in range(0, len(means), 20000):  # inverse-distance weights of the 8 nearest points
        dist, near = torch.cdist(means[s:s + 20000], tr.X).topk(min(8, len(tr.X)), largest=False)
        wts = 1.0 / (dist + 1e-9)
        disp[s:s + 20000] = ((wts / wts.sum(1, keepdim=True))[..., None] * dX[near]).sum(1)
    cam = next(iter(rec.cameras.values()))
    scene = Scene(rec, images, downscale=auto_downscale([(cam.width, cam.height)], 400))
    _, quats, scales, opacities, colors = (x.detach() for x in splats.render_args())
    n_img, out = len(tr.ids), []
    for beta in betas:
        kin = tr.kin + beta * torch.tensor(step[6 * n_img:])
        fx, fy, cx, cy = ((kin[0], kin[1], kin[2], kin[3]) if tr.model == "PINHOLE" else (kin[0], kin[0], kin[1], kin[2]))
        m = (means + beta * disp).float().contiguous()
        l1 = ss = mse = 0.0
        for n in range(n_img):
            dp = beta * torch.tensor(step[6 * n:6 * n + 6])
            E = so3_exp(dp[:3])
            V = torch.eye(4)
            V[:3, :3] = (E @ tr.R[n]).float()
            V[:3, 3] = (E @ tr.t[n] + dp[3:]).float()
            w, h = scene.render_size(n)
            s = w / cam.width
            K = torch.tensor([float(fx) * s, float(fy) * s, float(cx) * s, float(cy) * s])
            with torch.no_grad():
                img = render(m, quats, scales, opacities, colors, V, K, w, h, background,
                             sh_degree=splats.sh_degree).image
                y = scene.image(n)
                l1 += float((img - y).abs().mean())
                mse += float(((img - y) ** 2).mean())
                ss += float(ssim_map(img, y).mean())
        l1, ss, mse = l1 / n_img, ss / n_img, mse / n_img
        out.append({"beta": float(beta), "loss": 0.8 * l1 + 0.2 * (1 - ss), "psnr": -10 * math.log10(mse)})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--truth", type=Path, required=True, help="the true cameras (a COLMAP model)")
    ap.add_argument("--models", type=Path, nargs="+", required=True, help="models with tracks, scored against it")
    ap.add_argument("--run", type=Path, help="a refine-cameras output folder: the photometric loss along its step to the truth")
    ap.add_argument("--images", type=Path, help="the run's photos (with --run)")
    ap.add_argument("--betas", type=float, nargs="+", default=[-0.5, -0.25, 0.0, 0.25, 0.5, 0.75, 1.0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    if a.run is not None and a.images is None:
        ap.error("--run needs --images")
    torch.set_num_threads(a.threads)
    truth = pycolmap.Reconstruction(str(a.truth))
    doc = {"benchmark": "error_modes", "truth": str(a.truth),
           "models": {str(m): analyse(pycolmap.Reconstruction(str(m)), truth) for m in a.models}}
    if a.run is not None:
        doc["photometric_line"] = {"run": str(a.run), "points": photometric_line(a.run, a.images, truth, a.betas, a.threads)}
    doc["environment"] = describe(a.threads)
    print_results(doc, a.json)
    return 0


def moved_along(rec: pycolmap.Reconstruction, step: np.ndarray) -> pycolmap.Reconstruction:
    """A copy of ``rec`` with its cameras moved by the raw step ``step`` [C] (:class:`Tracks`'
    parameters) and its points by their Gauss-Newton response to it: a move the tracks see as
    little as the step's own cost (for tests)."""
    tr = Tracks(rec)
    _, Hcp, Hinv, _ = tr.schur()
    dX = (-torch.einsum("pab,pcb,c->pa", Hinv, Hcp, torch.tensor(step))).numpy()
    out = pycolmap.Reconstruction(rec)
    for n, iid in enumerate(tr.ids):
        E = so3_exp(torch.tensor(step[6 * n:6 * n + 3])).numpy()
        T = np.eye(4)
        T[:3, :3] = E @ tr.R[n].numpy()
        T[:3, 3] = E @ tr.t[n].numpy() + step[6 * n + 3:6 * n + 6]
        set_image_pose(out, iid, T)
    cam = out.camera(next(iter(out.cameras)))
    cam.params = np.asarray(cam.params, dtype=np.float64) + step[6 * len(tr.ids):]
    for j, pid in enumerate(sorted(out.points3D)):
        out.points3D[pid].xyz = out.points3D[pid].xyz + dX[j]
    return out


if __name__ == "__main__":
    sys.exit(main())
