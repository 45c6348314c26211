"""The ``refine-cameras`` command line.

    refine-cameras MODEL --images IMAGES --out OUT [--config C] [--set key=value ...]
    refine-cameras --demo [--out OUT]
    refine-cameras perturb MODEL --out NOISY --rot-deg R --trans T --focal F --pp P --seed S [--points retriangulate]
    refine-cameras eval PRED REF [--json J] [--md M] [--plot P]
    refine-cameras experiment configs/experiments/NAME.yaml
    refine-cameras view OUT

Bad input gives one line on stderr naming the file and the problem, and exit status 2
(``--debug`` shows the traceback instead).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import errno
import io
import json
import math
import os
import re
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional, Sequence

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX: no folder locks
    fcntl = None

from .atomic import temp_dir
from .environment import describe
from .errors import DiskFullError, InputError, not_a_regular_file

SUBCOMMANDS = ("perturb", "eval", "experiment", "view")

# The demo scene is small (240x180 photos): render it at full size, in fewer steps. No splat
# restarts: its 2,000 seed points need the whole run (restarts at 300 and 450: 27.0 dB, not 32.0).
# No final bundle adjustment: its principal point stays 4.4 px off, and on 240x180 photos the poses
# adjusted to it turn 1.1 deg to match (rotation 1.10 deg against 0.44; translation 0.0015 against 0.0100).
# Seeds a tenth of their kNN size: blobs as wide as the gaps between its sparse points render the
# scene fatter and fx shrank to match (2.70 % off at 1.0, 1.23 % at 0.1; docs/demo.md).
DEMO_OVERRIDES = [
    "data.downscale=1", "optim.steps=900", "optim.coarse_to_fine=[2,1]", "cameras.warmup=150",
    "splats.sh_degree=1", "splats.densify_from=100", "splats.densify_until=600", "splats.init_scale=0.1",
    "splats.max_gaussians=40000", "splats.restart_at=[]", "cameras.final_ba=none", "run.checkpoint_every=0",
    "cameras.lr_pose=0.05", "cameras.lr_focal=0.1", "cameras.lr_pp=0.3",  # its photos are small: finer steps
]


class _Fail(Exception):
    """An error already worded for the user (exit 2)."""


def _refine_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="refine-cameras",
        description="Refine a COLMAP model's poses and intrinsics (fx, fy, cx, cy) photometrically "
                    "with Gaussian splatting. Subcommands: " + ", ".join(SUBCOMMANDS) + ".")
    p.add_argument("model", nargs="?", help="COLMAP model folder (sparse/0), binary or text")
    p.add_argument("--images", help="folder of the model's images")
    p.add_argument("--out", help="output folder (must not hold a run already)")
    p.add_argument("--config", help="YAML config (default: the built-in defaults, configs/default.yaml)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config value, e.g. --set optim.steps=500 (repeatable)")
    p.add_argument("--demo", action="store_true", help="run on the embedded demo scene")
    p.add_argument("--seed", type=int, help="random seed (optim.seed)")
    p.add_argument("--threads", type=int, help="kernel threads (optim.threads; 0 = all cores)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--no-rerun", action="store_true", help="do not write out/refine.rrd")
    p.add_argument("--rerun", nargs="+", metavar=("MODE", "ADDR"),
                   help="'spawn' opens the Rerun viewer live, 'connect [ADDR]' streams to a running one "
                        "(out/refine.rrd is written as well unless --no-rerun)")
    p.add_argument("--resume", action="store_true",
                   help="continue from OUT.checkpoint.pt (written every run.checkpoint_every steps and "
                        "on SIGINT/SIGTERM); the result equals an uninterrupted run's")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    return p


def checkpoint_path(out: Path) -> Path:
    return out.with_name(out.name + ".checkpoint.pt")


_NO_SPACE = (errno.ENOSPC, errno.EDQUOT)


def _free_bytes(folder: Path) -> Optional[int]:
    try:
        return shutil.disk_usage(folder).free
    except OSError:
        return None


def _save_checkpoint(path: Path, refiner, cfg_dict: dict) -> None:
    """Write the checkpoint to ``path`` atomically: in full to ``path.tmp``, then renamed over the
    last one. Where it does not fit, the partial ``.tmp`` goes, the last good checkpoint stays and
    `DiskFullError` says how big it is."""
    import torch

    buf = io.BytesIO()  # serialised first: its size is known, and a full disk shows as OSError
    torch.save({"config": cfg_dict, "refiner": refiner.resume_state()}, buf)
    data = buf.getbuffer()
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        if e.errno in _NO_SPACE:
            raise DiskFullError(path, "the checkpoint", len(data), _free_bytes(path.parent)) from None
        raise


def _load_checkpoint(path: Path, cfg_dict: dict) -> dict:
    import torch

    why = not_a_regular_file(path)
    if why is not None:
        raise InputError(path, "no checkpoint to resume from" if why == "does not exist" else why)
    try:
        ck = torch.load(path, weights_only=True)  # never unpickles arbitrary objects
    except Exception as e:
        raise InputError(path, f"cannot read the checkpoint ({type(e).__name__})") from None
    if ck.get("config") != cfg_dict:
        raise InputError(path, "the checkpoint was written with another configuration; resume with the same "
                               "--config and --set options")
    return ck["refiner"]


def _check_out(out: Path, inputs: Sequence[tuple[str, Path]] = ()) -> Path:
    """Fail early on an --out that holds something already or cannot be made/written, that is the
    current folder or one above it, or that lies inside one of ``inputs`` ((what, folder): the
    model and images folders); creates nothing."""
    out_abs = Path(os.path.abspath(out))
    try:
        cwd = Path.cwd()
    except OSError:
        cwd = None
    if out_abs.parent == out_abs or (cwd is not None and (out_abs == cwd or out_abs in cwd.parents)):
        raise InputError(out, "is the current folder (or one above it); name a new folder for the output, "
                              "e.g. --out ./refined")
    if out.is_symlink():
        raise InputError(out, "is a symbolic link; name the folder itself, or a new one")
    out_real = Path(os.path.realpath(out))
    for what, folder in inputs:
        real = Path(os.path.realpath(folder))
        if out_real == real or real in out_real.parents:
            raise InputError(out, f"lies inside the input {what} {folder}; the input is never written: "
                                  "choose an --out outside it")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(out, "already exists and is not empty (it holds a run, or something else); "
                              "choose another --out")
    missing = _missing_parents(out)  # made later, once there is something to write
    ancestor = (missing[0] if missing else out.resolve()).parent
    if not ancestor.is_dir():
        raise InputError(out, f"cannot create the output folder ({ancestor} is not a folder)")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise InputError(out, "cannot write there (permission denied)")
    return out


def _missing_parents(out: Path) -> list[Path]:
    """The folders above --out that do not exist yet, outermost first."""
    missing, parent = [], out.resolve().parent
    while not parent.exists():
        missing.insert(0, parent)
        parent = parent.parent
    return missing


def _staging(out: Path) -> tuple[Path, list[Path]]:
    """A temporary folder beside --out (the finished run is renamed into place) and the parent
    folders made for it, outermost first, so that a failed run can remove them again.

    The folder is ``.OUT.<pid>-<start>.<random>.partial``: the pid and start time (Linux) of the
    process writing it. Under a lock on the parent folder, staging folders of this --out whose
    process is gone (SIGKILL, a crash) are removed, with a half-written checkpoint, and one whose
    process still runs stops this run: two runs never write one --out at once."""
    made = _missing_parents(out)
    try:
        for d in made:
            d.mkdir()
        parent = out.resolve().parent
        with _folder_lock(parent):
            _clear_stale(out, parent)
            pid = os.getpid()
            return temp_dir(parent, f".{out.resolve().name}.{pid}-{_proc_start(pid)}.", ".partial"), made
    except InputError:
        _discard(None, made)
        raise
    except OSError as e:
        _discard(None, made)
        if e.errno in _NO_SPACE:
            raise DiskFullError(out, "the staging folder", None, _free_bytes(out.resolve().parent)) from None
        raise InputError(out, f"cannot write there ({e.strerror})") from None


@contextlib.contextmanager
def _folder_lock(folder: Path):
    """An exclusive flock on ``folder`` (released when the block ends or the process dies)."""
    if fcntl is None:
        yield
        return
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _proc_start(pid: int) -> int:
    """The start time of process ``pid`` (clock ticks since boot, /proc), or 0 where unknown."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_bytes().rsplit(b")", 1)[1].split()
        return int(fields[19])
    except (OSError, IndexError, ValueError):
        return 0


