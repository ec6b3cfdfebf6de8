"""A robot's depth image as the depth policy's frame, scaled as the sim's camera scales it.

The sim's camera (common/sim/sensors.py `DepthCamera`) gives linear z-depth / far clip in
[0, 1], row-major, 1 where nothing is nearer than the far clip. A robot's image
(sensor_msgs/Image, 32FC1 metres or 16UC1 millimetres, any size) is resized to the layout's
height x width by taking, for each output pixel, the input pixel at its centre (no blending
across depth edges), then scaled the same way; 0 and NaN (no return) read as far. The
camera's field of view must match the policy's (sim.depth_fov_deg): it cannot be fixed here.
"""

from __future__ import annotations

import numpy as np

from sguide.common.obs import ObsLayout
from sguide.common.transport.ros2 import DepthImage


def resize_nearest(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """`image` sampled at the centres of a height x width grid over it."""
    h, w = image.shape
    rows = np.minimum((np.arange(height) + 0.5) * h / height, h - 1).astype(np.int64)
    cols = np.minimum((np.arange(width) + 0.5) * w / width, w - 1).astype(np.int64)
    return image[np.ix_(rows, cols)]


def depth_frame(image: DepthImage, layout: ObsLayout) -> np.ndarray:
    """The flat float32 frame of `image` (H*W of depth / max range in [0, 1])."""
    depth = resize_nearest(image.depth_m, layout.height, layout.width)
    no_return = ~np.isfinite(depth) | (depth <= 0.0)
    scaled = np.where(no_return, 1.0, np.clip(depth / layout.max_range, 0.0, 1.0))
    return scaled.astype(np.float32).reshape(-1)
