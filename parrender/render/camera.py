"""Camera, frusta, stereo, camera paths: the one place where the pipeline's matrices are made.

Conventions
-----------
* Right-handed world, OpenGL eye space: the camera looks down -Z with +Y up. Matrices are
  (4, 4) float64 numpy arrays acting on column vectors (``p_eye = V @ p``); they are rounded to
  float32 only when handed to GL, so that far-off cameras and tiny sub-frusta keep their precision
  until the last step.
* Positions are in the tree's *normalized* model space (the model fits the [-1, 1] box).
* Projections are conventional GL projections (NDC y up). The renderer alone flips Y so that GL's
  bottom-up memory rows come out as the image's top-down rows; nothing here knows about that.
* Pixel rectangles ``(x, y, w, h)`` use the image convention: ``y`` counts rows from the top.
* Euler angles (degrees) give ``R = Rx(x) @ Ry(y) @ Rz(z)``, the order in which eqPly's
  ``FrameData`` composes ``rotateX``, ``rotateY``, ``rotateZ``.
"""

from __future__ import annotations

import math
import os
import stat
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

DEFAULT_FOV_Y_DEG = 45.0
DEFAULT_DISTANCE = 3.2
"""Spin/orbit distance: a model filling the [-1, 1] box (radius <= sqrt 3) stays mostly in a 45 deg view."""
DEFAULT_EYE_BASE = 0.05
"""Interocular distance in normalized model units (the model spans 2); Equalizer's default eye base."""

NEAR_FAR_MARGIN = 1e-3
"""Relative padding of the fitted near/far planes (of the sphere radius), so rounding never clips the bounding sphere."""
MIN_NEAR_RATIO = 1e-3
"""Perspective near plane is never closer than ``far * MIN_NEAR_RATIO`` (camera inside the bounding sphere)."""
MIN_DEPTH_RANGE = 1e-6
"""Near and far are at least ``2 * MIN_DEPTH_RANGE * depth`` apart. A camera 1e17 radii away
would otherwise get ``near == far`` in float64 (a degenerate frustum). The floor only widens the
range (it never clips), and only for a model smaller than 1e-6 of its distance: under a pixel
unless the field of view is below about 1e-4 degrees."""
MAX_GL_COORDINATE = 1e30
"""Largest matrix entry ``frame_matrices`` hands on: GL gets float32 matrices (max 3.4e38) and the
perspective depth terms grow like ``distance / MIN_DEPTH_RANGE``, so a camera farther than about
1e24 model units from the model cannot be drawn and is refused with a clear error."""


# --------------------------------------------------------------------------- small matrix helpers


def _vec3(value, name: str) -> tuple[float, float, float]:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


def _tame(v: np.ndarray) -> np.ndarray | None:
    """``v`` rescaled into a range where its norm neither overflows nor underflows (None if zero).

    The plain norm of (1e300, 0, 0) overflows and that of (1e-300, 0, 0) underflows to zero;
    ordinary vectors are returned unchanged, so their rounding is what it always was.
    """
    peak = float(np.abs(v).max())
    if peak == 0.0 or not math.isfinite(peak):
        return None
    return v / peak if not 1e-150 < peak < 1e150 else v


def translation_matrix(offset) -> np.ndarray:
    """4x4 translation by ``offset`` (3,)."""
    m = np.eye(4)
    m[:3, 3] = offset
    return m


def euler_matrix(rotation_deg) -> np.ndarray:
    """4x4 rotation ``Rx(x) @ Ry(y) @ Rz(z)`` for Euler angles in degrees."""
    ax, ay, az = np.radians(np.asarray(rotation_deg, dtype=np.float64))
    cx, sx, cy, sy, cz, sz = (
        math.cos(ax),
        math.sin(ax),
        math.cos(ay),
        math.sin(ay),
        math.cos(az),
        math.sin(az),
    )
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    m = np.eye(4)
    m[:3, :3] = rx @ ry @ rz
    return m


