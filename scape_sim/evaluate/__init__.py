"""Evaluation against ground truth: the only reader of the simulation's truth objects.

One module per stage (registration, pose model, completion, ...); shared helpers in
``common``.
"""
