"""The Rerun recording of a real (short) demo refinement, read back with Rerun's own reader.

Rerun 0.41 has no ``rr.dataframe`` any more; its query API (``ChunkStore.reader``) needs the
optional ``datafusion`` package. The reading here uses the part that needs nothing else:
``rr.chunk.RrdReader(path).stream()`` gives the recording's chunks, each one a pyarrow
RecordBatch (entity path, timelines, component columns).
"""

from __future__ import annotations

import json
import socket
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from posesplat import cli, viz

STEPS, WARMUP, EVERY = 100, 30, 50  # rerun.every is the default (50)
LOGGED = [0, 50, 99]  # every 50 steps and the last step; the final state goes at step STEPS


def read_rrd(path) -> dict:
    """entity path -> [(step or None for static, {component column: value})] in logging order."""
    rows: dict = defaultdict(list)
    for chunk in rr.chunk.RrdReader(path).stream():
        rb = chunk.to_record_batch()
        names = rb.schema.names
        comps = [n for n in names if ":" in n and not n.startswith("rerun.")]
        steps = rb.column("step").to_pylist() if "step" in names else [None] * rb.num_rows
        cols = {n: rb.column(n).to_pylist() for n in comps}
        for i in range(rb.num_rows):
            rows[chunk.entity_path].append((steps[i], {n: cols[n][i] for n in comps if cols[n][i] is not None}))
    for v in rows.values():
        v.sort(key=lambda r: -1 if r[0] is None else r[0])
    return dict(rows)


def _steps(rows) -> list:
    return sorted({s for s, _ in rows})


def _last(rows, column):
    return [r for _, r in rows if column in r][-1][column]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("viz") / "out"
    rc = cli.main(["--demo", "--out", str(out), "--quiet", "--set", f"optim.steps={STEPS}",
                   "--set", f"cameras.warmup={WARMUP}", "--set", f"rerun.every={EVERY}"])
    assert rc == 0
    report = json.loads((out / "report.json").read_text())
    return out, report, read_rrd(out / "refine.rrd")


def _names(report) -> list:
    return [rr.escape_entity_path_part(im["name"]) for im in report["images"]]


def test_world_points_and_cameras(run):
    out, report, rec = run
    (step, world), = rec["/world"]
    assert step is None and world["ViewCoordinates:xyz"] == [[d.value for d in rr.ViewCoordinates.RDF.coordinates]]
    from posesplat.scene import image_pose, load_model, points3d

    scene_dir = Path(report["input"]["model"]).parents[1]
    inp, _ = load_model(report["input"]["model"])
    (step, pts), = rec["/world/points"]
    assert step is None and len(pts["Points3D:positions"]) == len(points3d(inp)[0]) > 0
    assert len(pts["Points3D:colors"]) == len(pts["Points3D:positions"])
    names = _names(report)
    assert len(names) == report["input"]["num_images"] == 16
    by_name = {inp.image(i).name: i for i in inp.reg_image_ids()}
    for im, name in zip(report["images"], names):
        for kind in ("initial", "reference"):
            rows = rec[f"/world/cameras/{kind}/{name}"]
            assert [s for s, _ in rows] == [None]  # static
        init = rec[f"/world/cameras/initial/{name}"][0][1]
        T = image_pose(inp, by_name[im["name"]])
        # the logged transform is world_from_camera, the inverse of COLMAP's T_cw
        np.testing.assert_allclose(init["Transform3D:translation"][0], -T[:3, :3].T @ T[:3, 3], atol=1e-5)
        np.testing.assert_allclose(np.reshape(init["Transform3D:mat3x3"][0], (3, 3), order="F"), T[:3, :3].T, atol=1e-6)
        refined = rec[f"/world/cameras/refined/{name}"]
        assert _steps(refined) == LOGGED + [STEPS]
        assert all("Transform3D:translation" in r and "Pinhole:image_from_camera" in r for _, r in refined)
    # the final refined cameras are the written model's (gauge removed)
    outm, _ = load_model(out / "sparse" / "0")
    out_by_name = {outm.image(i).name: i for i in outm.reg_image_ids()}
    for im, name in zip(report["images"], names):
        T = image_pose(outm, out_by_name[im["name"]])
        last = _last(rec[f"/world/cameras/refined/{name}"], "Transform3D:translation")
        np.testing.assert_allclose(last[0], -T[:3, :3].T @ T[:3, 3], atol=1e-5)
    # the splats at the end
    (step, splats), = rec["/world/splats"]
    assert step == STEPS and len(splats["Points3D:positions"]) == report["gaussians"]
    assert (scene_dir / "reference" / "0").is_dir()


