"""Camera-recovery experiments: ``refine-cameras experiment configs/experiments/NAME.yaml``.

An experiment (``posesplat.config.load_experiment``) is the grid scenes x noise levels x seeds x
variants. For each (scene, noise level, seed) the scene's model is perturbed
(``posesplat.perturbation.perturb`` with that seed; with ``points: retriangulate`` its points are then
triangulated from the perturbed cameras) into::

    OUT/<scene>/<noise-tag>/seed<k>/noisy/          the perturbed model (same format as the input)

and each variant refines it (``posesplat.app.run_refine`` with the variant's config, the
unperturbed model as the reference) into::

    OUT/<scene>/<noise-tag>/seed<k>/<variant>/      sparse/0, splats.ply, report.json, config.yaml

A cell's errors are ``pose_errors(noisy, original)`` (before) and ``pose_errors(refined,
original)`` (after). ``<noise-tag>`` spells the level, e.g. ``rot1_trans0.01_focal0.03_pp10``
(``..._pp10_retriangulate`` for re-triangulated points).

Resuming: a cell whose ``report.json`` exists is reused, not rerun (a cell is published atomically,
so an interrupted run leaves none half-written); a noisy model that exists is reused too (the
perturbation is deterministic for its seed). A cell interrupted by SIGINT/SIGTERM leaves its
checkpoint ``<variant>.checkpoint.pt`` beside its folder (see ``refine-cameras --resume``); the next
run of the experiment resumes that cell from it (the checkpoint's config must match). A reused
cell whose ``config.yaml`` differs from what its variant gives now (in ``data``, ``splats``,
``cameras`` or ``optim``, threads aside) is an error: delete that folder to rerun it, or choose
another ``out``. A failing cell stops the run (exit 2); the results files are written at the end.

Results, over every finished cell of the whole grid (cells of other seeds finished by an earlier
``--only-seeds`` run included)::

    OUT/results.csv         one row per cell (COLUMNS)
    OUT/results.md          the per-cell table and, per (scene, noise level, variant), medians over seeds
    OUT/errors_vs_noise.png error against noise level per variant
    OUT/before_after.png    per-image errors before and after, per cell (the first 12)

The refine seed is the variant config's ``optim.seed``; the grid's seeds seed the perturbation.
Cells write no ``refine.rrd`` unless ``--rerun`` is given (then as the variant's
``rerun.enabled`` says).
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from .atomic import write_atomic
from .errors import InputError

__all__ = ["Cell", "COLUMNS", "noise_tag", "plan", "run_experiment", "write_results", "main_experiment"]

_METRICS = ("rotation_deg", "translation_rel", "focal_pct", "pp_px")
_FRACS = ("frac_below_0.1deg", "frac_below_1deg")

#: The columns of results.csv, in order.
COLUMNS = (
    ["scene", "noise_tag", "noise_rot_deg", "noise_trans", "noise_focal", "noise_pp", "noise_points", "seed",
     "variant", "num_images"]
    + [f"{when}_{m}_{stat}" for when in ("before", "after") for m in _METRICS for stat in ("median", "mean")]
    + [f"{when}_rotation_{f}" for when in ("before", "after") for f in _FRACS]
    + ["psnr_before", "psnr_after", "wall_s"]
)

_RESERVED = {"noisy"}  # a variant may not be named like the noisy model's folder
_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]*$")


@dataclass
class Cell:
    """One (scene, noise level, seed, variant) of the grid."""

    scene: object  # SceneSpec
    noise: object  # NoiseSpec
    seed: int
    variant: str
    tag: str  # noise_tag(noise)
    noisy_dir: Path  # OUT/<scene>/<tag>/seed<k>/noisy
    dir: Path  # OUT/<scene>/<tag>/seed<k>/<variant>

    @property
    def done(self) -> bool:
        return (self.dir / "report.json").is_file()

    @property
    def label(self) -> str:
        return f"{self.scene.name}/{self.tag}/seed{self.seed}/{self.variant}"


def noise_tag(noise) -> str:
    """A folder name for a noise level, e.g. ``rot1_trans0.01_focal0.03_pp10``."""
    tag = "_".join(f"{k}{getattr(noise, a):g}" for k, a in
                   (("rot", "rot_deg"), ("trans", "trans"), ("focal", "focal"), ("pp", "pp")))
    return tag if noise.points == "keep" else f"{tag}_{noise.points}"


def plan(exp, seeds: Optional[Sequence[int]] = None) -> list[Cell]:
    """The cells of the grid (scene, noise, seed, variant order), restricted to ``seeds`` if given.

    Raises `InputError` for a name that cannot be a folder, a variant named ``noisy``, two noise
    levels with the same tag, or a seed that is not in the experiment."""
    out = Path(exp.out)
    where = f"experiment '{exp.name}'"
    for kind, names in (("scene", [s.name for s in exp.scenes]), ("variant", [v.name for v in exp.variants])):
        for n in names:
            if not _SAFE_NAME.match(n):
                raise InputError(f"{where}: {kind} name {n!r} cannot be a folder name "
                                 "(use letters, digits, '.', '_', '+', '-')")
    for v in exp.variants:
        if v.name in _RESERVED:
            raise InputError(f"{where}: variant name {v.name!r} is reserved (the perturbed model's folder)")
    tags = [noise_tag(n) for n in exp.noise]
    for i, t in enumerate(tags):
        if t in tags[:i]:
            raise InputError(f"{where}: noise[{i}] repeats noise[{tags.index(t)}] ({t})")
    if seeds is None:
        seeds = list(exp.seeds)
    else:
        for s in seeds:
            if s not in exp.seeds:
                raise InputError(f"{where}: --only-seeds: seed {s} is not one of the experiment's seeds {exp.seeds}")
    cells = []
    for scene in exp.scenes:
        for noise, tag in zip(exp.noise, tags):
            for seed in exp.seeds:
                if seed not in seeds:
                    continue
                base = out / scene.name / tag / f"seed{seed}"
                for v in exp.variants:
                    cells.append(Cell(scene, noise, seed, v.name, tag, base / "noisy", base / v.name))
    return cells


# ------------------------------------------------------------------------------------------------
# Running
# ------------------------------------------------------------------------------------------------


def _result_sections(cfg) -> dict:
    from .config import to_dict

    d = to_dict(cfg)
    d = {k: d[k] for k in ("data", "splats", "cameras", "optim")}
    d["optim"] = {k: v for k, v in d["optim"].items() if k != "threads"}
    return d


def _check_reused_config(cell: Cell, cfg) -> None:
    from .config import ConfigError, load_config

    path = cell.dir / "config.yaml"
    try:
        old = _result_sections(load_config(path))
    except ConfigError as e:
        raise InputError(path, f"cannot reuse this cell, its config does not load ({e}); delete "
                               f"{cell.dir} to rerun it") from None
    new = _result_sections(cfg)
    if old != new:
        diff = [f"{s}.{k}: {old[s].get(k)!r} -> {new[s].get(k)!r}" for s in new for k in new[s]
                if old[s].get(k) != new[s].get(k)]
        raise InputError(cell.dir, f"was refined with another config than variant '{cell.variant}' gives now "
                                   f"({'; '.join(diff[:3])}{'; ...' if len(diff) > 3 else ''}); delete the "
                                   "folder to rerun it, or choose another experiment 'out'")


class _Models:
    """Loaded models and errors, cached across the cells of a run."""

    def __init__(self):
        self._cache: dict = {}

    def load(self, path: Path):
        """``load_model(path)``, cached."""
        from .io import load_model

        key = ("model", str(path))
        if key not in self._cache:
            self._cache[key] = load_model(path)
        return self._cache[key]

    def errors(self, pred: Path, ref: Path) -> dict:
        """``pose_errors(pred, ref)``, cached; only ``ref`` (an input model) stays loaded."""
        from .io import load_model
        from .metrics import pose_errors

        key = ("errors", str(pred), str(ref))
        if key not in self._cache:
            try:
                self._cache[key] = pose_errors(load_model(pred)[0], self.load(ref)[0])
            except ValueError as e:  # fewer than 3 images in common
                raise InputError(pred, f"cannot compare with {ref}: {e}") from None
        return self._cache[key]


def _ensure_noisy(cell: Cell, models: _Models) -> bool:
    """Write the cell's perturbed model unless it exists; returns whether it was written."""
    from .app import write_model

    if cell.noisy_dir.is_dir() and any(cell.noisy_dir.iterdir()):
        return False
    rec, fmt = models.load(Path(cell.scene.model))
    write_model(perturbed_model(rec, cell.noise, cell.seed), cell.noisy_dir, fmt)
    return True


