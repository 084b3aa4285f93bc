"""Simulated tasks and their scripted experts: Meta-World's tasks, the obstacle push, the Panda knob, the
wrist camera they render, and the simulated Panda arm."""
