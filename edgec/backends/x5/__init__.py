"""The D-Robotics RDK X5 target: a cycle-costed simulator of the BPU and the A55 CPU."""

from edgec.backends.x5.backend import X5Backend, X5Executable

__all__ = ["X5Backend", "X5Executable"]