def test_step_timeline(run):
    _, report, rec = run
    assert _steps(rec["/scalars/loss"]) == list(range(STEPS))
    name = _names(report)[0]
    for kind in ("render", "error"):
        assert _steps(rec[f"/images/{name}/{kind}"]) == LOGGED
    assert [s for s, _ in rec[f"/images/{name}/photo"]] == [None]
    logged_images = sorted({e.split("/")[2] for e in rec if e.startswith("/images/")})
    assert len(logged_images) == 3  # rerun.images
    assert _steps(rec["/scalars/lr/splats/means"]) == LOGGED
    assert _steps(rec["/scalars/lr/cameras/pose"]) == LOGGED
    for e in ("/summary/rotation_deg", "/summary/center_shift", "/summary/table"):
        assert _steps(rec[e]) == [STEPS]


def test_values_match_the_report(run):
    _, report, rec = run
    cam = report["cameras"][0]
    cid = cam["camera_id"]
    for key in ("fx", "fy", "cx", "cy"):
        rows = rec[f"/scalars/intrinsics/{cid}/{key}"]
        assert _steps(rows) == LOGGED + [STEPS]
        assert rows[0][1]["Scalars:scalars"] == [cam["start"][key]]  # cameras held during the warm-up
        assert rows[-1][1]["Scalars:scalars"] == [cam["after"][key]]
    assert cam["after"]["fx"] != cam["before"]["fx"]  # the cameras did move
    name = _names(report)[0]
    K = np.reshape(_last(rec[f"/world/cameras/refined/{name}"], "Pinhole:image_from_camera")[0], (3, 3), order="F")
    a = cam["after"]
    np.testing.assert_allclose([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], [a["fx"], a["fy"], a["cx"], a["cy"]], rtol=1e-6)
    rot = [im["rotation_deg"] for im in report["images"]]
    shift = [im["translation"] for im in report["images"]]
    (_, bars), = rec["/summary/rotation_deg"]
    np.testing.assert_allclose(bars["BarChart:values"][0]["buffer"], rot)
    (_, bars), = rec["/summary/center_shift"]
    np.testing.assert_allclose(bars["BarChart:values"][0]["buffer"], shift)
    for im, name in zip(report["images"], _names(report)):
        rows = rec[f"/scalars/corrections/rotation_deg/{name}"]
        assert _steps(rows) == LOGGED + [STEPS]
        assert rows[0][1]["Scalars:scalars"][0] == pytest.approx(0.0, abs=1e-9)  # still before the warm-up ends
        assert rows[-1][1]["Scalars:scalars"] == [im["rotation_deg"]]
        assert rec[f"/scalars/corrections/center_shift/{name}"][-1][1]["Scalars:scalars"] == [im["translation"]]
    psnr = [r["Scalars:scalars"][0] for _, r in rec["/scalars/psnr"]]
    assert all(np.isfinite(psnr)) and max(psnr) > 15


def test_images_are_downsampled_and_heat_mapped(tmp_path):
    """image_max_px caps the long side of photo, render and error image."""
    out = tmp_path / "out"
    assert cli.main(["--demo", "--out", str(out), "--quiet", "--set", "optim.steps=3", "--set", "cameras.warmup=1",
                     "--set", "rerun.image_max_px=100", "--set", "rerun.images=1", "--set", "rerun.every=2"]) == 0
    rec = read_rrd(out / "refine.rrd")
    ims = sorted(e for e in rec if e.startswith("/images/"))
    assert len(ims) == 3
    for e in ims:
        fmt = rec[e][-1][1]["Image:format"][0]
        assert max(fmt["width"], fmt["height"]) <= 100 and fmt["width"] == 100
        buf = np.asarray(rec[e][-1][1]["Image:buffer"], dtype=np.uint8)
        assert buf.size == fmt["width"] * fmt["height"] * 3
    assert [e.rsplit("/", 1)[1] for e in ims] == ["error", "photo", "render"]
    assert _steps(rec[ims[2]]) == [0, 2] and _steps(rec[ims[0]]) == [0, 2]


def test_logging_time_is_reported(run):
    """The logger's own time is in the report (its share of a run is a benchmark's figure:
    benchmarks/refine_speed.py's "rerun" phase; a ratio asserted here measured the machine)."""
    _, report, _ = run
    t = report["time_s"]
    assert 0 < t["logging"] < t["total"], t


