"""Camera configs: one frozen dataclass per backend, registered by type name.

``realsense`` is a live D405; ``replay`` plays a RealSense recording (``.db3`` from SDK 2.59 or an
older ``.bag``) through the same SDK pipeline. Both are implemented by
:class:`drivers.camera.realsense.RealSenseCamera`, imported (with pyrealsense2) only by the factory.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from bus.keys import CAMERA_IDS
from drivers.base import DeviceConfig, DriverConfigError
from drivers.camera.d405 import D405Mode

_IMPL = "drivers.camera.realsense:RealSenseCamera"
RECORD_SUFFIX = ".db3"
REPLAY_SUFFIXES = (".db3", ".bag")


@dataclass(frozen=True, kw_only=True)
class CameraConfig(DeviceConfig):
    """Common to every camera backend.

    camera_id: ``left`` or ``right`` (which wrist camera; names the bus key and liveliness token).
    frame_timeout_s: how long :meth:`Camera.read` waits for a frame before it raises.
    mask_below_min_z: set depth closer than the mode's min-Z to 0 (no data), as the twin does.
    """

    KIND = "camera"
    camera_id: str
    frame_timeout_s: float = 2.0
    mask_below_min_z: bool = True

    def __post_init__(self) -> None:
        if self.camera_id not in CAMERA_IDS:
            raise DriverConfigError(f"camera id {self.camera_id!r} is not one of: {', '.join(CAMERA_IDS)}")
        if not self.frame_timeout_s > 0:
            raise DriverConfigError(f"frame timeout {self.frame_timeout_s!r} s must be > 0")


@CameraConfig.register("realsense", _IMPL)
@dataclass(frozen=True, kw_only=True)
class RealSenseCameraConfig(CameraConfig):
    """A live D405.

    serial: the camera's serial number; None picks the only connected D405 (an error when there are
    several). mode: depth and colour stream mode. record: also record the raw streams to this
    ``.db3`` file (replayable with the ``replay`` backend).
    """

    serial: str | None = None
    mode: D405Mode = D405Mode(848, 480, 30)
    record: Path | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.serial is not None and not self.serial.strip():
            raise DriverConfigError(
                "serial '' is empty; pass the D405's serial number (rs-enumerate-devices)"
            )
        if self.record is not None:
            if self.record.suffix != RECORD_SUFFIX:
                raise DriverConfigError(
                    f"record file {str(self.record)!r} must end in {RECORD_SUFFIX} (pyrealsense2 2.59 writes ROS 2 .db3)"
                )
            if not self.record.parent.is_dir():
                raise DriverConfigError(f"record folder {str(self.record.parent)!r} does not exist")


@CameraConfig.register("replay", _IMPL)
@dataclass(frozen=True, kw_only=True)
class RealSenseReplayConfig(CameraConfig):
    """A RealSense recording played back as if live.

    file: the recording. loop: start again at the end instead of finishing. realtime: pace frames at
    their recorded times (False: as fast as they are read).
    """

    file: Path
    loop: bool = False
    realtime: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.file.suffix not in REPLAY_SUFFIXES:
            raise DriverConfigError(
                f"replay file {str(self.file)!r} is not a RealSense recording; expected one of: {', '.join(REPLAY_SUFFIXES)}"
            )
        if not self.file.is_file():
            raise DriverConfigError(f"replay file {str(self.file)!r} does not exist")
