"""Visualisation: meshcat replays of true and imagined rollouts, and matplotlib plots.

- :mod:`physmbrl.viz.scene`: :class:`ReplayScene` (Pinocchio's MeshcatVisualizer over the
  URDF geometry, translucent ghosts, one meshcat animation, self-contained HTML export).
- :mod:`physmbrl.viz.ghosts`: the ghosts' imagined segments, their schedule and their errors
  against the truth (no meshcat).
- :mod:`physmbrl.viz.server`: a meshcat server bound to 127.0.0.1 only.
- :mod:`physmbrl.viz.plots`: PNG plots: imagined-vs-true errors, a simulated trajectory,
  running Lyapunov estimates.
"""

from .ghosts import (GhostRollout, ghost_starts, imagine_ghosts, imagine_segments, rollout_errors, simulator_step_fn,
                     torch_step_fn)
from .scene import ReplayScene, replay_scene
from .server import MeshcatServer, start_server

__all__ = ["ReplayScene", "GhostRollout", "ghost_starts", "imagine_ghosts", "imagine_segments", "replay_scene",
           "rollout_errors", "simulator_step_fn", "torch_step_fn", "MeshcatServer", "start_server"]
