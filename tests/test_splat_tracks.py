"""posesplat.splat_tracks: tracks placed by a depth map and aligned on the photos, on test_keypoints'
textured plane seen by three exactly known cameras."""

from __future__ import annotations

import numpy as np
import pycolmap

from posesplat.io import image_pose, set_image_pose
from posesplat.keypoints import KeypointOptions
from posesplat.splat_tracks import SplatTrackOptions, splat_tracks, with_added_tracks
from test_keypoints import K, _SCENE, _consistency_errors, _reader

W, H = 240, 180


def _plane_depth(rec: pycolmap.Reconstruction):
    """The exact depth (camera z) of the plane z = 0 under rec's camera of each image, opacity 1."""
    def depth(iid: int):
        T = image_pose(rec, iid)
        u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
        d_cam = np.stack([(u - K[2]) / K[0], (v - K[3]) / K[1], np.ones_like(u)], -1)
        R, t = T[:3, :3], T[:3, 3]
        c = -R.T @ t
        d = d_cam @ R
        return (-c[2] / d[..., 2]), np.ones((H, W))  # z of the ray's point = s since d_cam has z = 1
    return depth


def _turned(rec: pycolmap.Reconstruction, iid: int, deg: float) -> pycolmap.Reconstruction:
    """rec with image iid turned by deg about its camera's y axis."""
    out = pycolmap.Reconstruction(rec)
    a = np.radians(deg)
    Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    T = image_pose(out, iid)
    T[:3] = Ry @ T[:3]
    set_image_pose(out, iid, T)
    return out


def _new_tracks(base: pycolmap.Reconstruction, out: pycolmap.Reconstruction) -> pycolmap.Reconstruction:
    """out's points beyond base's, alone."""
    alone = pycolmap.Reconstruction(out)
    for pid in sorted(alone.points3D)[: len(base.points3D)]:
        alone.delete_point3D(pid)
    return alone


def test_projected_corners_are_aligned_where_the_photos_agree():
    rec, poses, _ = _SCENE
    # image 2 turned by 0.3 deg (about 1.2 px in these photos): its projections are off, its photo is not
    start = _turned(rec, 2, 0.3)
    out, report = splat_tracks(start, _plane_depth(start), _reader(), SplatTrackOptions(corners=150, border_px=8),
                               KeypointOptions(max_shift_px=3.0))
    assert report["tracks"] > 50 and report["kept_tracks"] > 0.8 * report["tracks"] and report["used"]
    assert len(out.points3D) == len(start.points3D) + report["kept_tracks"]
    err = _consistency_errors(_new_tracks(start, out), poses)  # against the true cameras
    # the same tracks where the turned camera projects them (no alignment step): a pixel off there
    raw, _ = splat_tracks(start, _plane_depth(start), _reader(), SplatTrackOptions(corners=150, border_px=8),
                          KeypointOptions(iterations=0, min_ncc=-1.0))  # every projection kept as it is
    err_raw = _consistency_errors(_new_tracks(start, raw), poses)
    print(np.percentile(err, [50, 75, 95]), np.percentile(err_raw, [50, 75, 95]))
    assert np.percentile(err, 75) < 0.1 and np.percentile(err_raw, 75) > 0.8
    # a track none of whose projections aligns is dropped, not kept where the cameras put it
    none, _ = splat_tracks(start, _plane_depth(start), _reader(), SplatTrackOptions(corners=150, border_px=8),
                           KeypointOptions(max_shift_px=1e-9))
    assert len(none.points3D) == len(start.points3D)


def test_tracks_the_alignment_mostly_rejects_are_not_used():
    start = _turned(_SCENE[0], 2, 0.3)  # image 2's projections 1.2 px off: a 0.3 px bound rejects them
    args = (start, _plane_depth(start), _reader())
    out, report = splat_tracks(*args, SplatTrackOptions(corners=150, border_px=8), KeypointOptions(max_shift_px=0.3))
    assert 0 < report["sample"]["kept_share"] < 0.7 and not report["used"]
    assert len(out.points3D) == len(start.points3D) and "kept_tracks" not in report  # decided on the sample
    out, report = splat_tracks(*args, SplatTrackOptions(corners=150, border_px=8, sample_every=1),
                               KeypointOptions(max_shift_px=0.3))
    assert report["kept_observations"] < 0.7 * report["observations"] and not report["used"]
    out, report = splat_tracks(*args, SplatTrackOptions(corners=150, border_px=8, min_kept=0.0),
                               KeypointOptions(max_shift_px=0.3))
    assert report["used"] and len(out.points3D) == len(start.points3D) + report["kept_tracks"]


