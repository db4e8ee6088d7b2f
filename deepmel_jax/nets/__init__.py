"""Networks layer: the Flax models, their losses and metrics, checkpoints, and the reuse API (load, predict, run_table).

Imports the data layer and the foundation; never the trainer, evaluation or deployment runtimes.
"""