def test_report_names_what_the_bits_depend_on(run):
    """Outputs are the same bits for any thread count, not across CPUs: torch picks its kernels by the
    vector unit, so the report says which one ran."""
    import torch

    env = run[1]["environment"]
    assert env["cpu_capability"] == torch.backends.cpu.get_cpu_capability() and env["torch"] == torch.__version__
    assert env["threads"] >= 1 and isinstance(env["cpu"], str)
    # the kernels' vector unit, from the compiler's macros, is one the CPU has (else they would not run)
    assert env["kernels_simd"] in ("avx512f", "avx2", "avx", "sse2", "neon", "none")
    if env["kernels_simd"] != "none" and sys.platform.startswith("linux") and env["machine"] == "x86_64":
        with open("/proc/cpuinfo") as f:
            flags = next(line for line in f if line.startswith("flags")).split()
        assert env["kernels_simd"] in flags, (env["kernels_simd"], "not among the CPU's flags")


@pytest.fixture(scope="module")
def scene(run):
    from posesplat.scene import Scene

    inp = run[1]["input"]
    return Scene.load(inp["model"], inp["images"])


def test_recordings_do_not_mix(tmp_path, scene):
    """Two loggers in one process write separate files and leave the global recording alone."""
    from posesplat.config import apply_overrides, load_config
    from posesplat.refiner import Refiner

    cfg = apply_overrides(load_config(None), cli.DEMO_OVERRIDES + ["rerun.images=0"])
    refiner = Refiner(scene, cfg)
    a = viz.RerunLogger(scene, cfg, save_path=tmp_path / "a.rrd")
    b = viz.RerunLogger(scene, cfg, save_path=tmp_path / "b.rrd")
    a.on_step(refiner, {"step": 1, "loss": 0.5, "psnr": 20.0})
    b.on_step(refiner, {"step": 7, "loss": 0.25, "psnr": 21.0})
    a.close()
    b.close()
    ra, rb = read_rrd(tmp_path / "a.rrd"), read_rrd(tmp_path / "b.rrd")
    assert ra["/scalars/loss"] == [(1, {"Scalars:scalars": [0.5]})]
    assert rb["/scalars/loss"] == [(7, {"Scalars:scalars": [0.25]})]
    assert "/world/cameras/reference/view_00.png" not in ra  # no reference given
    assert rr.get_global_data_recording() is None
    assert a.time_s > 0 and b.time_s > 0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_live_connect(tmp_path, capsys, scene):
    from posesplat.config import load_config

    cfg = load_config(None)
    server = rr.RecordingStream("posesplat-test-viewer")
    # newer rerun renamed serve_grpc to serve_relay (0.47 warns on the old name)
    serve = getattr(server, "serve_relay", None) or server.serve_grpc
    url = serve(grpc_port=_free_port())
    host_port = url.split("://", 1)[1].split("/", 1)[0]  # HOST:PORT is taken as rerun+http://HOST:PORT/proxy
    with viz.RerunLogger(scene, cfg, save_path=tmp_path / "a.rrd", live=["connect", host_port]) as lg:
        assert lg.sink_kinds == ["FileSink", "GrpcSink"]
    assert "/world/points" in read_rrd(tmp_path / "a.rrd")
    # nothing listening: a one-line warning, the file is still written, and no gRPC sink (one to a
    # dead address would stall the run 5 s at its start and end)
    dead = f"rerun+http://127.0.0.1:{_free_port()}/proxy"
    lg = viz.RerunLogger(scene, cfg, save_path=tmp_path / "b.rrd", live=["connect", dead])
    lg.close()
    assert lg.sink_kinds == ["FileSink"]
    assert dead in capsys.readouterr().err
    assert "/world/points" in read_rrd(tmp_path / "b.rrd")


def test_view_missing_recording(tmp_path, capsys):
    assert cli.main(["view", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(tmp_path / "nothing" / "refine.rrd") in err[0]


def test_view_opens_the_recording(run, monkeypatch):
    out, _, _ = run
    calls = []
    monkeypatch.setattr(viz.subprocess, "call", lambda cmd: calls.append(cmd) or 0)
    assert cli.main(["view", str(out)]) == 0
    assert calls and calls[0][-1] == str(out / "refine.rrd")
    assert cli.main(["view", str(out / "refine.rrd")]) == 0
    assert calls[1][-1] == str(out / "refine.rrd")
