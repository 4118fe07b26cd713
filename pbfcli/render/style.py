"""The picture's look: colours (RGB in 0..1), lights, and type sizes by image height."""

from __future__ import annotations

# A dark slate studio, a pale floor, water blues.
BACKGROUND_TOP = (0.22, 0.25, 0.30)
BACKGROUND_BOTTOM = (0.05, 0.06, 0.08)
SKY_TOP = (0.44, 0.49, 0.55)     # behind a surface: a slate sky over a dark horizon
SKY_BOTTOM = (0.16, 0.18, 0.21)
FLOOR = (0.30, 0.32, 0.36)
EDGES = (0.78, 0.82, 0.88)
GRID = (0.40, 0.43, 0.48)
OBSTACLE = (0.80, 0.74, 0.66)
TEXT = (0.93, 0.95, 0.97)
CAPTION = (0.70, 0.74, 0.80)
WATER = (0.13, 0.46, 0.86)

KEY_LIGHT = (-0.45, 0.60, 0.85)  # where the key light shines from, in camera space: left, up, front
FILL_LIGHT = (0.60, -0.35, 0.70)  # the surface's fill light: right, below, front
BENEATH_SCALE = 0.6     # particles under a surface: their spheres this much smaller
BENEATH_OPACITY = 0.45  # the surface over particles


def font_size(image_height: int, fraction: float) -> int:
    """A font size in points: ``fraction`` of the image's height, 9 at least."""
    return max(9, int(round(image_height * fraction)))