def look_at(position, target, up) -> np.ndarray:
    """4x4 view matrix of a camera at ``position`` looking at ``target`` (gluLookAt)."""
    eye = np.asarray(position, dtype=np.float64)
    forward = _tame(np.asarray(target, dtype=np.float64) - eye)
    if forward is None:
        raise ValueError("camera position and target coincide")
    forward /= np.linalg.norm(forward)
    up_v = _tame(np.asarray(up, dtype=np.float64))
    if up_v is None:
        up_v = np.zeros(3)  # a zero up vector: pick a perpendicular one below
    side = np.cross(forward, up_v)
    if np.linalg.norm(side) < 1e-12 * max(np.linalg.norm(up_v), 1e-300):
        # up parallel to the view direction: any perpendicular up gives a valid (if arbitrary) roll
        alt = np.array([0.0, 0.0, 1.0]) if abs(forward[1]) > 0.9 else np.array([0.0, 1.0, 0.0])
        side = np.cross(forward, alt)
    side /= np.linalg.norm(side)
    true_up = np.cross(side, forward)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = side, true_up, -forward
    m[:3, 3] = -m[:3, :3] @ eye
    return m


# --------------------------------------------------------------------------- camera


@dataclass(frozen=True)
class Camera:
    """A look-at camera plus the model's rotation, in normalized model space.

    ``projection`` is 'perspective' (vertical field of view ``fov_y_deg``) or 'orthographic'
    (``ortho_height`` model units visible vertically). ``model_rotation_deg`` (Euler degrees, see
    module docstring) rotates the model about its centre before viewing: eqPly's model rotation
    and the camera path's pre-rotation.
    """

    position: tuple[float, float, float] = (0.0, 0.0, DEFAULT_DISTANCE)
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    fov_y_deg: float = DEFAULT_FOV_Y_DEG
    projection: str = "perspective"
    ortho_height: float = 2.5
    model_rotation_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("position", "target", "up", "model_rotation_deg"):
            object.__setattr__(self, name, _vec3(getattr(self, name), name))
        if self.projection not in ("perspective", "orthographic"):
            raise ValueError(f"projection must be 'perspective' or 'orthographic', got {self.projection!r}")
        if not 0.0 < float(self.fov_y_deg) < 180.0:
            raise ValueError(f"fov_y_deg must be in (0, 180), got {self.fov_y_deg}")
        if not float(self.ortho_height) > 0.0:
            raise ValueError(f"ortho_height must be > 0, got {self.ortho_height}")
        if self.position == self.target:
            raise ValueError("camera position and target coincide")
        object.__setattr__(self, "fov_y_deg", float(self.fov_y_deg))
        object.__setattr__(self, "ortho_height", float(self.ortho_height))

    @property
    def orthographic(self) -> bool:
        """True for an orthographic projection."""
        return self.projection == "orthographic"

    @property
    def focal_distance(self) -> float:
        """Distance from the camera to its target: where stereo frusta converge."""
        return math.hypot(*np.subtract(self.target, self.position))  # hypot: no overflow for far cameras

    def view_matrix(self) -> np.ndarray:
        """4x4 float64 world-to-eye matrix (without the model rotation)."""
        return look_at(self.position, self.target, self.up)

    def model_matrix(self) -> np.ndarray:
        """4x4 float64 model rotation about the origin (the normalized model's centre)."""
        return euler_matrix(self.model_rotation_deg)

    @classmethod
    def orbit(
        cls,
        azimuth_deg: float,
        elevation_deg: float,
        distance: float = DEFAULT_DISTANCE,
        target=(0.0, 0.0, 0.0),
        fov_y_deg: float = DEFAULT_FOV_Y_DEG,
        **kwargs,
    ) -> Camera:
        """A camera on a sphere around ``target``: azimuth about +Y (0 = on +Z), elevation towards +Y.

        The up vector is the sphere's local "north", so the poles (elevation +-90) stay well defined.
        Extra keyword arguments go to the ``Camera`` constructor (projection, model rotation...).
        """
        if not distance > 0.0:
            raise ValueError(f"distance must be > 0, got {distance}")
        az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
        direction = np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
        up = np.array([-math.sin(el) * math.sin(az), math.cos(el), -math.sin(el) * math.cos(az)])
        tgt = np.asarray(_vec3(target, "target"))
        return cls(
            position=tuple(tgt + distance * direction),
            target=tuple(tgt),
            up=tuple(up),
            fov_y_deg=fov_y_deg,
            **kwargs,
        )


