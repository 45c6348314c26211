"""posesplat: camera pose and intrinsics refinement for COLMAP models with Gaussian splatting.

``posesplat.refine(model, images, **sections) -> Result`` is what ``refine-cameras`` runs;
``posesplat.load_config`` reads a config; ``posesplat.render`` is the differentiable rasterizer.
"""

from .app import Result, refine
from .config import load_config
from .render import get_num_threads, render, render_jvp, set_num_threads
from .render_output import RenderOutput

__all__ = ["refine", "Result", "load_config", "render", "render_jvp", "RenderOutput", "set_num_threads", "get_num_threads"]
__version__ = "0.1.0"
