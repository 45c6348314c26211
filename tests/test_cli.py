"""refine-cameras: what the command line does with good input (its errors: test_cli_errors.py)."""

from __future__ import annotations

import pytest
from shared_data import FOX, needs


def test_a_config_file_given_with_demo_goes_over_the_demo_settings(tmp_path, monkeypatch):
    """--demo's settings replace the defaults; a --config file and --set still win over them."""
    from posesplat import cli

    seen = {}

    def fake_run(model, images, out, cfg, **kw):
        seen["cfg"] = cfg
        return {}

    monkeypatch.setattr(cli, "run_refine", fake_run)
    cfg_file = tmp_path / "c.yaml"
    cfg_file.write_text("splats:\n  densify_from: 20\n  densify_until: 60\noptim:\n  steps: 80\n")
    assert cli.main_refine(["--demo", "--quiet", "--out", str(tmp_path / "o"), "--config", str(cfg_file),
                            "--set", "optim.steps=70"]) == 0
    cfg = seen["cfg"]
    assert (cfg.splats.densify_from, cfg.splats.densify_until, cfg.optim.steps) == (20, 60, 70)
    assert cfg.data.downscale == 1 and cfg.cameras.warmup == 150  # the demo's, where the file is silent


@pytest.mark.parametrize("stop_in", ["run", "printing"])
def test_a_stop_says_whether_the_outputs_were_written(tmp_path, monkeypatch, capsys, stop_in):
    """Ctrl-C while the run goes: nothing written; while its summary prints: the outputs are there."""
    from posesplat import cli

    def fake_run(model, images, out, cfg, **kw):
        if stop_in == "run":
            raise KeyboardInterrupt
        return {"time_s": {"total": 1.0}}

    def fake_print(report):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "run_refine", fake_run)
    monkeypatch.setattr(cli, "_print_comparison", fake_print)
    monkeypatch.setattr(cli, "received_signals", [])
    out = tmp_path / "o"
    assert cli.main_refine(["--demo", "--out", str(out)]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    want = "no output was written" if stop_in == "run" else f"after writing {out}/"
    assert err == [f"refine-cameras: interrupted; {want}"]


@pytest.mark.parametrize("chained", [True, False])
def test_a_stop_that_a_c_function_turned_into_a_system_error_is_still_one_line(tmp_path, monkeypatch, capsys, chained):
    """The signal handler's KeyboardInterrupt raised inside np.fromfile comes out as SystemError
    from it (a --workers CI run printed that traceback); a SystemError of its own is a bug, shown."""
    from posesplat import cli

    def fake_run(model, images, out, cfg, **kw):
        if chained:
            raise SystemError("<built-in function fspath> returned a result with an exception set") from KeyboardInterrupt()
        raise SystemError("a bug")

    monkeypatch.setattr(cli, "run_refine", fake_run)
    monkeypatch.setattr(cli, "received_signals", [])
    if not chained:
        with pytest.raises(SystemError):
            cli.main_refine(["--demo", "--out", str(tmp_path / "o")])
        return
    assert cli.main_refine(["--demo", "--out", str(tmp_path / "o")]) == 130
    assert capsys.readouterr().err.strip().splitlines() == ["refine-cameras: interrupted; no output was written"]


@needs(FOX / "sparse" / "0", FOX / "reference_ngp")
def test_eval_scores_against_a_reference_of_cameras_only(tmp_path, capsys):
    """instant-ngp's poses of the fox capture come without points; eval needs none."""
    import json

    from posesplat import cli

    out = tmp_path / "e.json"
    assert cli.main_eval([str(FOX / "reference_ngp"), str(FOX / "sparse" / "0"), "--json", str(out)]) == 0
    md = capsys.readouterr().out
    assert "rotation without the common turn" in md and "makes up for a principal point" in md
    assert "| principal point offset, median (px) | | (14.6, 5.27) | |" in md  # (554.6, 965.3) - (540, 960)
    err = json.loads(out.read_text())
    assert err["num_images"] == 50 and err["common_rotation"]["rotation_deg_without_common"]["median"] < 0.05


@pytest.mark.slow
def test_a_reader_that_leaves_early_gets_no_traceback(tmp_path):
    """`refine-cameras eval ... | head`: the pipe is closed before the table is written. The command
    ends quietly (exit 1) instead of printing a BrokenPipeError traceback."""
    import subprocess
    import sys

    from posesplat.demo import make_demo

    demo = make_demo(tmp_path / "demo")
    p = subprocess.Popen([sys.executable, "-m", "posesplat.cli", "eval", str(demo / "sparse" / "0"),
                          str(demo / "reference" / "0")], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()  # before the interpreter has even started: its write must fail
    err = p.stderr.read().decode()
    assert p.wait(timeout=120) == 1, err
    assert err == ""


@pytest.mark.slow
def test_the_demo_improves_every_median_it_prints(tmp_path):
    """refine-cameras --demo: rotation, translation, focal length and principal point all end
    closer to the truth than the input model's."""
    import json

    from posesplat import cli

    assert cli.main_refine(["--demo", "--quiet", "--no-rerun", "--out", str(tmp_path / "o")]) == 0
    ref = json.loads((tmp_path / "o" / "report.json").read_text())["against_reference"]
    for k in ("rotation_deg", "translation_rel", "focal_pct", "pp_px"):
        assert ref["after"][k]["median"] < ref["before"][k]["median"], k


@pytest.mark.slow
def test_an_auto_downscale_is_resolved_and_written_down(tmp_path, demo):
    """data.downscale 0 renders at the power of two that data.min_long_side asks for, and the run's
    config.yaml and checkpointed config say which (a resume resolves it alike)."""
    import yaml

    from posesplat import cli

    out = tmp_path / "o"
    assert cli.main_refine([str(demo / "sparse" / "0"), "--images", str(demo / "images"), "--out", str(out),
                            "--quiet", "--no-rerun", "--set", "optim.steps=6", "--set", "cameras.warmup=2",
                            "--set", "data.downscale=0", "--set", "data.min_long_side=100",
                            "--set", "splats.densify_from=100", "--set", "optim.threads=1"]) == 0
    assert yaml.safe_load((out / "config.yaml").read_text())["data"]["downscale"] == 2.0
