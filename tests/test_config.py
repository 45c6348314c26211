"""posesplat.config: defaults, shipped YAMLs, strict validation, overrides, dump/load, experiments."""

from __future__ import annotations

import dataclasses
import os
import re
from pathlib import Path

import pytest
import yaml

from posesplat.config import (
    DEFAULT_CONFIG_PATH,
    CamerasConfig,
    Config,
    ConfigError,
    DataConfig,
    ExperimentConfig,
    OptimConfig,
    apply_overrides,
    config_from_dict,
    dump_yaml,
    load_config,
    load_experiment,
    to_dict,
)
from posesplat.errors import InputError

REPO = Path(__file__).resolve().parent.parent
CONFIGS = REPO / "configs"
RUN_CONFIGS = sorted(CONFIGS.glob("*.yaml"))


def write(tmp_path: Path, text: str, name: str = "x.yaml") -> str:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return str(path)


def raises(match_all: list[str], fn, *args):
    """Call fn; it must raise a one-line ConfigError containing every string of match_all."""
    with pytest.raises(ConfigError) as info:
        fn(*args)
    msg = str(info.value)
    assert "\n" not in msg
    for s in match_all:
        assert s in msg, (s, msg)
    return info.value


# ------------------------------------------------------------------------------------------------
# defaults and shipped files
# ------------------------------------------------------------------------------------------------


def test_defaults():
    cfg = load_config(None)
    assert cfg == Config()
    assert cfg.data.downscale == 0.0 and cfg.data.min_long_side == 400 and cfg.data.cache_mb == 1024 and cfg.data.max_images == 0
    assert cfg.splats.sh_degree == 3 and cfg.splats.strategy == "3dgs"
    assert cfg.splats.lr_shN == 1.25e-4 and cfg.splats.max_gaussians == 150000
    assert cfg.cameras.poses and cfg.cameras.focal and cfg.cameras.principal_point
    assert not cfg.cameras.tie_fx_fy and cfg.cameras.fixed_images == [] and cfg.cameras.fixed_cameras == []
    assert cfg.cameras.warmup == 50 and cfg.cameras.lr_decay == 0.1 and cfg.cameras.condition
    assert cfg.cameras.lone_camera_warmup == 300 and cfg.cameras.lone_pp_from_tracks == 1.0
    assert cfg.splats.restart_at == [300, 600, 900, 1200, 1500, 2000]
    assert cfg.optim.steps == 3000 and cfg.optim.coarse_to_fine == [2, 1]
    assert cfg.optim.l1_weight == 0.8 and cfg.optim.ssim_weight == 0.2
    assert cfg.run.log_every == 50 and cfg.rerun.enabled and cfg.rerun.image_max_px == 256
    # mutable defaults are not shared between instances
    a, b = Config(), Config()
    a.optim.coarse_to_fine.append(7)
    assert b.optim.coarse_to_fine == [2, 1]


def test_default_yaml_is_exactly_the_defaults_and_lists_every_key():
    assert load_config(CONFIGS / "default.yaml") == Config()
    assert Path(DEFAULT_CONFIG_PATH) == CONFIGS / "default.yaml"
    raw = yaml.safe_load((CONFIGS / "default.yaml").read_text())
    assert raw == to_dict(Config())  # every key, with the default value


@pytest.mark.parametrize("path", RUN_CONFIGS, ids=lambda p: p.name)
def test_shipped_run_configs_load_and_validate(path):
    cfg = load_config(path)
    assert isinstance(cfg, Config)
    cfg.validate()


def test_shipped_configs_content():
    names = {p.name for p in RUN_CONFIGS}
    assert {"default.yaml", "fast.yaml", "poses-only.yaml", "full-intrinsics.yaml"} <= names
    fast = load_config(CONFIGS / "fast.yaml")
    assert fast.optim.steps <= 200 and fast.data.downscale >= 8
    assert fast.cameras.warmup < fast.optim.steps
    assert fast.splats.densify_until <= fast.optim.steps
    po = load_config(CONFIGS / "poses-only.yaml")
    assert po.cameras.poses and not po.cameras.focal and not po.cameras.principal_point
    assert po.optim == Config().optim  # partial file: everything else is the default
    full = load_config(CONFIGS / "full-intrinsics.yaml")
    c = full.cameras
    assert c.poses and c.focal and c.principal_point and not c.tie_fx_fy
    assert full.optim.steps > Config().optim.steps


