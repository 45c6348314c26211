"""COLMAP's camera models as posesplat sees them: which are supported, how many parameters each
has (from pycolmap itself), their pinhole intrinsics and their OpenCV distortion coefficients."""

from __future__ import annotations

import numpy as np
import pycolmap

# Models used as they are, and models whose images are undistorted to a pinhole camera.
PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
UNDISTORTED_MODELS = ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")
SUPPORTED_MODELS = PINHOLE_MODELS + UNDISTORTED_MODELS
# Models with a single focal length f (fx = fy = f).
SINGLE_FOCAL_MODELS = ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL")



def _model_tables() -> tuple[dict[int, str], dict[str, int]]:
    """Model id -> name and model name -> number of parameters, from pycolmap itself."""
    id_to_name: dict[int, str] = {}
    num_params: dict[str, int] = {}
    for name, member in pycolmap.CameraModelId.__members__.items():
        if name == "INVALID":
            continue
        try:
            cam = pycolmap.Camera.create_from_model_id(1, member, 1.0, 2, 2)
        except Exception:  # pragma: no cover - a model pycolmap cannot instantiate
            continue
        id_to_name[int(member)] = name
        num_params[name] = len(cam.params)
    return id_to_name, num_params


MODEL_ID_TO_NAME, MODEL_NUM_PARAMS = _model_tables()


def dist_coeffs(model: str, params: np.ndarray) -> np.ndarray:
    """OpenCV distortion coefficients of a supported COLMAP model (empty for pinhole models)."""
    p = np.asarray(params, dtype=np.float64)
    if model in PINHOLE_MODELS:
        return np.zeros(0)
    if model == "SIMPLE_RADIAL":  # f, cx, cy, k
        return np.array([p[3], 0.0, 0.0, 0.0])
    if model == "RADIAL":  # f, cx, cy, k1, k2
        return np.array([p[3], p[4], 0.0, 0.0])
    if model == "OPENCV":  # fx, fy, cx, cy, k1, k2, p1, p2
        return p[4:8].copy()
    if model == "FULL_OPENCV":  # fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6 (OpenCV's rational order)
        return p[4:12].copy()
    raise ValueError(f"unsupported camera model {model}")


def pinhole_intrinsics(camera: pycolmap.Camera) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) of a camera of a supported model, at its full resolution."""
    params = np.asarray(camera.params, dtype=np.float64)
    fi = list(camera.focal_length_idxs())
    pi = list(camera.principal_point_idxs())
    fx = float(params[fi[0]])
    fy = float(params[fi[1]]) if len(fi) > 1 else fx
    return fx, fy, float(params[pi[0]]), float(params[pi[1]])


def set_pinhole_intrinsics(camera: pycolmap.Camera, fx: float, fy: float, cx: float, cy: float) -> None:
    """Write pinhole intrinsics into a camera's own model parameters, keeping its distortion.

    Single-focal models (SIMPLE_PINHOLE, SIMPLE_RADIAL, RADIAL) get ``f = (fx + fy) / 2``.
    """
    params = np.array(camera.params, dtype=np.float64)
    fi = list(camera.focal_length_idxs())
    pi = list(camera.principal_point_idxs())
    if len(fi) == 1:
        params[fi[0]] = 0.5 * (float(fx) + float(fy))
    else:
        params[fi[0]], params[fi[1]] = float(fx), float(fy)
    params[pi[0]], params[pi[1]] = float(cx), float(cy)
    camera.params = params