def _process_alive(pid: int, start: int) -> bool:
    """Whether process ``pid`` runs and is the one that started at ``start`` (not a later process
    given the same pid; 0: unknown, the pid decides). A zombie is dead."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # it exists, run by another user
    except OSError:
        return True
    try:
        fields = Path(f"/proc/{pid}/stat").read_bytes().rsplit(b")", 1)[1].split()
        if fields[0] == b"Z":
            return False
        now = int(fields[19])
    except (OSError, IndexError, ValueError):
        return True
    return not (start and now != start)


def _clear_stale(out: Path, parent: Path) -> None:
    """Remove the staging folders of --out whose process is gone, and a half-written checkpoint;
    raise InputError if another live process writes this --out."""
    pattern = re.compile(r"^\." + re.escape(out.resolve().name) + r"\.(\d+)-(\d+)\.[^.]+\.partial$")
    live = []
    for entry in os.scandir(parent):
        m = pattern.match(entry.name)
        if m is None or not entry.is_dir(follow_symlinks=False):
            continue
        if _process_alive(int(m[1]), int(m[2])):
            live.append(int(m[1]))
        else:
            shutil.rmtree(entry.path, ignore_errors=True)
    if live:
        raise InputError(out, f"another run (pid {live[0]}) is writing this output folder now; wait for it "
                              "to end or choose another --out")
    ckpt = checkpoint_path(out.resolve())
    ckpt.with_name(ckpt.name + ".tmp").unlink(missing_ok=True)  # nobody writes it: a killed run's


def _discard(stage: Optional[Path], made: list[Path]) -> None:
    """Remove a staging folder and the parent folders made for it that are still empty."""
    if stage is not None:
        shutil.rmtree(stage, ignore_errors=True)
    for d in reversed(made):
        try:
            d.rmdir()
        except OSError:  # not empty (a checkpoint lies there) or already gone
            break


def _publish(stage: Path, out: Path) -> None:
    try:
        if out.exists():
            out.rmdir()  # empty (checked): os.replace needs it gone or empty
        os.replace(stage, out)
    except OSError as e:
        if e.errno in (errno.ENOTEMPTY, errno.EEXIST, errno.ENOTDIR, errno.EISDIR):
            raise InputError(out, "was filled by something else while this run worked; this run's output "
                                  "was discarded") from None
        raise


def _write_json(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=float))
    os.replace(tmp, path)


def _progress(cfg, quiet: bool):
    """(per-step update, phase label, bar), all None when quiet."""
    if quiet or cfg.run.quiet:
        return None, None, None
    from tqdm import tqdm

    bar = tqdm(total=cfg.optim.steps, unit="step", dynamic_ncols=True, file=sys.stderr)

    def update(info):
        bar.update(1)
        if info["step"] % 10 == 0 or info["step"] == cfg.optim.steps - 1:
            bar.set_postfix(loss=f"{info['loss']:.4f}", psnr=f"{info.get('psnr', float('nan')):.2f}",
                            n=info.get("gaussians", 0), refresh=False)

    def phase(name, done, of):  # after the steps: the bar is full, its label counts on
        bar.set_description_str(f"{name} {done}/{of}")

    return update, phase, bar


def run_refine(model: Path, images: Path, out: Path, cfg, *, quiet: bool = False, rerun: bool = True,
               rerun_live: Optional[Sequence[str]] = None, reference: Optional[Path] = None,
               resume: bool = False) -> dict:
    """Load, refine, write ``out/{sparse/0, splats.ply, report.json, config.yaml}``; returns the report."""
    from .config import dump_yaml, to_dict
    from .gaussians import save_ply
    from .refine import Interrupted, Refiner
    from .scene import Scene, load_model, write_refined_model

    t_start = time.perf_counter()
    _check_out(out, [("model folder", Path(model)), ("images folder", Path(images))])
    scene = Scene.load(model, images, downscale=cfg.data.downscale, cache_bytes=cfg.data.cache_mb << 20,
                       min_long_side=cfg.data.min_long_side)
    scene.check_refinable()
    if cfg.data.downscale == 0:  # auto: the run's config (config.yaml, the report) says what it chose
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, downscale=scene.downscale))
    refiner = None
    armed, deferred = [False], []

    def on_signal(signum, _frame):  # before the loop runs there is nothing to save: stop now, cleaning up
        _received.append(signum)
        if refiner is not None:
            refiner.request_stop()
        elif armed[0]:
            raise KeyboardInterrupt
        else:  # the staging folder is being made: stop once it is known, so the cleanup removes it
            deferred.append(signum)

    stops = {signal.SIGINT, signal.SIGTERM}
    signal.pthread_sigmask(signal.SIG_BLOCK, stops)  # held until the cleanup below is armed
    previous = {sig: signal.signal(sig, on_signal) for sig in stops}
    stage, made = None, []
    try:
        try:
            stage, made = _staging(out)
        finally:
            # the mask holds this thread only: a thread of a library may take the signal meanwhile,
            # and its Python handler then runs here before _staging returns (hence `deferred`)
            signal.pthread_sigmask(signal.SIG_UNBLOCK, stops)
        armed[0] = True
        if deferred:
            raise KeyboardInterrupt
        update, phase, bar = _progress(cfg, quiet)
        logger = None
        if (rerun and cfg.rerun.enabled) or rerun_live:
            from .viz import RerunLogger

            ref_rec = load_model(reference)[0] if reference is not None else None
            logger = RerunLogger(scene, cfg, save_path=stage / "refine.rrd" if (rerun and cfg.rerun.enabled) else None,
                                 live=rerun_live, reference=ref_rec)
        try:
            refiner = Refiner(scene, cfg, progress=update, on_step=logger.on_step if logger else None,
                              on_phase=phase)
            ckpt, cfg_dict = checkpoint_path(out), to_dict(cfg)
            if resume:
                refiner.load_state_dict(_load_checkpoint(ckpt, cfg_dict))
                if bar is not None:
                    bar.update(refiner.step)
            result = refiner.run(checkpoint=lambda r: _save_checkpoint(ckpt, r, cfg_dict))
            if bar is not None:
                bar.close()
            if logger is not None:
                logger.finish(refiner, result)
        finally:
            if logger is not None:
                logger.close()
        if logger is not None:
            result.report["time_s"]["logging"] = logger.time_s

        def stop_point():  # a SIGINT/SIGTERM while the outputs are written stops before the next one
            if refiner.stop_requested:
                _save_checkpoint(ckpt, refiner, cfg_dict)  # the end of the steps: --resume writes them
                raise Interrupted("stopped while writing the outputs")

        needed = _output_bytes(scene, result.splats)
        try:
            _reserve(stage, needed)
            stop_point()
            write_refined_model(scene, result.viewmats, result.intrinsics, stage / "sparse" / "0",
                                fmt=scene.model_format)
            _read_back(stage / "sparse" / "0", scene, needed, out)
            stop_point()
            save_ply(result.splats, stage / "splats.ply")
            dump_yaml(cfg, stage / "config.yaml")
        except OSError as e:
            if e.errno in _NO_SPACE:
                raise DiskFullError(out, "the outputs", needed, _free_bytes(stage)) from None
            raise
        stop_point()
        report = result.report
        report["input"] = {"model": str(model), "images": str(images), "format": scene.model_format,
                           "num_images": len(scene), "num_cameras": len(scene.cameras)}
        if reference is not None:
            from .metrics import pose_errors

            ref, _ = load_model(reference)
            inp, _ = load_model(model)
            outm, _ = load_model(stage / "sparse" / "0")
            report["against_reference"] = {"reference": str(reference), "before": _summary(pose_errors(inp, ref)),
                                           "after": _summary(pose_errors(outm, ref))}
        report["time_s"]["total"] = time.perf_counter() - t_start
        import resource

        report["environment"] = describe(cfg.optim.threads or os.cpu_count())
        # ru_maxrss: kilobytes on Linux, bytes on macOS
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        report["peak_memory_mb"] = rss / (1 << 20 if sys.platform == "darwin" else 1 << 10)
        try:
            _write_json(stage / "report.json", report)
        except OSError as e:
            if e.errno in _NO_SPACE:
                raise DiskFullError(out, "the outputs", needed, _free_bytes(stage)) from None
            raise
        stop_point()
        _publish(stage, out)
        ckpt.unlink(missing_ok=True)
    except BaseException:
        _discard(stage, made)
        raise
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return report


def _output_bytes(scene, splats) -> int:
    """About how many bytes the outputs take: the model as big as the input's (the same records;
    text a tenth more for the numbers' lengths), the PLY exactly, 64 KiB for report and config."""
    from .gaussians import ply_field_names
    from .scene import _MODEL_FILE_NAMES

    model = 0
    if scene.model_path is not None:
        for name in _MODEL_FILE_NAMES:
            f = Path(scene.model_path) / name
            if name.endswith(scene.model_format) and f.is_file():
                model += f.stat().st_size
    if scene.model_format == "txt":
        model = int(model * 1.1)
    ply = 4 * len(splats) * len(ply_field_names(splats.sh_degree)) + 4096
    return model + ply + (64 << 10)


