"""The application layer: a refine-cameras run from folders to folders, safely.

:func:`run_refine` loads a COLMAP model and its photos, refines them (:class:`posesplat.refiner.Refiner`)
and writes ``out/{sparse/0, splats.ply, report.json, config.yaml, refine.rrd}`` atomically (a staging
folder renamed into place; never half a result, never into the inputs), with checkpoints and
``--resume``, and SIGINT/SIGTERM turned into a checkpoint or a clean stop. :func:`write_model` writes
a model the same way; :func:`demo_scene` builds the embedded demo. The command line
(:mod:`posesplat.cli`) and the experiment runner (:mod:`posesplat.experiment`) call this module;
it calls neither.

Over 500 lines: a run's safety is one piece (staging, locks, stale-run cleanup, signals, disk
space, read-back, checkpoints, workers), and splitting it would spread that one protocol over
several files.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import json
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

from .atomic import NO_SPACE as _NO_SPACE
from .atomic import free_bytes as _free_bytes
from .atomic import temp_dir, write_atomic
from .checkpoint import checkpoint_path, load_checkpoint, save_checkpoint, tmp_path
from .environment import describe
from .errors import DiskFullError, InputError
from .log import logger as log
from .report import SCHEMA_VERSION, Report

__all__ = ["refine", "Result", "SCHEMA_VERSION", "DEMO_OVERRIDES", "demo_config", "run_refine", "launch_workers", "RANK0_STATUS_ENV", "write_model", "checkpoint_path", "demo_scene", "is_user_error",
           "write_json", "received_signals", "check_out"]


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


def demo_config():
    """The configuration ``refine-cameras --demo`` runs with: the defaults and :data:`DEMO_OVERRIDES`
    (the demo's photos are small: full-resolution fits, finer camera steps, no final adjustment).

    >>> import posesplat
    >>> posesplat.demo_config().optim.steps
    900
    """
    from .config import apply_overrides, load_config

    return apply_overrides(load_config(None), DEMO_OVERRIDES)


def check_out(out: Path, inputs: Sequence[tuple[str, Path]] = ()) -> Path:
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
    tmp_path(ckpt).unlink(missing_ok=True)  # nobody writes it: a killed run's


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


def write_json(path: Path, obj) -> None:
    write_atomic(path, json.dumps(obj, indent=1, default=float))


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
               resume: bool = False) -> Optional[Report]:
    """Load, refine, write ``out/{sparse/0, splats.ply, report.json, config.yaml}``; returns the report.

    Under torchrun (WORLD_SIZE > 1) every rank refines (:mod:`posesplat.distributed`) and rank 0
    alone writes; the other ranks return None."""
    from .distributed import World

    world = World.from_env()
    try:
        if not world.main:
            return _run_worker(model, images, cfg, world, resume)
        return _run_main(model, images, out, cfg, world, quiet=quiet, rerun=rerun, rerun_live=rerun_live,
                         reference=reference, resume=resume)
    finally:
        world.close()


#: set for the workers of ``--workers N``
LOCAL_WORKERS_ENV = "POSESPLAT_LOCAL_WORKERS"
#: the file where rank 0 of ``--workers N`` leaves its exit status (the launcher's, once stopped by a signal)
RANK0_STATUS_ENV = "POSESPLAT_RANK0_STATUS"


def launch_workers(n: int, argv: Sequence[str]) -> int:
    """``refine-cameras ... --workers N``: the same command in N processes on this machine through
    torchrun's launcher (``torch.distributed.launcher``; each process sees WORLD_SIZE and joins
    the group), rank 0 writing. A worker that fails or dies stops the others; returns the exit
    status (the first failed worker's, 2 for one that died of a signal)."""
    import logging
    import uuid

    from torch.distributed.elastic.multiprocessing.api import SignalException
    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError
    from torch.distributed.launcher.api import LaunchConfig, elastic_launch

    for name in list(logging.root.manager.loggerDict):  # the agent's notices and reports: one line below
        if name.startswith("torch.distributed.elastic"):
            logging.getLogger(name).setLevel(logging.CRITICAL)
    config = LaunchConfig(min_nodes=1, max_nodes=1, nproc_per_node=int(n), run_id=f"posesplat-{uuid.uuid4().hex[:8]}",
                          rdzv_backend="c10d", rdzv_endpoint="localhost:0", max_restarts=0, monitor_interval=0.2,
                          start_method="spawn")
    os.environ[LOCAL_WORKERS_ENV] = "1"  # the workers' inputs are this machine's: rank 0 alone says what is wrong
    status = Path(tempfile.gettempdir()) / f"posesplat-{config.run_id}.status"
    os.environ[RANK0_STATUS_ENV] = str(status)
    try:
        elastic_launch(config, sys.executable)("-m", "posesplat.cli", *argv)
    except ChildFailedError as e:
        rank, failure = e.get_first_failure()
        code = int(failure.exitcode)
        if code > 0:  # it said why itself (one line), or was stopped by a signal (128 + n)
            return code
        print(f"refine-cameras: error: worker {rank} of {n} died (signal {-code}); the others were stopped",
              file=sys.stderr)
        return 2
    except SignalException as e:
        # the launcher passed the signal on and waited for the workers; rank 0 said what it did,
        # unless it had ended already or was killed first
        said = status.read_text().strip() if status.is_file() else ""
        if said == "0":
            print("refine-cameras: interrupted after the workers had finished; the outputs were written",
                  file=sys.stderr)
        elif not said:
            print(f"refine-cameras: interrupted; the workers were stopped before they ended (signal "
                  f"{int(e.sigval)}); no output was written", file=sys.stderr)
        return 128 + int(e.sigval)
    finally:  # the workers are gone and said what happened: a late Ctrl-C does not change the status
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)
        status.unlink(missing_ok=True)
    return 0