def perturbed_model(rec, noise, seed: int):
    """:func:`posesplat.perturbation.perturb` of ``rec`` at a :class:`NoiseSpec` level, its points then
    re-triangulated from the perturbed cameras if ``noise.points`` says so."""
    from .perturbation import perturb
    from .tracks import retriangulated

    noisy = perturb(rec, noise.rot_deg, noise.trans, noise.focal, noise.pp, seed)
    return retriangulated(noisy) if noise.points == "retriangulate" else noisy


def _row(cell: Cell, before: dict, after: dict, report: dict) -> dict:
    n = cell.noise
    row = {"scene": cell.scene.name, "noise_tag": cell.tag, "noise_rot_deg": n.rot_deg, "noise_trans": n.trans,
           "noise_focal": n.focal, "noise_pp": n.pp, "noise_points": n.points, "seed": cell.seed, "variant": cell.variant,
           "num_images": after["num_images"]}
    for when, err in (("before", before), ("after", after)):
        for m in _METRICS:
            row[f"{when}_{m}_median"] = err[m]["median"]
            row[f"{when}_{m}_mean"] = err[m]["mean"]
    for when, err in (("before", before), ("after", after)):
        for f in _FRACS:
            row[f"{when}_rotation_{f}"] = err["rotation_deg"][f]
    ph = report.get("photometric", {})
    row["psnr_before"] = ph.get("before", {}).get("psnr", math.nan)
    row["psnr_after"] = ph.get("after", {}).get("psnr", math.nan)
    row["wall_s"] = report.get("time_s", {}).get("total", math.nan)
    return row