def _reserve(folder: Path, nbytes: int) -> None:
    """Fail now, writing nothing, if ``nbytes`` do not fit where ``folder`` is: they are allocated
    (posix_fallocate) and given back. Where the file system cannot tell, the writes will."""
    if not hasattr(os, "posix_fallocate"):
        return
    probe = folder / ".space-check"
    fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.posix_fallocate(fd, 0, max(1, nbytes))
    except OSError as e:
        if e.errno in _NO_SPACE:
            raise
    finally:
        os.close(fd)
        probe.unlink()


def _read_back(folder: Path, scene, needed: int, out: Path) -> None:
    """Check the written model (pycolmap's writers do not report a failed write: on a full disk
    they leave short files): it must read back with as many cameras, images and points."""
    from .scene import _precheck

    rec = scene.reconstruction
    try:
        raw = _precheck(folder, scene.model_format)
        ok = (len(raw.cameras), len(raw.images), len(raw.point_ids)) == (
            rec.num_cameras(), rec.num_images(), rec.num_points3D())
    except InputError:
        ok = False
    if not ok:
        free = _free_bytes(folder)
        if free is not None and free < needed:
            raise DiskFullError(out, "the refined model", needed, free)
        raise InputError(out, "the refined model did not read back as written (a disk or file system error?)")


