"""Rerun logging of a refinement, and ``refine-cameras view OUT``.

:class:`RerunLogger` writes one recording per run, through its own ``rr.RecordingStream`` (never
the global one, so several runs in one process do not mix). Its ``on_step`` is the Refiner's
``on_step`` hook; ``finish`` logs the final state; ``close`` flushes and closes the sinks;
``time_s`` is the time spent inside every logging call (construction, steps, finish, close).

What is logged, under which entity paths (``<name>`` is the image name, escaped for Rerun;
``<cid>`` a COLMAP camera id). The timeline is ``step``: training step ``s`` for the live state,
and ``optim.steps`` (one past the last training step) for the final state that ``finish`` logs.

======================================  =========================================================
``world``                               ``ViewCoordinates.RDF`` (COLMAP/OpenCV axes), static
``world/points``                        the model's sparse points with their colours, static
``world/splats``                        splat centres with their DC colours, at the final step
``world/cameras/initial/<name>``        input camera: ``Transform3D`` (world_from_camera, the
                                        inverse of COLMAP's T_cw) + ``Pinhole`` (fx, fy, cx, cy,
                                        full-resolution size), grey, static
``world/cameras/reference/<name>``      the reference model's camera (Sim(3)-aligned onto the
                                        input's camera centres), green, static; only with one
``world/cameras/refined/<name>``        refined camera, orange, every ``rerun.every`` steps, the
                                        last training step, and the final (gauge-free) state
``images/<name>/photo``                 the photo, static (it does not change)
``images/<name>/render``                the render with the refined camera, at each logged step
``images/<name>/error``                 |render - photo| (mean over RGB) as a heat map, 0..0.25
``scalars/loss``, ``scalars/psnr``      every step (training image), ``scalars/gaussians`` too;
                                        buffered, sent as columns at each logged step
``scalars/lr/splats/<group>``           learning rates at each logged step (``scalars/lr/cameras/
                                        <group>`` for pose, focal, pp)
``scalars/intrinsics/<cid>/{fx,fy,cx,cy}``  refined full-resolution intrinsics, each logged step
``scalars/corrections/rotation_deg/<name>``  per image: rotation of the correction (degrees) and
``scalars/corrections/center_shift/<name>``  the camera centre's move (scene units), from
                                        ``cams.viewmats()`` against ``cams.viewmats0``; the final
                                        values are report.json's (after the gauge removal)
``summary/rotation_deg``,               ``BarChart`` of the final per-image corrections (as in
``summary/center_shift``                report.json), in scene image order, at the final step
``summary/table``                       the same as a markdown table, at the final step
======================================  =========================================================

The renders are made with ``refiner.render_view`` under ``torch.no_grad`` at the coarsest pyramid
factor that still gives at least ``rerun.image_max_px`` on the long side (then area-downsampled to
at most that), so they stay cheap on large photos.
"""

from __future__ import annotations

import argparse
import math
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import rerun as rr
import torch
import torch.nn.functional as F

from .geometry import camera_centres
from .log import logger as log

__all__ = ["RerunLogger", "main_view", "notebook_show", "recording_path"]

INITIAL_COLOR = (150, 150, 150)
REFINED_COLOR = (255, 130, 0)
REFERENCE_COLOR = (40, 200, 90)
_DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"  # Rerun's default gRPC address
ERROR_MAX = 0.25  # the heat map saturates at this absolute error (images in [0, 1])


def _heat_lut() -> np.ndarray:
    """A 256x3 uint8 heat colour map close to matplotlib's inferno (black, purple, red, orange,
    pale yellow), interpolated here so that logging does not import matplotlib."""
    stops = np.array([0.0, 0.25, 0.5, 0.75, 1.0])
    rgb = np.array([(0, 0, 4), (87, 16, 110), (188, 55, 84), (249, 142, 9), (252, 255, 164)], dtype=np.float64)
    x = np.linspace(0.0, 1.0, 256)
    return np.stack([np.interp(x, stops, rgb[:, c]) for c in range(3)], -1).round().astype(np.uint8)


def _warn(msg: str) -> None:
    log.warning(f"refine-cameras: warning: {msg}")


def _reachable(url: str, timeout: float = 1.0) -> bool:
    """Whether something listens at a gRPC URL's host and port (rerun+http://HOST:PORT/proxy)."""
    from urllib.parse import urlparse

    try:
        u = urlparse(url)
        host, port = u.hostname or "127.0.0.1", u.port or 9876
        socket.create_connection((host, port), timeout=timeout).close()
        return True
    except (OSError, ValueError):
        return False


