"""The backend: perception, control, workflow, safety, recording."""
