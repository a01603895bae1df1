"""Facts taken from the paper, in one place: its systems, its methods, and Table 1.

``env``, ``curves``, ``analysis.report`` and ``sweep`` all read these names, so a system
list or a budget cannot drift apart between the environment registry, the plots, the table
and the experiment grid.  Nothing here imports anything: every module may depend on it.
"""

from __future__ import annotations

# The seven systems, in the paper's order (Table 1's rows; also the order of the plots).
SYSTEMS = ("reacher", "pendulum", "cartpole", "cart2pole", "acrobot", "cart3pole", "acro3bot")

# The three methods compared, in Table 1's order within a system.
METHODS = ("mbrl-dnn", "mbrl-lnn", "sac")

# Table 1: average return of each method.
RETURNS = {
    "reacher": {"mbrl-dnn": 942.7, "mbrl-lnn": 943.4, "sac": 943.2},
    "pendulum": {"mbrl-dnn": 787.3, "mbrl-lnn": 786.7, "sac": 786.8},
    "cartpole": {"mbrl-dnn": 899.4, "mbrl-lnn": 900.0, "sac": 897.4},
    "cart2pole": {"mbrl-dnn": 786.4, "mbrl-lnn": 828.3, "sac": 801.7},
    "acrobot": {"mbrl-dnn": 764.5, "mbrl-lnn": 911.8, "sac": 817.8},
    "cart3pole": {"mbrl-dnn": 757.0, "mbrl-lnn": 916.6, "sac": 759.4},
    "acro3bot": {"mbrl-dnn": 739.7, "mbrl-lnn": 929.4, "sac": 853.5},
}

# Table 1: environment steps each method was trained for.  The paper gives one budget per
# method to the three simple systems and a larger one to the four others.
SIMPLE_SYSTEMS = ("reacher", "pendulum", "cartpole")
STEPS_SIMPLE = {"mbrl-dnn": 250_000, "mbrl-lnn": 125_000, "sac": 1_250_000}
STEPS_HARD = {"mbrl-dnn": 2_000_000, "mbrl-lnn": 500_000, "sac": 10_000_000}


def steps(method: str, system: str, default: int | None = None) -> int | None:
    """Table 1's budget (environment steps) of ``method`` on ``system``.

    A system outside :data:`SIMPLE_SYSTEMS` (one of the four hard ones, or any other URDF)
    gets the hard budget: a new system is assumed to be at least as hard as the paper's
    harder ones.  A method the paper does not have gets ``default``.
    """
    table = STEPS_SIMPLE if system in SIMPLE_SYSTEMS else STEPS_HARD
    return table.get(method, default)