def _summary(errors: dict) -> dict:
    keys = ("rotation_deg", "translation_rel", "focal_pct", "pp_px")
    return {k: errors[k] for k in keys}


def _print_comparison(report: dict) -> None:
    ref = report.get("against_reference")
    ph = report["photometric"]
    # first the same final splats through both sets of cameras (fitted to the refined ones, so the
    # input's figure is pessimistic), then the input cameras on splats trained only for the warm-up
    lines = [f"PSNR on the final splats {ph['input_cameras_final_splats']['psnr']:.2f} dB (input cameras) -> "
             f"{ph['after']['psnr']:.2f} dB (refined); after the warm-up {ph['before']['psnr']:.2f} dB"]
    rp = report["reprojection_px"]
    lines.append(f"track reprojection error {rp['before']['mean']:.3f} px -> {rp['after']['mean']:.3f} px "
                 f"(points re-fitted to the cameras: {rp['before_retriangulated']['mean']:.3f} px -> "
                 f"{rp['after_retriangulated']['mean']:.3f} px)")
    ba = report.get("final_ba")
    if ba and "skipped" in ba:
        lines.append(f"final bundle adjustment skipped: {ba['skipped']}")
    elif ba:
        moved = "poses and focal lengths" if ba["focal"] else "poses"
        lines.append(f"final bundle adjustment ({moved} on the tracks, principal points held): "
                     f"{ba['reprojection_px']['before']:.3f} px -> {ba['reprojection_px']['after']:.3f} px, "
                     f"rotations moved {ba['rotation_moved_deg']['median']:.3f} deg (median)")
    if ref:
        b, a = ref["before"], ref["after"]
        lines.append("| error vs truth (median) | before | after |")
        lines.append("| --- | --- | --- |")
        for k, unit in (("rotation_deg", "deg"), ("translation_rel", "x scene size"), ("focal_pct", "%"),
                        ("pp_px", "px")):
            lines.append(f"| {k} ({unit}) | {b[k]['median']:.4g} | {a[k]['median']:.4g} |")
    print("\n".join(lines))


