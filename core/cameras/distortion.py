"""Lens distortion: one internal model covers what Metashape and OpenCV write.

On normalised coordinates (x, y) (core/cameras/intrinsics.py: (X/Z, Y/Z) for a perspective lens),
r2 = x^2 + y^2:

    radial = (1 + k1 r2 + k2 r2^2 + k3 r2^3 + k4 r2^4) / (1 + d1 r2 + d2 r2^2 + d3 r2^3)
    scale  = 1 + p3 r2 + p4 r2^2
    xd = x radial + (2 p1 x y + p2 (r2 + 2 x^2)) scale
    yd = y radial + (p1 (r2 + 2 y^2) + 2 p2 x y) scale
    xd += sx1 r2,   yd += sy1 r2          (thin prism, COLMAP's THIN_PRISM_FISHEYE)
    u = cx + fx xd + skew yd,   v = cy + fy yd

p1, p2 are in OpenCV's order; Metashape 1.4+'s P1 is this model's p2 and its P2 is p1.
OpenCV's rational k4..k6 are d1..d3 here; Metashape's k4 is an r^8 numerator term (k4 here).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Distortion:
    """Lens distortion terms of the internal model (module docstring). All zero means a pinhole."""

    k1: float = 0.0
    k2: float = 0.0
    k3: float = 0.0
    k4: float = 0.0
    d1: float = 0.0
    d2: float = 0.0
    d3: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    p3: float = 0.0
    p4: float = 0.0
    sx1: float = 0.0
    sy1: float = 0.0

    def is_zero(self) -> bool:
        return not any(getattr(self, n) for n in self.__dataclass_fields__)

    def terms_in_use(self) -> dict[str, float]:
        return {n: getattr(self, n) for n in self.__dataclass_fields__ if getattr(self, n) != 0.0}

    def apply(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distort normalised coordinates. x, y : (N,) float64 -> xd, yd : (N,) float64."""
        r2 = x * x + y * y
        radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * (self.k3 + r2 * self.k4)))
        # Terms that are zero are skipped: the result is bitwise the same (x / 1.0, x * 1.0), and faster.
        if self.d1 or self.d2 or self.d3:
            radial = radial / (1.0 + r2 * (self.d1 + r2 * (self.d2 + r2 * self.d3)))
        xd = x * radial
        yd = y * radial
        if self.p1 or self.p2:
            xy = x * y
            tx = 2.0 * self.p1 * xy + self.p2 * (r2 + 2.0 * x * x)
            ty = self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * xy
            if self.p3 or self.p4:
                scale = 1.0 + r2 * (self.p3 + r2 * self.p4)
                tx, ty = tx * scale, ty * scale
            xd = xd + tx
            yd = yd + ty
        if self.sx1 or self.sy1:
            xd = xd + self.sx1 * r2
            yd = yd + self.sy1 * r2
        return xd, yd

    def jacobian(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Partial derivatives (dxd/dx, dxd/dy, dyd/dx, dyd/dy) of `apply`, each (N,)."""
        r2 = x * x + y * y
        radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * (self.k3 + r2 * self.k4)))
        dradial = self.k1 + r2 * (2.0 * self.k2 + r2 * (3.0 * self.k3 + r2 * 4.0 * self.k4))  # d radial / d r2
        # Terms that are zero are skipped, as in `apply` (a denominator of 1, a scale of 1 with no slope).
        if self.d1 or self.d2 or self.d3:
            den = 1.0 + r2 * (self.d1 + r2 * (self.d2 + r2 * self.d3))
            dden = self.d1 + r2 * (2.0 * self.d2 + r2 * 3.0 * self.d3)
            radial, dradial = radial / den, (dradial * den - radial * dden) / (den * den)
        xy2 = 2.0 * x * y * dradial
        a = radial + 2.0 * x * x * dradial
        b = xy2
        c = xy2
        d = radial + 2.0 * y * y * dradial
        if self.p1 or self.p2:
            dtx_dx = 2.0 * self.p1 * y + 6.0 * self.p2 * x
            dtx_dy = 2.0 * self.p1 * x + 2.0 * self.p2 * y
            dty_dy = 6.0 * self.p1 * y + 2.0 * self.p2 * x
            if self.p3 or self.p4:
                scale = 1.0 + r2 * (self.p3 + r2 * self.p4)
                dscale = self.p3 + 2.0 * self.p4 * r2
                tx = 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x)
                ty = self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y
                a = a + dtx_dx * scale + 2.0 * x * tx * dscale
                b = b + dtx_dy * scale + 2.0 * y * tx * dscale
                c = c + dtx_dy * scale + 2.0 * x * ty * dscale  # dty/dx = dtx/dy
                d = d + dty_dy * scale + 2.0 * y * ty * dscale
            else:
                a, b, c, d = a + dtx_dx, b + dtx_dy, c + dtx_dy, d + dty_dy
        if self.sx1 or self.sy1:
            a = a + 2.0 * self.sx1 * x
            b = b + 2.0 * self.sx1 * y
            c = c + 2.0 * self.sy1 * x
            d = d + 2.0 * self.sy1 * y
        return a, b, c, d
