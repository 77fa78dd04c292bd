"""The cameras the command line asks for: one frame's camera (``render``) or a run's sequence (bench, compare, trade)."""

from __future__ import annotations

from collections.abc import Callable


def read_camera_path(args):
    """The ``--camera-path`` file, loaded (None without one); read once, before the model, so a bad file fails first."""
    from parrender.render.camera import load_camera_path

    return load_camera_path(camera_path_file(args.camera_path)) if args.camera_path is not None else None


def camera_path_file(value):
    """The file ``--camera-path`` names: a path, or the name of a shipped path (``fly-past``), as
    ``-c`` takes a file or a shipped config's name."""
    from pathlib import Path

    from parrender.config import shipped_camera_path

    path = Path(value)
    if path.exists() or path.suffix or len(path.parts) > 1:
        return path
    return shipped_camera_path(str(value))


def camera_from_args(args, tree=None, camera_path=None):
    """The camera of ``--view`` or the loaded ``camera_path`` at ``--frame`` (default: the spin's
    frame, with the bounding sphere of ``tree`` fitted to the ``--size`` view)."""
    from parrender.render.camera import Camera, fit_distance, spin_camera

    if camera_path is not None:
        return camera_path.camera_at(args.frame)
    if args.view is not None:
        azimuth, elevation, distance = args.view
        return Camera.orbit(azimuth, elevation, distance)
    if tree is None:
        return spin_camera(args.frame)
    return spin_camera(args.frame, distance=fit_distance(tree, args.size[0] / args.size[1]))


def camera_sequence(
    camera_path=None, view=None, start: int = 0, fit=None
) -> tuple[Callable[[int], object], str]:
    """``(frame -> Camera, description)``: the eqPly spin, a spin from ``view``, or a camera path.

    Frame numbers may be negative (warm-up frames run before frame 0), so the measured frames are
    the same whatever the warm-up. ``fit = (tree, (width, height))`` puts the default spin at the
    distance where the model's bounding sphere fills the view (``camera.fit_distance``); ``view``
    and camera paths keep their own distances.
    """
    from parrender.render.camera import (
        DEFAULT_DISTANCE,
        Camera,
        CameraPath,
        fit_distance,
        load_camera_path,
        spin_camera,
    )

    first = f", first frame {start}" if start else ""
    if camera_path is not None:
        # a loaded path is used as it is: callers that check the file early do not read it twice
        path = camera_path if isinstance(camera_path, CameraPath) else load_camera_path(camera_path)
        camera_path = path.source
        return (
            lambda f: path.camera_at(start + f)
        ), f"path {camera_path} ({path.loop_frames} frames a loop{first})"
    if view is not None:
        azimuth, elevation, distance = view
        return (
            (lambda f: Camera.orbit(azimuth + (start + f) % 360, elevation, distance)),
            f"spin from azimuth {azimuth:g}, elevation {elevation:g}, distance {distance:g}, 1 deg a frame{first}",
        )
    if fit is None:
        return (lambda f: spin_camera(start + f)), f"spin, 1 deg a frame{first}"
    tree, (width, height) = fit
    distance = fit_distance(tree, width / height) if tree is not None else DEFAULT_DISTANCE
    return (
        lambda f: spin_camera(start + f, distance=distance)
    ), f"spin at distance {distance:.4g} (bounding sphere fitted to the view), 1 deg a frame{first}"
