"""posesplat.refine, the public entry point: the CLI's run as a function, its Result, and the
import graph pointing one way (cli -> app -> refiner)."""

from __future__ import annotations

import ast
import hashlib
import json
import tempfile
from pathlib import Path

import pytest

import posesplat
from posesplat import cli
from posesplat.config import ConfigError

pytestmark = pytest.mark.slow  # runs the refiner or subprocesses: pytest -m "not slow" leaves it out

FEW = {"data": {"downscale": 1}, "optim": {"steps": 40}, "cameras": {"warmup": 10, "lm_iterations": 0},
       "splats": {"restart_at": [], "densify_from": 10, "densify_until": 30, "densify_every": 10, "sh_degree": 0},
       "run": {"checkpoint_every": 0}}
FEW_SETS = [f"{section}.{key}={json.dumps(value)}" for section, keys in FEW.items() for key, value in keys.items()]


def _digest(folder: Path) -> dict:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted((folder / "sparse" / "0").iterdir())}


def test_refine_is_the_clis_run(demo, tmp_path):
    """The same model, photos and settings give the CLI's bytes, and the Result holds what it wrote."""
    res = posesplat.refine(demo / "sparse" / "0", demo / "images", out=tmp_path / "api", **FEW)
    rc = cli.main(["refine", str(demo / "sparse" / "0"), "--images", str(demo / "images"), "--out",
                   str(tmp_path / "cli"), "--quiet", "--no-rerun", *[x for s in FEW_SETS for x in ("--set", s)]])
    assert rc == 0
    assert _digest(tmp_path / "api") == _digest(tmp_path / "cli")
    assert res.out == tmp_path / "api"
    report = json.loads((tmp_path / "api" / "report.json").read_text())
    assert json.loads(res.to_json()) == {"schema_version": posesplat.app.SCHEMA_VERSION, "out": str(tmp_path / "api"),
                                         "report": report}
    # report.json reads back into the typed report the run returned, field for field
    assert posesplat.report.Report.from_dict(report) == res.report
    assert res.report.time_s["total"] > 0 and res.report["gaussians"] == len(res.splats)
    # the model, splats and intrinsics are what the run wrote and reported
    assert sorted(res.model.reg_image_ids()) == sorted(im["image_id"] for im in report["images"])
    written = posesplat.gaussians.load_ply(tmp_path / "api" / "splats.ply")
    assert len(res.splats) == len(written) > 0
    for cam in report["cameras"]:
        after = cam["after"]
        assert res.intrinsics[cam["camera_id"]] == pytest.approx((after["fx"], after["fy"], after["cx"], after["cy"]))
        assert res.intrinsics[cam["camera_id"]] != pytest.approx(tuple(cam["before"].values()))  # it moved


def test_refine_without_out_leaves_nothing(demo, monkeypatch):
    made = []
    real = tempfile.TemporaryDirectory

    def recording(*a, **k):
        t = real(*a, **k)
        made.append(Path(t.name))
        return t

    monkeypatch.setattr(tempfile, "TemporaryDirectory", recording)
    res = posesplat.refine(demo / "sparse" / "0", demo / "images", config={"optim": {"steps": 20}}, **FEW)
    assert res.out is None and len(res.model.images) > 0 and len(res.splats) > 0
    assert made and not any(p.exists() for p in made)


def test_refine_refuses_a_wrong_key_by_name(demo, tmp_path):
    with pytest.raises(ConfigError, match="did you mean 'optim.steps'"):
        posesplat.refine(demo / "sparse" / "0", demo / "images", out=tmp_path / "o", optim={"stepz": 3})
    assert not (tmp_path / "o").exists()


def _module_name(pkg: Path, path: Path) -> str:
    """``io.colmap`` for posesplat/io/colmap.py, ``io`` for posesplat/io/__init__.py."""
    parts = list(path.relative_to(pkg).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(pkg: Path, path: Path) -> set[str]:
    """The posesplat modules a module imports (anywhere in it, function-level imports included),
    as dotted names below the package (``io.colmap``); ``from . import x`` counts as both the
    package and its module x."""
    package = list(path.relative_to(pkg).parts[:-1])  # the package holding it ([] for posesplat itself)
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if not isinstance(node, ast.ImportFrom):
            continue
        if node.level:
            base = package[: len(package) - (node.level - 1)]
            target = base + (node.module.split(".") if node.module else [])
        elif node.module == "posesplat" or (node.module or "").startswith("posesplat."):
            target = node.module.split(".")[1:]
        else:
            continue
        if target:
            names.add(".".join(target))
        names.update(".".join(target + [a.name]) for a in node.names)
    return names


def test_imports_point_one_way():
    pkg = Path(posesplat.__file__).parent
    graph = {_module_name(pkg, p): _imports(pkg, p) for p in sorted(pkg.rglob("*.py"))}
    graph = {m: {d for d in deps if d in graph and d != m} for m, deps in graph.items()}
    assert "io.colmap" in graph["scene"] and "scene" in graph["refiner"]  # the walk sees the edges
    assert "cli" not in set().union(*(v for k, v in graph.items() if k != "cli")), "only the CLI may import the CLI"
    # io/ is below everything that reads a model: it imports nothing of the package but errors and atomic
    for m, deps in graph.items():
        if m == "io" or m.startswith("io."):
            assert all(d in ("errors", "atomic") or d.startswith("io.") for d in deps), (m, deps)
    # no cycle anywhere: a depth-first search finds no back edge
    state: dict[str, int] = {}

    def visit(m, path):
        state[m] = 1
        for n in sorted(graph.get(m, ())):
            if n not in graph:
                continue
            assert state.get(n) != 1, "import cycle: " + " -> ".join(path + [n])
            if n not in state:
                visit(n, path + [n])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])


def test_a_mistyped_command_is_named(capsys):
    assert cli.main(["evall", "x", "y"]) == 2
    assert capsys.readouterr().err.strip() == "refine-cameras: unknown command 'evall' (did you mean 'eval'?)"


def test_config_lists_every_key_with_its_default_and_meaning(capsys):
    from posesplat.config import Config, to_dict

    assert cli.main(["config", "--list"]) == 0
    lines = {ln.split(" = ", 1)[0]: ln.split(" = ", 1)[1] for ln in capsys.readouterr().out.splitlines()}
    flat = {f"{s}.{k}": v for s, keys in to_dict(Config()).items() for k, v in keys.items()}
    assert set(lines) == set(flat)
    for key, value in flat.items():
        assert lines[key].startswith(json.dumps(value)), key
        assert "#" in lines[key], f"{key} has no meaning listed"
    assert "steps" in lines["optim.steps"].split("#", 1)[1]
    assert cli.main(["config", "optim.stepz"]) == 2
    assert "did you mean 'optim.steps'" in capsys.readouterr().err


def test_tests_refuse_another_checkouts_posesplat(tmp_path):
    """Run from a copy of the tests beside no package of theirs, the suite stops at once and says
    which posesplat it found (an editable install of another clone would otherwise be tested)."""
    import shutil
    import subprocess
    import sys

    here = Path(__file__).resolve().parent
    (tmp_path / "tests").mkdir()
    shutil.copy(here / "conftest.py", tmp_path / "tests" / "conftest.py")
    (tmp_path / "tests" / "test_x.py").write_text("def test_x():\n    pass\n")
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=120)
    assert run.returncode != 0
    assert f"not from this checkout ({tmp_path})" in run.stdout + run.stderr