# --------------------------------------------------------------------------- frusta


@dataclass(frozen=True)
class Frustum:
    """A view volume in eye space, glFrustum/glOrtho style: the near-plane window and the depth range.

    For a perspective frustum ``left..top`` lie on the near plane; for an orthographic one they are
    the view window itself.
    """

    left: float
    right: float
    bottom: float
    top: float
    near: float
    far: float
    orthographic: bool = False

    def __post_init__(self) -> None:
        if not (self.right > self.left and self.top > self.bottom and self.far > self.near):
            raise ValueError(f"degenerate frustum {self}")
        if not self.orthographic and not self.near > 0.0:
            raise ValueError(f"a perspective frustum needs near > 0, got {self.near}")

    def matrix(self) -> np.ndarray:
        """4x4 float64 projection matrix (glFrustum or glOrtho), NDC y up, z in [-1, 1]."""
        l, r, b, t, n, f = self.left, self.right, self.bottom, self.top, self.near, self.far
        m = np.zeros((4, 4))
        if self.orthographic:
            m[0, 0], m[0, 3] = 2.0 / (r - l), -(r + l) / (r - l)
            m[1, 1], m[1, 3] = 2.0 / (t - b), -(t + b) / (t - b)
            m[2, 2], m[2, 3] = -2.0 / (f - n), -(f + n) / (f - n)
            m[3, 3] = 1.0
        else:
            m[0, 0], m[0, 2] = 2.0 * n / (r - l), (r + l) / (r - l)
            m[1, 1], m[1, 2] = 2.0 * n / (t - b), (t + b) / (t - b)
            m[2, 2], m[2, 3] = -(f + n) / (f - n), -2.0 * f * n / (f - n)
            m[3, 2] = -1.0
        return m


def _sphere_of(tree_or_sphere) -> tuple[np.ndarray, float]:
    if hasattr(tree_or_sphere, "node_center"):
        tree = tree_or_sphere
        if tree.node_count == 0:
            return np.zeros(3), 1.0
        return np.asarray(tree.node_center[0], dtype=np.float64), float(tree.node_radius[0])
    center, radius = tree_or_sphere
    return np.asarray(_vec3(center, "sphere center")), float(radius)


