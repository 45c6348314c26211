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
import os
import signal
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

from .app import (
    DEMO_OVERRIDES,
    LOCAL_WORKERS_ENV,
    RANK0_STATUS_ENV,
    check_out,
    checkpoint_path,
    demo_scene,
    is_user_error,
    launch_workers,
    received_signals,
    run_refine,
    write_json,
    write_model,
)
from .errors import InputError
from .log import configure as configure_logging

SUBCOMMANDS = ("refine", "perturb", "eval", "experiment", "view", "config")  # refine: also without its name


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
    p.add_argument("--threads", type=int, help="kernel threads (optim.threads; 0 = all cores), per worker")
    p.add_argument("--workers", type=int, default=1, metavar="N",
                   help="data-parallel processes on this machine (torchrun's launcher; each renders its "
                        "own images, rank 0 writes); for several machines run torchrun yourself")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no notes: warnings and errors only")
    p.add_argument("-v", "--verbose", action="count", default=0, help="say what each stage did (logging's DEBUG level)")
    p.add_argument("--no-rerun", action="store_true", help="do not write out/refine.rrd")
    p.add_argument("--rerun", nargs="+", metavar=("MODE", "ADDR"),
                   help="'spawn' opens the Rerun viewer live, 'connect [ADDR]' streams to a running one "
                        "(out/refine.rrd is written as well unless --no-rerun)")
    p.add_argument("--resume", action="store_true",
                   help="continue from OUT.checkpoint.pt (written every run.checkpoint_every steps and "
                        "on SIGINT/SIGTERM); the result equals an uninterrupted run's")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    return p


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


def main_refine(argv: Sequence[str]) -> int:
    code = 2
    try:
        _sigterm_as_interrupt()
        code = _main_refine(argv)
    except KeyboardInterrupt:  # a stop before _main_refine's own handling began
        if os.environ.get("RANK", "0") == "0":
            print("refine-cameras: interrupted; no output was written", file=sys.stderr)
        code = _signal_status()
    finally:
        status = os.environ.get(RANK0_STATUS_ENV)
        if status and os.environ.get("RANK") == "0":  # for the launcher, should a signal stop it
            with contextlib.suppress(OSError):
                Path(status).write_text(f"{code}\n")
    return code


def _sigterm_as_interrupt() -> None:
    """Until the run installs its own handler (a checkpoint, then a stop), SIGTERM is SIGINT's
    one line; a worker the launcher stops (once another failed) ends quietly, rank 0 saying what
    went wrong. (pycolmap, whose glog handler would print a native crash report, was loaded by
    ``import posesplat`` with SIGTERM's handler kept.)"""
    quiet_worker = os.environ.get(LOCAL_WORKERS_ENV) == "1"
    signal.signal(signal.SIGTERM, signal.SIG_DFL if quiet_worker else _interrupt)


def _main_refine(argv: Sequence[str]) -> int:
    from .config import apply_overrides, load_config
    from .refiner import Interrupted

    p = _refine_parser()
    a = p.parse_args(argv)
    debug = a.debug
    written = None  # the output folder, once the run has written it
    configure_logging(quiet=a.quiet, verbose=a.verbose)
    if a.workers < 1:
        p.error(f"--workers must be >= 1, got {a.workers}")
    if a.workers > 1 and "WORLD_SIZE" not in os.environ:
        return launch_workers(a.workers, ["refine", *argv])
    try:
        overrides = list(a.overrides)
        reference, base = None, None
        if a.demo:
            out = Path(os.path.normpath(a.out or "out/demo"))
            check_out(out)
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
            if os.environ.get("RANK", "0") == "0":  # rank 0 wrote the checkpoint and says so
                print(f"refine-cameras: {e}; checkpoint {checkpoint_path(out)} written, no output; "
                      "run the same command with --resume to continue", file=sys.stderr)
            return _signal_status()
        if not report:  # a data-parallel worker: rank 0 writes and reports
            return 0
        written = out  # a stop from here on comes after the outputs were written
        if not a.quiet:
            _print_comparison(report)
            print(f"wrote {out}/ (sparse/0, splats.ply, report.json, config.yaml) in "
                  f"{report['time_s']['total']:.0f} s")
        return 0
    except (KeyboardInterrupt, SystemError) as e:
        # a stop raised by the signal handler inside some C functions (np.fromfile) comes out as
        # SystemError("... returned a result with an exception set") with the KeyboardInterrupt as cause
        if isinstance(e, SystemError) and not isinstance(e.__cause__, KeyboardInterrupt):
            raise
        if os.environ.get("RANK", "0") == "0":
            said = f"after writing {written}/" if written is not None else "no output was written"
            print(f"refine-cameras: interrupted; {said}", file=sys.stderr)
        return _signal_status()
    except Exception as e:  # worded errors exit 2; anything else is a bug: show it
        if debug or not is_user_error(e):
            raise
        if _says_errors(e):
            print(f"refine-cameras: error: {e}", file=sys.stderr)
        elif os.environ.get(LOCAL_WORKERS_ENV) == "1":
            # rank 0 fails on the same input and says why; exiting first would make the launcher
            # stop rank 0 before it does. It stops this one (SIGTERM, quietly) once rank 0 exits
            time.sleep(LOCAL_WORKER_ERROR_WAIT_S)
        return 2


LOCAL_WORKER_ERROR_WAIT_S = 30.0  # the most a silent worker waits for rank 0 to end the job


