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


def tilt_towards(up: np.ndarray) -> str:
    """The tilt that stands the scan direction ``up`` (3,) up, as a name ``orientation_matrix`` takes:
    ``"up(x,y,z)"``, the unit direction to 4 decimals (a tilt between the named ones, found from a body)."""
    u = np.asarray(up, np.float64) / np.linalg.norm(up)
    return "up({:.4f},{:.4f},{:.4f})".format(*(u + 0.0))  # + 0.0: no "-0.0000"


def tilt_matrix(tilt: str) -> np.ndarray:
    """(3, 3) the turn of a tilt: a ``TILTS`` name, or ``tilt_towards``'s ``"up(x,y,z)"``."""
    if tilt in TILTS:
        return TILTS[tilt]
    if tilt.startswith("up(") and tilt.endswith(")"):
        return upright_turn(np.array([float(x) for x in tilt[3:-1].split(",")]))
    raise ValueError(f"unknown tilt {tilt!r}: one of {sorted(TILTS)} or 'up(x,y,z)'")


def principal_tilts(points: np.ndarray, min_angle: float = np.radians(20.0), upward_only: bool = False) -> list[str]:
    """The two tilts (``tilt_towards``, one per sign) standing up the scan's principal axis, the direction of
    most spread of ``points`` (N, 3): a person lying, leaping or diving is longest from head to feet. None
    (``[]``) where that axis lies within ``min_angle`` (radians) of a named tilt's, which stands it up already.
    ``upward_only``: only the one whose head end points up the scan (+Y, the user's up), not upside down."""
    centred = np.asarray(points, np.float64) - np.mean(points, axis=0)
    axis = np.linalg.eigh(centred.T @ centred)[1][:, -1]
    named = np.array(list(TILT_AXES.values()))
    if np.max(np.abs(named @ axis)) >= np.cos(min_angle):
        return []
    if upward_only:
        return [tilt_towards(axis if axis[1] >= 0 else -axis)]
    return [tilt_towards(axis), tilt_towards(-axis)]


def scan_up(rot: np.ndarray) -> np.ndarray:
    """(3,) the scan direction an orientation ``rot`` (``orientation_matrix``) stands up: the one it turns onto +Y."""
    return np.asarray(rot)[1]


def orientation_matrix(yaw: float, tilt: str = "upright") -> np.ndarray:
    """(3, 3) the turn a scan's normalised points get before the network (``points @ R.T``): the tilt, then
    the yaw about +Y."""
    return yaw_matrix(yaw) @ tilt_matrix(tilt)
