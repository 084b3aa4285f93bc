"""Controllers: the shared interface, the LMLS shooting planner, baselines."""