def _says_errors(e: BaseException) -> bool:
    """Whether this process prints a run's error: under ``--workers`` (one machine, the same inputs
    for all) only rank 0 does, but any worker says it lost the others; under torchrun every rank
    does (another machine's inputs may fail where rank 0's do not)."""
    from .distributed import WorkerLost

    return (os.environ.get(LOCAL_WORKERS_ENV) != "1" or os.environ.get("RANK", "0") == "0"
            or isinstance(e, WorkerLost))


def _interrupt(signum, frame) -> None:
    """A stop signal before the run handles its own: as Ctrl-C (nothing written, one line)."""
    received_signals.append(signum)
    raise KeyboardInterrupt


def _signal_status() -> int:
    """The shell's status for a run stopped by a signal: 128 + its number (SIGINT 130, SIGTERM 143)."""
    return 128 + (received_signals[-1] if received_signals else signal.SIGINT)


def main_perturb(argv: Sequence[str]) -> int:
    from .config import NoiseSpec
    from .experiment import perturbed_model
    from .io import load_model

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


def main_eval(argv: Sequence[str]) -> int:
    from .io import load_model
    from .metrics import errors_markdown, pose_errors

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
        write_json(Path(a.json), err)
    if a.md:
        Path(a.md).write_text(md + "\n")
    if a.plot:
        from .plots import plot_pose_errors

        plot_pose_errors(err, Path(a.plot), before=before, title=f"{a.pred} vs {a.ref}")
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    try:
        rc = _dispatch(list(sys.argv[1:] if argv is None else argv))
        sys.stdout.flush()  # a reader that left early shows here, not in the interpreter's exit
        return rc
    except BrokenPipeError:  # `refine-cameras eval ... | head`: the reader left early
        # point stdout at /dev/null so the interpreter's last flush does not fail a second time
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


def _key_help() -> dict[str, str]:
    """Dotted key -> its comment in configs/default.yaml (where this source tree has that file)."""
    import re

    from .config import DEFAULT_CONFIG_PATH

    helps: dict[str, str] = {}
    try:
        lines = Path(DEFAULT_CONFIG_PATH).read_text(encoding="utf-8").splitlines()
    except OSError:
        return helps
    section, last = None, None
    for line in lines:
        if m := re.match(r"^([a-z_]+):\s*(#.*)?$", line):
            section, last = m.group(1), None
        elif section and (m := re.match(r"^  ([a-z_0-9]+):[^#]*#\s?(.*)$", line)):
            last = f"{section}.{m.group(1)}"
            helps[last] = m.group(2).strip()
        elif last and (m := re.match(r"^\s{6,}#\s?(.*)$", line)):
            helps[last] += " " + m.group(1).strip()
        else:  # a blank line, a key without a comment, a comment of its own: no continuation
            last = None
    return helps


def main_config(argv: Sequence[str]) -> int:
    import difflib
    import json

    from .config import Config, key_ranges, to_dict

    p = argparse.ArgumentParser(prog="refine-cameras config",
                                description="Every config key with its default, range and meaning "
                                            "(configs/default.yaml is the same, as a file to copy).")
    p.add_argument("key", nargs="?", help="one dotted key (e.g. optim.steps); default: all of them")
    p.add_argument("--list", action="store_true", help="list every key (the default)")
    a = p.parse_args(argv)
    flat = {f"{section}.{k}": v for section, keys in to_dict(Config()).items() for k, v in keys.items()}
    if a.key and a.key not in flat:
        close = difflib.get_close_matches(a.key, list(flat), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        print(f"refine-cameras config: unknown config key {a.key!r}{hint}", file=sys.stderr)
        return 2
    ranges, helps = key_ranges(), _key_help()
    for key in [a.key] if a.key else flat:
        text = helps.get(key, "")
        rng = "" if text.startswith(ranges.get(key, "\0")) else ranges.get(key, "")  # the comment gives it first
        extra = "  ".join(x for x in (rng, text) if x)
        print(f"{key} = {json.dumps(flat[key])}" + (f"  # {extra}" if extra else ""))
    return 0


def _unknown_command(word: str) -> str | None:
    """The one-line error for a first word that looks like a mistyped subcommand (not an option,
    not a path that exists, close to a subcommand's name), else None."""
    import difflib

    if word.startswith("-") or os.path.exists(word):
        return None
    close = difflib.get_close_matches(word, SUBCOMMANDS, n=1, cutoff=0.75)
    return f"refine-cameras: unknown command {word!r} (did you mean {close[0]!r}?)" if close else None


def _dispatch(argv: list[str]) -> int:
    if argv and argv[0] == "refine":
        return main_refine(argv[1:])
    if argv and argv[0] not in SUBCOMMANDS:
        msg = _unknown_command(argv[0])
        if msg:
            print(msg, file=sys.stderr)
            return 2
    if argv and argv[0] == "perturb":
        return main_perturb(argv[1:])
    if argv and argv[0] == "eval":
        return main_eval(argv[1:])
    if argv and argv[0] == "config":
        return main_config(argv[1:])
    if argv and argv[0] == "experiment":
        from .experiment import main_experiment

        return main_experiment(argv[1:])
    if argv and argv[0] == "view":
        from .viz import main_view

        return main_view(argv[1:])
    return main_refine(argv)


if __name__ == "__main__":
    sys.exit(main())
