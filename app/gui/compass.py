"""A large compass dial: a fixed rose with north up and a needle along the sensor's heading.

The needle points where the sensor's x axis points, ``heading`` degrees clockwise from magnetic
north (``app.live``'s convention), so turning the stage by +theta (counter-clockwise seen from
above) swings the needle theta degrees anticlockwise.
"""

from __future__ import annotations

import math

from PySide6.QtCore import QPointF, QRectF, QSize, Qt
from PySide6.QtGui import QColor, QFont, QPainter, QPainterPath, QPen, QPolygonF
from PySide6.QtWidgets import QSizePolicy, QWidget


class CompassDial(QWidget):
    """Draw the heading of the sensor's x axis on a compass rose."""

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self._heading_deg = math.nan
        self._caption = ""
        self.setMinimumSize(280, 280)
        self.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Expanding)

    def sizeHint(self) -> QSize:
        return QSize(460, 460)

    @property
    def heading_deg(self) -> float:
        """Return the heading shown, degrees (NaN: no needle)."""
        return self._heading_deg

    def set_heading(self, heading_deg: float, caption: str = "") -> None:
        """Show ``heading_deg`` (degrees clockwise from north; NaN hides the needle)."""
        if heading_deg == self._heading_deg and caption == self._caption:
            return
        self._heading_deg = heading_deg
        self._caption = caption
        self.update()

    def paintEvent(self, event: object) -> None:
        side = min(self.width(), self.height()) - 8
        if side <= 20:
            return
        p = QPainter(self)
        p.setRenderHint(QPainter.RenderHint.Antialiasing)
        p.translate(self.width() / 2, self.height() / 2)
        r = side / 2
        pal = self.palette()
        fg = pal.windowText().color()
        p.setPen(QPen(fg, 2))
        p.setBrush(pal.base())
        p.drawEllipse(QPointF(0, 0), r, r)

        # ticks every 5 deg, longer every 30; degree labels every 30, cardinal letters
        for deg in range(0, 360, 5):
            a = math.radians(deg)
            sx, sy = math.sin(a), -math.cos(a)
            inner = r * (0.86 if deg % 30 == 0 else 0.92)
            p.setPen(QPen(fg, 2.0 if deg % 30 == 0 else 1.0))
            p.drawLine(QPointF(sx * inner, sy * inner), QPointF(sx * r * 0.98, sy * r * 0.98))
        small = QFont(self.font())
        small.setPixelSize(max(9, int(r * 0.07)))
        big = QFont(self.font())
        big.setPixelSize(max(12, int(r * 0.13)))
        big.setBold(True)
        for deg in range(0, 360, 30):
            a = math.radians(deg)
            sx, sy = math.sin(a), -math.cos(a)
            if deg % 90 == 0:
                p.setFont(big)
                p.setPen(QColor("#c62828") if deg == 0 else fg)
                text, radius = "NESW"[deg // 90], r * 0.70
            else:
                p.setFont(small)
                p.setPen(fg)
                text, radius = f"{deg}", r * 0.74
            box = QRectF(sx * radius - r * 0.15, sy * radius - r * 0.1, r * 0.3, r * 0.2)
            p.drawText(box, Qt.AlignmentFlag.AlignCenter, text)

        if math.isfinite(self._heading_deg):
            p.save()
            p.rotate(self._heading_deg)
            tip, tail, half = r * 0.62, r * 0.40, r * 0.07
            north = QPolygonF([QPointF(0, -tip), QPointF(half, 0), QPointF(-half, 0)])
            south = QPolygonF([QPointF(0, tail), QPointF(half, 0), QPointF(-half, 0)])
            p.setPen(QPen(QColor("#1a1a1a"), 1))
            p.setBrush(QColor("#1565c0"))
            p.drawPolygon(north)
            p.setBrush(QColor("#b0bec5"))
            p.drawPolygon(south)
            p.restore()
            p.setBrush(fg)
            p.drawEllipse(QPointF(0, 0), r * 0.03, r * 0.03)
        else:
            p.setFont(big)
            p.setPen(QColor("#777777"))
            p.drawText(
                QRectF(-r, -r * 0.2, 2 * r, r * 0.4), Qt.AlignmentFlag.AlignCenter, "no heading"
            )
        if self._caption:
            p.setFont(small)
            p.setPen(fg)
            path = QPainterPath()
            path.addText(0, 0, small, self._caption)
            w = path.boundingRect().width()
            p.drawText(QPointF(-w / 2, r * 0.35), self._caption)
        p.end()
