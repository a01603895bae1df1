"""Facts taken from the paper, in one place: its systems, its methods, and Table 1.

``env``, ``experiments.learning_curves``, ``experiments.table1`` and ``experiments.grid`` all
read these names, so a system list or a budget cannot drift apart between the environment
registry, the plots, the table and the experiment grid.  Nothing here imports anything: every module may depend on it.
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

# Table 1's other columns, per method: held-out dynamics error, reward error, solved (Y/N) and
# trajectory error (SAC has no learned model: None where the paper prints "--").
DYNAMICS_ERROR = {
    "reacher": {"mbrl-dnn": 126.57e-5, "mbrl-lnn": 4.7557e-5},
    "pendulum": {"mbrl-dnn": 108.93e-5, "mbrl-lnn": 3.4559e-5},
    "cartpole": {"mbrl-dnn": 149.31e-5, "mbrl-lnn": 6.014e-5},
    "cart2pole": {"mbrl-dnn": 499.94e-5, "mbrl-lnn": 70.389e-5},
    "acrobot": {"mbrl-dnn": 799.90e-5, "mbrl-lnn": 48.046e-5},
    "cart3pole": {"mbrl-dnn": 1196.0e-5, "mbrl-lnn": 61.3e-5},
    "acro3bot": {"mbrl-dnn": 1322.0e-5, "mbrl-lnn": 156.34e-5},
}
REWARD_ERROR = {
    "reacher": {"mbrl-dnn": 7.2217e-4, "mbrl-lnn": 8.4078e-4},
    "pendulum": {"mbrl-dnn": 8.198e-4, "mbrl-lnn": 8.3962e-4},
    "cartpole": {"mbrl-dnn": 7.5226e-4, "mbrl-lnn": 8.6215e-4},
    "cart2pole": {"mbrl-dnn": 16.049e-4, "mbrl-lnn": 8.8135e-4},
    "acrobot": {"mbrl-dnn": 8.848e-4, "mbrl-lnn": 7.9032e-4},
    "cart3pole": {"mbrl-dnn": 17.044e-4, "mbrl-lnn": 6.5141e-4},
    "acro3bot": {"mbrl-dnn": 16.6256e-4, "mbrl-lnn": 10.308e-4},
}
SOLVED = {system: {"mbrl-dnn": "Y", "mbrl-lnn": "Y", "sac": "Y"} for system in
          ("reacher", "pendulum", "cartpole", "cart2pole", "acrobot", "cart3pole", "acro3bot")}
for _system in ("acrobot", "cart3pole", "acro3bot"):
    SOLVED[_system]["mbrl-dnn"] = "N"
TRAJECTORY_ERROR = {
    "reacher": {"mbrl-dnn": 1.0984, "mbrl-lnn": 0.2036},
    "pendulum": {"mbrl-dnn": 0.6933, "mbrl-lnn": 0.1099},
    "cartpole": {"mbrl-dnn": 0.5141, "mbrl-lnn": 0.1645},
    "cart2pole": {"mbrl-dnn": 2.6164, "mbrl-lnn": 0.9744},
    "acrobot": {"mbrl-dnn": 4.8975, "mbrl-lnn": 2.2121},
    "cart3pole": {"mbrl-dnn": 18.2503, "mbrl-lnn": 1.3601},
    "acro3bot": {"mbrl-dnn": 16.0338, "mbrl-lnn": 2.8153},
}
# Table 1: finite-time MLE per system (the mean over the three methods' policies).  The paper
# prints no unit; physmbrl's estimates are per second of simulated time.
SYSTEM_MLE = {"reacher": -0.0051, "pendulum": -0.0811, "cartpole": -0.1617, "cart2pole": 0.3241,
              "acrobot": 0.4265, "cart3pole": 0.8099, "acro3bot": 0.6230}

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
