"""Simulated robot tasks for edgec: the ALOHA bimanual tasks of gym-aloha (MuJoCo).

Needs the ``sim`` extra (gym-aloha, which brings mujoco and dm_control).

- :mod:`edgec.sim.aloha` builds the tasks without the per-step rendering of gym-aloha's
  gym wrapper: the joint-space task (what a policy controls) and the mocap end-effector
  task (what the scripted experts control), with deterministic, seeded object poses and
  on-demand rendering of only the cameras asked for.
- :mod:`edgec.sim.scripted` holds the scripted experts (end-effector waypoints).
- :mod:`edgec.sim.dataset` writes and reads the demonstration format (one ``.npz`` per
  episode plus JSON metadata).

The submodules import mujoco lazily through gym-aloha; importing :mod:`edgec.sim` itself
costs nothing.
"""

TASKS = ("transfer_cube", "insertion")

__all__ = ["TASKS"]
