"""Optuna sweeps of training configs on Ray: the search space (config), the study's bookkeeping (study), the
driver loop (driver), rank-0 pruning from inside a training (pruning), MLflow parent / child runs (tracking)
and the report (report). `acot sweep` (pipelines/sweep.py) wires them to the training and evaluation."""
