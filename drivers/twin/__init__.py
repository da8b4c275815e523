"""The simulated twin: patient, robot, cameras and scanner, with ground truth."""
