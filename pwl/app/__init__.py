"""The application layer: experiment config, runner, stages, evaluation and the command-line tools.

Each public command `python -m pwl.<tool>` is a thin alias of `pwl.app.<tool>`.
"""
