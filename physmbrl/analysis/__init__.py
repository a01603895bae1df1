"""Analysis of trained models: Lyapunov exponents (``variational``: the method on ODEs and
maps; ``finite_time``: physmbrl Systems under a policy), imagined-trajectory quality
(``imagination``, ``trajectory_check``), the learned physics against Pinocchio
(``physics_check``) and the deterministic policy of any run (``policies``).

Submodules are imported explicitly (``from physmbrl.analysis import variational``) so that
importing the package stays cheap.
"""