def _load_scene(model: Path, images: Path, cfg):
    """(scene, cfg with the downscale it chose)."""
    from .scene import Scene

    scene = Scene.load(model, images, downscale=cfg.data.downscale, cache_bytes=cfg.data.cache_mb << 20,
                       min_long_side=cfg.data.min_long_side)
    scene.check_refinable()
    if cfg.data.downscale == 0:  # auto: the run's config (config.yaml, the report) says what it chose
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, downscale=scene.downscale))
    return scene, cfg


def _run_worker(model: Path, images: Path, cfg, world, resume: bool) -> None:
    """A rank other than 0: the same refinement, nothing written (rank 0 checkpoints and writes)."""
    from .refiner import Refiner

    refiner = None

    def on_signal(signum, _frame):  # as rank 0's: the stop is agreed on at the next step
        received_signals.append(signum)
        if refiner is None:
            raise KeyboardInterrupt
        refiner.request_stop()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        scene, cfg = _load_scene(model, images, cfg)
        refiner = Refiner(scene, cfg, world=world)
        state = world.broadcast(None) if resume else None
        if state is not None:
            refiner.load_state_dict(state)
        refiner.run(checkpoint=lambda r: r.state_dict())  # its share of rank 0's checkpoints
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return None


def _run_main(model: Path, images: Path, out: Path, cfg, world, *, quiet: bool, rerun: bool,
              rerun_live: Optional[Sequence[str]], reference: Optional[Path], resume: bool) -> dict:
    from .config import dump_yaml, to_dict
    from .gaussians import save_ply
    from .io import load_model, write_refined_model
    from .refiner import Interrupted, Refiner

    t_start = time.perf_counter()
    check_out(out, [("model folder", Path(model)), ("images folder", Path(images))])
    scene, cfg = _load_scene(model, images, cfg)
    log.debug(f"loaded {len(scene)} images of {len(scene.cameras)} camera(s) from {model} ({scene.model_format}); "
              f"fitting at 1/{scene.downscale:g} of full resolution")
    refiner = None
    armed, deferred = [False], []

    def on_signal(signum, _frame):  # before the loop runs there is nothing to save: stop now, cleaning up
        received_signals.append(signum)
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
                              on_phase=phase, world=world)
            ckpt, cfg_dict = checkpoint_path(out), to_dict(cfg)
            if resume:
                refiner.load_state_dict(world.broadcast(load_checkpoint(ckpt, cfg_dict)))
                if bar is not None:
                    bar.update(refiner.step)
            result = refiner.run(checkpoint=lambda r: save_checkpoint(ckpt, r, cfg_dict))
            if bar is not None:
                bar.close()
            if logger is not None:
                logger.finish(refiner, result)
        finally:
            if logger is not None:
                logger.close()
        if logger is not None:
            result.report.time_s["logging"] = logger.time_s
        _log_stages(result.report)

        def stop_point():  # a SIGINT/SIGTERM while the outputs are written stops before the next one
            if refiner.stop_requested:
                save_checkpoint(ckpt, refiner, cfg_dict)  # the end of the steps: --resume writes them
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
        report.input = {"model": str(model), "images": str(images), "format": scene.model_format,
                        "num_images": len(scene), "num_cameras": len(scene.cameras)}
        if reference is not None:
            from .metrics import pose_errors

            ref, _ = load_model(reference)
            inp, _ = load_model(model)
            outm, _ = load_model(stage / "sparse" / "0")
            report.against_reference = {"reference": str(reference), "before": _summary(pose_errors(inp, ref)),
                                        "after": _summary(pose_errors(outm, ref))}
        report.time_s["total"] = time.perf_counter() - t_start
        import resource

        report.environment = describe(cfg.optim.threads or os.cpu_count())
        report.workers = world.size
        # ru_maxrss: kilobytes on Linux, bytes on macOS
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        report.peak_memory_mb = rss / (1 << 20 if sys.platform == "darwin" else 1 << 10)
        try:
            write_json(stage / "report.json", report.to_dict())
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
    from .io import MODEL_FILE_NAMES

    model = 0
    if scene.model_path is not None:
        for name in MODEL_FILE_NAMES:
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
    from .io.colmap_check import precheck

    rec = scene.reconstruction
    try:
        raw = precheck(folder, scene.model_format)
        ok = (len(raw.cameras), len(raw.images), len(raw.point_ids)) == (
            rec.num_cameras(), rec.num_images(), rec.num_points3D())
    except InputError:
        ok = False
    if not ok:
        free = _free_bytes(folder)
        if free is not None and free < needed:
            raise DiskFullError(out, "the refined model", needed, free)
        raise InputError(out, "the refined model did not read back as written (a disk or file system error?)")


