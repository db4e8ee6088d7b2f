"""Evaluation layer: RMSE tables over (repeat, teach) cells, path following, the classical baseline, reports.

Imports networks, data and deployment runtimes; never the trainer.
"""
