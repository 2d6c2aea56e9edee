"""The simulated cell's layout: where the parts area is and the arm's home and drop poses.

Frames: `world` has its origin on the table top at the robot base; the arm's `base` frame is
T_world_base (identity by default: the base stands at the world origin, z up). At `HOME_Q_DEG`
the wrist camera looks straight down from about 0.65 m above the centre of the parts area
(beyond the D455's 0.52 m minimum depth), its image x axis along world +x.
"""
from __future__ import annotations

import numpy as np

HOME_Q_DEG = (83.5, -94.0, 67.0, -75.0, -90.0, 82.5)
# the drop pose: swung 55 deg about the base towards the +x end of the table, same arm shape
DROP_Q_DEG = (28.5, -94.0, 67.0, -75.0, -90.0, 82.5)

PARTS_AREA_CENTRE_XY = (0.0, -0.45)     # world, m
PARTS_AREA_SIZE_XY = (0.46, 0.30)       # m; inside the wrist camera's view at home

HOME_Q = np.deg2rad(HOME_Q_DEG)
DROP_Q = np.deg2rad(DROP_Q_DEG)
