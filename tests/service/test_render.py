"""The power map's drawing: the limit's contour where the map crosses it, around the LER."""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

from service.render import render_power_map

SIDE = 201
EXTENT = (-2.0, 2.0, -2.0, 2.0)


def _drawn(ler_half_side: float) -> tuple[Image.Image, object]:
    """Render P = -10 r^2 dB (it crosses t = -10 dB on the unit circle), an LER square."""
    axis = np.linspace(-2.0, 2.0, SIDE)
    x, y = np.meshgrid(axis, axis)
    power_db = -10.0 * (x**2 + y**2)
    h = ler_half_side
    square = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    rendered = render_power_map(
        power_db, EXTENT, width=640, height=560, outlines=[square],
        elements=np.array([[5.0, 5.0]]), user=(5.0, 5.0), threshold_db=-10.0,
        title="test", unit="m",
    )  # fmt: skip
    return Image.open(io.BytesIO(rendered.png)).convert("RGB"), rendered.axes


def _red_at(image: Image.Image, box, x: float, y: float) -> bool:
    """Return whether a pixel within one of position (x, y) is red (a line is ~1 px wide)."""
    px = round(box.left + (x - EXTENT[0]) / (EXTENT[1] - EXTENT[0]) * box.width)
    py = round(box.top + (EXTENT[3] - y) / (EXTENT[3] - EXTENT[2]) * box.height)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            r, g, b = image.getpixel((px + dx, py + dy))
            if r > 180 and g < 90 and b < 90:
                return True
    return False


def test_the_limits_contour_is_drawn_where_the_map_crosses_it():
    image, box = _drawn(ler_half_side=1.3)  # the circle lies within the LER's surroundings
    on_circle = [(1.0, 0.0), (0.0, -1.0), (-np.sqrt(0.5), np.sqrt(0.5))]
    assert all(_red_at(image, box, x, y) for x, y in on_circle)
    off_circle = [(0.5, 0.0), (1.5, 0.0), (0.0, 0.0)]
    assert not any(_red_at(image, box, x, y) for x, y in off_circle)


def test_far_from_the_ler_no_contour_is_drawn():
    image, box = _drawn(ler_half_side=0.2)  # contour only within 0.2 of the square: none
    assert not any(_red_at(image, box, x, y) for x, y in [(1.0, 0.0), (0.0, -1.0)])
