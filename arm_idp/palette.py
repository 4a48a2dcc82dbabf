"""One colour per role, shared by the video (MuJoCo view, C-space panel, legend) and the figures:
matplotlib's tab10 hues, so a figure and a video frame of the same scene agree. Imports nothing,
so the learning side's figures and the motion stage's video both read it without crossing layers.
"""
from __future__ import annotations

RGB = tuple[int, int, int]

START: RGB = (31, 119, 180)
GOAL: RGB = (44, 160, 44)
PATH: RGB = (255, 127, 14)
OBSTACLE: RGB = (70, 70, 78)
ARM: RGB = (148, 103, 189)
COLLISION: RGB = (214, 39, 40)  # an arm-obstacle contact, or a policy's move into an obstacle
FREE: RGB = (240, 240, 240)

# (label, colour) in the order legends list them
LEGEND: tuple[tuple[str, RGB], ...] = (
    ("start", START), ("goal", GOAL), ("path", PATH), ("obstacle", OBSTACLE), ("arm", ARM),
    ("contact / blocked", COLLISION))


def tint(colour: RGB, amount: float = 0.45) -> RGB:
    """`colour` mixed with white (amount = share of the colour kept): a light fill of the role."""
    return tuple(int(round(255 - amount * (255 - c))) for c in colour)  # type: ignore[return-value]


def rgba(colour: RGB, alpha: float = 1.0) -> tuple[float, float, float, float]:
    """0..1 RGBA of a role colour (MuJoCo geoms, matplotlib)."""
    return (colour[0] / 255, colour[1] / 255, colour[2] / 255, alpha)