def fit_near_far(
    view_matrix,
    sphere_center,
    sphere_radius,
    orthographic: bool = False,
    min_near_ratio: float = MIN_NEAR_RATIO,
) -> tuple[float, float]:
    """Near/far planes that just enclose a bounding sphere as seen through ``view_matrix``.

    The planes are ``d -+ r`` (``d`` = the sphere centre's distance along the view axis, ``r`` the
    radius scaled by the view's largest axis scale), padded by ``NEAR_FAR_MARGIN * r``. Fitting every
    frame keeps the depth buffer's precision on the model instead of a fixed 0.01..1000.

    Perspective: when the camera is inside (or close to) the sphere ``d - r`` would be <= 0; then
    near = ``far * min_near_ratio`` (default 1e-3). That ratio bounds the depth precision lost: at
    the far plane one depth step (2^-24) spans about ``far * 2^-24 / min_near_ratio`` = 6e-5 far, still
    fine for z-compositing, while geometry closer than 0.1 % of far to the eye is clipped (it would
    fill the screen anyway). A sphere entirely behind the camera gives an arbitrary valid range (the
    frame is empty). Orthographic: near may be negative (the volume may extend behind the camera).
    However far the camera, the planes stay at least ``MIN_DEPTH_RANGE`` of the distance from the
    sphere's centre, so ``near < far`` holds in float64.
    All workers rendering one frame use the same sphere (the whole model's), hence the same planes
    and comparable depth values.
    """
    view = np.asarray(view_matrix, dtype=np.float64)
    center_eye = view[:3, :3] @ np.asarray(sphere_center, dtype=np.float64) + view[:3, 3]
    scale = float(np.linalg.norm(view[:3, :3], axis=0).max())
    radius = max(float(sphere_radius) * scale, 1e-12)
    depth = -float(center_eye[2])
    pad = NEAR_FAR_MARGIN * radius
    near, far = depth - radius - pad, depth + radius + pad
    floor = abs(depth) * MIN_DEPTH_RANGE
    if radius + pad < floor:
        near, far = depth - floor, depth + floor
    if orthographic:
        return near, far
    if far <= 0.0:
        return radius * min_near_ratio, radius
    return max(near, far * min_near_ratio), far


def frame_frustum(
    camera: Camera,
    width: int,
    height: int,
    near: float,
    far: float,
    eye: float = 0.0,
    focal_distance: float | None = None,
) -> Frustum:
    """The full-frame frustum of ``camera`` for a ``width`` x ``height`` output.

    ``eye`` is the eye's offset along the camera's x axis (stereo, see ``stereo_eye``): the window
    is shifted by ``-eye`` at ``focal_distance`` (default: the camera's distance to its target) so
    both eyes' frusta share one window there (asymmetric off-axis frusta, zero parallax at the
    focal plane). Orthographic projections have no parallax; shifting the window by ``-eye`` keeps
    both eyes' images identical to the mono one.
    """
    if width <= 0 or height <= 0:
        raise ValueError(f"size must be positive, got {width}x{height}")
    aspect = width / height
    if camera.orthographic:
        half_h = camera.ortho_height / 2.0
        half_w = half_h * aspect
        shift = 0.0  # eye offset and window shift cancel exactly
        return Frustum(-half_w + shift, half_w + shift, -half_h, half_h, near, far, True)
    half_h = near * math.tan(math.radians(camera.fov_y_deg) / 2.0)
    half_w = half_h * aspect
    focal = camera.focal_distance if focal_distance is None else float(focal_distance)
    if not focal > 0.0:
        raise ValueError(f"focal_distance must be > 0, got {focal}")
    shift = -eye * near / focal
    return Frustum(-half_w + shift, half_w + shift, -half_h, half_h, near, far, False)


def sub_frustum(frustum: Frustum, full_width: int, full_height: int, viewport: Sequence[int]) -> Frustum:
    """The part of ``frustum`` that projects onto pixel rectangle ``viewport`` of the full output.

    ``viewport = (x, y, w, h)`` in pixels of the ``full_width`` x ``full_height`` output, ``y`` from
    the top row. The result is exactly the corresponding sub-rectangle of the window (same near/far),
    so a tile rendered alone with it covers the same pixels as that region of the full frame.
    """
    x, y, w, h = (int(v) for v in viewport)
    if w <= 0 or h <= 0 or x < 0 or y < 0 or x + w > full_width or y + h > full_height:
        raise ValueError(f"viewport {tuple(viewport)} is not inside the {full_width}x{full_height} output")
    # each edge comes from one formula of its pixel index, so neighbouring tiles share their edges
    # bit for bit; the far edges use the full frustum's value (l + sx * W may round away from r)
    sx = (frustum.right - frustum.left) / full_width
    sy = (frustum.top - frustum.bottom) / full_height
    left = frustum.left + sx * x
    right = frustum.left + sx * (x + w) if x + w < full_width else frustum.right
    top = frustum.top - sy * y
    bottom = frustum.top - sy * (y + h) if y + h < full_height else frustum.bottom
    return Frustum(left, right, bottom, top, frustum.near, frustum.far, frustum.orthographic)


