"""Shared helpers: independent NumPy references for geometry checks, and tree comparison.

The references are written from scratch in float64 NumPy (not by calling the package), so that an
invariant checked against them is not the code checking itself.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest


def np_segment_distance(p: np.ndarray, segs: np.ndarray) -> np.ndarray:
    """Distances (..., Q, S) from points p (..., Q, 2) to segments segs (..., S, 4) (leading dims broadcast)."""
    p = np.asarray(p, np.float64)[..., :, None, :]
    segs = np.asarray(segs, np.float64)[..., None, :, :]
    a, e = segs[..., :2], segs[..., 2:] - segs[..., :2]
    u = np.clip(np.sum((p - a) * e, -1) / np.maximum(np.sum(e * e, -1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + u[..., None] * e), axis=-1)


def np_static_clearance(p, segments, seg_mask, circles, circle_mask, boxes=None, box_mask=None) -> np.ndarray:
    """Distance (..., Q) from points p (..., Q, 2) to the nearest valid segment or disc rim of each scene.

    Geometry: segments (..., S, 4), seg_mask (..., S), circles (..., C, 3), circle_mask (..., C), optional
    boxes (..., B, 4) as (cx, cy, w, h) with box_mask (..., B); negative inside a disc or a box (minus the
    depth); +inf when nothing is valid.
    """
    p = np.asarray(p, np.float64)
    d_seg = np.where(np.asarray(seg_mask, bool)[..., None, :], np_segment_distance(p, segments), np.inf)
    c = np.asarray(circles, np.float64)[..., None, :, :]
    d_circ = np.linalg.norm(p[..., :, None, :] - c[..., :2], axis=-1) - c[..., 2]
    d_circ = np.where(np.asarray(circle_mask, bool)[..., None, :], d_circ, np.inf)
    best = np.minimum(d_seg.min(-1), d_circ.min(-1))
    if boxes is not None and np.shape(boxes)[-2] > 0:
        b = np.asarray(boxes, np.float64)[..., None, :, :]
        depth = np.minimum(0.5 * b[..., 2] - np.abs(p[..., :, None, 0] - b[..., 0]),
                           0.5 * b[..., 3] - np.abs(p[..., :, None, 1] - b[..., 1]))
        inside = (depth > 0) & np.asarray(box_mask, bool)[..., None, :]
        best = np.minimum(best, np.where(inside, -depth, np.inf).min(-1))
    return best


def np_ped_clearance(p, ped_pos, ped_mask, ped_radius) -> np.ndarray:
    """Distance (..., Q) from points p (..., Q, 2) to the nearest valid pedestrian rim, ped_pos (..., P, 2)."""
    d = np.linalg.norm(np.asarray(p, np.float64)[..., :, None, :] - np.asarray(ped_pos, np.float64)[..., None, :, :],
                       axis=-1) - ped_radius
    return np.where(np.asarray(ped_mask, bool)[..., None, :], d, np.inf).min(-1)


def box_rects(segments: np.ndarray, seg_mask: np.ndarray, n_boxes: int) -> list[tuple[float, float, float, float]]:
    """Axis-aligned rectangles (xmin, ymin, xmax, ymax) of the boxes stored as the last 4*n_boxes segments."""
    if n_boxes == 0:
        return []
    segs = np.asarray(segments)[-4 * n_boxes:].reshape(n_boxes, 4, 4)
    mask = np.asarray(seg_mask)[-4 * n_boxes:].reshape(n_boxes, 4)[:, 0]
    out = []
    for s, m in zip(segs, mask):
        if m:
            xs, ys = s[:, [0, 2]].ravel(), s[:, [1, 3]].ravel()
            out.append((xs.min(), ys.min(), xs.max(), ys.max()))
    return out


def inside_any_rect(p: np.ndarray, rects) -> np.ndarray:
    """Whether points p (N, 2) lie strictly inside any of the rectangles. (N,) bool."""
    p = np.asarray(p)
    inside = np.zeros(len(p), bool)
    for x0, y0, x1, y1 in rects:
        inside |= (p[:, 0] > x0) & (p[:, 0] < x1) & (p[:, 1] > y0) & (p[:, 1] < y1)
    return inside


def trees_bitwise_equal(a, b) -> bool:
    """Whether two pytrees have the same structure and bitwise identical leaves."""
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    if ta != tb:
        return False
    return all(np.array_equal(np.asarray(x), np.asarray(y)) and np.asarray(x).dtype == np.asarray(y).dtype
               for x, y in zip(la, lb))


class CompileCounter:
    """Counts XLA backend compilations while active (`with CompileCounter() as c: ...; c.count`)."""

    EVENT = "/jax/core/compile/backend_compile_duration"

    def __init__(self):
        self.count = 0

    def _listener(self, event, duration, **kwargs):
        if event == self.EVENT:
            self.count += 1

    def __enter__(self):
        jax.monitoring.register_event_duration_secs_listener(self._listener)
        return self

    def __exit__(self, *exc):
        jax.monitoring.unregister_event_duration_listener(self._listener)
        return False


# Programs compiled by one test (an env step, a training chunk) are reused by the others through
# JAX's persistent compilation cache: different closures with the same config lower to the same HLO.
import os as _os  # noqa: E402
import tempfile as _tempfile  # noqa: E402

jax.config.update("jax_compilation_cache_dir",
                  _os.environ.get("OTD3_TEST_JAX_CACHE", _os.path.join(_tempfile.gettempdir(), "otd3_jax_test_cache")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


# Test files that share the training program of test_learner_train.SHARED run on one worker, so that
# JAX's cache compiles it once (run with `--dist loadgroup`); every other file is a group of its own,
# as `--dist loadfile` would make it, so that its module fixtures are built once.
SHARED_PROGRAM_FILES = ("test_learner_train.py", "test_resume.py", "test_python_api.py")


@pytest.hookimpl(tryfirst=True)  # Before pytest-xdist reads the groups (older versions read them in this hook).
def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            name = item.path.name
            item.add_marker(pytest.mark.xdist_group("shared-training" if name in SHARED_PROGRAM_FILES else name))
