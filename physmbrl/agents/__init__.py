"""Reinforcement-learning agents.  ``mbrl``: the paper's model-based actor-critic (Algorithm 1)."""