def stereo_eye(camera: Camera, eye: str, eye_base: float = DEFAULT_EYE_BASE) -> tuple[np.ndarray, float]:
    """The view matrix of one eye and its offset along the camera's x axis.

    'left' sits at ``-eye_base / 2``, 'right' at ``+eye_base / 2``, 'mono' at 0. Pass the offset as
    ``frame_frustum(..., eye=offset)``: the eyes are translated, not toed in, and the asymmetric
    frusta converge at the focal distance (the parallel-axis off-axis method, no vertical parallax).
    The returned view excludes the model rotation.
    """
    offsets = {"left": -0.5, "right": 0.5, "mono": 0.0}
    if eye not in offsets:
        raise ValueError(f"eye must be 'left', 'right' or 'mono', got {eye!r}")
    shift = offsets[eye] * float(eye_base)
    return translation_matrix((-shift, 0.0, 0.0)) @ camera.view_matrix(), shift


# --------------------------------------------------------------------------- per-frame matrices


@dataclass(frozen=True, eq=False)
class FrameMatrices:
    """Everything a renderer needs to draw one task of one frame.

    ``view`` (4x4 float64) maps normalized model coordinates to eye space and includes the model
    rotation; ``projection`` (4x4 float64) is the task's (possibly tile-) projection, NDC y up;
    ``near``/``far`` are the whole model's fitted planes (equal for every task of a frame).
    ``frustum`` is the task's frustum, ``size`` the task's pixel size, ``viewport`` its rectangle in
    the full output (None for the full frame), ``full_size`` the full output's size and
    ``full_projection`` the full frame's projection. Culling and the ROI use ``projection``; the
    renderer draws a tile with ``full_projection`` and a GL viewport offset by the tile's origin,
    so every vertex is transformed bit-identically to the full frame (see ``Renderer.render``).
    """

    view: np.ndarray
    projection: np.ndarray
    near: float
    far: float
    frustum: Frustum | None = None
    size: tuple[int, int] | None = None
    viewport: tuple[int, int, int, int] | None = None
    full_size: tuple[int, int] | None = None
    full_projection: np.ndarray | None = None
    jitter: tuple[float, float] = (0.0, 0.0)  # the sample offset both projections carry (pixels)

    @property
    def view_proj(self) -> np.ndarray:
        """``projection @ view`` (float64), the matrix culling tests boxes against."""
        return self.projection @ self.view


