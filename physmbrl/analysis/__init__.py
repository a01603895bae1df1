"""Analysis tools: Lyapunov exponents (``lyapunov``: the method on ODEs and maps;
``finite_time``: physmbrl Systems under a policy), imagined-trajectory quality
(``imagination``, ``trajectory_check``) and the paper's results table (``report``).

Submodules are imported explicitly (``from physmbrl.analysis import lyapunov``) so that
importing the package stays cheap.
"""
