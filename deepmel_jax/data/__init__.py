"""Data layer: the UTIAS pose graph, seeded label tables, the fixed-shape batch pipeline, workdir files, the
synthetic world.

Imports only the foundation (errors, config, geometry, atomic); never a network, trainer or evaluation.
"""