def frame_matrices(
    camera: Camera,
    tree_or_sphere,
    width: int,
    height: int,
    viewport=None,
    eye: str = "mono",
    eye_base: float = DEFAULT_EYE_BASE,
    focal_distance: float | None = None,
    jitter=(0.0, 0.0),
) -> FrameMatrices:
    """The matrices of one frame (``viewport=None``) or of one tile of it, for one eye.

    ``tree_or_sphere`` is a KdTree (its root's bounding sphere is used) or ``(center, radius)``.
    Near/far are fitted to the whole model for the full frame, so every tile and every DB range of
    the frame gets the same depth mapping. ``viewport = (x, y, w, h)`` (pixels, y from the top)
    selects a tile via ``sub_frustum``. This is the only place the pipeline's matrices are made.
    A camera so far away that a matrix entry would exceed ``MAX_GL_COORDINATE`` raises ``ValueError``.

    ``jitter = (dx, dy)`` moves every pixel's sample point by that many pixels of the full output
    (x right, y down: the image convention), for sub-pixel anti-aliasing and subpixel compounds:
    the image is translated by ``-jitter`` in NDC, after the projection, so a tile and the full
    frame move alike and ``(0, 0)`` leaves the matrices bit for bit as without it.
    """
    width, height = int(width), int(height)
    center, radius = _sphere_of(tree_or_sphere)
    eye_view, shift = stereo_eye(camera, eye, eye_base)
    view = eye_view @ camera.model_matrix()
    near, far = fit_near_far(view, center, radius, orthographic=camera.orthographic)
    frustum = frame_frustum(camera, width, height, near, far, eye=shift, focal_distance=focal_distance)
    size = (width, height)
    full_projection = frustum.matrix()
    vp = None
    if viewport is not None:
        vp = tuple(int(v) for v in viewport)
        frustum = sub_frustum(frustum, width, height, vp)
        size = (vp[2], vp[3])
    projection = frustum.matrix()
    dx, dy = (float(v) for v in jitter)
    if not (math.isfinite(dx) and math.isfinite(dy)):
        raise ValueError(f"jitter must be finite pixels, got {tuple(jitter)}")
    full_projection = jitter_projection(full_projection, (dx, dy), (width, height))
    projection = jitter_projection(projection, (dx, dy), size)
    peak = max(float(np.abs(m).max()) for m in (view, projection, full_projection))
    if not peak <= MAX_GL_COORDINATE:  # also catches NaN
        distance = math.hypot(*(view[:3, :3] @ center + view[:3, 3]))  # hypot: no overflow at 1e300
        raise ValueError(
            f"the camera is {distance:.3g} model units from the model's centre: its matrices "
            f"would overflow GL's float32 (limit {MAX_GL_COORDINATE:g}); move the camera closer"
        )
    return FrameMatrices(
        view=view,
        projection=projection,
        near=near,
        far=far,
        frustum=frustum,
        size=size,
        viewport=vp,
        full_size=(width, height),
        full_projection=full_projection,
        jitter=(dx, dy),
    )


def jitter_projection(projection: np.ndarray, jitter, size) -> np.ndarray:
    """``projection`` with every sample point of its ``size = (w, h)`` image moved by ``jitter``
    pixels (x right, y down): the image translated by ``-jitter`` in NDC (``x' = x + tx * w_clip``).
    Zero jitter returns ``projection`` itself."""
    dx, dy = (float(v) for v in jitter)
    if dx == 0.0 and dy == 0.0:
        return projection
    shift = np.eye(4)
    shift[0, 3], shift[1, 3] = -2.0 * dx / size[0], 2.0 * dy / size[1]
    return shift @ projection


# --------------------------------------------------------------------------- animation


def fit_distance(tree_or_sphere, aspect: float = 1.0, fov_y_deg: float = DEFAULT_FOV_Y_DEG) -> float:
    """Orbit distance (from the origin) at which the bounding sphere just fills the view.

    The sphere (a tree's root sphere, or ``(center, radius)``) touches the narrower of the view's
    two sides (``aspect`` = width / height), so it stays whole at every orbit angle. The model
    is normalized about the origin, where orbits aim; the sphere centre's offset from it (float32
    rounding, at most) is added so the fit stays conservative.
    """
    center, radius = _sphere_of(tree_or_sphere)
    if not (math.isfinite(radius) and radius > 0.0):
        return DEFAULT_DISTANCE
    half_y = math.radians(fov_y_deg) / 2.0
    half_x = math.atan(math.tan(half_y) * float(aspect))
    return radius / math.sin(min(half_y, half_x)) + float(np.linalg.norm(center))


def spin_camera(
    frame: int,
    frames_per_turn: int = 360,
    distance: float = DEFAULT_DISTANCE,
    elevation: float = 20.0,
    fov_y_deg: float = DEFAULT_FOV_Y_DEG,
) -> Camera:
    """The default animation: orbit the model once every ``frames_per_turn`` frames.

    Front ends pass ``distance = fit_distance(tree, aspect)`` so the model fills the view;
    ``DEFAULT_DISTANCE`` is the fixed fallback for callers without a model at hand.
    """
    if frames_per_turn <= 0:
        raise ValueError(f"frames_per_turn must be > 0, got {frames_per_turn}")
    return Camera.orbit(
        360.0 * (frame % frames_per_turn) / frames_per_turn, elevation, distance, fov_y_deg=fov_y_deg
    )