def test_partial_file_merges_over_defaults(tmp_path):
    cfg = load_config(write(tmp_path, "optim:\n  steps: 10\ncameras:\n  focal: false\nrun:\n"))
    expected = Config()
    expected.optim.steps = 10
    expected.cameras.focal = False
    assert cfg == expected
    assert load_config(write(tmp_path, "", "empty.yaml")) == Config()


# ------------------------------------------------------------------------------------------------
# strict validation
# ------------------------------------------------------------------------------------------------


def test_unknown_top_level_key(tmp_path):
    p = write(tmp_path, "optimm:\n  steps: 3\n")
    e = raises(["unknown config key 'optimm'", p, "did you mean 'optim'"], load_config, p)
    assert e.key == "optimm" and e.source == p
    assert isinstance(e, ValueError) and isinstance(e, InputError)


def test_unknown_nested_key(tmp_path):
    p = write(tmp_path, "optim:\n  stepz: 3\n")
    raises([f"unknown config key 'optim.stepz' in {p}", "did you mean 'optim.steps'"], load_config, p)
    p = write(tmp_path, "cameras:\n  poses: true\n  rotation: false\n", "y.yaml")
    raises(["unknown config key 'cameras.rotation'", p], load_config, p)


@pytest.mark.parametrize(
    "text, key, expected, got",
    [
        ("optim:\n  steps: abc\n", "optim.steps", "int", "str"),
        ("optim:\n  steps: 2.5\n", "optim.steps", "int", "float"),
        ("optim:\n  steps: true\n", "optim.steps", "int", "bool"),
        ("data:\n  downscale: fast\n", "data.downscale", "float", "str"),
        ("data:\n  downscale: true\n", "data.downscale", "float", "bool"),
        ("cameras:\n  poses: 1\n", "cameras.poses", "bool", "int"),
        ("cameras:\n  poses: 'yes please'\n", "cameras.poses", "bool", "str"),
        ("cameras:\n  fixed_images: a.jpg\n", "cameras.fixed_images", "list[str]", "str"),
        ("cameras:\n  fixed_images: [a.jpg, 7]\n", "cameras.fixed_images[1]", "str", "int"),
        ("cameras:\n  fixed_cameras: [1, x]\n", "cameras.fixed_cameras[1]", "int", "str"),
        ("optim:\n  coarse_to_fine: 4\n", "optim.coarse_to_fine", "list[int]", "int"),
        ("optim:\n  seed:\n", "optim.seed", "int", "null"),
        ("optim: 5\n", "optim", "mapping", "int"),
    ],
)
def test_wrong_types(tmp_path, text, key, expected, got):
    p = write(tmp_path, text)
    msg = str(raises([f"'{key}'", p], load_config, p))
    assert f"expects {expected}" in msg or f"must be a {expected}" in msg, msg
    assert f"got {got}" in msg, msg


def test_numbers_are_converted_where_harmless(tmp_path):
    # an int for a float, and '5e-3' (a string to PyYAML, a float to YAML 1.2) for a float
    cfg = load_config(write(tmp_path, "data:\n  downscale: 2\nsplats:\n  lr_scales: 5e-3\n"))
    assert cfg.data.downscale == 2.0 and isinstance(cfg.data.downscale, float)
    assert cfg.splats.lr_scales == 5e-3


def test_top_level_not_a_mapping(tmp_path):
    p = write(tmp_path, "- 1\n- 2\n")
    raises(["must be a mapping", "got list", p], load_config, p)


def test_missing_file_and_bad_yaml(tmp_path):
    missing = str(tmp_path / "nope.yaml")
    raises([missing], load_config, missing)
    p = write(tmp_path, "optim:\n  steps: [1, 2\n")
    raises(["invalid YAML", p, "line"], load_config, p)


