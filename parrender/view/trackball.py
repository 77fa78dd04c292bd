"""The camera a pointer steers: a virtual trackball around a target, pan, zoom, orthographic.

The trackball is a rotation matrix, not azimuth/elevation angles, so dragging over the poles
neither flips nor locks (an orbit in angles does at elevation +-90). A horizontal drag turns
about the view's up axis and a vertical drag about its side axis, each by ``DEG_PER_PIXEL``
of the drag, like eqPly's ``Channel`` trackball.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from parrender.render.camera import DEFAULT_FOV_Y_DEG, Camera

DEG_PER_PIXEL = 0.4
"""Trackball rotation per pixel of drag: a drag across a 900-pixel-wide view turns the model once."""
ZOOM_PER_NOTCH = 1.1
"""Distance factor per wheel notch (100 units of ``deltaY``, a mouse's notch in Chromium and Firefox)."""
MAX_NOTCHES = 120.0
"""Most wheel notches one event counts (1.1**120 is 93,000x: more than the nearest to the farthest zoom)."""
MIN_DISTANCE, MAX_DISTANCE = 0.05, 1000.0
"""Zoom limits in normalized model units (the model spans 2)."""
MAX_PAN = 100.0
"""How far the target may move from the model's centre, in model units."""


def _rotation(axis: np.ndarray, degrees: float) -> np.ndarray:
    """3x3 rotation by ``degrees`` about unit vector ``axis`` (Rodrigues)."""
    x, y, z = axis
    c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + s * k + (1.0 - c) * (k @ k)


@dataclass
class Trackball:
    """Camera state: ``rotation`` (camera frame in world space, columns side/up/back), ``distance``
    from ``target``, ``orthographic``. ``home`` is where ``reset`` returns to."""

    distance: float
    elevation_deg: float = 20.0
    fov_y_deg: float = DEFAULT_FOV_Y_DEG
    orthographic: bool = False
    target: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))

    def __post_init__(self) -> None:
        self.home_distance = float(self.distance)
        self.reset()

    def reset(self) -> None:
        """Back to the start view: the spin's first frame (azimuth 0, ``elevation_deg``), centred."""
        self.distance = self.home_distance
        self.target = np.zeros(3)
        # tilting the camera up by the elevation is a rotation about the side axis (x)
        self.rotation = _rotation(np.array([1.0, 0.0, 0.0]), -self.elevation_deg)

    def orbit(self, dx: float, dy: float) -> None:
        """Turn the camera around the target by a drag of (``dx``, ``dy``) pixels."""
        side, up = self.rotation[:, 0], self.rotation[:, 1]
        # the camera moves opposite to the drag so the model seems to follow the pointer
        turn = _rotation(up, -dx * DEG_PER_PIXEL) @ _rotation(side, -dy * DEG_PER_PIXEL)
        rotation = turn @ self.rotation
        # re-orthonormalize: thousands of small products drift away from a rotation
        u, _, vt = np.linalg.svd(rotation)
        self.rotation = u @ vt

    def pan(self, dx: float, dy: float, view_height_px: int) -> None:
        """Move the target with a drag of (``dx``, ``dy``) pixels so the point under it follows."""
        units_per_px = self.view_height() / max(int(view_height_px), 1)
        side, up = self.rotation[:, 0], self.rotation[:, 1]
        target = self.target - side * dx * units_per_px + up * dy * units_per_px
        norm = float(np.linalg.norm(target))
        self.target = target if norm <= MAX_PAN else target * (MAX_PAN / norm)

    def zoom(self, wheel_delta: float) -> None:
        """Zoom by a wheel's ``deltaY`` (positive: away)."""
        # one event moves at most MAX_NOTCHES: a hostile delta must not overflow the power
        notches = min(max(float(wheel_delta) / 100.0, -MAX_NOTCHES), MAX_NOTCHES)
        factor = ZOOM_PER_NOTCH**notches
        self.distance = min(max(self.distance * factor, MIN_DISTANCE), MAX_DISTANCE)

    def view_height(self) -> float:
        """Model units the view spans vertically at the target's depth."""
        return 2.0 * self.distance * math.tan(math.radians(self.fov_y_deg) / 2.0)

    def camera(self) -> Camera:
        """The ``Camera`` of this state (orthographic: the same height at the target as perspective)."""
        back, up = self.rotation[:, 2], self.rotation[:, 1]
        position = self.target + back * self.distance
        extra = (
            {"projection": "orthographic", "ortho_height": self.view_height()} if self.orthographic else {}
        )
        return Camera(
            position=tuple(position),
            target=tuple(self.target),
            up=tuple(up),
            fov_y_deg=self.fov_y_deg,
            **extra,
        )
