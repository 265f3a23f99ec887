"""The compass dial: a needle along the heading, none when there is no heading."""

from __future__ import annotations

import math
from typing import Any

from PySide6.QtGui import QColor

from app.gui.compass import CompassDial


def _blue_pixels(dial: CompassDial) -> list[tuple[int, int]]:
    image = dial.grab().toImage()
    needle = QColor("#1565c0")
    return [
        (x, y)
        for y in range(0, image.height(), 3)
        for x in range(0, image.width(), 3)
        if image.pixelColor(x, y) == needle
    ]


def test_the_needle_points_along_the_heading(qtbot: Any) -> None:
    dial = CompassDial()
    qtbot.addWidget(dial)
    dial.resize(300, 300)
    for heading, (dx, dy) in ((0.0, (0, -1)), (90.0, (1, 0)), (180.0, (0, 1)), (270.0, (-1, 0))):
        dial.set_heading(heading, "|B| 46.32 uT")
        pixels = _blue_pixels(dial)
        assert pixels, heading
        cx = sum(x for x, _ in pixels) / len(pixels) - 150
        cy = sum(y for _, y in pixels) / len(pixels) - 150
        # the blue (north) half of the needle lies on the heading's side of the centre
        assert cx * dx + cy * dy > 20, (heading, cx, cy)
    dial.set_heading(math.nan)
    assert not _blue_pixels(dial)
    assert math.isnan(dial.heading_deg)