def run_experiment(exp, *, seeds: Optional[Sequence[int]] = None, quiet: bool = False, rerun: bool = False,
                   dry_run: bool = False, log: Optional[Callable[[str], None]] = None) -> list[dict]:
    """Run (or reuse) the cells of ``plan(exp, seeds)`` and return one result row per finished cell
    of the whole grid (``COLUMNS`` plus ``"reused"``, whether that cell was reused or was not run by
    this call). ``dry_run`` checks the inputs and logs the plan without writing anything (returns
    []). ``log`` receives one line per cell (default: print; nothing with ``quiet``)."""
    import json

    from .app import checkpoint_path, run_refine
    from .refiner import Interrupted, NumericalError

    if log is None:
        log = print if dry_run or not quiet else (lambda s: None)
    todo = plan(exp, seeds)
    grid = plan(exp)
    models = _Models()
    configs = {v.name: exp.variant_config(v.name) for v in exp.variants}
    for scene in exp.scenes:  # fail before the first (long) cell on a bad scene
        models.load(Path(scene.model))
        if not Path(scene.images).is_dir():
            raise InputError(scene.images, f"is not a folder (the images of scene '{scene.name}')")
    if dry_run:
        stale = 0
        for i, cell in enumerate(todo):
            status = "run (resume from its checkpoint)" if checkpoint_path(cell.dir).is_file() else "run"
            if cell.done:
                try:
                    _check_reused_config(cell, configs[cell.variant])
                    status = "reuse"
                except InputError as e:
                    status, stale = f"STALE: {e.problem}", stale + 1
            log(f"[{i + 1}/{len(todo)}] {cell.label}: {status}")
        n_run = sum(not c.done for c in todo)
        log(f"dry run: {len(todo)} cells in {exp.out}: {len(todo) - n_run - stale} to reuse, {n_run} to run"
            + (f", {stale} stale (an error when run)" if stale else "") + "; nothing written")
        return []
    # every finished cell goes into the results: refuse ones made with another config up front
    for cell in grid:
        if cell.done:
            _check_reused_config(cell, configs[cell.variant])
    ran = set()
    for i, cell in enumerate(todo):
        head = f"[{i + 1}/{len(todo)}] {cell.label}"
        cfg = configs[cell.variant]
        if cell.done:
            log(f"{head}: reused")
            continue
        _ensure_noisy(cell, models)
        log(f"{head}: refining ...")
        t0 = time.perf_counter()
        ckpt = checkpoint_path(cell.dir)
        resume = ckpt.is_file()
        if resume:
            log(f"{head}: resuming from {ckpt}")
        try:
            run_refine(cell.noisy_dir, Path(cell.scene.images), cell.dir, cfg, quiet=quiet, rerun=rerun,
                       reference=Path(cell.scene.model), resume=resume)
        except NumericalError as e:  # name the cell (an InputError names its file already)
            raise NumericalError(f"{cell.label}: {e}") from None
        except Interrupted as e:
            raise Interrupted(f"cell {cell.label} {e}; checkpoint {ckpt} written") from None
        except InputError as e:
            if resume and e.path == str(ckpt):
                raise InputError(ckpt, f"{e.problem}; delete it to start cell {cell.label} afresh") from None
            raise
        ran.add(cell.label)
        b = models.errors(cell.noisy_dir, Path(cell.scene.model))
        a = models.errors(cell.dir / "sparse" / "0", Path(cell.scene.model))
        log(f"{head}: {time.perf_counter() - t0:.0f} s, rotation {b['rotation_deg']['median']:.3g} -> "
            f"{a['rotation_deg']['median']:.3g} deg, translation {b['translation_rel']['median']:.3g} -> "
            f"{a['translation_rel']['median']:.3g}, focal {b['focal_pct']['median']:.3g} -> "
            f"{a['focal_pct']['median']:.3g} %, pp {b['pp_px']['median']:.3g} -> {a['pp_px']['median']:.3g} px "
            "(median)")
    rows = []
    for cell in grid:
        if not cell.done:
            continue
        if not cell.noisy_dir.is_dir():  # removed by hand: the perturbation is deterministic
            _ensure_noisy(cell, models)
        try:
            report = json.loads((cell.dir / "report.json").read_text())
        except (OSError, ValueError) as e:
            raise InputError(cell.dir / "report.json", f"cannot read it ({e}); delete {cell.dir} to rerun the cell") from None
        b = models.errors(cell.noisy_dir, Path(cell.scene.model))
        a = models.errors(cell.dir / "sparse" / "0", Path(cell.scene.model))
        row = _row(cell, b, a, report)
        row["reused"] = cell.label not in ran
        row["_errors"] = (b, a)  # per-image errors for the plots (not written to the CSV)
        rows.append(row)
    return rows