def demo_scene() -> Path:
    """The demo scene's folder (sparse/0, images, reference/0), built once into the temp folder."""
    import hashlib

    from . import demo

    # keyed by the generator's source, so a changed demo is never served stale
    tag = hashlib.sha256(Path(demo.__file__).read_bytes()).hexdigest()[:12]
    scene_dir = Path(tempfile.gettempdir()) / f"posesplat-demo-scene-{tag}"
    if not (scene_dir / "sparse" / "0").is_dir():
        print(f"building the demo scene in {scene_dir} ...", file=sys.stderr)
        demo.make_demo(scene_dir)
    return scene_dir


def main_refine(argv: Sequence[str]) -> int:
    from .config import apply_overrides, load_config
    from .refine import Interrupted

    p = _refine_parser()
    a = p.parse_args(argv)
    debug = a.debug
    try:
        overrides = list(a.overrides)
        reference, base = None, None
        if a.demo:
            out = Path(os.path.normpath(a.out or "out/demo"))
            _check_out(out)
            scene_dir = demo_scene()
            model, images, reference = scene_dir / "sparse" / "0", scene_dir / "images", scene_dir / "reference" / "0"
            # the demo's settings replace the defaults; a --config file and --set go over them
            base = apply_overrides(load_config(None), DEMO_OVERRIDES)
        else:
            if not a.model or not a.images or not a.out:
                p.error("MODEL, --images and --out are required (or --demo)")
            # normpath: "runs/x/" and "runs/./x" are the folder "runs/x" (its staging folder and
            # checkpoint are named after it)
            model, images, out = Path(a.model), Path(a.images), Path(os.path.normpath(a.out))
        if a.seed is not None:
            overrides.append(f"optim.seed={a.seed}")
        if a.threads is not None:
            overrides.append(f"optim.threads={a.threads}")
        cfg = apply_overrides(load_config(a.config, base), overrides)
        if a.rerun and a.rerun[0] not in ("spawn", "connect"):
            p.error(f"--rerun takes 'spawn' or 'connect [ADDR]', got {a.rerun[0]!r}")
        try:
            report = run_refine(model, images, out, cfg, quiet=a.quiet, rerun=not a.no_rerun,
                                rerun_live=a.rerun, reference=reference, resume=a.resume)
        except Interrupted as e:
            print(f"refine-cameras: {e}; checkpoint {checkpoint_path(out)} written, no output; "
                  "run the same command with --resume to continue", file=sys.stderr)
            return _signal_status()
        if not a.quiet:
            _print_comparison(report)
            print(f"wrote {out}/ (sparse/0, splats.ply, report.json, config.yaml) in "
                  f"{report['time_s']['total']:.0f} s")
        return 0
    except KeyboardInterrupt:
        print("refine-cameras: interrupted; no output was written", file=sys.stderr)
        return _signal_status()
    except Exception as e:  # worded errors exit 2; anything else is a bug: show it
        if debug or not _is_user_error(e):
            raise
        print(f"refine-cameras: error: {e}", file=sys.stderr)
        return 2


