"""posesplat: camera pose and intrinsics refinement for COLMAP models with Gaussian splatting.

``posesplat.refine(model, images, **sections) -> Result`` is what ``refine-cameras`` runs;
``posesplat.load_config`` reads a config; ``posesplat.render`` is the differentiable rasterizer.
Also public: ``demo_config``, ``make_demo`` (the demo scene), ``load_model`` and
``pinhole_intrinsics`` (COLMAP models), ``perturb``, ``pose_errors``, ``errors_markdown`` and
``psnr`` (scoring), ``notebook_show`` (a Rerun recording inline).
"""


def _load_pycolmap_keeping_sigterm() -> None:
    """pycolmap's glog installs, on import, a SIGTERM handler that prints a native crash report
    (and can deadlock in malloc doing so): load it first, SIGTERM held back, and put back what
    SIGTERM did before (Python's default, or the program's own handler)."""
    import signal

    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
    try:
        previous = signal.getsignal(signal.SIGTERM)
        import pycolmap  # noqa: F401

        signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})


_load_pycolmap_keeping_sigterm()

from .app import Result, refine
from .config import load_config
from .render import get_num_threads, render, render_jvp, set_num_threads
from .render_output import RenderOutput

# the helpers a walkthrough needs, imported on first use (``import posesplat`` stays light)
_LAZY = {"demo_config": "app", "make_demo": "demo", "load_model": "io", "pinhole_intrinsics": "io",
         "perturb": "perturbation", "pose_errors": "metrics", "errors_markdown": "metrics", "psnr": "metrics",
         "notebook_show": "viz"}

__all__ = ["refine", "Result", "load_config", "render", "render_jvp", "RenderOutput", "set_num_threads",
           "get_num_threads", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'posesplat' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))


__version__ = "0.1.0"
