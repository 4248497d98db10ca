"""The simulated motor driver and robot: dynamics and the firmware process."""
