"""A robot's depth image as the depth policy's frame, scaled as the sim's camera scales it.

The sim's camera (common/sim/sensors.py `DepthCamera`) is a pinhole with square pixels, the
policy's horizontal field of view (sim.depth_fov_deg) over its width and the vertical one
that its aspect gives; it gives linear z-depth / far clip in [0, 1], row-major, 1 where
nothing is nearer than the far clip. A robot's image (sensor_msgs/Image, 32FC1 metres or
16UC1 millimetres, any size) becomes that frame:

- with the camera's intrinsics (``camera_info``, sensor_msgs/CameraInfo: K's fx, fy, cx,
  cy; ROS's convention, integer pixel coordinates at pixel centres): each policy pixel takes
  the robot pixel on the same ray (`CameraView`: cropped and resampled to the sim camera's
  field of view, nearest pixel, no blending across depth edges; z-depth is the same number
  for the same point in both cameras, whose optical axes are the base's heading). A camera
  whose image does not cover the policy's whole field of view is refused (`CameraTooNarrow`,
  naming both fields of view): padding the missing edge as "no return" would show the
  policy free space where the camera saw nothing;
- without them (no camera_info): taken to have the policy's field of view, resized by
  taking the input pixel at each output pixel's centre (`resize_nearest`).

0 and NaN (no return) read as far. The camera is taken to sit at the base's centre, looking
straight ahead, as the sim's does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sguide.common.obs import ObsLayout
from sguide.common.transport.ros2 import CameraIntrinsics, DepthImage


class CameraTooNarrow(ValueError):
    """A depth camera whose image does not cover the policy's field of view."""


def resize_nearest(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """`image` sampled at the centres of a height x width grid over it."""
    h, w = image.shape
    rows = np.minimum((np.arange(height) + 0.5) * h / height, h - 1).astype(np.int64)
    cols = np.minimum((np.arange(width) + 0.5) * w / width, w - 1).astype(np.int64)
    return image[np.ix_(rows, cols)]


def policy_fov_deg(layout: ObsLayout) -> tuple[float, float]:
    """(horizontal, vertical) field of view of the sim's camera, degrees."""
    half = math.radians(layout.fov_deg) / 2
    vertical = 2 * math.atan(math.tan(half) * layout.height / layout.width)
    return layout.fov_deg, math.degrees(vertical)


def camera_fov_deg(camera: CameraIntrinsics) -> tuple[float, float]:
    """(horizontal, vertical) field of view of a pinhole camera, edge to edge, degrees."""
    h = math.atan((camera.cx + 0.5) / camera.fx) + math.atan(
        (camera.width - 0.5 - camera.cx) / camera.fx
    )
    v = math.atan((camera.cy + 0.5) / camera.fy) + math.atan(
        (camera.height - 0.5 - camera.cy) / camera.fy
    )
    return math.degrees(h), math.degrees(v)


@dataclass(frozen=True)
class CameraView:
    """For each policy pixel, the robot camera's pixel on the same ray (module docstring)."""

    camera: CameraIntrinsics
    rows: np.ndarray  # (height,) robot image row of each policy row
    cols: np.ndarray  # (width,) robot image column of each policy column

    @classmethod
    def of(cls, camera: CameraIntrinsics, layout: ObsLayout) -> CameraView:
        """The view of `camera` for `layout`'s frame; CameraTooNarrow if it does not cover it."""
        f = (layout.width / 2) / math.tan(math.radians(layout.fov_deg) / 2)  # sim's, square
        x = (np.arange(layout.width) + 0.5 - layout.width / 2) / f  # ray slopes of the centres
        y = (np.arange(layout.height) + 0.5 - layout.height / 2) / f
        u = camera.fx * x + camera.cx
        v = camera.fy * y + camera.cy
        cols, rows = np.rint(u).astype(np.int64), np.rint(v).astype(np.int64)
        if (
            cols.min() < 0
            or cols.max() >= camera.width
            or rows.min() < 0
            or (rows.max() >= camera.height)
        ):
            have, need = camera_fov_deg(camera), policy_fov_deg(layout)
            raise CameraTooNarrow(
                f"the depth camera ({camera.frame or 'no frame'}: camera_info {camera.width}x"
                f"{camera.height}, fx {camera.fx:g}, fy {camera.fy:g}) sees {have[0]:.1f}° x "
                f"{have[1]:.1f}°, narrower than the policy's {need[0]:.1f}° x {need[1]:.1f}° "
                "(sim.depth_fov_deg): a policy cannot be shown what the camera does not see"
            )
        return cls(camera, rows, cols)

    def describe(self, layout: ObsLayout) -> str:
        have, need = camera_fov_deg(self.camera), policy_fov_deg(layout)
        return (
            f"depth camera {self.camera.width}x{self.camera.height} sees {have[0]:.1f}° x "
            f"{have[1]:.1f}° (camera_info): cropped to the policy's {need[0]:.1f}° x "
            f"{need[1]:.1f}°, resampled to {layout.width}x{layout.height}"
        )


def image_problem(image: DepthImage, view: CameraView | None) -> str | None:
    """Why an image cannot be read through `view`: its size is not camera_info's."""
    if view is None:
        return None
    h, w = image.depth_m.shape
    c = view.camera
    if (w, h) != (c.width, c.height):
        return f"depth image {w}x{h}, but camera_info says {c.width}x{c.height}"
    return None


def depth_frame(image: DepthImage, layout: ObsLayout, view: CameraView | None = None) -> np.ndarray:
    """The flat float32 frame of `image` (H*W of depth / max range in [0, 1]); through the
    camera's `view` where its intrinsics are known (the image must be camera_info's size)."""
    if view is None:
        depth = resize_nearest(image.depth_m, layout.height, layout.width)
    else:
        depth = image.depth_m[np.ix_(view.rows, view.cols)]
    no_return = ~np.isfinite(depth) | (depth <= 0.0)
    scaled = np.where(no_return, 1.0, np.clip(depth / layout.max_range, 0.0, 1.0))
    return scaled.astype(np.float32).reshape(-1)
