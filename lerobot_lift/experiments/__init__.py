"""Experiments on the sim, built from resumable steps (the scripts under ``examples/`` run them).

- :mod:`~lerobot_lift.experiments.steps`: collect, train, run a DAgger variant, score checkpoints with a
  cache, each skipped when its output exists, so an interrupted experiment resumes where it stopped;
- :mod:`~lerobot_lift.experiments.reports`: curves, tables, pooling seeds, figures (one panel or several);
- :mod:`~lerobot_lift.experiments.sim_comparison`: the paper's five-variant comparison
  (``examples/reproduce_sim.py``).
"""