@pytest.mark.parametrize(
    "text, key",
    [
        ("optim:\n  steps: 0\n", "optim.steps"),
        ("optim:\n  batch: 0\n", "optim.batch"),
        ("optim:\n  ssim_weight: 1.5\n", "optim.ssim_weight"),
        ("optim:\n  ssim_weight: -0.1\n", "optim.ssim_weight"),
        ("optim:\n  l1_weight: -1\n", "optim.l1_weight"),
        ("optim:\n  l1_weight: 0\n  ssim_weight: 0\n", "optim.l1_weight"),
        ("optim:\n  coarse_to_fine: []\n", "optim.coarse_to_fine"),
        ("optim:\n  coarse_to_fine: [1, 2]\n", "optim.coarse_to_fine"),
        ("optim:\n  coarse_to_fine: [2, 0]\n", "optim.coarse_to_fine[1]"),
        ("optim:\n  coarse_to_fine: [4, 2, 1]\n  coarse_to_fine_switch: [100]\n", "optim.coarse_to_fine_switch"),
        ("optim:\n  coarse_to_fine: [4, 2, 1]\n  coarse_to_fine_switch: [900, 300]\n", "optim.coarse_to_fine_switch[1]"),
        ("optim:\n  coarse_to_fine: [4, 2, 1]\n  coarse_to_fine_switch: [300, 3000]\n", "optim.coarse_to_fine_switch[1]"),
        ("optim:\n  threads: -1\n", "optim.threads"),
        ("data:\n  downscale: 0.5\n", "data.downscale"),
        ("data:\n  downscale: .inf\n", "data.downscale"),
        ("data:\n  max_images: -1\n", "data.max_images"),
        ("splats:\n  sh_degree: 4\n", "splats.sh_degree"),
        ("splats:\n  init_opacity: 1.0\n", "splats.init_opacity"),
        ("splats:\n  init_scale: 0\n", "splats.init_scale"),
        ("splats:\n  strategy: adc\n", "splats.strategy"),
        ("splats:\n  lr_means: -1.0e-4\n", "splats.lr_means"),
        ("splats:\n  densify_from: 500\n  densify_until: 100\n", "splats.densify_until"),
        ("splats:\n  max_gaussians: 0\n", "splats.max_gaussians"),
        ("cameras:\n  lr_pose: -1.0e-3\n", "cameras.lr_pose"),
        ("cameras:\n  lr_decay: 0\n", "cameras.lr_decay"),
        ("cameras:\n  lr_decay: 2\n", "cameras.lr_decay"),
        ("cameras:\n  warmup: -1\n", "cameras.warmup"),
        ("cameras:\n  lone_camera_warmup: -2\n", "cameras.lone_camera_warmup"),
        ("cameras:\n  lone_pp_from_tracks: -0.5\n", "cameras.lone_pp_from_tracks"),
        ("splats:\n  restart_at: [500, 500]\n", "splats.restart_at[1]"),
        ("splats:\n  restart_at: [0]\n", "splats.restart_at[0]"),
        ("cameras:\n  fixed_cameras: [0]\n", "cameras.fixed_cameras[0]"),
        ("cameras:\n  fixed_images: [a.jpg, a.jpg]\n", "cameras.fixed_images"),
        ("rerun:\n  every: 0\n", "rerun.every"),
        ("run:\n  log_every: -5\n", "run.log_every"),
    ],
)
def test_out_of_range(tmp_path, text, key):
    p = write(tmp_path, text)
    e = raises([f"'{key}'", p], load_config, p)
    assert e.key == key


def test_validate_catches_values_set_in_code():
    cfg = Config()
    cfg.optim.steps = -3
    raises(["'optim.steps'", "> 0"], cfg.validate)
    cfg = Config(data=DataConfig(downscale=2))  # an int for a float is fine in code
    assert cfg.validate() is cfg
    cfg = Config(cameras=CamerasConfig(poses="no"))  # type: ignore[arg-type]
    raises(["'cameras.poses'", "bool", "str"], cfg.validate)
    raises(["'optim.ssim_weight'"], config_from_dict, {"optim": {"ssim_weight": 2}})


# ------------------------------------------------------------------------------------------------
# overrides
# ------------------------------------------------------------------------------------------------


