"""Files in and out: COLMAP models (read, validated, written) and the camera models they use.

- :mod:`posesplat.io.camera_models`: COLMAP's camera models as posesplat sees them (which are
  supported, their pinhole intrinsics, their OpenCV distortion coefficients);
- :mod:`posesplat.io.colmap_check`: a byte-walker over the model's files that checks them before
  pycolmap reads them (pycolmap reads a truncated cameras.bin silently, with garbage intrinsics,
  and fails on a truncated images.bin with a random rig id);
- :mod:`posesplat.io.colmap`: read a model (``load_model``), poses and observations of its images,
  and write a refined one atomically (``write_refined_model``).

Images and their pyramids are :mod:`posesplat.scene`'s; splats' PLY files are
:mod:`posesplat.gaussians`'s.
"""

from .camera_models import (
                            PINHOLE_MODELS,
                            SINGLE_FOCAL_MODELS,
                            SUPPORTED_MODELS,
                            UNDISTORTED_MODELS,
                            pinhole_intrinsics,
                            set_pinhole_intrinsics,
)
from .colmap import (
                            MODEL_FILE_NAMES,
                            all_observations,
                            detect_format,
                            image_observations,
                            image_pose,
                            load_model,
                            set_image_pose,
                            with_own_cameras,
                            write_refined_model,
)

__all__ = ["PINHOLE_MODELS", "SINGLE_FOCAL_MODELS", "SUPPORTED_MODELS", "UNDISTORTED_MODELS", "pinhole_intrinsics",
           "set_pinhole_intrinsics", "MODEL_FILE_NAMES", "all_observations", "detect_format", "image_observations",
           "image_pose", "load_model", "set_image_pose", "with_own_cameras", "write_refined_model"]
