"""The view's keys (eqPly's) and mouse, once: the session's dispatch, the protocol's check and the page's help."""

from __future__ import annotations

from dataclasses import dataclass

IDLE_AA_SAMPLES = 16
"""Samples idle anti-aliasing accumulates per still view (``i``): 16 reach about 55 dB against the
64-sample ground truth (see the README's trade study) in about a second at the default size."""


@dataclass(frozen=True)
class KeyAction:
    """One entry of the key table: what the help says, and the session method that runs."""

    help: str
    method: str


KEY_TABLE: dict[str, KeyAction] = {
    "s": KeyAction(
        "statistics overlay on/off (per-worker draw / readback / composite, frame rate)", "toggle_overlay"
    ),
    "d": KeyAction("demo colours on/off (each worker's part in its own colour)", "toggle_demo"),
    "f": KeyAction("freeze load balancing", "freeze_balance"),
    "F": KeyAction("unfreeze load balancing", "unfreeze_balance"),
    " ": KeyAction("reset the camera", "reset_camera"),
    "o": KeyAction("orthographic / perspective", "toggle_ortho"),
    "r": KeyAction("cycle shading (phong, flat, gouraud)", "cycle_shading"),
    "q": KeyAction("lower JPEG quality", "lower_quality"),
    "Q": KeyAction("raise JPEG quality", "raise_quality"),
    "i": KeyAction(
        f"idle anti-aliasing on/off ({IDLE_AA_SAMPLES} samples while the camera holds still)",
        "idle_antialiasing",
    ),
    "h": KeyAction("help on/off", "toggle_help"),
}
"""Every key of the view, once: the page's help and the protocol's accepted keys come from it."""


def help_lines() -> list[str]:
    """The help text, one line per key, plus the mouse."""
    names = {" ": "space"}
    return ["left drag: orbit (trackball)", "right or middle drag: pan", "wheel: zoom"] + [
        f"{names.get(key, key)}: {action.help}" for key, action in KEY_TABLE.items()
    ]
