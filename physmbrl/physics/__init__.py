"""The physics: a URDF read into Pinocchio (System), the exact simulator, integrators,
friction, analytic derivatives and the CasADi-compiled step. Nothing here learns.
"""