def test_overrides():
    base = Config()
    cfg = apply_overrides(
        base,
        [
            "optim.steps=500",
            "cameras.fixed_images=[a.jpg,b.jpg]",
            "cameras.poses=false",
            "cameras.fixed_cameras=[1, 2]",
            "data.downscale=2",
            "splats.strategy=mcmc",
            "splats.lr_means=1e-5",
            "run={quiet: true, log_every: 5}",
        ],
    )
    assert cfg.optim.steps == 500
    assert cfg.cameras.fixed_images == ["a.jpg", "b.jpg"]
    assert cfg.cameras.poses is False and cfg.cameras.fixed_cameras == [1, 2]
    assert cfg.data.downscale == 2.0 and cfg.splats.strategy == "mcmc" and cfg.splats.lr_means == 1e-5
    assert cfg.run.quiet and cfg.run.log_every == 5 and cfg.run.checkpoint_every == 500
    assert base == Config()  # the input is not changed
    assert apply_overrides(base, []) == base
    # later items win
    assert apply_overrides(base, ["optim.steps=5", "optim.steps=7"]).optim.steps == 7


@pytest.mark.parametrize(
    "item, key",
    [
        ("optim.stepz=5", "optim.stepz"),
        ("optimm.steps=5", "optimm"),
        ("optim.steps=abc", "optim.steps"),
        ("optim.steps=0", "optim.steps"),
        ("optim.steps=", "optim.steps"),
        ("cameras.poses=maybe", "cameras.poses"),
        ("cameras.fixed_images=[a.jpg, 3]", "cameras.fixed_images[1]"),
        ("optim.ssim_weight=1.2", "optim.ssim_weight"),
        ("optim.steps.x=1", "optim.steps"),
        ("optim=5", "optim"),
    ],
)
def test_bad_overrides_name_the_item(item, key):
    e = raises([f"'{key}'", f"--set {item}"], apply_overrides, Config(), [item])
    assert e.source == f"--set {item}"


def test_malformed_overrides():
    raises(["section.key=value", "--set optim.steps"], apply_overrides, Config(), ["optim.steps"])
    raises(["--set =3"], apply_overrides, Config(), ["=3"])
    raises(["--set optim.steps=[1"], apply_overrides, Config(), ["optim.steps=[1"])


# ------------------------------------------------------------------------------------------------
# dump / load
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("path", [None, *RUN_CONFIGS], ids=lambda p: "defaults" if p is None else p.name)
def test_dump_load_round_trip(tmp_path, path):
    cfg = apply_overrides(
        load_config(path),
        ["cameras.fixed_images=[0001.jpg, '0002.jpg']", "splats.lr_shN=1e-7", "optim.coarse_to_fine=[8, 2, 1]",
         "optim.steps=500", "optim.coarse_to_fine_switch=[10, 20]"],  # steps: cameras-only.yaml has 1
    )
    out = tmp_path / "sub" / "resolved.yaml"
    dump_yaml(cfg, out)
    again = load_config(out)
    assert again == cfg
    assert to_dict(again) == to_dict(cfg)
    assert yaml.safe_load(out.read_text()) == to_dict(cfg)  # every key is written


def test_to_dict_is_plain():
    d = to_dict(Config())
    assert set(d) == {"data", "splats", "cameras", "optim", "run", "rerun"}
    assert d["optim"]["coarse_to_fine"] == [2, 1]
    assert yaml.safe_load(yaml.safe_dump(d)) == d


# ------------------------------------------------------------------------------------------------
# coarse-to-fine schedule
# ------------------------------------------------------------------------------------------------


def test_pyramid_schedule():
    o = OptimConfig(steps=300, coarse_to_fine=[4, 2, 1])
    assert o.pyramid_levels() == [(0, 4), (100, 2), (200, 1)]
    assert [o.pyramid_factor(s) for s in (0, 99, 100, 199, 200, 299)] == [4, 4, 2, 2, 1, 1]
    o = OptimConfig(steps=300, coarse_to_fine=[4, 2, 1], coarse_to_fine_switch=[50, 250])
    assert [o.pyramid_factor(s) for s in (49, 50, 249, 250)] == [4, 2, 2, 1]
    assert OptimConfig(coarse_to_fine=[1]).pyramid_levels() == [(0, 1)]
    cfg = dataclasses.replace(Config(), data=dataclasses.replace(Config().data, downscale=4.0))
    assert cfg.downscale_at(0) == 8.0 and cfg.downscale_at(cfg.optim.steps - 1) == 4.0


