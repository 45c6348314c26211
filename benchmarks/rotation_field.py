#!/usr/bin/env python3
"""How much of a refined model's rotation error is one linear field over the views.

After the Sim(3) alignment of the camera centres (as ``refine-cameras eval``), each image's
residual rotation e_i (rotation vector, world frame, radians) is fitted as e_i = M o_i + c, where o_i
is the reference view's rotation away from the mean of all reference views (world frame) and M
(3x3), c (3) are shared. A joint photometric problem over a narrow arc of views keeps such a field
nearly free (the bas-relief ambiguity: the relief of the scene traded against how far the views
turn from each other), so a large R^2 says the residual is that global mode, not per-image noise.
Prints one JSON object: the R^2, M, c (degrees), the median |e| and the median |e - fit| (degrees).

usage: python benchmarks/rotation_field.py PRED REF
e.g.   python benchmarks/rotation_field.py /tmp/run/sparse/0 ../shared/data/fox/sparse/0
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from posesplat.metrics import align_sim3, camera_centers, rotvec
from posesplat.scene import load_model


def chordal_mean(Rs: np.ndarray) -> np.ndarray:
    """The rotation nearest (Frobenius) to the mean of [N,3,3] rotations."""
    U, _, Vt = np.linalg.svd(Rs.sum(0))
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def rotation_field(pred, ref) -> dict:
    """The fit of the module docstring for two pycolmap Reconstructions (images matched by name)."""
    pn = {pred.image(i).name: i for i in pred.reg_image_ids()}
    rn = {ref.image(i).name: i for i in ref.reg_image_ids()}
    names = sorted(set(pn) & set(rn))
    if len(names) < 5:
        raise SystemExit(f"rotation_field: {len(names)} images in common; need at least 5")
    sim = align_sim3(camera_centers(pred, [pn[n] for n in names]), camera_centers(ref, [rn[n] for n in names]))
    # camera-to-world rotations, the prediction's turned into the reference's frame
    Qr = np.array([ref.image(rn[n]).cam_from_world().rotation.matrix().T for n in names])
    Qp = np.array([sim.rotation @ pred.image(pn[n]).cam_from_world().rotation.matrix().T for n in names])
    Qm = chordal_mean(Qr)
    o = np.array([rotvec(Q @ Qm.T) for Q in Qr])
    e = np.array([rotvec(P @ Q.T) for P, Q in zip(Qp, Qr)])
    A = np.concatenate([o, np.ones((len(o), 1))], 1)
    X, *_ = np.linalg.lstsq(A, e, rcond=None)
    res = e - A @ X
    r2 = 1.0 - float((res ** 2).sum() / ((e - e.mean(0)) ** 2).sum())
    deg = lambda v: float(np.degrees(v))
    return {"images": len(names), "r2": round(r2, 4), "M": np.round(X[:3].T, 5).tolist(),
            "c_deg": [round(deg(v), 4) for v in X[3]],
            "spread_deg": round(deg(np.linalg.norm(o, axis=1).max()), 2),
            "median_error_deg": round(deg(np.median(np.linalg.norm(e, axis=1))), 4),
            "median_error_without_field_deg": round(deg(np.median(np.linalg.norm(res, axis=1))), 4)}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("pred", help="the refined COLMAP model")
    ap.add_argument("ref", help="the reference COLMAP model")
    a = ap.parse_args(argv)
    print(json.dumps(rotation_field(load_model(a.pred, need_points=False)[0],
                                    load_model(a.ref, need_points=False)[0])))


if __name__ == "__main__":
    main()
