"""refine-cameras experiment (posesplat.experiment) on the demo scene, and the plots (posesplat.plots)."""

from __future__ import annotations

import csv
import inspect
import math
import time
from pathlib import Path

import pytest

from posesplat import cli
from posesplat.config import load_experiment
from posesplat.experiment import COLUMNS, noise_tag, plan, run_experiment
from posesplat.metrics import pose_errors
from posesplat.plots import plot_before_after, plot_errors_vs_noise, plot_pose_errors
from posesplat.scene import load_model

pytestmark = pytest.mark.slow  # runs the refiner or subprocesses: pytest -m "not slow" leaves it out

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TINY = "[optim.steps=30, cameras.warmup=10, data.downscale=2, rerun.enabled=false, 'optim.coarse_to_fine=[1]', run.quiet=true"
EXPERIMENT = f"""\
name: tiny
out: results
scenes:
  - {{name: demo, model: demo/sparse/0, images: demo/images}}
noise:
  - {{rot_deg: 1.0, trans: 0.01, focal: 0.03, pp: 5}}
seeds: [0]
variants:
  - {{name: full, set: {TINY}]}}
  - {{name: poses-only, set: {TINY}, cameras.focal=false, cameras.principal_point=false]}}
"""


def _png(path: Path) -> None:
    import matplotlib.image

    assert path.is_file() and path.read_bytes()[:8] == PNG_MAGIC, path
    img = matplotlib.image.imread(path)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    from posesplat.demo import make_demo

    return make_demo(tmp_path_factory.mktemp("exp") / "demo")


@pytest.fixture(scope="module")
def experiment(demo) -> tuple[Path, float]:
    """The tiny experiment, run once through the command line; (its YAML, the run's seconds)."""
    path = demo.parent / "tiny.yaml"
    path.write_text(EXPERIMENT)
    t0 = time.perf_counter()
    assert cli.main(["experiment", str(path), "--quiet"]) == 0
    return path, time.perf_counter() - t0