def _log_stages(report: Report) -> None:
    """What each stage did, at DEBUG (``refine-cameras -v``)."""
    ka = (report.get("initial_ba") or {}).get("keypoints")
    if ka:
        log.debug(f"keypoint stage: {ka.get('moved', 0)} of {ka.get('observations', 0)} keypoints aligned, "
                  + ("adopted" if ka.get("adopted") else "not adopted (the adjustment fits the input's better)"))
    times = ", ".join(f"{k} {v:.1f} s" for k, v in report.get("time_s", {}).items() if isinstance(v, (int, float)) and v > 0)
    log.debug(f"stages: {times}")


def _summary(errors: dict) -> dict:
    keys = ("rotation_deg", "translation_rel", "focal_pct", "pp_px")
    return {k: errors[k] for k in keys}


def demo_scene() -> Path:
    """The demo scene's folder (sparse/0, images, reference/0), built once into the temp folder."""
    import hashlib

    from . import demo

    # keyed by the generator's source, so a changed demo is never served stale
    tag = hashlib.sha256(Path(demo.__file__).read_bytes()).hexdigest()[:12]
    scene_dir = Path(tempfile.gettempdir()) / f"posesplat-demo-scene-{tag}"
    if not (scene_dir / "sparse" / "0").is_dir():
        log.info(f"building the demo scene in {scene_dir} ...")
        demo.make_demo(scene_dir)
    return scene_dir


received_signals: list[int] = []  # the stop signals run_refine's handler saw, in order


def is_user_error(e: BaseException) -> bool:
    from .refiner import NumericalError

    return isinstance(e, (InputError, NumericalError))


