"""refine-cameras: how the command line puts a run's configuration together."""

from __future__ import annotations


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
