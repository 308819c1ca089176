"""Fast row solve of a rolling-shutter projection (`Camera.project`), exact to 1e-9 px.

A point seen by a rolling-shutter camera lands on the row v whose pose images it there: with
sigma = (v - h/2) / (h/2), the camera-frame point of the middle row's pose p becomes q(s) = R_rs^s (p - s t_rs)
at row pose s, and the solution is the s with sigma(v(q(s))) = s (core/cameras.py, `RollingShutter`).

Cost is what this module is for (a fixed-point or secant solve in float64 takes 5-6 full projections).
Here:
1. float32, two Newton steps from the middle row (the first without trigonometry: R_rs^0 = I), the
   second also giving the exact derivatives of u and v along s.
   float32 trigonometry is vectorised (float64's is not), and float32 leaves the row good to ~1e-7.
2. float64, one exact projection through the row pose s of step 1, then the exact row residual r of
   that projection moves s by -r / r' and the pixel along the float32 tangent (du/ds, dv/ds). The
   tangent's error times that last (float32-sized) step is far below 1e-9 px; it is estimated per
   point from the curvature the float32 steps saw, and points above 1e-9 px / 4 (or not finite) go to
   the general solver (`Camera._project_rolling`), as do cameras this module does not handle.

Handled: the perspective projection with radial k1..k4 and tangential p1, p2 (Metashape's frame model;
the sensors that write rolling shutters). Fisheye, rational and thin-prism terms take the general solver.
"""
from __future__ import annotations

import numpy as np

# Error budget of the tangent step, in pixels (a quarter of the 1e-9 px contract).
_TOL_PX = 2.5e-10
# The float32 steps must have left the row this close; larger steps mean a motion too fast for two steps.
_MAX_STEP = 1e-5


def handles(intrinsics) -> bool:
    d = intrinsics.distortion
    return (intrinsics.projection == "perspective"
            and not (d.d1 or d.d2 or d.d3 or d.p3 or d.p4 or d.sx1 or d.sy1))


def _y_jacobian(x, y, xy, y2, r2, radial, k1, k2, k3, k4, p1, p2, with_dradial=False):
    """d yd / dx (which is also d xd / dy) and d yd / dy of the distortion at (x, y), float32 (N,) each."""
    if k4:
        dradial = k1 + r2 * (2 * k2 + r2 * (3 * k3 + r2 * (4 * k4)))
    else:
        dradial = k1 + r2 * (2 * k2 + r2 * (3 * k3))
    cross = 2 * xy * dradial + 2 * (p1 * x + p2 * y)
    dyy = radial + 2 * y2 * dradial + 6 * p1 * y + 2 * p2 * x
    return (cross, dyy, dradial) if with_dradial else (cross, dyy)


