"""UnPose core: the algorithm library of UnPose-ROS. Imports no ROS; plain numpy/torch in, out."""

from __future__ import annotations

__version__ = "0.1.0"
