"""Evaluation: closed-loop rollouts in the simulator, statistics, reports."""
