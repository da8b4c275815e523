"""Device drivers: real, simulated and replay."""