def _to_u8(img: torch.Tensor) -> np.ndarray:
    return (img.detach().clamp(0, 1) * 255 + 0.5).to(torch.uint8).numpy()


class RerunLogger:
    """Logs one refinement to Rerun (see the module docstring for what goes where).

    ``save_path``: write the recording there (the recording's own file sink). ``live``: None,
    ``["spawn"]`` (start a viewer and stream to it) or ``["connect", ADDR]`` (stream to a running
    viewer at the gRPC URL ADDR, Rerun's default ``rerun+http://127.0.0.1:9876/proxy`` without
    one); both may be given at once. ``reference``: a ``pycolmap.Reconstruction`` whose cameras
    are shown beside the input's. With no sink at all the data stays in memory.
    """

    def __init__(self, scene, cfg, *, save_path=None, live: Optional[Sequence[str]] = None,
                 reference=None, application_id: str = "posesplat", recording_id: Optional[str] = None):
        t0 = time.perf_counter()
        self.time_s = 0.0
        self.rr = rr
        self.scene, self.cfg = scene, cfg
        self.every = int(cfg.rerun.every)
        self.steps = int(cfg.optim.steps)
        self.max_px = int(cfg.rerun.image_max_px)
        self.save_path = Path(save_path) if save_path is not None else None
        self.closed = False
        self.logged_steps: list[int] = []
        self._names = [rr.escape_entity_path_part(im.name) for im in scene.images]
        self._cam_ids = sorted(scene.cameras)
        self._photos_logged: set[int] = set()
        self._pending: dict[str, tuple[list, list]] = {}
        n = len(scene)
        k = min(int(cfg.rerun.images), n)
        self.image_indices = sorted({int(round(x)) for x in np.linspace(0, n - 1, k)}) if k > 0 else []
        self._lut = _heat_lut() if self.image_indices else None

        self.rec = rr.RecordingStream(application_id, recording_id=recording_id)
        sinks = []
        if self.save_path is not None:
            self.save_path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.save_path)))
        if live:
            url = self._live_url(live)
            if _reachable(url):
                sinks.append(rr.GrpcSink(url))
            else:  # the run goes on; a sink with no viewer would only stall it (5 s at start and end)
                _warn(f"no Rerun viewer answers at {url}; not streaming live"
                      + (f" (the recording is still written to {self.save_path})" if self.save_path else ""))
        self._has_sinks = bool(sinks)
        self.sink_kinds = [type(s).__name__ for s in sinks]  # which outputs it writes to (FileSink, GrpcSink)
        if sinks:
            self.rec.set_sinks(*sinks)
        else:
            self.memory = self.rec.memory_recording()

        V0 = scene.viewmats()
        c0 = camera_centres(V0).numpy()
        spread = np.linalg.norm(c0 - c0.mean(0), axis=1) if len(c0) else np.zeros(1)
        self.scene_size = float(np.median(spread)) or 1.0
        self.plane = 0.15 * self.scene_size  # frustum depth drawn in the 3D view
        self._log_static(V0, reference)
        self.time_s += time.perf_counter() - t0

    # --- helpers -------------------------------------------------------------------------------
    def _live_url(self, live: Sequence[str]) -> str:
        mode = live[0]
        if mode == "spawn":
            port = int(_DEFAULT_URL.rsplit(":", 1)[1].split("/")[0])
            try:
                rr.spawn(port=port, connect=False, recording=self.rec)  # waits for the viewer to listen
            except Exception as e:  # no display, no viewer binary
                _warn(f"cannot start the Rerun viewer ({e})")
            return _DEFAULT_URL
        if mode == "connect":
            addr = live[1] if len(live) > 1 and live[1] else _DEFAULT_URL
            return addr if "://" in addr else f"rerun+http://{addr}/proxy"  # HOST:PORT is fine too
        raise ValueError(f"live must be None, ['spawn'] or ['connect', ADDR], got {list(live)!r}")

    @contextmanager
    def _timed(self):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.time_s += time.perf_counter() - t0

    def _camera(self, path: str, T_cw: np.ndarray, K, size, color, static: bool = False) -> None:
        """A camera: Transform3D world_from_camera (= T_cw^-1) and its Pinhole."""
        rr = self.rr
        R, t = T_cw[:3, :3], T_cw[:3, 3]
        fx, fy, cx, cy = (float(v) for v in K)
        self.rec.log(path, rr.Transform3D(translation=-R.T @ t, mat3x3=R.T),
                     rr.Pinhole(image_from_camera=[[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]],
                                resolution=[float(size[0]), float(size[1])], camera_xyz=rr.ViewCoordinates.RDF,
                                image_plane_distance=self.plane, color=color),
                     static=static)

    def _size_of(self, index: int) -> tuple[int, int]:
        cam = self.scene.camera_of(index)
        return cam.width, cam.height

    def _log_static(self, V0: torch.Tensor, reference) -> None:
        rr, scene = self.rr, self.scene
        from .scene import points3d

        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)
        xyz, rgb = points3d(scene)
        if len(xyz):
            self.rec.log("world/points", rr.Points3D(xyz.numpy(), colors=_to_u8(rgb)), static=True)
        Vn = V0.numpy()
        for im in scene.images:
            cam = scene.cameras[im.camera_id]
            self._camera(f"world/cameras/initial/{self._names[im.index]}", Vn[im.index], cam.full_intrinsics,
                         (cam.width, cam.height), INITIAL_COLOR, static=True)
        if reference is not None:
            self._log_reference(reference, Vn)

    def _log_reference(self, ref, V0: np.ndarray) -> None:
        """The reference cameras, moved by a Sim(3) fitted to the camera centres of the images both
        models share (by name), so that they sit in the input's frame and scale."""
        from .io import image_pose, pinhole_intrinsics
        from .metrics import align_sim3

        by_name = {ref.image(i).name: i for i in ref.reg_image_ids()}
        shared = [im for im in self.scene.images if im.name in by_name]
        if not shared:
            return
        Tr = {im.index: image_pose(ref, by_name[im.name]) for im in shared}
        if len(shared) >= 3:
            cr = np.array([-T[:3, :3].T @ T[:3, 3] for T in Tr.values()])
            ci = camera_centres(torch.as_tensor(V0[[im.index for im in shared]])).numpy()
            sim = align_sim3(cr, ci)  # x_input = s R x_ref + t
            s, Rs, ts = float(sim.scale), sim.rotation, sim.translation
        else:
            s, Rs, ts = 1.0, np.eye(3), np.zeros(3)
        for im in shared:
            T = Tr[im.index]
            Rn = T[:3, :3] @ Rs.T
            Tn = np.eye(4)
            Tn[:3, :3], Tn[:3, 3] = Rn, s * T[:3, 3] - Rn @ ts
            cam = ref.image(by_name[im.name]).camera
            self._camera(f"world/cameras/reference/{self._names[im.index]}", Tn, pinhole_intrinsics(cam),
                         (cam.width, cam.height), REFERENCE_COLOR, static=True)

    # --- the hooks -----------------------------------------------------------------------------
    def on_step(self, refiner, info: dict) -> None:
        """The Refiner's ``on_step``: scalars every step (buffered, sent in columns at each logged
        step), cameras, learning rates, corrections and images every ``rerun.every`` steps."""
        with self._timed():
            step = int(info["step"])
            self._buffer("scalars/loss", step, info["loss"])
            if "psnr" in info:
                self._buffer("scalars/psnr", step, info["psnr"])
            if "gaussians" in info:
                self._buffer("scalars/gaussians", step, info["gaussians"])
            if step % self.every == 0 or step == self.steps - 1:
                self.rec.set_time("step", sequence=step)
                self.logged_steps.append(step)
                self._send_buffered()
                self._log_state(refiner)
                self._log_images(refiner)

    def _buffer(self, path: str, step: int, value) -> None:
        v = float(value)
        if math.isfinite(v):
            steps, values = self._pending.setdefault(path, ([], []))
            steps.append(step)
            values.append(v)

    def _send_buffered(self) -> None:
        """Send the per-step scalars gathered since the last call, one column batch per entity
        (a per-step ``log`` call costs more than a training step's share allows on small scenes)."""
        for path, (steps, values) in self._pending.items():
            if steps:
                self.rec.send_columns(path, indexes=[rr.TimeColumn("step", sequence=np.asarray(steps, np.int64))],
                                      columns=rr.Scalars.columns(scalars=np.asarray(values, np.float64)))
        self._pending = {}

    @torch.no_grad()
    def _log_state(self, refiner) -> None:
        cams = refiner.cams
        V = cams.viewmats().detach()
        K = cams.camera_intrinsics().detach()
        self._log_cameras(V.numpy(), {cid: K[k].tolist() for k, cid in enumerate(self._cam_ids)})
        self._log_lrs(refiner)
        D = V @ torch.linalg.inv(cams.viewmats0)
        from .cameras import rotation_angle_deg

        rot = rotation_angle_deg(D[:, :3, :3])
        shift = torch.linalg.norm(camera_centres(V) - camera_centres(cams.viewmats0), dim=1).numpy()
        self._log_corrections(rot, shift)

    def _log_cameras(self, V: np.ndarray, intrinsics: dict) -> None:
        rr, rec = self.rr, self.rec
        for im in self.scene.images:
            self._camera(f"world/cameras/refined/{self._names[im.index]}", V[im.index], intrinsics[im.camera_id],
                         self._size_of(im.index), REFINED_COLOR)
        for cid in self._cam_ids:
            for key, v in zip(("fx", "fy", "cx", "cy"), intrinsics[cid]):
                rec.log(f"scalars/intrinsics/{cid}/{key}", rr.Scalars(float(v)))

    def _log_lrs(self, refiner) -> None:
        rr, rec = self.rr, self.rec
        for kind, opt in (("splats", getattr(refiner, "opt", None)), ("cameras", getattr(refiner, "cam_opt", None))):
            if opt is None:
                continue
            for i, g in enumerate(opt.param_groups):
                name = rr.escape_entity_path_part(str(g.get("name", i)))
                rec.log(f"scalars/lr/{kind}/{name}", rr.Scalars(float(g["lr"])))

    def _log_corrections(self, rot, shift) -> None:
        rr, rec = self.rr, self.rec
        for k, name in enumerate(self._names):
            rec.log(f"scalars/corrections/rotation_deg/{name}", rr.Scalars(float(rot[k])))
            rec.log(f"scalars/corrections/center_shift/{name}", rr.Scalars(float(shift[k])))

    def _factor(self, index: int) -> int:
        """The coarsest power-of-two pyramid factor whose image is still >= image_max_px long."""
        w, h = self.scene.render_size(index)
        long = max(w, h)
        if long <= self.max_px:
            return 1
        return 2 ** int(math.floor(math.log2(long / self.max_px)))

    def _fit(self, img: torch.Tensor) -> torch.Tensor:
        h, w = img.shape[:2]
        if max(h, w) <= self.max_px:
            return img
        s = self.max_px / max(h, w)
        size = (min(self.max_px, max(1, round(h * s))), min(self.max_px, max(1, round(w * s))))
        return F.interpolate(img.permute(2, 0, 1)[None], size=size, mode="area")[0].permute(1, 2, 0)

    @torch.no_grad()
    def _log_images(self, refiner) -> None:
        rr, rec = self.rr, self.rec
        for i in self.image_indices:
            _, target, img = refiner.render_view(i, self._factor(i))
            target, img = self._fit(target), self._fit(img.detach().clamp(0, 1))
            base = f"images/{self._names[i]}"
            if i not in self._photos_logged:
                rec.log(f"{base}/photo", rr.Image(_to_u8(target)), static=True)
                self._photos_logged.add(i)
            rec.log(f"{base}/render", rr.Image(_to_u8(img)))
            err = (img - target).abs().mean(-1)
            idx = (err.clamp(0, ERROR_MAX) * (255 / ERROR_MAX) + 0.5).to(torch.long).numpy()
            rec.log(f"{base}/error", rr.Image(self._lut[idx]))

    def finish(self, refiner, result) -> None:
        """The final state at step ``optim.steps``: refined cameras and splats in the input's frame
        and scale (after the gauge removal), intrinsics, corrections and their bar charts."""
        with self._timed():
            rr, rec = self.rr, self.rec
            self._send_buffered()
            rec.set_time("step", sequence=self.steps)
            V = np.stack([np.asarray(result.viewmats[im.image_id], dtype=np.float64) for im in self.scene.images])
            self._log_cameras(V, {cid: list(result.intrinsics[cid]) for cid in self._cam_ids})
            images = result.report.get("images", [])
            if len(images) == len(self.scene):
                rot = [float(r["rotation_deg"]) for r in images]
                shift = [float(r["translation"]) for r in images]
            else:  # no report: compute them from the refined poses
                from .cameras import rotation_angle_deg

                V0 = self.scene.viewmats()
                Vt = torch.as_tensor(V)
                rot = list(rotation_angle_deg((Vt @ torch.linalg.inv(V0))[:, :3, :3]))
                shift = torch.linalg.norm(camera_centres(Vt) - camera_centres(V0), dim=1).tolist()
            self._log_corrections(rot, shift)
            rec.log("summary/rotation_deg", rr.BarChart(np.asarray(rot, dtype=np.float64), color=REFINED_COLOR))
            rec.log("summary/center_shift", rr.BarChart(np.asarray(shift, dtype=np.float64), color=REFINED_COLOR))
            rows = ["| # | image | rotation (deg) | centre shift (scene units) |", "| --- | --- | --- | --- |"]
            rows += [f"| {k} | {im.name} | {rot[k]:.4f} | {shift[k]:.5f} |" for k, im in enumerate(self.scene.images)]
            rec.log("summary/table", rr.TextDocument("\n".join(rows), media_type=rr.MediaType.MARKDOWN))
            splats = result.splats if getattr(result, "splats", None) is not None else refiner.splats
            with torch.no_grad():
                from .gaussians import sh0_to_rgb

                means = splats.means.detach().float().numpy()
                rgb = sh0_to_rgb(splats.sh0.detach()[:, 0, :].float())
            rec.log("world/splats", rr.Points3D(means, colors=_to_u8(rgb)))

    def close(self) -> None:
        """Flush everything and close the sinks (the .rrd is complete afterwards). Idempotent."""
        if self.closed:
            return
        with self._timed():
            self._send_buffered()
            try:
                self.rec.flush(timeout_sec=10.0)
            except Exception as e:  # a live viewer that went away; the file sink is flushed regardless
                _warn(f"Rerun flush: {e}")
            if self._has_sinks:  # drops the sinks: the file sink writes its footer
                self.rec.disconnect()
            self.closed = True

    def __enter__(self) -> "RerunLogger":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# refine-cameras view OUT
