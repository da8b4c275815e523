"""The browser operator console (viser)."""
