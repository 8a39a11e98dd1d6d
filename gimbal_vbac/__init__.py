"""gimbal_vbac: vision-based attitude control for a 3-servo yaw-pitch-roll camera gimbal."""

__version__ = "0.1.0"
