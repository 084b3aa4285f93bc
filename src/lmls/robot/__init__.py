"""The real-world path's robot side: the Robot protocol, safety limits, kinematics, adapters, the run loop."""
