"""Training layer: `train_and_evaluate`, the story of one run (jitted steps, validation, checkpoints, resume).

The top of the library: only the command-line modules import it.
"""