def test_depth_maps_rendered_again_beyond_the_budget_give_the_same_tracks():
    start = _turned(_SCENE[0], 2, 0.3)
    calls = []

    def depth(iid):
        calls.append(iid)
        return _plane_depth(start)(iid)

    outs = []
    for budget in (256.0, 0.0):
        calls.clear()
        out, _ = splat_tracks(start, depth, _reader(), SplatTrackOptions(corners=150, border_px=8, map_budget_mb=budget))
        outs.append((out, len(calls)))
    (a, n_kept), (b, n_again) = outs
    assert n_kept == 3 and n_again == 6
    for iid in a.reg_image_ids():
        assert np.array([p.xy for p in a.image(iid).points2D]).tobytes() == \
            np.array([p.xy for p in b.image(iid).points2D]).tobytes()


def test_no_corner_where_the_photo_is_flat_or_the_splats_are_transparent():
    rec, _, _ = _SCENE
    flat, report = splat_tracks(rec, _plane_depth(rec), _reader(flat=True))
    assert report["corners"] == 0 and len(flat.points3D) == len(rec.points3D)
    clear = lambda iid: (_plane_depth(rec)(iid)[0], np.zeros((H, W)))
    _, report = splat_tracks(rec, clear, _reader())
    assert report["corners"] == 0


def test_added_tracks_keep_the_models_own():
    rec, _, _ = _SCENE
    iids = sorted(rec.reg_image_ids())
    extra = [([(iids[0], np.array([10.5, 20.25])), (iids[2], np.array([30.0, 40.0]))], np.array([0.1, 0.2, 0.0]))]
    out = with_added_tracks(rec, extra)
    assert len(out.points3D) == len(rec.points3D) + 1
    for (_, p), (_, q) in zip(sorted(rec.points3D.items()), sorted(out.points3D.items())):  # the model's, unchanged
        assert np.array_equal(q.xyz, p.xyz)
        for e, f in zip(sorted((e.image_id, e.point2D_idx) for e in p.track.elements),
                        sorted((e.image_id, e.point2D_idx) for e in q.track.elements)):
            assert e[0] == f[0]
            assert np.array_equal(rec.image(e[0]).points2D[e[1]].xy, out.image(f[0]).points2D[f[1]].xy)
    last = out.points3D[max(out.points3D)]
    got = {int(e.image_id): np.array(out.image(e.image_id).points2D[e.point2D_idx].xy) for e in last.track.elements}
    assert set(got) == {iids[0], iids[2]} and np.array_equal(got[iids[0]], [10.5, 20.25])


def test_same_bytes_whatever_the_thread_count():
    import cv2
    import torch

    start = _turned(_SCENE[0], 2, 0.3)
    old, old_cv = torch.get_num_threads(), cv2.getNumThreads()
    outs = []
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            cv2.setNumThreads(n)
            out, _ = splat_tracks(start, _plane_depth(start), _reader(), SplatTrackOptions(corners=150, border_px=8))
            outs.append(out)
    finally:
        torch.set_num_threads(old)
        cv2.setNumThreads(old_cv)
    a, b = outs
    assert len(a.points3D) == len(b.points3D) > len(start.points3D)
    for iid in a.reg_image_ids():
        xa = np.array([p.xy for p in a.image(iid).points2D])
        xb = np.array([p.xy for p in b.image(iid).points2D])
        assert xa.tobytes() == xb.tobytes()


def test_a_stop_request_is_honoured_between_the_phases():
    start = _turned(_SCENE[0], 2, 0.3)
    calls = []

    class Stop(Exception):
        pass

    def check():
        calls.append(len(calls))
        if len(calls) == 2:  # after the second depth map
            raise Stop

    try:
        splat_tracks(start, _plane_depth(start), _reader(), SplatTrackOptions(corners=150, border_px=8), check=check)
        raise AssertionError("not stopped")
    except Stop:
        pass
    assert calls == [0, 1]
    calls.clear()
    n = []
    splat_tracks(start, _plane_depth(start), _reader(), SplatTrackOptions(corners=150, border_px=8),
                 check=lambda: n.append(1))
    assert len(n) == 3 + 2  # three depth maps, the sample's alignment and the whole's
