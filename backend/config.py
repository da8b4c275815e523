"""The backend's configuration: one dataclass tree, loadable from TOML with ``--set a.b=value`` overrides.

::

    BackendConfig
      perception: PerceptionConfig   (backend.perception)
      control:    ControlConfig      (backend.control)
      safety:     SafetyConfig       (backend.safety)
      workflow:   WorkflowConfig     (backend.workflow)
      core:       CoreConfig         (this module: stream pairing, histories, display budget)

A TOML file holds any subset of the tree as tables (``[control]``, ``[workflow]``, ...). An override
``workflow.sweep_step_deg=0.5`` sets one leaf; its value is read as a TOML value (``true``, ``1.5``,
``[1, 2]``, ``"text"``), and a value that is not valid TOML is taken as a bare string (so
``--set workflow.score=intensity`` works unquoted). Every value is checked against the field's type;
an unknown key is refused with the list of valid keys.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from backend.control import ControlConfig
from backend.perception import PerceptionConfig
from backend.safety import SafetyConfig
from backend.workflow import WorkflowConfig


class ConfigError(ValueError):
    """A configuration file or override that cannot be applied (names the key, the value and why)."""


@dataclass(frozen=True)
class CoreConfig:
    """How the core assembles its inputs.

    pair_tolerance_s: left and right camera frames are fused as one pair when their stamps differ by
        at most this (s): two free-running D405s expose up to half a frame period apart (16.7 ms at
        30 fps), plus their stamps' jitter.
    camera_stamp_lag_s: how long after its exposure a camera frame is stamped (s; the driver's
        stamps lag the exposure): each frame's points are placed with the robot pose at its stamp
        minus this. 0 trusts the stamps. With ``estimate_stamp_lag`` the starting value of the
        online estimate.
    estimate_stamp_lag: estimate the camera stamp lag online from how the fitted normal turns with
        the probe (``backend.perception.StampLagEstimator``); False keeps ``camera_stamp_lag_s``.
    pose_history_s: how much robot-state history is kept (s) to find T_b_p at a camera frame's stamp.
    pose_max_gap_s: the robot state used for a camera frame must lie within this of the frame's
        exposure (s); otherwise the pair is not fused and the surface reports why.
    tilt_history_s: how much history of the measured normal-relative angles is kept (s) to find the
        tilt at which a B-mode frame was taken.
    rate_window_s: window (s) over which each input stream's arrival rate is measured.
    teleop_timeout_s: a teleop twist older than this (s) is treated as zero.
    normal_filter_tau_s: time constant (s) of the first-order filter on the fitted normal
        (``backend.perception.NormalFilter``); 0 uses each fit's normal as it is.
    exam, view: default exam and view names stored with a lock and its preset.
    """

    pair_tolerance_s: float = 0.025
    camera_stamp_lag_s: float = 0.0
    estimate_stamp_lag: bool = True
    pose_history_s: float = 0.5
    pose_max_gap_s: float = 0.01
    tilt_history_s: float = 2.0
    rate_window_s: float = 1.0
    teleop_timeout_s: float = 0.2
    normal_filter_tau_s: float = 0.0
    exam: str = "echocardiography"
    view: str = "S4C"


@dataclass(frozen=True)
class BackendConfig:
    """The whole backend configuration (see the module docstring for the tree)."""

    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    workflow: WorkflowConfig = field(default_factory=WorkflowConfig)
    core: CoreConfig = field(default_factory=CoreConfig)


def keys(cfg: Any, prefix: str = "") -> list[str]:
    """Every leaf key of a config dataclass tree, dotted (``workflow.sweep_step_deg``, ...)."""
    out: list[str] = []
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            out.extend(keys(value, name + "."))
        else:
            out.append(name)
    return out


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """``value`` checked (and where lossless converted) for a field of type ``tp``."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(tp)
        if value is None and type(None) in options:
            return None
        for opt in options:
            if opt is type(None):
                continue
            try:
                return _coerce(value, opt, where)
            except ConfigError:
                continue
        raise ConfigError(f"{where}: {value!r} fits none of {[_type_name(o) for o in options]}")
    if origin is typing.Literal:
        if value not in typing.get_args(tp):
            raise ConfigError(f"{where}: {value!r} is not one of {list(typing.get_args(tp))}")
        return value
    if origin in (tuple, list):
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        args = typing.get_args(tp)
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if origin is tuple and args:
            if len(args) != len(value):
                raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
            return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        inner = args[0] if args else Any
        return origin(_coerce(v, inner, f"{where}[{i}]") for i, v in enumerate(value))
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        kt, vt = typing.get_args(tp) or (Any, Any)
        return {_coerce(k, kt, f"{where} key"): _coerce(v, vt, f"{where}.{k}") for k, v in value.items()}
    if tp is Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if isinstance(tp, type) and isinstance(value, tp):
        return value
    raise ConfigError(f"{where}: cannot set a {_type_name(tp)} field from {value!r}")


def apply(cfg: Any, values: Mapping[str, Any], where: str = "") -> Any:
    """A copy of the config dataclass ``cfg`` with the nested ``values`` applied and checked."""
    if not isinstance(values, Mapping):
        raise ConfigError(f"{where or 'config'}: expected a table of keys, got {values!r}")
    hints = typing.get_type_hints(type(cfg))
    names = {f.name for f in dataclasses.fields(cfg)}
    changes: dict[str, Any] = {}
    for key, value in values.items():
        path = f"{where}{key}"
        if key not in names:
            valid = [f"{where}{k}" for k in sorted(names)]
            raise ConfigError(f"unknown configuration key {path!r}; valid keys here: {valid}")
        current = getattr(cfg, key)
        if dataclasses.is_dataclass(current) and not isinstance(current, type):
            changes[key] = apply(current, value, path + ".")
        else:
            changes[key] = _coerce(value, hints[key], path)
    try:
        return dataclasses.replace(cfg, **changes)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where or 'config'}: {exc}") from None


def parse_set(item: str) -> dict[str, Any]:
    """``"a.b.c=1.5"`` → ``{"a": {"b": {"c": 1.5}}}`` (see the module docstring for the value syntax)."""
    key, sep, raw = item.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ConfigError(
            f"override {item!r} is not KEY=VALUE with a dotted key, e.g. workflow.sweep_step_deg=0.5"
        )
    raw = raw.strip()
    try:
        value: Any = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    nested: dict[str, Any] = {}
    node = nested
    parts = key.split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = value
    return nested


def load_config(path: str | Path | None = None, sets: Iterable[str] = ()) -> BackendConfig:
    """The defaults, then the TOML file at ``path`` (if any), then each ``--set`` override in order."""
    cfg = BackendConfig()
    if path is not None:
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise ConfigError(f"configuration file {str(p)!r} does not exist") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{p}: not valid TOML ({exc})") from None
        cfg = apply(cfg, data)
    for item in sets:
        cfg = apply(cfg, parse_set(item))
    return cfg
