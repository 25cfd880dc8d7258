"""Settings of the synthetic world: cameras, scene and sensors (light to import: no ray casting)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kitti.geometry import Calibration


@dataclass(frozen=True)
class WorldSpec:
    """Camera, scene and sensor settings of the synthetic world (values: the synth_data profile section)."""

    width: int
    height: int
    focal: float
    cx: float
    cy: float
    baseline: float
    cam2_offset: float  # camera 2 sits this far left of camera 0, as in KITTI
    camera_height: float
    min_cars: int
    max_cars: int
    min_depth: float
    max_depth: float
    noise_sigma: float
    exposure_jitter: float
    dontcare_height: float
    lidar_dropout: float
    # Occluders (synthetic.street_objects): up to this many per frame, each count drawn uniformly.
    max_pedestrians: int
    max_cyclists: int
    max_vans: int
    max_trucks: int

    def __post_init__(self) -> None:
        if self.width < 8 or self.height < 8:
            raise ValueError("width and height must be at least 8 pixels")
        if self.focal <= 0 or self.baseline <= 0:
            raise ValueError("focal and baseline must be positive")
        if not 0 < self.min_cars <= self.max_cars:
            raise ValueError("need 0 < min_cars <= max_cars")
        if not 0 < self.min_depth < self.max_depth:
            raise ValueError("need 0 < min_depth < max_depth")
        if not 0 <= self.lidar_dropout < 1:
            raise ValueError("lidar_dropout must be in [0, 1)")
        if self.noise_sigma < 0 or self.exposure_jitter < 0 or self.dontcare_height < 0:
            raise ValueError("noise_sigma, exposure_jitter and dontcare_height must be >= 0")
        if min(self.max_pedestrians, self.max_cyclists, self.max_vans, self.max_trucks) < 0:
            raise ValueError("max_pedestrians, max_cyclists, max_vans and max_trucks must be >= 0")
        if self.camera_height <= 0:
            raise ValueError("camera_height must be positive")

    def calibration(self) -> Calibration:
        f, cx, cy = self.focal, self.cx, self.cy
        K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])

        def proj(cam_x: float) -> np.ndarray:
            # P = K [I | t] with the camera centre at (cam_x, 0, 0): t = (-cam_x, 0, 0).
            return np.hstack([K, K @ np.array([[-cam_x], [0.0], [0.0]])])

        # Velodyne (x forward, y left, z up) 1.73 m above the ground and 0.27 m behind camera 0.
        R = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
        t = np.array([[0.0], [self.camera_height - 1.73], [-0.27]])
        return Calibration(
            P0=proj(0.0), P1=proj(self.baseline), P2=proj(-self.cam2_offset),
            P3=proj(self.baseline - self.cam2_offset), R0_rect=np.eye(3), Tr_velo_to_cam=np.hstack([R, t]),
        )
