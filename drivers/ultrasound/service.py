"""The ultrasound process: publish every B-mode frame on ``ultrasound/bmode``."""

from __future__ import annotations

import logging
import threading

from bus import keys
from bus.session import Bus
from drivers.base import publish_stream
from drivers.ultrasound.ultrasound import Ultrasound

log = logging.getLogger("omnitilt.drivers.ultrasound")


def serve(source: Ultrasound, bus: Bus, stop: threading.Event) -> int:
    """Run ``source`` on ``bus`` until ``stop`` is set or the replay ends; returns the exit code.

    Declares the liveliness token ``ultrasound`` and prints ``ready: ultrasound ...`` after the first
    published frame.
    """
    return publish_stream(source, bus, keys.BMODE, stop, log)