# ------------------------------------------------------------------------------------------------
# Results
# ------------------------------------------------------------------------------------------------


def _fmt(v) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def _csv_text(rows: Sequence[dict]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for r in rows:
        w.writerow([_fmt(r[c]) for c in COLUMNS])
    return buf.getvalue()


def _g(v, digits: int = 3) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{digits}g}"


def _ba(r: dict, m: str) -> str:
    return f"{_g(r[f'before_{m}_median'])} → {_g(r[f'after_{m}_median'])}"


def _markdown(exp, rows: Sequence[dict], n_grid: int) -> str:
    lines = [f"# Experiment `{exp.name}`", "",
             f"{len(rows)} of {n_grid} cells finished. Errors against the unperturbed model, after a Sim(3) "
             "alignment: input (noisy) → refined, per-cell medians over the images. Rotation in degrees, "
             "translation in scene sizes, focal in %, principal point in pixels.", "",
             "## Cells", "",
             "| scene | noise | seed | variant | rotation | translation | focal | pp | < 0.1° | < 1° | PSNR | time (s) |",
             "| --- | --- | ---: | --- | --- | --- | --- | --- | --- | --- | --- | ---: |"]
    for r in rows:
        lines.append(
            f"| {r['scene']} | {r['noise_tag']} | {r['seed']} | {r['variant']} | {_ba(r, 'rotation_deg')} | "
            f"{_ba(r, 'translation_rel')} | {_ba(r, 'focal_pct')} | {_ba(r, 'pp_px')} | "
            f"{100 * r['before_rotation_frac_below_0.1deg']:.0f}% → {100 * r['after_rotation_frac_below_0.1deg']:.0f}% | "
            f"{100 * r['before_rotation_frac_below_1deg']:.0f}% → {100 * r['after_rotation_frac_below_1deg']:.0f}% | "
            f"{_g(r['psnr_before'], 4)} → {_g(r['psnr_after'], 4)} | {r['wall_s']:.0f} |")
    lines += ["", "## Per variant: medians over seeds", "",
              "| scene | noise | variant | seeds | rotation | translation | focal | pp | < 1° after | PSNR after | time (s) |",
              "| --- | --- | --- | ---: | --- | --- | --- | --- | --- | --- | ---: |"]
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["scene"], r["noise_tag"], r["variant"]), []).append(r)
    for (scene, tag, variant), rs in groups.items():
        med = {k: float(np.median([r[k] for r in rs])) for k in COLUMNS[9:]}
        lines.append(
            f"| {scene} | {tag} | {variant} | {len(rs)} | {_ba(med, 'rotation_deg')} | {_ba(med, 'translation_rel')} | "
            f"{_ba(med, 'focal_pct')} | {_ba(med, 'pp_px')} | {100 * med['after_rotation_frac_below_1deg']:.0f}% | "
            f"{_g(med['psnr_after'], 4)} | {med['wall_s']:.0f} |")
    return "\n".join(lines) + "\n"


