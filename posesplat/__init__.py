"""posesplat: camera pose and intrinsics refinement for COLMAP models with Gaussian splatting."""

from .render import get_num_threads, render, set_num_threads
from .render_output import RenderOutput

__all__ = ["render", "RenderOutput", "set_num_threads", "get_num_threads"]
__version__ = "0.1.0"
