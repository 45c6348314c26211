#!/usr/bin/env python3
"""Rasterizer speed on the "garden-init" scene (../shared/bench/README.md); prints JSON.

For 648x420 and 1296x840: forward and forward+backward milliseconds (median of --runs), pairs per
second (in the tile lists and blended), the speed-up from 1 to 2 threads, and the same figures for
posesplat.reference measured in the same run, with the ratio. Loss: sum of the image.

The arithmetic bound: each evaluated (pixel, Gaussian) pair costs the vector lane operations
counted in csrc/rasterize.cpp's ``forward_chunk`` (OPS_PER_PAIR["forward"]) and, in the backward,
``backward_chunk``'s replay and gradients (OPS_PER_PAIR["backward"]); the bound is their total over
the pairs evaluated, at the machine's float rate measured in the same run: a float32 matmul's
GFLOP/s at the same thread count, halved because the kernels are built without FMA contraction
(``-ffp-contract=off``: one operation per instruction where the matmul's FMA counts two). It
leaves out the projection, the binning and all memory traffic, so no run reaches it.

usage: python benchmarks/raster.py [--runs 7] [--ref-runs 2] [--no-reference] [--scene PATH.npz]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the checkout this script lies in, not another installed copy

import posesplat  # noqa: E402
from posesplat import reference  # noqa: E402
from posesplat.environment import describe  # noqa: E402
from refine_speed import calibration  # noqa: E402  (benchmarks/, beside this script)

# operations per lane (one evaluated pair), counted in csrc/rasterize.cpp (docs/speed.md lists them)
OPS_PER_PAIR = {"forward": 59, "backward": 114}
BUILDER = ROOT.parent / "shared" / "bench" / "garden_init.py"


def load_scene(path: Path | None) -> dict:
    if path is None:
        path = Path(tempfile.gettempdir()) / "posesplat_garden_init.npz"
        if not path.exists():
            subprocess.run([sys.executable, str(BUILDER), str(path)], check=True)
    d = np.load(path)
    return {k: d[k] for k in d.files}


def inputs(d: dict, scale: str, grad: bool) -> tuple:
    t = lambda k: torch.from_numpy(np.ascontiguousarray(d[k])).float()
    suffix = "_2x" if scale == "2x" else ""
    tensors = [t("means"), t("quats"), t("scales"), t("opacities"), t("colors"), t("viewmat"),
               t("intrinsics" + suffix)]
    if grad:
        tensors = [x.requires_grad_(True) for x in tensors]
    return (*tensors, int(d["width" + suffix]), int(d["height" + suffix]))


def timed(fn, runs: int) -> float:
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def measure(renderer, args_fwd, args_bwd, runs: int) -> dict:
    def fwd():
        with torch.no_grad():
            renderer(*args_fwd)

    def fwd_bwd():
        for x in args_bwd[:7]:
            x.grad = None
        renderer(*args_bwd).image.sum().backward()

    fwd()  # warm-up (allocations, page faults)
    return {"forward_ms": timed(fwd, runs), "forward_backward_ms": timed(fwd_bwd, runs)}


def tile_stats(args_fwd) -> dict:
    """Work figures of one forward (tile-list entries, pairs evaluated, pairs blended)."""
    from posesplat.render import _Project  # the wrapper's own counters

    with torch.no_grad():
        means, quats, scales, opac, colors, viewmat, K, w, h = args_fwd
        m2, con, _, dep, ext, radii, _ = _Project.apply(means, quats, scales, None, opac, None, viewmat, K,
                                                        w, h, 0, posesplat.conventions.NEAR_PLANE, False)
        from posesplat import _C
        img = torch.empty(h, w, 3)
        tf = torch.empty(h, w)
        binning, n_eval, n_blend = _C.rasterize_forward(m2, con, colors, opac, ext, dep, radii, None,
                                                        w, h, img, tf)
    return {"visible_gaussians": int((radii > 0).sum()), "tile_entries": int(binning.entries),
            "pairs_evaluated": int(n_eval), "pairs_blended": int(n_blend)}


def float_rate(threads: int) -> float:
    """Operations per second without FMA at ``threads``: half the matmul calibration's GFLOP/s."""
    rate = calibration(threads)["gflops"] / 2 * 1e9
    torch.set_num_threads(1)  # as main() has it: the calibration set torch's threads
    return rate


def arithmetic_bound(pairs_evaluated: int, m: dict, rate: float) -> dict:
    """The compositing's arithmetic bound (module docstring) at ``rate`` (:func:`float_rate`), and
    each measured time as a multiple of it."""
    fwd = OPS_PER_PAIR["forward"] * pairs_evaluated / rate * 1e3
    both = (OPS_PER_PAIR["forward"] + OPS_PER_PAIR["backward"]) * pairs_evaluated / rate * 1e3
    return {"calibration_gflops": 2 * rate / 1e9, "bound_forward_ms": fwd, "bound_forward_backward_ms": both,
            "forward_over_bound": m["forward_ms"] / fwd, "forward_backward_over_bound": m["forward_backward_ms"] / both}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--ref-runs", type=int, default=2)
    ap.add_argument("--no-reference", action="store_true")
    ap.add_argument("--scene", type=Path, default=None)
    opts = ap.parse_args()
    d = load_scene(opts.scene)
    torch.set_num_threads(1)  # torch's own threads would compete with the kernels' for the cores
    result = {"scene": "garden-init", "gaussians": int(d["means"].shape[0]),
              "machine": describe(), "runs": opts.runs, "resolutions": {}}
    old = posesplat.get_num_threads()
    rates = {threads: float_rate(threads) for threads in (1, 2)}  # once per run, not per resolution
    for scale in ("1x", "2x"):
        fa, ba = inputs(d, scale, False), inputs(d, scale, True)
        res = {"width": fa[7], "height": fa[8], **tile_stats(fa)}
        for threads in (1, 2):
            posesplat.set_num_threads(threads)
            m = measure(posesplat.render, fa, ba, opts.runs)
            m["blended_pairs_per_s_forward"] = res["pairs_blended"] / (m["forward_ms"] / 1e3)
            m["tile_pairs_per_s_forward"] = res["tile_entries"] * 256 / (m["forward_ms"] / 1e3)
            m["blended_pairs_per_s_forward_backward"] = res["pairs_blended"] / (m["forward_backward_ms"] / 1e3)
            m.update(arithmetic_bound(res["pairs_evaluated"], m, rates[threads]))
            res[f"posesplat_{threads}_threads"] = m
        posesplat.set_num_threads(old)
        one, two = res["posesplat_1_threads"], res["posesplat_2_threads"]
        res["speedup_1_to_2_threads"] = {"forward": one["forward_ms"] / two["forward_ms"],
                                         "forward_backward": one["forward_backward_ms"] / two["forward_backward_ms"]}
        if not opts.no_reference:
            torch.set_num_threads(2)  # the reference at its best on this machine
            r = measure(reference.render, fa, ba, opts.ref_runs)
            torch.set_num_threads(1)
            res["reference_torch_2_threads"] = r
            res["speedup_vs_reference_2_threads"] = {
                "forward": r["forward_ms"] / two["forward_ms"],
                "forward_backward": r["forward_backward_ms"] / two["forward_backward_ms"]}
        result["resolutions"][f"{fa[7]}x{fa[8]}"] = res
        print(json.dumps({f"{fa[7]}x{fa[8]}": res}, indent=1), file=sys.stderr, flush=True)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
