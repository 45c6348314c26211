"""benchmarks/rotation_field.py finds a linear field of rotation errors that was put into a model,
through a similarity of the whole model, and finds none in independent per-image errors."""

from __future__ import annotations


import numpy as np
import pycolmap
import pytest

from benchmark_scripts import load_benchmark
from posesplat.metrics import rotvec
from posesplat.scene import image_pose, load_model, set_image_pose



def _module():
    return load_benchmark("rotation_field")


@pytest.fixture(scope="module")
def reference(demo):
    return load_model(demo / "reference" / "0")[0]


def _with_errors(ref, errors, sim_R, sim_s, sim_t):
    """A copy of ``ref`` whose camera-to-world rotations are turned by the world-frame rotation
    vectors ``errors`` (centres kept), then moved as a whole by x' = s R x + t."""
    pred = pycolmap.Reconstruction(ref)
    for k, iid in enumerate(sorted(ref.images)):
        T = image_pose(ref, iid)
        Q, c = T[:3, :3].T, -T[:3, :3].T @ T[:3, 3]
        Qp = sim_R @ pycolmap.Rotation3d(errors[k]).matrix() @ Q
        cp = sim_s * sim_R @ c + sim_t
        out = np.eye(4)
        out[:3, :3] = Qp.T
        out[:3, 3] = -Qp.T @ cp
        set_image_pose(pred, iid, out)
    return pred


def test_a_linear_field_is_found_through_a_similarity(reference):
    mod = _module()
    ids = sorted(reference.images)
    Qr = np.array([image_pose(reference, i)[:3, :3].T for i in ids])
    Qm = mod.chordal_mean(Qr)
    o = np.array([rotvec(Q @ Qm.T) for Q in Qr])
    M = np.array([[0.01, 0.002, -0.004], [0.0, 0.006, 0.003], [0.005, -0.002, 0.008]])
    c = np.radians([0.05, -0.03, 0.02])
    sim_R = pycolmap.Rotation3d(np.array([0.3, -0.2, 0.1])).matrix()
    pred = _with_errors(reference, o @ M.T + c, sim_R, 1.7, np.array([0.5, -1.0, 2.0]))
    got = mod.rotation_field(pred, reference)
    assert got["r2"] > 0.999
    np.testing.assert_allclose(got["M"], M, atol=2e-4)
    np.testing.assert_allclose(got["c_deg"], np.degrees(c), atol=2e-3)
    assert got["median_error_without_field_deg"] < 0.01 * got["median_error_deg"]


def test_independent_errors_are_no_field(reference):
    mod = _module()
    rng = np.random.default_rng(0)
    errors = np.radians(0.5) * rng.normal(size=(len(reference.images), 3))
    got = mod.rotation_field(_with_errors(reference, errors, np.eye(3), 1.0, np.zeros(3)), reference)
    assert got["r2"] < 0.4
    assert got["median_error_without_field_deg"] > 0.6 * got["median_error_deg"]