# ------------------------------------------------------------------------------------------------
# experiments
# ------------------------------------------------------------------------------------------------


def test_fox_experiment_loads_and_resolves_paths():
    path = CONFIGS / "experiments" / "fox.yaml"
    exp = load_experiment(path)
    assert isinstance(exp, ExperimentConfig) and exp.name == "fox"
    shared = (REPO.parent / "shared" / "data" / "fox").resolve()
    assert [s.name for s in exp.scenes] == ["fox"]
    assert Path(exp.scenes[0].model) == shared / "sparse" / "0"
    assert Path(exp.scenes[0].images) == shared / "images"
    assert os.path.isabs(exp.out) and os.path.isabs(exp.base)
    assert Path(exp.base) == CONFIGS / "default.yaml"
    assert len(exp.noise) == 1
    n = exp.noise[0]
    assert (n.rot_deg, n.trans, n.focal, n.pp) == (1.0, 0.01, 0.03, 10.0)
    assert exp.seeds == [0, 1, 2]
    assert [v.name for v in exp.variants] == ["default", "poses-only", "photometric", "held-centres", "late-cameras"]
    assert exp.variant_config("default") == load_config(CONFIGS / "default.yaml")
    po = exp.variant_config("poses-only")
    ref = load_config(CONFIGS / "poses-only.yaml")
    assert po.cameras == ref.cameras and po.splats == ref.splats
    assert exp.variant_config("photometric").cameras.final_ba == "none"
    held = exp.variant_config("held-centres")
    assert (held.splats.lr_means, held.cameras.warmup) == (0.0, 50)
    assert exp.variant_config("late-cameras").cameras.warmup == 300
    # the same file loads identically from another working directory
    cwd = os.getcwd()
    try:
        os.chdir(path.parent)
        assert load_experiment("fox.yaml") == exp
    finally:
        os.chdir(cwd)
    with pytest.raises(KeyError):
        exp.variant_config("nope")


EXP = """\
name: t
out: results
scenes:
  - {name: s, model: m/sparse/0, images: m/images}
noise:
  - {rot_deg: 0.5}
"""


def test_experiment_defaults_and_relative_paths(tmp_path):
    exp = load_experiment(write(tmp_path, EXP))
    assert exp.scenes[0].model == str(tmp_path / "m" / "sparse" / "0")
    assert exp.out == str(tmp_path / "results")
    assert exp.base == DEFAULT_CONFIG_PATH and exp.seeds == [0]
    assert [v.name for v in exp.variants] == ["default"]
    assert exp.noise[0].rot_deg == 0.5 and exp.noise[0].pp == 0.0
    write(tmp_path, "optim:\n  steps: 7\n", "base.yaml")
    exp = load_experiment(write(tmp_path, EXP + "base: base.yaml\nvariants:\n  - {name: a, set: [optim.batch=2]}\n"))
    assert exp.base == str(tmp_path / "base.yaml")
    a = exp.variant_config("a")
    assert a.optim.steps == 7 and a.optim.batch == 2


@pytest.mark.parametrize(
    "extra, match",
    [
        ("bogus: 1\n", ["unknown config key 'bogus'"]),
        ("seeds: [0, x]\n", ["'seeds[1]'", "int", "str"]),
        ("seeds: []\n", ["'seeds'"]),
        ("seeds: [1, 1]\n", ["'seeds'"]),
        ("variants:\n  - {name: a, sett: []}\n", ["unknown config key 'variants[0].sett'"]),
        ("variants:\n  - {name: a}\n  - {name: a}\n", ["'variants'", "twice"]),
        ("variants:\n  - {name: a, set: [optim.stepz=3]}\n", ["'optim.stepz'", "variants[0].set[0]"]),
        ("variants:\n  - {name: a, set: [optim.steps=-3]}\n", ["'optim.steps'", "variants[0].set[0]"]),
        ("base: missing.yaml\n", ["missing.yaml"]),
    ],
)
def test_experiment_validation(tmp_path, extra, match):
    p = write(tmp_path, EXP + extra)
    raises([*match, p], load_experiment, p)


