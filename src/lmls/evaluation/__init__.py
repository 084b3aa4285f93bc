"""Evaluation: closed-loop rollouts in the simulator, statistics, lmls demo and the bench (suites, cached
stages, results folders, reports)."""