# --------------------------------------------------------------------------------------------


def recording_path(out: str | Path) -> Path:
    """OUT/refine.rrd for a run folder; an .rrd path as given."""
    p = Path(out)
    return p if p.suffix == ".rrd" and not p.is_dir() else p / "refine.rrd"


def notebook_show(path, *, width: Optional[int] = None, height: Optional[int] = None) -> bool:
    """Show a saved recording (a run folder or an .rrd) inline in a Jupyter notebook.

    Needs the ``rerun-notebook`` package (``pip install rerun-notebook``). Where it is missing,
    or the widget cannot be made, prints one line saying so and returns False instead of raising,
    so a headless run of a notebook goes on. Does not block: without a frontend the data is only
    queued.
    """
    path = recording_path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no recording there")
    try:
        import rerun_notebook  # noqa: F401
    except ImportError:
        print(f"(no inline Rerun viewer here: the rerun-notebook package is not installed; "
              f"open the recording with `refine-cameras view {path}`)")
        return False
    try:
        rec = rr.RecordingStream("posesplat-notebook")
        rec.notebook_show(width=width, height=height)  # a widget bound to this stream
        rec.log_file_from_path(path)  # forwards the saved recording (its own id) to the widget
        return True
    except Exception as e:
        print(f"(no inline Rerun viewer here: {type(e).__name__}: {e}; "
              f"open the recording with `refine-cameras view {path}`)")
        return False


def _viewer_command(path: Path) -> list[str]:
    # the viewer that ships with this rerun-sdk (same version as the recording's writer)
    return [sys.executable, "-m", "rerun_cli", str(path)]


def main_view(argv: Sequence[str]) -> int:
    """``refine-cameras view OUT``: open OUT/refine.rrd in the Rerun viewer (blocks until it closes)."""
    p = argparse.ArgumentParser(prog="refine-cameras view",
                                description="Open a run's Rerun recording (OUT/refine.rrd) in the Rerun viewer.")
    p.add_argument("out", help="the run's output folder (or a .rrd file)")
    a = p.parse_args(list(argv))
    path = recording_path(a.out)
    if not path.is_file():
        print(f"refine-cameras view: error: {path}: no recording there (was the run made with --no-rerun?)",
              file=sys.stderr)
        return 2
    try:
        return subprocess.call(_viewer_command(path))
    except OSError as e:
        print(f"refine-cameras view: error: cannot start the Rerun viewer ({e})", file=sys.stderr)
        return 2