@pytest.mark.parametrize(
    "text, match",
    [
        ("name: t\nout: o\n", ["missing config key 'scenes'"]),
        ("name: t\nscenes: []\nout: o\n", ["'scenes'"]),
        ("name: t\nout: o\nscenes:\n  - {name: s, model: m}\n", ["missing config key 'scenes[0].images'"]),
        ("name: t\nout: o\nscenes:\n  - {name: s, model: m, images: i, extra: 1}\n",
         ["unknown config key 'scenes[0].extra'"]),
        ("name: t\nout: o\nscenes:\n  - {name: s, model: m, images: i}\nnoise:\n  - {rot_deg: -1}\n",
         ["'noise[0].rot_deg'", ">= 0"]),
        ("name: t\nout: o\nscenes:\n  - {name: s, model: m, images: i}\nnoise:\n  - {rot: 1}\n",
         ["unknown config key 'noise[0].rot'"]),
        ("- 1\n", ["must be a mapping"]),
    ],
)
def test_experiment_structure_errors(tmp_path, text, match):
    p = write(tmp_path, text)
    raises([*match, p], load_experiment, p)


def test_experiment_in_code_validates():
    exp = load_experiment(CONFIGS / "experiments" / "fox.yaml")
    exp2 = dataclasses.replace(exp, seeds=[-1])
    raises(["'seeds[0]'"], exp2.validate)


# ------------------------------------------------------------------------------------------------
# issue 23: every number has a documented range; config files are bounded
# ------------------------------------------------------------------------------------------------


def test_every_range_is_in_default_yaml():
    """Each key's comment in configs/default.yaml starts with the schema's range of it."""
    import re

    from posesplat.config import DEFAULT_CONFIG_PATH, key_ranges

    section, documented = None, {}
    for line in Path(DEFAULT_CONFIG_PATH).read_text().splitlines():
        m = re.match(r"^([a-z]+):\s*$", line)
        if m:
            section = m.group(1)
        m = re.match(r"^  ([A-Za-z_0-9]+):[^#]*#\s*(.*)$", line)
        if m and section:
            documented[f"{section}.{m.group(1)}"] = m.group(2)
    ranges = key_ranges()
    assert len(ranges) > 40
    for key, rng in ranges.items():
        assert key in documented, f"{key} has no comment in default.yaml"
        comment = documented[key]
        assert comment.startswith(rng) or comment.startswith(f"each in {rng}"), (key, rng, comment)


@pytest.mark.parametrize("key", sorted(__import__("posesplat.config", fromlist=["key_ranges"]).key_ranges()))
def test_each_range_is_checked_at_both_ends(key):
    """Just past each end of a key's range is refused, naming the key; the default is inside it."""
    from posesplat.config import Config, _hints, apply_overrides
    import dataclasses

    section, name = key.split(".")
    cls = _hints(Config)[section]
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    lo, hi, lo_open, hi_open = f.metadata["range"]
    is_int = "int" in str(_hints(cls)[name])
    step = 1 if is_int else max(abs(hi or 1), 1) * 1e-6
    for bound, open_, sign in ((lo, lo_open, -1), (hi, hi_open, 1)):
        if bound is None:
            continue
        bad = bound if open_ else bound + sign * step
        value = f"[{bad}]" if "list" in str(_hints(cls)[name]) else repr(bad)
        with pytest.raises(ConfigError, match=re.escape(f"'{key}") + r".* must be"):
            apply_overrides(Config(), [f"{key}={value}"])


def test_a_downscale_between_0_and_1_is_refused_naming_auto():
    raises(["data.downscale", "0 (auto)"], apply_overrides, load_config(None), ["data.downscale=0.5"])
    assert apply_overrides(load_config(None), ["data.downscale=1"]).data.downscale == 1.0
