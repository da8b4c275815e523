"""A RealSense D405 through pyrealsense2, live or from a recording, on one pipeline code path.

Live: the camera is picked by serial, depth (z16) and colour (rgb8) are enabled in the same mode,
and the raw streams can be recorded to a ``.db3`` file. Replay: ``rs.config.enable_device_from_file``
feeds a recording to the same pipeline. Either way each frameset becomes one RgbdFrame:

- depth (H, W) uint16 in depth units, ``depth_scale_m`` from the depth sensor's ``get_depth_scale()``
  (1e-4 m on the D405); depth closer than the mode's min-Z is set to 0 when configured;
- colour (H, W, 3) uint8 RGB; the D405 colour comes from the depth imager and is already registered
  to depth; a stream whose intrinsics differ from depth's is aligned to depth with ``rs.align``;
- K (3, 3) from the depth stream profile's intrinsics (pixels);
- a frameset whose depth and colour timestamps are more than half a frame period apart is not a
  registered pair (the SDK's syncer emits one when a looping recording wraps around): it is dropped
  and counted in ``dropped_unpaired``;
- stamp: the frame's host-clock time (global or system time domain) live, the arrival time on the
  system clock otherwise and on replay (a recording's own times lie in the past).
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from bus.messages import RgbdFrame
from drivers.base import (
    DeviceTimeoutError,
    DriverConfigError,
    DriverConnectionError,
    EndOfRecording,
    import_sdk,
)
from drivers.camera.camera import Camera
from drivers.camera.configs import CameraConfig, RealSenseCameraConfig, RealSenseReplayConfig
from drivers.camera.d405 import min_z_m

log = logging.getLogger("omnitilt.drivers.camera")

MODEL = "D405"
_POLL_S = 0.1


def select_serial(devices: list[tuple[str, str]], serial: str | None) -> str:
    """Pick the camera to open from the connected ``(name, serial)`` pairs.

    With ``serial`` given it must be connected and be a D405; without, exactly one D405 must be.
    """
    listing = ", ".join(f"{name} [{s}]" for name, s in devices) or "none"
    if serial is not None:
        for name, s in devices:
            if s == serial:
                if MODEL not in name:
                    raise DriverConfigError(f"camera {serial} is a {name}, not a RealSense {MODEL}")
                return s
        raise DriverConnectionError(
            f"no RealSense camera with serial {serial} is connected (connected: {listing}); check the USB 3 "
            "cable and port, and `rs-enumerate-devices`"
        )
    d405 = [s for name, s in devices if MODEL in name]
    if not d405:
        raise DriverConnectionError(
            f"no RealSense {MODEL} is connected (connected: {listing}); plug it into a USB 3 port and check "
            "`rs-enumerate-devices`"
        )
    if len(d405) > 1:
        raise DriverConfigError(f"several {MODEL} cameras are connected ({', '.join(d405)}); pass --serial")
    return d405[0]


def _k_matrix(intr: Any) -> np.ndarray:
    return np.array([[intr.fx, 0.0, intr.ppx], [0.0, intr.fy, intr.ppy], [0.0, 0.0, 1.0]], dtype="<f8")


class RealSenseCamera(Camera):
    """A D405 (``realsense`` config) or a RealSense recording (``replay`` config)."""

    def __init__(self, config: CameraConfig) -> None:
        if not isinstance(config, RealSenseCameraConfig | RealSenseReplayConfig):
            raise DriverConfigError(f"RealSenseCamera cannot run a {type(config).__name__}")
        self.config = config
        self.camera_id = config.camera_id
        self.name = f"camera-{config.camera_id}"
        self.rs = import_sdk("pyrealsense2", "realsense")
        self._pipe: Any = None
        self._playback: Any = None
        self._align: Any = None
        self._replay = isinstance(config, RealSenseReplayConfig)
        self._serial = ""
        self._seq = 0
        self._details = ""
        self._pair_tol_ms = 0.0
        self.dropped_unpaired = 0
        self.depth_scale_m = 0.0
        self.K = np.eye(3)
        self.min_z_m = 0.0

    # -- connection ---------------------------------------------------------------------------

    def _rs_config(self) -> Any:
        rs = self.rs
        cfg = rs.config()
        c = self.config
        if isinstance(c, RealSenseReplayConfig):
            cfg.enable_device_from_file(str(c.file), repeat_playback=c.loop)
            cfg.enable_stream(rs.stream.depth, rs.format.z16, 0)
            cfg.enable_stream(rs.stream.color, rs.format.rgb8, 0)
            return cfg
        assert isinstance(c, RealSenseCameraConfig)
        devices = [
            (d.get_info(rs.camera_info.name), d.get_info(rs.camera_info.serial_number))
            for d in rs.context().query_devices()
        ]
        self._serial = select_serial(devices, c.serial)
        cfg.enable_device(self._serial)
        m = c.mode
        cfg.enable_stream(rs.stream.depth, m.width, m.height, rs.format.z16, m.fps)
        cfg.enable_stream(rs.stream.color, m.width, m.height, rs.format.rgb8, m.fps)
        if c.record is not None:
            cfg.enable_record_to_file(str(c.record))
        return cfg

    def _unresolvable(self) -> DriverConfigError:
        """Explain why the requested streams do not exist on the device or in the recording."""
        rs = self.rs
        c = self.config
        where = (
            f"recording {str(c.file)!r}" if isinstance(c, RealSenseReplayConfig) else f"D405 {self._serial}"
        )
        try:
            if isinstance(c, RealSenseReplayConfig):
                ctx = rs.context()
                dev = ctx.load_device(str(c.file))
            else:
                dev = next(
                    d
                    for d in rs.context().query_devices()
                    if d.get_info(rs.camera_info.serial_number) == self._serial
                )
            offered = sorted(
                {
                    f"{p.stream_name()} {p.format().name} {p.as_video_stream_profile().width()}x"
                    f"{p.as_video_stream_profile().height()}@{p.fps()}"
                    for s in dev.query_sensors()
                    for p in s.get_stream_profiles()
                    if p.is_video_stream_profile()
                }
            )
        except Exception as exc:  # the listing is best effort; the refusal itself stands
            offered = [f"(could not list the streams: {exc})"]
        want = "z16 depth + rgb8 colour" + (f" at {c.mode}" if isinstance(c, RealSenseCameraConfig) else "")
        return DriverConfigError(f"the {where} has no {want}; it offers: {'; '.join(offered) or 'nothing'}")

    def connect(self) -> None:
        if self._pipe is not None:
            return
        rs = self.rs
        cfg = self._rs_config()
        pipe = rs.pipeline()
        if not cfg.can_resolve(rs.pipeline_wrapper(pipe)):
            raise self._unresolvable()
        if isinstance(self.config, RealSenseReplayConfig):
            # set the pace before the pipeline starts, or the first frames play in real time and drop
            resolved = cfg.resolve(rs.pipeline_wrapper(pipe))
            resolved.get_device().as_playback().set_real_time(self.config.realtime)
        try:
            profile = pipe.start(cfg)
        except RuntimeError as exc:
            raise DriverConnectionError(
                f"could not start the RealSense pipeline for {self.name}: {exc}; check that no other program "
                "uses the camera and that it is on a USB 3 port"
            ) from exc
        try:
            self._take_profile(profile)
        except BaseException:
            pipe.stop()
            raise
        self._pipe = pipe

    def _take_profile(self, profile: Any) -> None:
        """Take depth scale, intrinsics and mode from the started pipeline's profile."""
        rs = self.rs
        dev = profile.get_device()
        if self._replay:
            self._playback = dev.as_playback()
        self.depth_scale_m = float(dev.first_depth_sensor().get_depth_scale())
        dprof = profile.get_stream(rs.stream.depth).as_video_stream_profile()
        cprof = profile.get_stream(rs.stream.color).as_video_stream_profile()
        dint, cint = dprof.get_intrinsics(), cprof.get_intrinsics()
        self.K = _k_matrix(dint)
        registered = (dint.width, dint.height) == (cint.width, cint.height) and np.allclose(
            _k_matrix(cint), self.K
        )
        self._align = None if registered else rs.align(rs.stream.depth)
        self.min_z_m = min_z_m(dint.width, dint.height)
        self._pair_tol_ms = 500.0 / dprof.fps()
        mode = f"{dint.width}x{dint.height}@{dprof.fps()}"
        if self._replay:
            assert isinstance(self.config, RealSenseReplayConfig)
            src = f"replay {self.config.file.name} ({mode}{', loop' if self.config.loop else ''})"
        else:
            src = f"{MODEL} serial {self._serial} {mode}"
            if isinstance(self.config, RealSenseCameraConfig) and self.config.record is not None:
                src += f" recording to {self.config.record}"
        self._details = (
            f"{src} depth-scale {self.depth_scale_m:.3g} m min-Z {self.min_z_m * 1000:.0f} mm "
            f"fx {self.K[0, 0]:.1f} fy {self.K[1, 1]:.1f} cx {self.K[0, 2]:.1f} cy {self.K[1, 2]:.1f} "
            f"colour {'registered' if registered else 'aligned to depth'}"
        )
        log.info("%s: %s", self.name, self._details)

    def disconnect(self) -> None:
        pipe, self._pipe = self._pipe, None
        self._playback = None
        if pipe is not None:
            pipe.stop()

    def describe(self) -> str:
        return self._details

    # -- frames -------------------------------------------------------------------------------

    def _wait(self) -> Any:
        deadline = time.monotonic() + self.config.frame_timeout_s
        while True:
            ok, frames = self._pipe.try_wait_for_frames(int(_POLL_S * 1000))
            if ok:
                if self._align is not None:
                    frames = self._align.process(frames)
                depth, color = frames.get_depth_frame(), frames.get_color_frame()
                if depth and color:
                    if abs(depth.get_timestamp() - color.get_timestamp()) <= self._pair_tol_ms:
                        return depth, color
                    self.dropped_unpaired += 1
                    log.debug(
                        "%s: dropped an unpaired frameset (depth #%d at %.1f ms, colour #%d at %.1f ms)",
                        self.name,
                        depth.get_frame_number(),
                        depth.get_timestamp(),
                        color.get_frame_number(),
                        color.get_timestamp(),
                    )
            elif (
                self._playback is not None
                and self._playback.current_status() == self.rs.playback_status.stopped
            ):
                raise EndOfRecording(f"{self.name}: the recording ended after {self._seq} frames")
            if time.monotonic() > deadline:
                raise DeviceTimeoutError(
                    f"{self.name}: no depth+colour frame within {self.config.frame_timeout_s:g} s"
                )

    def _stamp(self, depth: Any) -> float:
        domain = depth.get_frame_timestamp_domain()
        if not self._replay and domain in (
            self.rs.timestamp_domain.global_time,
            self.rs.timestamp_domain.system_time,
        ):
            return depth.get_timestamp() / 1000.0
        return time.time()

    def read(self) -> RgbdFrame:
        if self._pipe is None:
            raise DriverConnectionError(f"{self.name} is not connected; call connect() first")
        depth_f, color_f = self._wait()
        depth = np.array(depth_f.get_data(), dtype="<u2", copy=True)
        color = np.array(color_f.get_data(), dtype="|u1", copy=True)
        if self.config.mask_below_min_z:
            near = depth < np.uint16(round(self.min_z_m / self.depth_scale_m))
            depth[near] = 0
        frame = RgbdFrame(
            camera_id=self.camera_id,
            seq=self._seq,
            stamp_s=self._stamp(depth_f),
            depth_scale_m=self.depth_scale_m,
            K=self.K,
            depth=depth,
            color=color,
        )
        self._seq += 1
        return frame