class CameraPathError(ValueError):
    """A camera path file that cannot be parsed; the message names the file and line."""


@dataclass(frozen=True)
class CameraPath:
    """An eqPly camera path: keyframes interpolated linearly, looping.

    ``frames[k]`` is the cumulative frame number of step ``k`` (each step adds max(its count, 1),
    as eqPly does); ``translations`` and ``rotations_deg`` are (n, 3) float64. The view at a step is
    ``R(rotation) @ T(translation) @ R(model_rotation)``, eqPly's ``rotation * translate * model``;
    the rotations are stored already remapped the way eqPly's loader reads them (see
    ``load_camera_path``).
    """

    model_rotation_deg: tuple[float, float, float]
    frames: np.ndarray
    translations: np.ndarray
    rotations_deg: np.ndarray
    fov_y_deg: float = DEFAULT_FOV_Y_DEG
    source: str = "<path>"

    @property
    def loop_frames(self) -> int:
        """Frames in one loop (the path jumps from its last step back to its first)."""
        return int(self.frames[-1] - self.frames[0]) if len(self.frames) > 1 else 1

    def pose_at(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """(translation, rotation_deg) at ``frame`` (frame 0 = the first step; loops)."""
        if len(self.frames) == 1:
            return self.translations[0].copy(), self.rotations_deg[0].copy()
        t = float(self.frames[0] + (int(frame) % self.loop_frames))
        k = int(np.searchsorted(self.frames, t, side="right")) - 1
        k = min(max(k, 0), len(self.frames) - 2)
        f0, f1 = float(self.frames[k]), float(self.frames[k + 1])
        a = (t - f0) / (f1 - f0)
        trans = self.translations[k] * (1.0 - a) + self.translations[k + 1] * a
        rot = self.rotations_deg[k] * (1.0 - a) + self.rotations_deg[k + 1] * a
        return trans, rot

    def view_at(self, frame: int) -> np.ndarray:
        """4x4 float64 view matrix (without the model rotation) at ``frame``."""
        trans, rot = self.pose_at(frame)
        return euler_matrix(rot) @ translation_matrix(trans)

    def camera_at(self, frame: int) -> Camera:
        """The ``Camera`` at ``frame``; its view matrix equals ``view_at(frame)`` up to rounding."""
        trans, rot = self.pose_at(frame)
        basis = euler_matrix(rot)[:3, :3]  # rows: camera x, y, z axes in world coordinates
        position = -trans
        forward = -basis[2]
        # the target (and so the stereo focal distance) is the model centre's depth along the view axis
        focal = float(np.dot(-position, forward))
        if focal <= 1e-9:
            focal = max(float(np.linalg.norm(position)), 1.0)
        return Camera(
            position=tuple(position),
            target=tuple(position + focal * forward),
            up=tuple(basis[1]),
            fov_y_deg=self.fov_y_deg,
            model_rotation_deg=self.model_rotation_deg,
        )


MAX_CAMERA_PATH_BYTES = 1 << 20
"""Largest camera path file read (as for configs): eqPly's paths are a few kilobytes."""
MAX_CAMERA_PATH_STEPS = 65536
"""Most steps of one camera path (each holds 7 numbers in memory several times over while it loads)."""
MAX_CAMERA_STEP_FRAMES = 1_000_000_000
"""Largest frame count of one step; with at most ``MAX_CAMERA_PATH_STEPS`` steps the total stays far
inside int64 (a count of 2**63 or more would overflow it)."""


def _read_camera_path_text(path: Path) -> str:
    """The text of the camera path file ``path``: a regular file of at most ``MAX_CAMERA_PATH_BYTES``
    bytes of UTF-8, or a ``CameraPathError`` saying which limit it breaks."""
    try:
        # O_NONBLOCK: opening a FIFO must not wait for a writer (it is then refused as not regular)
        with os.fdopen(os.open(path, os.O_RDONLY | os.O_NONBLOCK), "rb") as f:
            if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):
                raise CameraPathError(f"{path}: cannot read camera path (not a regular file)")
            raw = f.read(MAX_CAMERA_PATH_BYTES + 1)
    except OSError as exc:
        raise CameraPathError(f"{path}: cannot read camera path ({exc.strerror or exc})") from None
    if len(raw) > MAX_CAMERA_PATH_BYTES:
        raise CameraPathError(f"{path}: larger than {MAX_CAMERA_PATH_BYTES} bytes; not a camera path")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise CameraPathError(f"{path}: not a text camera path (byte {exc.start} is not UTF-8)") from None


