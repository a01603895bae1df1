"""Experiments over many runs: the Ray sweep grid, learning curves, Table 1 and robustness.
"""