def solve_rows(camera, X: np.ndarray, Y: np.ndarray, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (u, v), each (N,) float64, of middle-row camera-frame points X, Y, Z (N,) float64, and a
    (N,) bool of the points this solve could not certify (their pixels are NaN; `Camera` solves them
    the general way). NaN also where the point is not imaged (behind, outside the lens's field)."""
    intr, rs = camera.intrinsics, camera.rolling_shutter
    half = 0.5 * camera.height
    d = intr.distortion
    f32 = np.float32
    k1, k2, k3, k4, p1, p2 = (f32(v) for v in (d.k1, d.k2, d.k3, d.k4, d.p1, d.p2))
    fx, fy, cx, cy, sk = (f32(v) for v in (intr.fx, intr.fy, intr.cx, intr.cy, intr.skew))
    kx, ky, kz = (f32(v) for v in rs._axis)
    th = f32(rs._angle)
    wx, wy, wz = th * kx, th * ky, th * kz
    tx, ty, tz = (f32(v) for v in rs.translation)
    kt = np.cross(rs._axis, rs.translation).astype(f32)
    ktk = f32(np.dot(rs._axis, rs.translation))
    h32, ih = f32(half), f32(1.0 / half)

    def radial_of(r2):
        if d.k4:
            return 1 + r2 * (k1 + r2 * (k2 + r2 * (k3 + r2 * k4)))
        return 1 + r2 * (k1 + r2 * (k2 + r2 * k3))

    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        X32, Y32, Z32 = X.astype(f32), Y.astype(f32), Z.astype(f32)
        # -- step 0, the middle row: exact projection in float32, a cheap slope ---------------------------
        iz = 1 / Z32
        x, y = X32 * iz, Y32 * iz
        xy = x * y
        x2, y2 = x * x, y * y
        r2 = x2 + y2
        radial = radial_of(r2)
        yd = y * radial + (p1 * (r2 + 2 * y2) + 2 * p2 * xy)
        xd = x * radial + (2 * p1 * xy + p2 * (r2 + 2 * x2))
        u0 = cx + fx * xd + sk * yd
        v0 = cy + fy * yd
        # Newton from the middle row: dq/ds = omega x p - t there (no trigonometry), then dv/ds.
        dqz = (wx * Y32 - wy * X32) - tz
        dx = ((wy * Z32 - wz * Y32) - tx - x * dqz) * iz
        dy = ((wz * X32 - wx * Z32) - ty - y * dqz) * iz
        cross, dyy = _y_jacobian(x, y, xy, y2, r2, radial, k1, k2, k3, k4, p1, p2)
        s1 = -((v0 - h32) * ih) / (fy * (cross * dx + dyy * dy) * ih - 1)
        # -- step 1: the row pose s1, exact derivatives ------------------------------------------------
        a = s1 * th
        c, sn = np.cos(a), np.sin(a)
        g = 1 - c
        px, py, pz = X32 - s1 * tx, Y32 - s1 * ty, Z32 - s1 * tz
        gk = g * (kx * px + ky * py + kz * pz)
        qx = c * px + sn * (ky * pz - kz * py) + gk * kx
        qy = c * py + sn * (kz * px - kx * pz) + gk * ky
        qz = c * pz + sn * (kx * py - ky * px) + gk * kz
        iz = 1 / qz
        x, y = qx * iz, qy * iz
        xy = x * y
        x2, y2 = x * x, y * y
        r2 = x2 + y2
        radial = radial_of(r2)
        yd = y * radial + (p1 * (r2 + 2 * y2) + 2 * p2 * xy)
        xd = x * radial + (2 * p1 * xy + p2 * (r2 + 2 * x2))
        u1 = cx + fx * xd + sk * yd
        v1 = cy + fy * yd
        # dq/ds = omega x q - R^s t
        gt = g * ktk
        dqx = (wy * qz - wz * qy) - (c * tx + sn * kt[0] + gt * kx)
        dqy = (wz * qx - wx * qz) - (c * ty + sn * kt[1] + gt * ky)
        dqz = (wx * qy - wy * qx) - (c * tz + sn * kt[2] + gt * kz)
        dx = (dqx - x * dqz) * iz
        dy = (dqy - y * dqz) * iz
        cross, dyy, dradial = _y_jacobian(x, y, xy, y2, r2, radial, k1, k2, k3, k4, p1, p2, True)
        dxd = (radial + 2 * x2 * dradial + 2 * p1 * y + 6 * p2 * x) * dx + cross * dy
        dyd = cross * dx + dyy * dy
        du1 = fx * dxd + sk * dyd
        dv1 = fy * dyd
        slope1 = dv1 * ih - 1
        s2 = s1 - ((v1 - h32) * ih - s1) / slope1
        # -- the exact projection at s2, one tangent step ----------------------------------------------
        s = s2.astype(np.float64)
        u, v = camera._rolling_pixels(X, Y, Z, s)
        step = ((v - half) * (1.0 / half) - s) / -slope1
        u += du1 * step
        v += dv1 * step
        # Error of that step (float32 suffices): the tangent is taken at s1, not at the root (curvature
        # times the distance, the curvature from the Taylor remainder of the float32 pixels at 0 and s1),
        # the tangent's own float32 error, and the same slope error in the step, all times the step.
        astep = np.abs(step).astype(f32)
        curv = np.maximum(np.abs(u0 - u1 + du1 * s1), np.abs(v0 - v1 + dv1 * s1))
        curv *= 2 / np.maximum(s1 * s1, f32(1e-6))
        drift = np.abs(s2 - s1) + astep
        speed = np.maximum(np.abs(du1), np.abs(dv1))
        err = (curv * drift + f32(1e-6) * speed) * astep * (1 + speed * ih / np.abs(slope1))
        bad = ~((err < _TOL_PX) & (astep < _MAX_STEP) & np.isfinite(u) & np.isfinite(v))
    u[bad] = np.nan
    v[bad] = np.nan
    return u, v, bad
