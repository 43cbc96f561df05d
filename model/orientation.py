"""Which way a scan is turned before the network sees it: a tilt that stands the person up, then a yaw.

The field was trained on people standing on their feet (any yaw, leaning ~7 degrees at most,
``model.train.TILT_SD``), so a scan goes to it turned so that the person is upright. A tilt names the scan
direction that becomes +Y: the scan's own up, or one of its four horizontal axes (a person lying, leaping or
diving with the head that way). Pure functions of arrays; the normalised and metric frames of
``model.pipeline`` differ by a scale and a shift only, so a turn is the same in both.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from model.synthetic import yaw_matrix

# The scan direction each tilt stands up: the scan's up and its four horizontal axes. Diagonals between the
# axes (a person lying 45 degrees from both, who reaches the network leaning 45 degrees under either) were
# tried in session 25: a synthetic body lying at 45 degrees went from 89 cm mean vertex error to 1.4 cm, realval
# clean was unchanged (3.90 cm), but realval partial got worse (11.96 -> 13.46 cm: on single views the extra
# tilts push the right one out of the 4 best-screened, shape 10 21.5 -> 45.0; with 6 candidates 32 chose worse,
# 47.8 -> 70.0). Not kept.
TILT_AXES = {
    "upright": (0.0, 1.0, 0.0),
    "x_up": (1.0, 0.0, 0.0), "minus_x_up": (-1.0, 0.0, 0.0), "z_up": (0.0, 0.0, 1.0), "minus_z_up": (0.0, 0.0, -1.0),
}


def upright_turn(up: np.ndarray) -> np.ndarray:
    """(3, 3) the smallest rotation taking the direction ``up`` (3,) onto +Y (about their common normal; half
    a turn about X for -Y)."""
    u = np.asarray(up, np.float64)
    u = u / np.linalg.norm(u)
    axis = np.cross(u, [0.0, 1.0, 0.0])
    s, c = float(np.linalg.norm(axis)), float(u[1])
    if s < 1e-9:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    return Rotation.from_rotvec(axis / s * np.arctan2(s, c)).as_matrix()


# (3, 3) turn of each tilt, applied to the normalised scan before the yaw ("upright" is the identity).
TILTS = {name: upright_turn(axis) for name, axis in TILT_AXES.items()}


def orientation_matrix(yaw: float, tilt: str = "upright") -> np.ndarray:
    """(3, 3) the turn a scan's normalised points get before the network (``points @ R.T``): the tilt, then
    the yaw about +Y."""
    return yaw_matrix(yaw) @ TILTS[tilt]
