"""The real-world path's robot side: `lmls run` (the control loop on an arm), the Franka adapter and hand-eye
calibration. The arm stack they drive is `lmls.arm`."""
