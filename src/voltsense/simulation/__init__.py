"""Simulated days: the grid twin, the sensors and the control loop (``voltsense simulate``)."""