_received: list[int] = []  # the stop signals run_refine's handler saw, in order


def _signal_status() -> int:
    """The shell's status for a run stopped by a signal: 128 + its number (SIGINT 130, SIGTERM 143)."""
    return 128 + (_received[-1] if _received else signal.SIGINT)


def _is_user_error(e: BaseException) -> bool:
    from .refine import NumericalError

    return isinstance(e, (InputError, NumericalError, _Fail))


def main_perturb(argv: Sequence[str]) -> int:
    from .config import NoiseSpec
    from .experiment import perturbed_model
    from .scene import load_model

    p = argparse.ArgumentParser(prog="refine-cameras perturb", description="Write a perturbed copy of a model.")
    p.add_argument("model")
    p.add_argument("--out", required=True)
    p.add_argument("--rot-deg", type=float, default=0.0, help="rotation noise sigma (degrees)")
    p.add_argument("--trans", type=float, default=0.0, help="centre noise sigma (fraction of the scene size)")
    p.add_argument("--focal", type=float, default=0.0, help="focal factor - 1 (0.03 = +3%%)")
    p.add_argument("--pp", type=float, default=0.0, help="principal point offset (pixels)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--points", choices=("keep", "retriangulate"), default="keep",
                   help="keep the points as they are (default), or triangulate them from the perturbed cameras")
    p.add_argument("--debug", action="store_true")
    a = p.parse_args(argv)
    try:
        rec, fmt = load_model(a.model)
        noise = NoiseSpec(rot_deg=a.rot_deg, trans=a.trans, focal=a.focal, pp=a.pp, points=a.points)
        write_model(perturbed_model(rec, noise, a.seed), Path(os.path.normpath(a.out)), fmt,
                    inputs=[("model folder", Path(a.model))])
        return 0
    except InputError as e:
        if a.debug:
            raise
        print(f"refine-cameras perturb: error: {e}", file=sys.stderr)
        return 2


