"""Analysis tools: Lyapunov exponents (``lyapunov``), imagined-trajectory quality
(``imagination``, ``trajectory_check``) and the paper's results table (``report``).

Submodules are imported explicitly (``from physmbrl.analysis import lyapunov``) so that
importing the package stays cheap.
"""
