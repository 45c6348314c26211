#!/usr/bin/env python3
"""Camera recovery against exactly known cameras, from pycolmap's own SfM of rendered photos.

The user's path, end to end: photos of a scene whose cameras are known exactly
(:mod:`posesplat.truth`: splats trained on real photos or a real point cloud, one shared camera
with fx = fy and the principal point 5-15 px off the centre, rendered at 2x, area-downsampled,
saved as JPEG) go through pycolmap's SfM with its defaults (SIMPLE_RADIAL and PINHOLE variants).
In the same run, each of these is scored against the truth (``refine-cameras eval``'s errors):

- ``colmap``: COLMAP's cameras, the input;
- ``ba``: one ``pycolmap.bundle_adjustment`` of that model with focal length, principal point and
  extra (distortion) parameters free: the strongest simple baseline;
- ``ba_cauchy``: the same with Cauchy's robust loss at 1 px (SIFT's keypoint errors have a long
  tail: fox's reach 4.5 px against a median of 0.3);
- ``ka_ba``: the keypoints aligned photometrically (:func:`posesplat.keypoints.refine_keypoints`,
  the default's first stage), then that same adjustment: what the keypoint stage alone brings;
- ``posesplat``: ``refine-cameras`` with the default config;
- ``posesplat_no_final_ba``: the same with ``cameras.final_ba=none``;
- ``posesplat_from_truth`` (a diagnostic, not a method): the SfM model with the true cameras
  (distortion 0, points triangulated from them), refined photometrically alone
  (``cameras.initial_ba=none``, ``track_weight=0``, ``final_ba=none``): how far the photometric fit
  wanders from the truth when it starts there, the floor below which it cannot place the cameras.

One build decides little: three full rebuilds of one scene differed by up to 50 % for the same
method. ``--seeds 0 1 2`` scores every method on several builds, each of the photos less
``--drop`` (3) of them drawn with its seed and mapped again on one thread from the same features
and matches (deterministic: the same seed gives the same build), and adds each metric's median
and range over the builds and the per-build ratio to ``ba``.

The scene (splats, photos, SfM) is built once into ``--cache`` (default
``~/.cache/posesplat/sfm_truth``; never inside the repository: the fox splats derive from the fox
photos, whose licence forbids redistribution). Prints one JSON object; ``--md`` also writes a
markdown table.

usage: python benchmarks/sfm_truth.py --scene fox [--variants SIMPLE_RADIAL PINHOLE]
           [--methods colmap ba posesplat posesplat_no_final_ba] [--seeds 0 1 2 [--drop 3]]
           [--parallel 2] [--set key=value ...]
           [--json out.json] [--md out.md]
e.g.   python benchmarks/sfm_truth.py --scene garden --json benchmarks/results/sfm_truth-garden.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Optional

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the checkout this script lies in, not another installed copy

import numpy as np  # noqa: E402
import pycolmap  # noqa: E402

from posesplat.environment import describe, print_results  # noqa: E402
from posesplat.ba import bundle_adjust  # noqa: E402
from posesplat.keypoints import refine_keypoints  # noqa: E402
from posesplat.metrics import pose_errors  # noqa: E402
from posesplat.scene import Scene  # noqa: E402
from posesplat.truth import (fox_scene, garden_scene, run_sfm, tiny_scene, truth_model, truth_start_model,  # noqa: E402
                             write_photos)

DATA = ROOT.parent / "shared" / "data"
METRICS = ("rotation_deg", "translation_rel", "focal_pct", "pp_px")
METHODS = ("colmap", "ba", "ba_cauchy", "ka_ba", "posesplat", "posesplat_no_final_ba", "posesplat_from_truth")
# the photometric fit alone, from the truth
FROM_TRUTH = ["cameras.initial_ba=none", "cameras.track_weight=0", "cameras.final_ba=none"]
# fox: the splats come from refine-cameras itself with the cameras held (COLMAP's are the truth's)
FOX_TRAIN = ["--set", "cameras.poses=false", "--set", "cameras.focal=false", "--set", "cameras.principal_point=false",
             "--set", "cameras.final_ba=none", "--set", "splats.restart_at=[]", "--set", "optim.steps=2500",
             "--set", "cameras.lm_iterations=0"]
# the tiny scene's runs: few steps (plumbing, not accuracy)
TINY_SETS = ["data.downscale=1", "optim.steps=60", "cameras.warmup=10", "splats.restart_at=[]",
             "splats.densify_from=20", "splats.densify_until=40", "splats.densify_every=20",
             "cameras.final_ba_splat_steps=10", "splats.sh_degree=0", "run.checkpoint_every=0",
             "cameras.lr_pose=0.05", "cameras.lr_focal=0.1", "cameras.lr_pp=0.3"]  # small photos: the demo's steps


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "posesplat.cli", *args]


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _run(cmd: list[str], log: Path) -> None:
    with open(log, "w") as f:
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=_env(), cwd=ROOT).returncode
    if rc != 0:
        tail = log.read_text().strip().splitlines()[-1:] or ["(no output)"]
        raise RuntimeError(f"{' '.join(cmd[2:5])}... exited {rc}: {tail[0]}")


def build_scene(name: str, cache: Path):
    """The scene ``name`` (fox, garden, tiny), its photos in ``cache/name/images`` and its truth
    model in ``cache/name/truth`` (both built once)."""
    folder = cache / name
    folder.mkdir(parents=True, exist_ok=True)
    if name == "fox":
        ply = folder / "splats-trained" / "splats.ply"
        if not ply.exists():
            _run(_cli(str(DATA / "fox" / "sparse" / "0"), "--images", str(DATA / "fox" / "images"),
                      "--out", str(folder / "splats-trained"), *FOX_TRAIN, "--no-rerun", "--quiet"),
                 folder / "train.log")
        scene = fox_scene(ply, DATA / "fox" / "sparse" / "0")
    elif name == "garden":
        scene = garden_scene(DATA / "garden" / "test_garden.npz")
    elif name == "tiny":
        scene = tiny_scene()
    else:
        raise SystemExit(f"sfm_truth: unknown scene {name!r} (fox, garden, tiny)")
    if not (folder / "images").is_dir():
        write_photos(scene, folder / "images")
    truth = folder / "truth"
    if not (truth / "images.txt").exists():
        truth.mkdir(exist_ok=True)
        truth_model(scene).write_text(str(truth))
    return scene, folder


def sfm_model(folder: Path, variant: str, threads: int = 0, seed: Optional[int] = None, drop: int = 3) -> Path:
    """pycolmap's SfM of the scene's photos with a ``variant`` camera (built once; ``threads`` 0:
    all cores, whose mapper is not deterministic; 1: the same model every time). With ``seed``:
    another build, of the photos less ``drop`` of them drawn with that seed, the mapper alone run
    again (on one thread: one model per seed) on the same features and matches, in
    ``sfm-VARIANT-dropK-seedS``. (The mapper's own random seed changes nothing on these scenes:
    garden's rotations agreed to 1e-10 deg between seeds.)"""
    model = folder / _build_name(variant, seed, drop) / "sparse-input"
    if not (model / "cameras.bin").exists():
        if seed is not None:
            sfm_model(folder, variant, threads)  # its features and matches
            names = sorted(p.name for p in (folder / "images").iterdir() if p.is_file())
            gone = set(np.random.default_rng(seed).choice(len(names), size=drop, replace=False).tolist())
            rec = run_sfm(folder / "images", folder / _build_name(variant, seed, drop) / "work", camera_model=variant,
                          threads=1, database=folder / f"sfm-{variant}" / "work" / "database.db",
                          image_names=[n for k, n in enumerate(names) if k not in gone])
        else:
            # another variant's features and matches where there are some: extraction and exhaustive
            # matching are most of the SfM's time, and they do not depend on the camera model
            dbs = sorted(folder.glob("sfm-*/work/database.db"))
            done = [d for d in dbs if (d.parents[1] / "sparse-input" / "cameras.bin").exists()]
            rec = run_sfm(folder / "images", folder / f"sfm-{variant}" / "work", camera_model=variant,
                          threads=threads, database=done[0] if done else None)
        model.mkdir(parents=True, exist_ok=True)
        rec.write_binary(str(model))
    return model


def _build_name(variant: str, seed: Optional[int], drop: int = 3) -> str:
    return f"sfm-{variant}" if seed is None else f"sfm-{variant}-drop{drop}-seed{seed}"


def from_truth_model(build: Path, rec: pycolmap.Reconstruction, truth: pycolmap.Reconstruction) -> Path:
    """The SfM model of the ``build`` folder with the true cameras (:func:`posesplat.truth.truth_start_model`; built once)."""
    model = build / "truth-start"
    if not (model / "cameras.bin").exists():
        model.mkdir(parents=True, exist_ok=True)
        truth_start_model(rec, truth).write_binary(str(model))
    return model


def across_builds(results: dict, builds: list[tuple[str, Optional[int]]]) -> dict:
    """Per variant and method: each metric's median, min and max over the builds, and the
    per-build ratio to ``ba`` (the method's error over the adjustment's on the same build)."""
    out: dict[str, dict] = {}
    for variant in dict.fromkeys(v for v, _ in builds):
        rows = [results[_row_name(v, s)] for v, s in builds if v == variant]
        methods = [m for m in METHODS if all(m in r for r in rows)]
        table = out[variant] = {"builds": len(rows)}
        for m in methods:
            entry = table[m] = {}
            for k in METRICS:
                vals = [r[m][k] for r in rows]
                entry[k] = {"median": float(np.median(vals)), "min": min(vals), "max": max(vals)}
                if "ba" in methods:
                    ratios = [r[m][k] / r["ba"][k] for r in rows]
                    entry[k]["vs_ba"] = {"median": float(np.median(ratios)), "min": min(ratios), "max": max(ratios)}
    return out


def _row_name(variant: str, seed: Optional[int]) -> str:
    return variant if seed is None else f"{variant} seed {seed}"


def _scores(pred: pycolmap.Reconstruction, truth: pycolmap.Reconstruction) -> dict:
    e = pose_errors(pred, truth)
    out = {k: e[k]["median"] for k in METRICS}
    out["images"] = e["num_images"]
    out["alignment_residual_rel"] = e.get("alignment", {}).get("residual_rel")
    return out


def _posesplat(model: Path, images: Path, out: Path, sets: list[str], threads: int) -> dict:
    if not (out / "report.json").exists():
        args = [str(model), "--images", str(images), "--out", str(out), "--no-rerun", "--quiet",
                "--set", f"optim.threads={threads}"]
        for s in sets:
            args += ["--set", s]
        t0 = time.perf_counter()
        _run(_cli(*args), out.with_suffix(".log"))
        wall = time.perf_counter() - t0
    else:
        wall = None
    report = json.loads((out / "report.json").read_text())
    return {"model": out / "sparse" / "0", "wall_s": wall, "time_s": report["time_s"]["total"],
            "peak_memory_mb": report["peak_memory_mb"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="fox", choices=("fox", "garden", "tiny"))
    ap.add_argument("--cache", type=Path, default=Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
                    / "posesplat" / "sfm_truth")
    ap.add_argument("--variants", nargs="+", default=["SIMPLE_RADIAL", "PINHOLE"])
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--set", action="append", default=[], dest="sets", metavar="KEY=VALUE",
                    help="config overrides for the posesplat runs (both)")
    ap.add_argument("--label", default="", help="a name for the runs' folders, so other --set runs do not reuse them")
    ap.add_argument("--threads", type=int, default=1, help="kernel threads of each posesplat run")
    ap.add_argument("--sfm-threads", type=int, default=0, help="pycolmap's threads for the SfM (0: all; 1: deterministic)")
    ap.add_argument("--seeds", type=int, nargs="+", default=None, metavar="S",
                    help="score on several builds: per seed, the photos less --drop of them drawn with it, "
                         "mapped again on one thread (the same features and matches); adds the medians, "
                         "ranges and ratios to ba over the builds")
    ap.add_argument("--drop", type=int, default=3, help="photos each --seeds build leaves out")
    ap.add_argument("--parallel", type=int, default=2, help="posesplat runs side by side")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--md", type=Path)
    a = ap.parse_args(argv)
    t_start = time.perf_counter()
    scene, folder = build_scene(a.scene, a.cache)
    truth = pycolmap.Reconstruction(str(folder / "truth"))
    sets = (TINY_SETS if a.scene == "tiny" else []) + a.sets
    label = a.label or "default"
    results: dict[str, dict] = {}
    jobs = []
    builds = [(v, s) for v in a.variants for s in (a.seeds or [None])]
    for variant, seed in builds:
        model = sfm_model(folder, variant, a.sfm_threads, seed, a.drop)
        rec = pycolmap.Reconstruction(str(model))
        cam = next(iter(rec.cameras.values()))
        row = results[_row_name(variant, seed)] = {"registered": rec.num_reg_images(),
                                                   "of": len(scene.poses) - (a.drop if seed is not None else 0),
                                  "points": len(rec.points3D), "colmap_camera": [float(v) for v in cam.params]}
        if "colmap" in a.methods:
            row["colmap"] = _scores(rec, truth)
        if "ba" in a.methods:
            t0 = time.perf_counter()
            ba = bundle_adjust(rec, poses=True, focal=True, principal_point=True, distortion=True)
            row["ba"] = dict(_scores(ba, truth), time_s=time.perf_counter() - t0)
        if "ba_cauchy" in a.methods:
            t0 = time.perf_counter()
            ba = bundle_adjust(rec, poses=True, focal=True, principal_point=True, distortion=True, cauchy_px=1.0)
            row["ba_cauchy"] = dict(_scores(ba, truth), time_s=time.perf_counter() - t0)
        if "ka_ba" in a.methods:
            t0 = time.perf_counter()
            ka, ka_report = refine_keypoints(rec, Scene(rec, folder / "images").read_photo)
            ka_s = time.perf_counter() - t0
            ba = bundle_adjust(ka, poses=True, focal=True, principal_point=True, distortion=True)
            row["ka_ba"] = dict(_scores(ba, truth), time_s=time.perf_counter() - t0, keypoints_s=ka_s,
                                moved=ka_report["moved"], shift_px=ka_report["shift_px"])
        for method, extra in (("posesplat", []), ("posesplat_no_final_ba", ["cameras.final_ba=none"]),
                              ("posesplat_from_truth", FROM_TRUTH)):
            if method in a.methods:
                build = model.parent  # sfm-VARIANT[-dropK-seedS]
                start = model if method != "posesplat_from_truth" else from_truth_model(build, rec, truth)
                jobs.append((_row_name(variant, seed), method, start, build / f"{method}-{label}", sets + extra))
    with ThreadPoolExecutor(max(1, a.parallel)) as pool:
        futures = [(v, m, pool.submit(_posesplat, model, folder / "images", out, s, a.threads))
                   for v, m, model, out, s in jobs]
        for variant, method, fut in futures:
            run = fut.result()
            rec = pycolmap.Reconstruction(str(run.pop("model")))
            results[variant][method] = dict(_scores(rec, truth), **run)
    doc = {"benchmark": "sfm_truth", "scene": a.scene, "views": len(scene.poses),
           "size": [scene.width, scene.height], "true_camera": list(scene.K), "sets": sets, "label": label,
           "results": results, "environment": describe(a.threads), "total_s": time.perf_counter() - t_start}
    if a.seeds:
        doc["seeds"], doc["drop"] = a.seeds, a.drop
        doc["across_builds"] = across_builds(results, builds)
    print_results(doc, a.json)
    if a.md:
        a.md.write_text(markdown(doc) + "\n")
    return 0


def markdown(doc: dict) -> str:
    """One table per variant: the medians of every method against the truth."""
    lines = [f"sfm_truth, scene {doc['scene']}: {doc['views']} views at {doc['size'][0]}x{doc['size'][1]}, "
             f"true camera {tuple(round(v, 2) for v in doc['true_camera'])}"]
    for variant, row in doc["results"].items():
        lines += ["", f"{variant}: {row['registered']}/{row['of']} registered, {row['points']} points",
                  "", "| cameras | rotation (deg) | translation | focal (%) | pp (px) | time (s) |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for m in METHODS:
            if m in row:
                r = row[m]
                t = r.get("time_s")
                lines.append(f"| {m} | {r['rotation_deg']:.4g} | {r['translation_rel']:.4g} | {r['focal_pct']:.4g} | "
                             f"{r['pp_px']:.4g} | {'' if t is None else f'{t:.0f}'} |")
    for variant, table in doc.get("across_builds", {}).items():
        lines += ["", f"{variant} over {table['builds']} builds (each without {doc['drop']} photos, seeds "
                  f"{doc['seeds']}): median [min, max]; "
                  "below each, the error over ba's on the same build",
                  "", "| cameras | rotation (deg) | translation | focal (%) | pp (px) |", "| --- | --- | --- | --- | --- |"]
        for m in METHODS:
            if m in table:
                e = table[m]
                lines.append(f"| {m} | " + " | ".join(f"{e[k]['median']:.4g} [{e[k]['min']:.3g}, {e[k]['max']:.3g}]"
                                                      for k in METRICS) + " |")
                if m != "ba" and "vs_ba" in e[METRICS[0]]:
                    lines.append("| (over ba) | " + " | ".join(
                        f"{e[k]['vs_ba']['median']:.2f}x [{e[k]['vs_ba']['min']:.2f}, {e[k]['vs_ba']['max']:.2f}]"
                        for k in METRICS) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