def write_model(rec, out: Path, fmt: str, inputs: Sequence[tuple[str, Path]] = ()) -> None:
    """Write a reconstruction atomically into an empty or new folder (not inside ``inputs``)."""
    check_out(out, inputs)
    stage, made = _staging(out)
    try:
        (rec.write_binary if fmt == "bin" else rec.write_text)(str(stage))
        _publish(stage, out)
    except BaseException:
        _discard(stage, made)
        raise


# --- the public entry point ------------------------------------------------------------------
@dataclasses.dataclass
class Result:
    """What :func:`refine` gives back.

    ``model``: the refined ``pycolmap.Reconstruction`` (the input's ids, names, camera models and
    points); ``splats``: the fitted :class:`posesplat.gaussians.Splats`, in the model's frame;
    ``report``: report.json's content, a :class:`posesplat.report.Report` (errors, losses, times;
    docs/usage.md); ``out``: the folder the outputs were written to, or None.
    """

    model: object
    splats: object
    report: Report
    out: Optional[Path] = None
    schema_version: int = SCHEMA_VERSION

    @property
    def background(self):
        """[3] float32 tensor: the background colour the splats were fitted with (render with it)."""
        import torch

        return torch.tensor(self.report["background"], dtype=torch.float32)

    @property
    def intrinsics(self) -> dict[int, tuple[float, float, float, float]]:
        """Camera id -> refined (fx, fy, cx, cy), full-resolution pixels."""
        from .io import pinhole_intrinsics

        return {int(cid): tuple(float(v) for v in pinhole_intrinsics(cam)) for cid, cam in self.model.cameras.items()}

    def to_json(self) -> str:
        """The result without its model and splats (those are files): schema version, output folder
        and report."""
        return json.dumps({"schema_version": self.schema_version, "out": None if self.out is None else str(self.out),
                           "report": self.report.to_dict()}, indent=1, default=float)


def refine(model: str | os.PathLike, images: str | os.PathLike, config=None, *, out: str | os.PathLike | None = None,
           quiet: bool = True, rerun: bool = False, reference: str | os.PathLike | None = None,
           **sections) -> Result:
    """Refine a COLMAP model's poses and intrinsics against its photos, as ``refine-cameras`` does.

    Args:
        model: the COLMAP model folder (``sparse/0``; .bin or .txt).
        images: the folder of the photos it names.
        config: None (the defaults), a YAML path, a ``posesplat.config.Config`` or a dict of sections.
        out: write the outputs there (a new or empty folder, as the CLI's ``--out``); None: into a
            temporary folder that is removed once the result is read back.
        quiet: no progress bar. rerun: write ``refine.rrd`` too. reference: a model to score against.
        **sections: config sections given over ``config``, e.g. ``optim={"steps": 500}``,
            ``cameras={"focal": False}``; a wrong key is refused with a "did you mean".

    Returns:
        :class:`Result`. Raises :class:`posesplat.errors.InputError` (and its ``ConfigError``) for bad
        input, worded as the CLI's one line.

    >>> import posesplat
    >>> posesplat.refine("no/such/model", "no/such/images")  # doctest: +IGNORE_EXCEPTION_DETAIL
    Traceback (most recent call last):
    posesplat.errors.InputError: no/such/model: ...
    """
    import pycolmap

    from .config import Config, config_from_dict, load_config
    from .gaussians import load_ply

    if config is None or isinstance(config, (str, os.PathLike)):
        cfg = load_config(config)
    elif isinstance(config, Config):
        cfg = config.validate()
    else:
        cfg = config_from_dict(config, "refine(config=...)")
    if sections:
        cfg = config_from_dict(sections, "refine() keyword arguments", base=cfg)
    with contextlib.ExitStack() as stack:
        if out is None:
            folder = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="posesplat-"))) / "run"
        else:
            folder = Path(os.path.normpath(out))
        report = run_refine(Path(model), Path(images), folder, cfg, quiet=quiet, rerun=rerun,
                            reference=None if reference is None else Path(reference))
        rec = pycolmap.Reconstruction(str(folder / "sparse" / "0"))
        splats = load_ply(folder / "splats.ply")
    return Result(model=rec, splats=splats, report=report, out=None if out is None else folder)
