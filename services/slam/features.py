"""Sonar features: CFAR detections turned into Cartesian points in the body frame,
voxel-downsampled and outlier-filtered (open3d)."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from vmnav.services.slam.cfar import soca_cfar
from vmnav.shared.config import CfarConfig
from vmnav.shared.messages import SonarImage


def detections(msg: SonarImage, cfg: CfarConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows, cols, intensities) of the CFAR detections of an image."""
    image = msg.as_array()
    hits = soca_cfar(image, cfg.training_cells, cfg.guard_cells, cfg.false_alarm_rate,
                     cfg.intensity_floor)
    rows, cols = np.nonzero(hits)
    return rows, cols, image[rows, cols].astype(np.float32)


def polar_to_xy(msg: SonarImage, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Body-frame points of image cells; `rows` may be fractional (a sub-bin range)."""
    bin_m = (msg.range_max_m - msg.range_min_m) / msg.n_bins
    r = msg.range_min_m + (rows + 0.5) * bin_m
    b = np.asarray(msg.bearings_rad)[cols]
    return np.column_stack([r * np.cos(b), r * np.sin(b)])


def first_returns(rows: np.ndarray, cols: np.ndarray,
                  intensities: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One (fractional row, col) per beam: the intensity-weighted centre of the beam's first run
    of consecutive detections.

    A return is spread over several range bins (pulse length, range noise), and CFAR marks most
    of them. Used as points, such a run makes every surface a band a metre thick, whose local
    normals are noise and whose near edge moves with the viewpoint; that biased scan matching
    toward zero motion and let arcs of circular pens match rotated. The run's centre is the
    range the surface is at, and behind the first surface a forward-looking sonar sees nothing
    but its own multipath and clutter."""
    if len(rows) == 0:
        return rows.astype(float), cols
    order = np.lexsort((rows, cols))
    rows, cols, w = rows[order], cols[order], intensities[order].astype(float)
    starts = np.r_[True, (cols[1:] != cols[:-1]) | (rows[1:] != rows[:-1] + 1)]
    run = np.cumsum(starts) - 1
    centre = np.bincount(run, w * rows) / np.bincount(run, w)
    run_cols = cols[starts]
    first = np.r_[True, run_cols[1:] != run_cols[:-1]]
    return centre[first], run_cols[first]


def clean(points: np.ndarray, voxel_m: float, radius_m: float, min_neighbors: int) -> np.ndarray:
    """Voxel down-sampling, then radius outlier removal. (N, 2) in, (M, 2) out."""
    if len(points) == 0:
        return points.reshape(0, 2)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
        np.column_stack([points, np.zeros(len(points))])))
    cloud = cloud.voxel_down_sample(voxel_m)
    if min_neighbors > 0 and len(cloud.points) > 0:
        cloud, _ = cloud.remove_radius_outlier(nb_points=min_neighbors + 1, radius=radius_m)
    out = np.asarray(cloud.points)[:, :2]
    return out[np.lexsort((out[:, 1], out[:, 0]))]  # a canonical order: results never depend on it


def free_space(msg: SonarImage, rows: np.ndarray, cols: np.ndarray,
               step_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Points (body frame) observed empty: along every beam, up to its first detection (or the
    full range), every `step_m`; and the detections themselves, as hits."""
    bin_m = (msg.range_max_m - msg.range_min_m) / msg.n_bins
    first = np.full(msg.n_beams, msg.range_max_m)
    if len(rows):
        r = msg.range_min_m + (rows + 0.5) * bin_m
        np.minimum.at(first, cols, r)
    bearings = np.asarray(msg.bearings_rad)
    free = []
    for j in range(0, msg.n_beams, 2):
        ranges = np.arange(msg.range_min_m + step_m, first[j] - step_m, step_m)
        free.append(np.column_stack([ranges * np.cos(bearings[j]),
                                     ranges * np.sin(bearings[j])]))
    hits = polar_to_xy(msg, rows, cols)
    return (np.vstack(free) if free else np.zeros((0, 2))), hits