def write_model(rec, out: Path, fmt: str, inputs: Sequence[tuple[str, Path]] = ()) -> None:
    """Write a reconstruction atomically into an empty or new folder (not inside ``inputs``)."""
    _check_out(out, inputs)
    stage, made = _staging(out)
    try:
        (rec.write_binary if fmt == "bin" else rec.write_text)(str(stage))
        _publish(stage, out)
    except BaseException:
        _discard(stage, made)
        raise


def main_eval(argv: Sequence[str]) -> int:
    from .metrics import pose_errors
    from .scene import load_model

    p = argparse.ArgumentParser(prog="refine-cameras eval",
                                description="Pose and intrinsics errors of PRED against REF after a Sim(3) alignment.")
    p.add_argument("pred")
    p.add_argument("ref")
    p.add_argument("--json", help="write the errors as JSON here")
    p.add_argument("--md", help="write the markdown table here")
    p.add_argument("--plot", metavar="PNG", help="write a PNG of the per-image rotation and translation errors here")
    p.add_argument("--before", metavar="MODEL",
                   help="with --plot: also draw MODEL's errors against REF (e.g. the input model) as 'before'")
    p.add_argument("--debug", action="store_true")
    a = p.parse_args(argv)
    try:
        pred, _ = load_model(a.pred, need_points=False)  # scoring needs cameras only
        ref, _ = load_model(a.ref, need_points=False)
        err = pose_errors(pred, ref)
        before = pose_errors(load_model(a.before, need_points=False)[0], ref) if a.before else None
    except (InputError, ValueError) as e:  # ValueError: fewer than 3 images in common
        if a.debug:
            raise
        print(f"refine-cameras eval: error: {e}", file=sys.stderr)
        return 2
    md = errors_markdown(err)
    print(md)
    al = err["alignment"]
    if al["poor"]:
        print(f"refine-cameras eval: warning: one similarity leaves the camera centres {al['residual_rel']:.3g} x the "
              f"scene size apart (rms; largest {al['residual_max_rel']:.3g}): the models differ by more than a "
              "similarity (a folded or broken reconstruction?), so these errors measure the alignment", file=sys.stderr)
    if a.json:
        _write_json(Path(a.json), err)
    if a.md:
        Path(a.md).write_text(md + "\n")
    if a.plot:
        from .plots import plot_pose_errors

        plot_pose_errors(err, Path(a.plot), before=before, title=f"{a.pred} vs {a.ref}")
    return 0


