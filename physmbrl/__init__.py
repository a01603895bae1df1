"""physmbrl: physics-informed model-based reinforcement learning on rigid-body robots.

Physics (``system``, ``sim``, ``tasks``, ``symbolic``), learning (``models``, ``agents``),
analysis (``analysis``) and I/O (``env``, ``viz``, ``cli``) live in separate modules.
"""

__version__ = "0.1.0"

from .errors import PhysmbrlError, ShapeError, SimulationError, UnsupportedJointError, URDFError
from .physics.system import System

__all__ = ["System", "PhysmbrlError", "URDFError", "UnsupportedJointError", "SimulationError",
           "ShapeError", "__version__"]
