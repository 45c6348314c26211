"""What a run's speed and low bits depend on besides its inputs, for reports and benchmarks."""

from __future__ import annotations

import os
import platform


def cpu_name() -> str:
    """The CPU's model name (Linux: /proc/cpuinfo, where platform.processor() is often empty)."""
    name = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            name = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), name)
    except OSError:
        pass
    return name


def describe(threads: int | None = None) -> dict:
    """Python, CPU, torch and its ``cpu_capability`` (torch picks its CPU kernels by vector unit, so
    another CPU gives other low bits and, over a long fit, other figures), the vector unit posesplat's
    kernels were compiled for (their speed, not their bits), cores and threads."""
    import torch

    from . import _C

    return {"python": platform.python_version(), "machine": platform.machine(), "cpu": cpu_name(),
            "cores": os.cpu_count(), "torch": torch.__version__,
            "cpu_capability": torch.backends.cpu.get_cpu_capability(), "kernels_simd": str(_C.SIMD),
            "threads": threads}


def print_results(doc: dict, path=None) -> None:
    """A benchmark's result: JSON on stdout, and the same text in ``path`` (a pathlib.Path) if given."""
    import json

    text = json.dumps(doc, indent=2)
    print(text)
    if path:
        path.write_text(text + "\n")