def errors_markdown(err: dict) -> str:
    r = err["rotation_deg"]
    rows = ["| metric | mean | median | max |", "| --- | --- | --- | --- |"]
    for k, unit in (("rotation_deg", "deg"), ("translation_rel", "x scene size"), ("focal_pct", "%"), ("pp_px", "px")):
        v = err[k]
        rows.append(f"| {k} ({unit}) | {v['mean']:.4g} | {v['median']:.4g} | {v['max']:.4g} |")
    c = err["common_rotation"]
    rows.append(f"| rotation without the common turn (deg) | {c['rotation_deg_without_common']['mean']:.4g} | "
                f"{c['rotation_deg_without_common']['median']:.4g} | {c['rotation_deg_without_common']['max']:.4g} |")
    dx, dy = err["pp_offset_px"]
    rows.append(f"| principal point offset, median (px) | | ({dx:.3g}, {dy:.3g}) | |")
    al = err["alignment"]
    rows.append(f"| alignment residual, rms (x scene size) | | {al['residual_rel']:.3g} | {al['residual_max_rel']:.3g} |")
    rows.append(f"\nimages: {err['num_images']}, under 0.1 deg: {100 * r['frac_below_0.1deg']:.0f}%, "
                f"under 1 deg: {100 * r['frac_below_1deg']:.0f}%; the turn all cameras share in their own "
                f"frames: {math.hypot(*c['deg'][:2]):.3g} deg of tilt/pan, which makes up for a principal point "
                f"({c['as_pp_px'][0]:.3g}, {c['as_pp_px'][1]:.3g}) px off the reference's")
    return "\n".join(rows)


def main(argv: Optional[Sequence[str]] = None) -> int:
    try:
        rc = _dispatch(list(sys.argv[1:] if argv is None else argv))
        sys.stdout.flush()  # a reader that left early shows here, not in the interpreter's exit
        return rc
    except BrokenPipeError:  # `refine-cameras eval ... | head`: the reader left early
        # point stdout at /dev/null so the interpreter's last flush does not fail a second time
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


def _dispatch(argv: list[str]) -> int:
    if argv and argv[0] == "perturb":
        return main_perturb(argv[1:])
    if argv and argv[0] == "eval":
        return main_eval(argv[1:])
    if argv and argv[0] == "experiment":
        from .experiment import main_experiment

        return main_experiment(argv[1:])
    if argv and argv[0] == "view":
        from .viz import main_view

        return main_view(argv[1:])
    return main_refine(argv)


if __name__ == "__main__":
    sys.exit(main())
