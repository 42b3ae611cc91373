"""The vision's baseline: the original report's Hough pipeline, with its defects fixed.

Not used by the robot (as `tileloc.reference` holds the localizer's codac baselines): kept so that
`tileloc bench vision` and the tests measure the primary method against it in the same run
(`TileObserver(camera, method="hough")` calls `hough_observe`). It uses the package's public
names only.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from tileloc.camera import CameraModel
from tileloc.geometry import wrap_half, wrap_pi
from tileloc.vision.bound import MAX_BOUND_DEG
from tileloc.vision.types import Observation, Quality, to_robot

_HOUGH_K = 8.0  # bound = K · standard error of the circular means + floor (as the primary)
_HOUGH_FLOOR_PX = 0.5
_HOUGH_FLOOR_DEG = 0.1
# The baseline's own limits, twice the primary's of its time (its bound is coarser): the baseline
# is what the primary is measured against, so it does not move with the primary's.
_HOUGH_MAX_BOUND_TILES = 0.1


def hough_observe(cam: CameraModel, img: np.ndarray) -> Observation | None:
    """Grey → Laplacian → Canny → close + dilate → HoughLinesP → 4α orientation → bags → offsets.

    Fixes over the seed report: offsets are signed (side of the principal point along the line
    family's normal) and averaged as phases on the circle (a median of fractional offsets near 0
    and 1 gives ½); both Canny edges of a grout line enter the circular mean, which is their centre.
    """
    s = cam.px_per_tile
    blur = cv2.GaussianBlur(img, (5, 5), 0)
    lap = cv2.convertScaleAbs(cv2.Laplacian(blur, cv2.CV_16S, ksize=3))
    edges = cv2.Canny(lap, 40, 120)
    kernel = np.ones((3, 3), np.uint8)
    edges = cv2.dilate(cv2.morphologyEx(edges, cv2.MORPH_CLOSE, kernel), kernel)
    lines = cv2.HoughLinesP(edges, 1, math.pi / 180, threshold=80, minLineLength=int(0.5 * s), maxLineGap=6)
    if lines is None or len(lines) < 4:
        return None
    seg = np.asarray(lines).reshape(-1, 4).astype(np.float64)
    # Endpoints into the camera frame (tile units): lens and intrinsics handled exactly.
    u = np.concatenate([seg[:, 0], seg[:, 2]])
    v = np.concatenate([seg[:, 1], seg[:, 3]])
    c1, c2 = cam.ideal_px_to_camera(*cam.undistort_px(u, v))
    n = seg.shape[0]
    d1 = c1[n:] - c1[:n]
    d2 = c2[n:] - c2[:n]
    length = np.hypot(d1, d2)
    # A line of family 1 runs along Rot(−Y3)·(0, 1) in the camera frame (it keeps w1 constant):
    # its direction angle atan2(d2, d1) ≡ π/2 − Y3 (mod π/2). Orientation: circular mean of 4α.
    alpha = np.arctan2(d2, d1)
    z = np.sum(length * np.exp(4j * alpha))
    y3 = wrap_pi(math.pi / 2 - 0.25 * math.atan2(z.imag, z.real))
    dev = np.angle(np.exp(4j * (alpha - (math.pi / 2 - y3)))) / 4.0
    keep = np.abs(dev) < math.radians(4.0)  # orientation filtering, as the report
    if keep.sum() < 4:
        return None
    z = np.sum(length[keep] * np.exp(4j * alpha[keep]))
    y3 = wrap_pi(math.pi / 2 - 0.25 * math.atan2(z.imag, z.real))
    ct, st = math.cos(y3), math.sin(y3)
    mid1 = 0.5 * (c1[:n] + c1[n:])
    mid2 = 0.5 * (c2[:n] + c2[n:])
    r1 = ct * mid1 - st * mid2  # (Rot(Y3)·c)_1: w1 = Y1 + r1
    r2 = st * mid1 + ct * mid2
    # Bags: family 1 lines have constant r1 (direction along r2), family 2 the converse.
    along2 = np.abs(st * d1 + ct * d2) > np.abs(ct * d1 - st * d2)
    fam1 = keep & along2
    fam2 = keep & ~along2
    if fam1.sum() < 2 or fam2.sum() < 2:
        return None
    y1, se1 = _circular_offset(-r1[fam1], length[fam1])
    y2, se2 = _circular_offset(-r2[fam2], length[fam2])
    se3 = float(np.sqrt(np.sum(length[keep] * dev[keep] ** 2) / np.sum(length[keep])) / math.sqrt(keep.sum()))
    floor = _HOUGH_FLOOR_PX / s
    bound = (_HOUGH_K * se1 + floor, _HOUGH_K * se2 + floor, _HOUGH_K * se3 + math.radians(_HOUGH_FLOOR_DEG))
    quality: Quality = {
        "lines": float(n),
        "lines_used": float(keep.sum()),
        "se1_tiles": se1,
        "se2_tiles": se2,
        "se3_rad": se3,
        "bound_px": max(bound[0], bound[1]) * s,
    }
    if max(bound[0], bound[1]) > _HOUGH_MAX_BOUND_TILES or bound[2] > math.radians(MAX_BOUND_DEG * 2):
        return None
    return to_robot(cam, (y1, y2, y3), bound, quality)


def _circular_offset(offsets_tiles: np.ndarray, weights: np.ndarray) -> tuple[float, float]:
    """Weighted circular mean of offsets (period 1 tile) and its standard error (tiles)."""
    z = np.sum(weights * np.exp(2j * np.pi * offsets_tiles)) / np.sum(weights)
    mean = math.atan2(z.imag, z.real) / (2 * math.pi)
    resid = _wrap_half_arr(offsets_tiles - mean)
    sd = math.sqrt(float(np.sum(weights * resid**2) / np.sum(weights)))
    return wrap_half(mean), sd / math.sqrt(len(offsets_tiles))


def _wrap_half_arr(v: np.ndarray) -> np.ndarray:
    return (v + 0.5) % 1.0 - 0.5
