"""Identification of the plant on the device (docs/identify.md): ``gimbal-vbac identify``
excites each joint, measures the camera's rotation from the tracked homography and fits the
loop delay, the servo response, the rate limit, the deadband and each joint's scale and
sign; the result is the plant file (``control.plant_file``) the control law uses."""
