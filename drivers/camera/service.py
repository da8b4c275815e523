"""The camera process: publish every frame of one camera on ``camera/<id>/rgbd``."""

from __future__ import annotations

import logging
import threading

from bus import keys
from bus.session import Bus
from drivers.base import publish_stream
from drivers.camera.camera import Camera

log = logging.getLogger("omnitilt.drivers.camera")


def serve(camera: Camera, bus: Bus, stop: threading.Event) -> int:
    """Run ``camera`` on ``bus`` until ``stop`` is set or the recording ends; returns the exit code.

    Declares the liveliness token ``camera-<id>`` and prints ``ready: camera-<id> ...`` after the
    first published frame.
    """
    return publish_stream(camera, bus, keys.CAMERA_RGBD, stop, log, camera_id=camera.camera_id)