def load_camera_path(path, fov_y_deg: float = DEFAULT_FOV_Y_DEG) -> CameraPath:
    """Read an eqPly camera path file.

    Format: whitespace-separated numbers; the first three are the model pre-rotation in degrees;
    then groups of seven: frames since the previous step, position (a translation applied to the
    model, eqPly's camera "position"; (0, 0, -3) puts the model 3 units in front of the camera), and
    rotation x y z in degrees. Like eqPly's loader the file rotation ``(rx, ry, rz)`` is applied as
    ``(-ry, rx, rz)``, so paths recorded for eqPly replay identically. ``#`` starts a comment.
    Errors name the file and line.
    """
    path = Path(path)
    text = _read_camera_path_text(path)
    numbers: list[tuple[float, int]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        for token in line.split("#", 1)[0].split():
            try:
                value = float(token)
            except ValueError:
                raise CameraPathError(f"{path}:{lineno}: not a number: {token!r}") from None
            if not math.isfinite(value):
                raise CameraPathError(f"{path}:{lineno}: not a finite number: {token!r}")
            numbers.append((value, lineno))
            if len(numbers) > 3 + 7 * MAX_CAMERA_PATH_STEPS:
                raise CameraPathError(
                    f"{path}:{lineno}: more than {MAX_CAMERA_PATH_STEPS} camera steps; not a camera path"
                )
    if len(numbers) < 3:
        raise CameraPathError(f"{path}:1: expected the model pre-rotation (3 numbers) first")
    if len(numbers) == 3:
        raise CameraPathError(f"{path}:{numbers[-1][1]}: no camera steps after the model pre-rotation")
    body = numbers[3:]
    if len(body) % 7:
        lineno = body[len(body) // 7 * 7][1]
        raise CameraPathError(
            f"{path}:{lineno}: incomplete step: expected 7 numbers "
            f"(frames, position x y z, rotation x y z), got {len(body) % 7}"
        )
    frames, trans, rots = [], [], []
    total = 0
    for s in range(0, len(body), 7):
        vals = [v for v, _ in body[s : s + 7]]
        lineno = body[s][1]
        if not 0 <= vals[0] <= MAX_CAMERA_STEP_FRAMES or vals[0] != int(vals[0]):
            raise CameraPathError(
                f"{path}:{lineno}: frame count must be a non-negative integer up to {MAX_CAMERA_STEP_FRAMES}, "
                f"got {vals[0]:g}"
            )
        total += max(int(vals[0]), 1)
        frames.append(total)
        trans.append(vals[1:4])
        rots.append([-vals[5], vals[4], vals[6]])
    return CameraPath(
        model_rotation_deg=tuple(v for v, _ in numbers[:3]),
        frames=np.asarray(frames, dtype=np.int64),
        translations=np.asarray(trans, dtype=np.float64),
        rotations_deg=np.asarray(rots, dtype=np.float64),
        fov_y_deg=fov_y_deg,
        source=str(path),
    )
