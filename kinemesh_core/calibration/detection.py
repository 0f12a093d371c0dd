"""Retro-reflective marker detection in IR images (the calibration's first stage).

Retro-reflectors return the sensor's own IR illumination and show up as small bright (often saturated)
blobs. Each frame is thresholded half-way between the background level and the brightest pixel, connected
components become candidates, and each candidate gets an intensity-weighted sub-pixel centroid (background
subtracted, so blurred edges pull the centroid to the true centre). Shape tests reject noise specks, large
specular highlights and blobs cut by the image border; what is left is checked against the depth map and the
floor later (:mod:`kinemesh_core.calibration.geometry`). Detections from several frames of a static camera
are merged per marker (:func:`merge_frames`), which averages centroid noise down and drops transient blobs
(a reflection on a moving person, a marker covered for a moment).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from kinemesh_core.typed import Array


@dataclass(frozen=True)
class DetectionOptions:
    """Tolerances of the IR blob detector.

    ``min_contrast`` is the smallest (peak - background) IR difference that counts as a marker at all;
    ``threshold_fraction`` places the segmentation threshold between background and peak.
    """

    threshold_fraction: float = 0.5
    min_contrast: float = 2000.0
    min_ratio: float = 4.0
    min_area_px: int = 2
    min_shape_area_px: int = 6
    max_area_px: int = 600
    max_elongation: float = 4.0
    border_margin_px: int = 2
    window_margin_px: int = 4
    merge_radius_px: float = 2.5
    min_frame_fraction: float = 0.34


@dataclass(frozen=True)
class Blob:
    """One IR candidate in one frame."""

    centroid_px: tuple[float, float]
    area_px: int
    elongation: float
    radius_px: float


@dataclass(frozen=True)
class FrameDetections:
    """Candidates of one frame; ``rejected`` holds (centroid, reason) pairs for the report."""

    blobs: tuple[Blob, ...]
    rejected: tuple[tuple[tuple[float, float], str], ...] = ()
    background: float = 0.0
    peak: float = 0.0


@dataclass(frozen=True)
class MergedMarker:
    """A marker candidate merged over the frames of one static camera.

    centroid_px : (2,) mean centroid; ``spread_px`` the RMS scatter of the per-frame centroids;
    ``first_half_px``/``second_half_px`` the means over the first and second half of the frames (a camera
    that moved during the capture shows a consistent shift between the two).
    """

    centroid_px: Array
    radius_px: float
    frames_seen: int
    spread_px: float
    first_half_px: Array | None = None
    second_half_px: Array | None = None


@dataclass(frozen=True)
class MergedDetections:
    markers: tuple[MergedMarker, ...]
    n_frames: int
    transient: int = 0
    rejected_reasons: dict[str, int] = field(default_factory=dict)
    peak_contrast: float = 0.0


def detect_blobs(ir: ArrayLike, options: DetectionOptions | None = None) -> FrameDetections:
    """Detect bright marker blobs in one IR image.

    Parameters
    ----------
    ir : (H, W) array of IR intensities (uint16 from a Kinect-class sensor, any numeric type works).
    options : detector tolerances.

    Returns
    -------
    FrameDetections with sub-pixel centroids (OpenCV pixel convention: top-left pixel centre at (0, 0)).
    """
    from scipy import ndimage

    opts = options or DetectionOptions()
    img = np.asarray(ir, dtype=np.float64)
    if img.ndim != 2 or img.size == 0:
        raise ValueError(f"ir must be a non-empty (H, W) image, got shape {img.shape}")
    background = float(np.median(img))
    peak = float(img.max())
    # Retro-reflectors return ~100x what the diffuse floor does: a marker must stand well above the floor,
    # and each blob well above its own surroundings (a bright illumination hot spot on the floor is not).
    if peak - background < opts.min_contrast or peak < opts.min_ratio * max(background, 1.0):
        return FrameDetections((), (), background, peak)
    threshold = max(background + opts.threshold_fraction * (peak - background), opts.min_ratio * background)
    labels, n = ndimage.label(img > threshold)
    if n == 0:
        return FrameDetections((), (), background, peak)
    slices = ndimage.find_objects(labels)
    h, w = img.shape
    blobs: list[Blob] = []
    rejected: list[tuple[tuple[float, float], str]] = []
    for k, sl in enumerate(slices, start=1):
        if sl is None:
            continue
        ys, xs = sl
        area = int(np.count_nonzero(labels[sl] == k))
        # Window around the blob, 2 px wider, for the background-subtracted weighted centroid.
        y0, y1 = max(ys.start - opts.window_margin_px, 0), min(ys.stop + opts.window_margin_px, h)
        x0, x1 = max(xs.start - opts.window_margin_px, 0), min(xs.stop + opts.window_margin_px, w)
        win = img[y0:y1, x0:x1]
        own = labels[y0:y1, x0:x1]
        # Pixels of other blobs in the window must not pull the centroid.
        mask = (own == 0) | (own == k)
        ring = win[(own == 0)]
        local_bg = float(np.median(ring)) if ring.size else background
        wts = np.where(mask, np.clip(win - local_bg, 0.0, None), 0.0)
        total = float(wts.sum())
        if total <= 0:
            continue
        gy, gx = np.mgrid[y0:y1, x0:x1]
        cx = float((wts * gx).sum() / total)
        cy = float((wts * gy).sum() / total)
        centroid = (cx, cy)
        if float(win[own == k].max()) < opts.min_ratio * max(local_bg, 1.0):
            rejected.append((centroid, "not bright enough against its surroundings"))
            continue
        if area < opts.min_area_px:
            rejected.append((centroid, "too small (noise)"))
            continue
        if area > opts.max_area_px:
            rejected.append((centroid, "too large for a marker (a reflection or a lamp?)"))
            continue
        m = opts.border_margin_px
        if ys.start < m or xs.start < m or ys.stop > h - m or xs.stop > w - m:
            rejected.append((centroid, "cut by the image border"))
            continue
        # Second moments of the segmented region give the elongation (floor foreshortening is allowed).
        py, px = np.nonzero(labels[sl] == k)
        cov = np.cov(np.stack([px, py]).astype(np.float64)) if area > 2 else np.eye(2)
        ev = np.linalg.eigvalsh(cov + 1e-3 * np.eye(2))
        elongation = float(np.sqrt(ev[1] / ev[0]))
        # Tiny far blobs (a few pixels) have no meaningful shape.
        if area >= opts.min_shape_area_px and elongation > opts.max_elongation:
            rejected.append((centroid, f"elongated (ratio {elongation:.1f}): not a round marker"))
            continue
        blobs.append(Blob(centroid, area, elongation, float(np.sqrt(area / np.pi))))
    return FrameDetections(tuple(blobs), tuple(rejected), background, peak)


def merge_frames(frames: list[FrameDetections], options: DetectionOptions | None = None) -> MergedDetections:
    """Merge per-frame detections of a static camera into one candidate per marker.

    Blobs within ``merge_radius_px`` of each other across frames are one marker. Markers seen in fewer than
    ``min_frame_fraction`` of the frames are dropped as transient. Per marker the centroid is the mean of
    its per-frame centroids after dropping those more than 3 robust sigmas (and 0.5 px) from the median.
    """
    from scipy.spatial import cKDTree

    opts = options or DetectionOptions()
    n_frames = len(frames)
    if n_frames == 0:
        raise ValueError("merge_frames needs at least one frame of detections")
    reasons: dict[str, int] = {}
    for f in frames:
        for _, r in f.rejected:
            key = r.split(" (")[0]
            reasons[key] = reasons.get(key, 0) + 1
    pts: list[tuple[float, float]] = []
    frame_of: list[int] = []
    radius: list[float] = []
    for i, f in enumerate(frames):
        for b in f.blobs:
            pts.append(b.centroid_px)
            frame_of.append(i)
            radius.append(b.radius_px)
    peak_contrast = max((f.peak - f.background for f in frames), default=0.0)
    if not pts:
        return MergedDetections((), n_frames, 0, reasons, peak_contrast)
    P = np.asarray(pts)
    F = np.asarray(frame_of)
    Rr = np.asarray(radius)
    # Union-find over pairs closer than the merge radius.
    parent = np.arange(len(P))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = int(parent[i])
        return i

    for i, j in cKDTree(P).query_pairs(opts.merge_radius_px):
        ri, rj = find(i), find(j)
        if ri != rj:
            parent[max(ri, rj)] = min(ri, rj)
    roots = np.array([find(i) for i in range(len(P))])
    markers: list[MergedMarker] = []
    transient = 0
    min_frames = max(1, int(np.ceil(opts.min_frame_fraction * n_frames)))
    half = n_frames / 2.0
    for r in np.unique(roots):
        idx = np.nonzero(roots == r)[0]
        # One centroid per frame: where a frame has two blobs in the cluster keep the first.
        _, first = np.unique(F[idx], return_index=True)
        idx = idx[first]
        if len(idx) < min_frames:
            transient += 1
            continue
        c = P[idx]
        med = np.median(c, axis=0)
        d = np.linalg.norm(c - med, axis=1)
        mad = 1.4826 * float(np.median(d)) if len(d) > 2 else 0.0
        keep = d <= max(3.0 * mad, 0.5, float(np.median(d)))
        c, fi = c[keep], F[idx][keep]
        mean = c.mean(axis=0)
        spread = float(np.sqrt(np.mean(np.sum((c - mean) ** 2, axis=1))))
        a, b = c[fi < half], c[fi >= half]
        markers.append(
            MergedMarker(
                centroid_px=mean,
                radius_px=float(np.median(Rr[idx])),
                frames_seen=len(c),
                spread_px=spread,
                first_half_px=a.mean(axis=0) if len(a) else None,
                second_half_px=b.mean(axis=0) if len(b) else None,
            )
        )
    return MergedDetections(tuple(markers), n_frames, transient, reasons, peak_contrast)
