"""The imaging workflow: the state machine (contact, sweep, lock, recover, track) and view presets."""

from backend.workflow.config import WorkflowConfig
from backend.workflow.errors import PresetError, Refused, WorkflowError
from backend.workflow.machine import (
    CONTACT_STATES,
    STATES,
    LockedTarget,
    Observation,
    Workflow,
    WorkflowEvent,
)
from backend.workflow.presets import DEFAULT_PRESETS_DIR, Preset, PresetStore

__all__ = [
    "CONTACT_STATES",
    "DEFAULT_PRESETS_DIR",
    "STATES",
    "LockedTarget",
    "Observation",
    "Preset",
    "PresetError",
    "PresetStore",
    "Refused",
    "Workflow",
    "WorkflowConfig",
    "WorkflowError",
    "WorkflowEvent",
]