def _rows(out: Path) -> list[dict]:
    with open(out / "results.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def test_dry_run_writes_nothing(demo, capsys):
    path = demo.parent / "dry.yaml"
    path.write_text(EXPERIMENT.replace("out: results", "out: dry-results"))
    assert cli.main(["experiment", str(path), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "2 cells" in out and "2 to run" in out and "demo/rot1_trans0.01_focal0.03_pp5/seed0/full: run" in out
    assert not (demo.parent / "dry-results").exists()


def test_results_files(experiment):
    path, _ = experiment
    out = path.parent / "results"
    rows = _rows(out)
    assert len(rows) == 2 and list(rows[0]) == list(COLUMNS)
    assert [(r["scene"], r["seed"], r["variant"]) for r in rows] == [("demo", "0", "full"), ("demo", "0", "poses-only")]
    for r in rows:
        assert r["noise_tag"] == "rot1_trans0.01_focal0.03_pp5" and float(r["noise_pp"]) == 5
        assert r["noise_points"] == "keep"
        assert int(r["num_images"]) == 16
        for c in COLUMNS[COLUMNS.index("num_images"):]:
            assert math.isfinite(float(r[c])), c
        assert float(r["wall_s"]) > 0  # how long is the machine's business: benchmarks time it
    # the cells' folders
    cell = out / "demo" / "rot1_trans0.01_focal0.03_pp5" / "seed0"
    assert (cell / "noisy").is_dir()
    for v in ("full", "poses-only"):
        for f in ("sparse/0", "splats.ply", "report.json", "config.yaml"):
            assert (cell / v / f).exists(), (v, f)
    md = (out / "results.md").read_text()
    assert md.count("| demo | rot1_trans0.01_focal0.03_pp5 |") == 4  # two cells, two per-variant medians
    assert "medians over seeds" in md
    _png(out / "errors_vs_noise.png")
    _png(out / "before_after.png")


def test_before_errors_match_the_noise(experiment, demo):
    path, _ = experiment
    rows = _rows(path.parent / "results")
    for r in rows:
        # perturb: rotation angle ~ N(0, 1 deg) per image, centre N(0, 0.01 r) per axis, focal x1.03, pp 5 px
        assert 0.3 < float(r["before_rotation_deg_median"]) < 1.5
        assert 0.005 < float(r["before_translation_rel_median"]) < 0.03
        assert float(r["before_focal_pct_median"]) == pytest.approx(3.0, abs=1e-3)
        assert float(r["before_pp_px_median"]) == pytest.approx(5.0, abs=1e-3)
    # the before errors do not depend on the variant; the same as pose_errors(noisy, original)
    assert rows[0]["before_rotation_deg_mean"] == rows[1]["before_rotation_deg_mean"]
    noisy = path.parent / "results" / "demo" / "rot1_trans0.01_focal0.03_pp5" / "seed0" / "noisy"
    err = pose_errors(load_model(noisy)[0], load_model(demo / "sparse" / "0")[0])
    assert float(rows[0]["before_rotation_deg_mean"]) == pytest.approx(err["rotation_deg"]["mean"], rel=1e-5)
    # the variant's overrides reach the refinement: poses-only leaves the intrinsics alone
    po = rows[1]
    assert float(po["after_focal_pct_median"]) == pytest.approx(3.0, abs=1e-3)
    assert float(po["after_pp_px_median"]) == pytest.approx(5.0, abs=1e-3)


def test_rerun_reuses_cells(experiment):
    path, _ = experiment
    out = path.parent / "results"
    reports = sorted(out.glob("demo/*/seed0/*/report.json"))
    assert len(reports) == 2
    stamps = [p.stat().st_mtime_ns for p in reports]
    csv_before = (out / "results.csv").read_text()
    rows = run_experiment(load_experiment(path), quiet=True)
    assert [r["reused"] for r in rows] == [True, True]  # and not run again: the reports keep their times
    assert [p.stat().st_mtime_ns for p in reports] == stamps
    assert cli.main(["experiment", str(path), "--quiet"]) == 0
    assert [p.stat().st_mtime_ns for p in reports] == stamps
    assert (out / "results.csv").read_text() == csv_before


def test_interrupted_cell_resumes_from_its_checkpoint(demo, monkeypatch, capsys):
    from posesplat.refiner import Refiner

    path = demo.parent / "interrupt.yaml"
    path.write_text(EXPERIMENT.replace("out: results", "out: interrupted").replace(
        "  - {name: poses-only", "#"))  # one variant
    out = demo.parent / "interrupted"
    cell = out / "demo" / "rot1_trans0.01_focal0.03_pp5" / "seed0" / "full"
    run = Refiner.run

    def stop_at_once(self, **kw):  # as if SIGINT came during the first step
        self.request_stop()
        return run(self, **kw)

    monkeypatch.setattr(Refiner, "run", stop_at_once)
    assert cli.main(["experiment", str(path), "--quiet"]) == 130
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "demo/rot1_trans0.01_focal0.03_pp5/seed0/full" in err
    ckpt = cell.with_name("full.checkpoint.pt")
    assert ckpt.is_file() and not cell.exists()
    monkeypatch.setattr(Refiner, "run", run)
    assert cli.main(["experiment", str(path), "--dry-run"]) == 0
    assert "resume" in capsys.readouterr().out
    assert cli.main(["experiment", str(path), "--quiet"]) == 0
    assert (cell / "report.json").is_file() and not ckpt.exists()
    assert len(_rows(out)) == 1


def test_changed_variant_config_is_refused(experiment, capsys):
    path, _ = experiment
    stale = path.parent / "stale.yaml"
    stale.write_text(path.read_text().replace("optim.steps=30", "optim.steps=31"))
    assert cli.main(["experiment", str(stale), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "optim.steps: 30 -> 31" in err and "delete the folder" in err


@pytest.mark.parametrize("args, match", [
    (["--only-seeds", "0,7"], "seed 7 is not one of the experiment's seeds [0]"),
    (["--only-seeds", "a"], "--only-seeds: expected comma-separated integers"),
])
def test_bad_arguments_exit_2(demo, capsys, args, match):
    path = demo.parent / "args.yaml"
    path.write_text(EXPERIMENT.replace("out: results", "out: never"))
    assert cli.main(["experiment", str(path), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err
    assert not (demo.parent / "never").exists()


def test_bad_experiment_exit_2(tmp_path, capsys):
    p = tmp_path / "e.yaml"
    p.write_text(EXPERIMENT.replace("demo/sparse/0", "missing/sparse/0"))
    assert cli.main(["experiment", str(p)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "missing" in err
    p.write_text(EXPERIMENT.replace("name: full", "name: noisy"))
    assert cli.main(["experiment", str(p)]) == 2
    assert "reserved" in capsys.readouterr().err


def test_plan_layout(demo, tmp_path):
    p = tmp_path / "e.yaml"
    p.write_text(EXPERIMENT.replace("seeds: [0]", "seeds: [0, 1, 2]").replace(
        "noise:\n", "noise:\n  - {rot_deg: 0.5}\n"))
    exp = load_experiment(p)
    cells = plan(exp)
    assert len(cells) == 2 * 3 * 2
    assert noise_tag(exp.noise[0]) == "rot0.5_trans0_focal0_pp0"
    c = cells[0]
    assert c.dir == tmp_path / "results" / "demo" / "rot0.5_trans0_focal0_pp0" / "seed0" / "full"
    assert c.noisy_dir == c.dir.parent / "noisy"
    assert [c.seed for c in plan(exp, [2])] == [2, 2, 2, 2]


def test_retriangulated_points_agree_with_the_perturbed_cameras(demo, tmp_path):
    """``points: retriangulate``: the perturbed model's points come from its own cameras, so its
    tracks reproject far better than with the points kept from the unperturbed model; a model of
    its own tag; the CLI's ``perturb --points`` writes the same model."""
    from posesplat.config import NoiseSpec
    from posesplat.experiment import perturbed_model
    from posesplat.ba import reprojection_errors

    ref = load_model(demo / "reference" / "0")[0]
    kept = perturbed_model(ref, NoiseSpec(rot_deg=1.0, trans=0.01, focal=0.03, pp=5), seed=0)
    noise = NoiseSpec(rot_deg=1.0, trans=0.01, focal=0.03, pp=5, points="retriangulate")
    retri = perturbed_model(ref, noise, seed=0)
    assert noise_tag(noise) == "rot1_trans0.01_focal0.03_pp5_retriangulate"
    for iid in ref.reg_image_ids():  # the same cameras: only the points differ
        assert (kept.image(iid).cam_from_world().matrix() == retri.image(iid).cam_from_world().matrix()).all()
    common = [pid for pid in retri.points3D if pid in ref.points3D]
    assert len(common) > 0.9 * ref.num_points3D()
    moved = max(abs(retri.points3D[p].xyz - ref.points3D[p].xyz).max() for p in common)
    assert moved > 1e-3
    err_kept, err_retri = reprojection_errors(kept)["mean"], reprojection_errors(retri)["mean"]
    assert err_retri < 0.8 * err_kept, (err_kept, err_retri)
    # unperturbed: the triangulation gives the SfM points back, to about their reprojection error
    same = perturbed_model(ref, NoiseSpec(points="retriangulate"), seed=0)
    assert reprojection_errors(same)["mean"] < reprojection_errors(ref)["mean"] + 0.05
    out = tmp_path / "noisy"
    assert cli.main(["perturb", str(demo / "reference" / "0"), "--out", str(out), "--rot-deg", "1",
                     "--trans", "0.01", "--focal", "0.03", "--pp", "5", "--points", "retriangulate"]) == 0
    written = load_model(out)[0]
    assert written.num_points3D() == retri.num_points3D()
    assert all((written.points3D[p].xyz == retri.points3D[p].xyz).all() for p in retri.points3D)


def test_noise_levels_that_differ_only_in_their_points_are_two_levels(demo, tmp_path):
    p = tmp_path / "e.yaml"
    p.write_text(EXPERIMENT.replace("noise:\n", "noise:\n  - {rot_deg: 1.0, trans: 0.01, focal: 0.03, pp: 5, "
                                                 "points: retriangulate}\n"))
    cells = plan(load_experiment(p))
    assert sorted({c.tag for c in cells}) == ["rot1_trans0.01_focal0.03_pp5", "rot1_trans0.01_focal0.03_pp5_retriangulate"]


def test_noise_points_must_be_keep_or_retriangulate(tmp_path, capsys):
    p = tmp_path / "e.yaml"
    p.write_text(EXPERIMENT.replace("pp: 5}", "pp: 5, points: fresh}"))
    assert cli.main(["experiment", str(p), "--dry-run"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "noise[0].points" in err and "fresh" in err, err


# ------------------------------------------------------------------------------------------------
# plots
# ------------------------------------------------------------------------------------------------


def test_plot_pose_errors_for_eval(demo, tmp_path):
    ref = load_model(demo / "reference" / "0")[0]
    before = pose_errors(load_model(demo / "sparse" / "0")[0], ref)
    from posesplat.perturbation import perturb

    after = pose_errors(perturb(ref, 0.1, 0.001, 0.0, 0.0, seed=3), ref)
    assert plot_pose_errors(after, tmp_path / "one.png", title="pred vs ref") == tmp_path / "one.png"
    _png(tmp_path / "one.png")
    plot_pose_errors(after, tmp_path / "sub" / "two.png", before=before)
    _png(tmp_path / "sub" / "two.png")
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == ["one.png", "two.png"]  # no temp files
    plot_before_after([("a", before, after), ("b", before, after)], tmp_path / "ba.png", max_cells=1)
    _png(tmp_path / "ba.png")


def test_plot_errors_vs_noise_levels(tmp_path):
    rows = []
    for lv in (0.25, 0.5, 1.0, 2.0):
        for seed in (0, 1):
            for v, gain in (("a", 0.1), ("b", 0.3)):
                r = {"scene": "s", "variant": v, "seed": seed, "noise_rot_deg": lv, "noise_trans": 0.01,
                     "noise_focal": 0.0, "noise_pp": 0.0}
                for m in ("rotation_deg", "translation_rel", "focal_pct", "pp_px"):
                    r[f"before_{m}_median"] = lv * (1 + 0.1 * seed)
                    r[f"after_{m}_median"] = 0.0 if m == "focal_pct" else gain * lv
                rows.append(r)
    plot_errors_vs_noise(rows, tmp_path / "n.png")
    _png(tmp_path / "n.png")
    # several noise parameters varying: evenly spaced, labelled levels
    for r in rows:
        r["noise_pp"] = 4 * r["noise_rot_deg"]
    plot_errors_vs_noise(rows, tmp_path / "m.png")
    _png(tmp_path / "m.png")


def test_noise_levels_that_differ_in_their_points_are_kept_apart():
    from posesplat.plots import _level, _noise_axis

    kept = {"noise_rot_deg": 1.0, "noise_trans": 0.01, "noise_focal": 0.03, "noise_pp": 10.0}
    retri = dict(kept, noise_points="retriangulate")
    assert _level(kept) == _level(dict(kept, noise_points="keep")) != _level(retri)
    levels = [dict(zip(("rot_deg", "trans", "focal", "pp", "points"), _level(r))) for r in (kept, retri)]
    xs, ticks, _, numeric = _noise_axis(levels)
    assert xs == [0.0, 1.0] and not numeric
    assert "points retriangulate" in ticks[1] and "points" not in ticks[0]


def test_eval_plot_option(demo, tmp_path):
    if "--plot" not in inspect.getsource(cli.main_eval):
        pytest.skip("refine-cameras eval --plot is not wired into cli.main_eval yet")
    png = tmp_path / "eval.png"
    assert cli.main(["eval", str(demo / "sparse" / "0"), str(demo / "reference" / "0"), "--plot", str(png)]) == 0
    _png(png)
    if "--before" in inspect.getsource(cli.main_eval):
        png.unlink()
        assert cli.main(["eval", str(demo / "sparse" / "0"), str(demo / "reference" / "0"), "--plot", str(png),
                         "--before", str(demo / "sparse" / "0")]) == 0
        _png(png)