def _write_text(path: Path, text: str) -> None:
    write_atomic(path, text)


def write_results(exp, rows: Sequence[dict], out: Optional[Path] = None, *, n_grid: Optional[int] = None) -> list[Path]:
    """Write results.csv, results.md, errors_vs_noise.png and before_after.png into ``out``
    (default ``exp.out``) from ``run_experiment`` rows; returns the paths written (no PNGs and an
    empty table when there are no rows)."""
    from .plots import plot_before_after, plot_errors_vs_noise

    out = Path(exp.out if out is None else out)
    out.mkdir(parents=True, exist_ok=True)
    n_grid = len(plan(exp)) if n_grid is None else n_grid
    written = []
    _write_text(out / "results.csv", _csv_text(rows))
    written.append(out / "results.csv")
    _write_text(out / "results.md", _markdown(exp, rows, n_grid))
    written.append(out / "results.md")
    if rows:
        written.append(plot_errors_vs_noise(rows, out / "errors_vs_noise.png"))
        cells = [(f"{r['scene']} / {r['noise_tag']} / seed {r['seed']} / {r['variant']}", *r["_errors"])
                 for r in rows if "_errors" in r]
        if cells:
            written.append(plot_before_after(cells, out / "before_after.png"))
    return written


# ------------------------------------------------------------------------------------------------
# Command line
# ------------------------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="refine-cameras experiment",
        description="Run a camera-recovery experiment: perturb each scene's cameras (per noise level and "
                    "seed), refine with each variant, and tabulate and plot the errors against the "
                    "unperturbed model. Finished cells are reused.")
    p.add_argument("experiment", help="experiment YAML, e.g. configs/experiments/fox.yaml")
    p.add_argument("--dry-run", action="store_true", help="check the inputs and list the cells; write nothing")
    p.add_argument("--only-seeds", metavar="S,S,...",
                   help="run only these of the experiment's seeds (the results still cover every finished cell)")
    p.add_argument("--rerun", action="store_true",
                   help="write each cell's refine.rrd as its config's rerun.enabled says (default: none)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    return p


def _parse_seeds(text: str) -> list[int]:
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise InputError(f"--only-seeds: expected comma-separated integers like 0,1, got {text!r}") from None
    if not seeds:
        raise InputError(f"--only-seeds: expected comma-separated integers like 0,1, got {text!r}")
    return seeds


def main_experiment(argv: Sequence[str]) -> int:
    from .app import is_user_error
    from .config import load_experiment
    from .refiner import Interrupted

    a = _parser().parse_args(list(argv))
    try:
        exp = load_experiment(a.experiment)
        seeds = _parse_seeds(a.only_seeds) if a.only_seeds is not None else None
        t0 = time.perf_counter()
        rows = run_experiment(exp, seeds=seeds, quiet=a.quiet, rerun=a.rerun, dry_run=a.dry_run)
        if a.dry_run:
            return 0
        written = write_results(exp, rows)
        if not a.quiet:
            n_reused = sum(r["reused"] for r in rows)
            print(f"{len(rows)} of {len(plan(exp))} cells finished ({len(rows) - n_reused} run now) in "
                  f"{time.perf_counter() - t0:.0f} s; wrote " + ", ".join(str(p) for p in written))
        return 0
    except Interrupted as e:  # SIGINT/SIGTERM during a refinement: its checkpoint was written
        print(f"refine-cameras experiment: {e}; finished cells are kept: run the same command to "
              "continue (the cell resumes from its checkpoint)", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print("refine-cameras experiment: interrupted; finished cells are kept: run the same command to "
              "continue", file=sys.stderr)
        return 130
    except Exception as e:
        if a.debug or not is_user_error(e):
            raise
        print(f"refine-cameras experiment: error: {e}", file=sys.stderr)
        return 2
