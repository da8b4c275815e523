"""Wrist RGB-D cameras (RealSense D405): live, or replayed from a recording.

``make_camera(config)`` builds the camera a config describes; pyrealsense2 is imported only then.
"""

from drivers.base import make_device
from drivers.camera.camera import Camera
from drivers.camera.configs import CameraConfig, RealSenseCameraConfig, RealSenseReplayConfig
from drivers.camera.d405 import D405Mode, parse_mode


def make_camera(config: CameraConfig) -> Camera:
    """The camera for ``config`` (imports its SDK now; MissingSDKError names the extra to install)."""
    cam = make_device(config)
    assert isinstance(cam, Camera)
    return cam


__all__ = [
    "Camera",
    "CameraConfig",
    "D405Mode",
    "RealSenseCameraConfig",
    "RealSenseReplayConfig",
    "make_camera",
    "parse_mode",
]
