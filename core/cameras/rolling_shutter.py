"""Rolling shutter: the camera's motion while the sensor is read out (`RollingShutter`) and the row solve
of a projection through it (`project_on_rows`, for `Camera.project`).

A point seen by a rolling-shutter camera lands on the row v whose pose images it there: with
sigma = (v - h/2) / (h/2), the camera-frame point of the middle row's pose p becomes q(s) = R_rs^s (p - s t_rs)
at row pose s, and the solution is the s with sigma(v(q(s))) = s.

Two solves, exact to 1e-9 px. The general one (`_general_solve`: fixed-point then secant steps in float64)
takes 5-6 full projections per point; the fast one (`solve_rows`) is what a drone's frame lens gets:
1. float32, two Newton steps from the middle row (the first without trigonometry: R_rs^0 = I), the
   second also giving the exact derivatives of u and v along s. float32 trigonometry is vectorised
   (float64's is not), and float32 leaves the row good to ~1e-7 (~1e-4 px).
2. float64, one exact projection through the row pose s the steps reached; its exact row residual r
   moves s by -r / r' and the pixel along the float32 tangent (du/ds, dv/ds). The tangent's error (it is
   taken at the step's start, not at the root) times that last, float32-sized step is the output's
   error: estimated per point from the curvature the float32 pixels show (a Taylor remainder), it must
   be under 1e-9 px / 4.
3. Points it is not under take another float32 step from where they are, and an exact check (up to
   _PASSES in all: rows far off the sensor, fast motions); what is left, and cameras the fast solve
   does not handle, go to the general solve. A drone's readout leaves none on the image and one image
   size around it (tests/test_shutter_rows.py).

All arithmetic is element-wise: a point's pixel does not depend on the other points in its block.

The fast solve handles the perspective projection with radial k1..k4 and tangential p1, p2 (Metashape's
frame model; the sensors that write rolling shutters). Fisheye, rational and thin-prism terms take the
general solve.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np

# Rodrigues turns of at most this angle use the Taylor series of sin and 1 - cos (exact in float64 to
# the last bit there, and several times cheaper than numpy's float64 sin and cos). A quarter radian
# covers the rows a perspective lens images for readouts of up to ~3 degrees.
_SERIES_MAX_ANGLE = 0.25
# Rolling-shutter projection: fixed-point then secant steps on the row until it moves less than this.
_SHUTTER_TOL_PX = 1e-9
_SHUTTER_MAX_ITER = 30
# Error budget of the tangent step, in pixels (a quarter of the 1e-9 px contract).
_TOL_PX = 2.5e-10
# The float32 steps must have left the row this close; larger steps mean a motion too fast for two steps.
_MAX_STEP = 1e-5
# Float32 steps (each with its exact check) before the rest goes to the general solve.
_PASSES = 3


@dataclass(frozen=True, eq=False)
class RollingShutter:
    """The camera's motion while the sensor is read out, row by row (Metashape's `<rolling_shutter>`).

    rotation : (3, 3) R_rs, translation : (3,) t_rs in the camera frame, world units. The pose of image
    row v is pose @ [R_rs^(-sigma) | sigma t_rs] with sigma = (v - h/2) / (h/2): the middle row has the
    camera's own pose, the first and last rows sigma = -1, +1.
    """

    rotation: np.ndarray
    translation: np.ndarray

    def __post_init__(self) -> None:
        r = np.asarray(self.rotation, dtype=np.float64)
        t = np.asarray(self.translation, dtype=np.float64).reshape(-1)
        if r.shape != (3, 3) or t.shape != (3,) or not (np.all(np.isfinite(r)) and np.all(np.isfinite(t))):
            raise ValueError("rolling shutter needs a finite (3, 3) rotation and (3,) translation")
        if np.abs(r.T @ r - np.eye(3)).max() > 1e-6 or np.linalg.det(r) < 0:
            raise ValueError("rolling shutter rotation is not a rotation (orthonormal, det +1)")
        object.__setattr__(self, "rotation", r)
        object.__setattr__(self, "translation", t)
        # Axis-angle of R_rs (the principal logarithm), for fractional powers R_rs^sigma.
        # atan2 of (sin, cos) stays accurate for the small angles of a readout (arccos would not).
        w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
        angle = float(np.arctan2(0.5 * np.linalg.norm(w), 0.5 * (np.trace(r) - 1.0)))
        if angle == 0.0:
            axis = np.zeros(3)
        elif np.pi - angle < 1e-6:  # near 180 degrees w vanishes: the axis is the +1 eigenvector
            vals, vecs = np.linalg.eigh(0.5 * (r + r.T))
            axis = vecs[:, np.argmax(vals)]
        else:
            axis = w / np.linalg.norm(w)
        object.__setattr__(self, "_axis", axis)
        object.__setattr__(self, "_angle", angle)

    def is_zero(self) -> bool:
        return self._angle == 0.0 and not np.any(self.translation)

    @cached_property
    def _float32(self) -> _Motion32:
        """The motion's constants for the fast solve (made once: a projection solves many blocks)."""
        return _Motion32(self)

    def rotate(self, v: np.ndarray, power: np.ndarray) -> np.ndarray:
        """R_rs^power applied to each row: v (N, 3), power (N,) -> (N, 3) (Rodrigues, per row)."""
        return np.stack(self.rotate_xyz(v[:, 0], v[:, 1], v[:, 2], power), axis=-1)

    def to_row_frame(self, X: np.ndarray, Y: np.ndarray, Z: np.ndarray, sigma: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Middle-row camera-frame coordinates (N,) each -> the frame of row pose sigma (N,):
        R_rs^sigma (p - sigma t_rs), the inverse of that row's [R_rs^(-sigma) | sigma t_rs]."""
        x, y, z = (sigma * -t for t in self.translation)
        x += X
        y += Y
        z += Z
        return self.rotate_xyz(x, y, z, sigma)

    def rotate_xyz(self, x: np.ndarray, y: np.ndarray, z: np.ndarray, power: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`rotate` on coordinates as separate (N,) arrays (numpy is slow on a 3-long inner axis)."""
        if self._angle == 0.0:
            return x.copy(), y.copy(), z.copy()
        a = np.asarray(power, dtype=np.float64) * self._angle
        kx, ky, kz = self._axis
        s, g = _sin_versin(a)
        # Rodrigues, x c + (k x v) s + k (k . v)(1 - c), written in place (half the memory traffic).
        along = kx * x
        along += ky * y
        along += kz * z
        along *= g
        c = np.subtract(1.0, g, out=g)
        # Each product goes through one scratch array (it stays in cache; the same operations, in order).
        tmp = np.empty_like(along)
        out = []
        for v, (ka, a), (kb, b), k in ((x, (ky, z), (kz, y), kx), (y, (kz, x), (kx, z), ky),
                                       (z, (kx, y), (ky, x), kz)):
            cross = ka * a
            cross -= np.multiply(kb, b, out=tmp)
            cross *= s
            cross += np.multiply(v, c, out=tmp)
            cross += np.multiply(k, along, out=tmp)
            out.append(cross)
        return out[0], out[1], out[2]


# Taylor coefficients of sin(a) / a and of (1 - cos(a)) / a^2 in powers of a^2.
_SIN_SERIES = (1.0, -1 / 6, 1 / 120, -1 / 5040, 1 / 362880, -1 / 39916800)
_VERSIN_SERIES = (0.5, -1 / 24, 1 / 720, -1 / 40320, 1 / 3628800, -1 / 479001600)


def _sin_versin(a: np.ndarray, n_sin: int = 6, n_versin: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """sin(a) and 1 - cos(a) of radians a (N,), in a's float type: Taylor series of n_sin / n_versin terms (Horner in
    a^2, in place) where |a| is at most _SERIES_MAX_ANGLE, numpy's sin and cos elsewhere (per element, so a value
    does not depend on its neighbours). The defaults (to a^11 / a^12) leave out terms below 1e-17 relative there:
    float64's; 4 / 3 terms (to a^7 / a^6) leave out 4e-11 / 2e-8, under float32's 6e-8, at a third of numpy's
    float32 sin and cos's time. 1 - cos comes without cancellation either way."""
    a = np.asarray(a)
    if a.dtype != np.float32:
        a = a.astype(np.float64, copy=False)
    c = a.dtype.type
    big = np.abs(a) > _SERIES_MAX_ANGLE  # NaN stays in the series: NaN either way
    a2 = a * a
    s, g = a2 * c(_SIN_SERIES[n_sin - 1]), a2 * c(_VERSIN_SERIES[n_versin - 1])
    for k in range(n_sin - 2, 0, -1):
        s += c(_SIN_SERIES[k])
        s *= a2
    for k in range(n_versin - 2, 0, -1):
        g += c(_VERSIN_SERIES[k])
        g *= a2
    s += c(1.0)
    s *= a
    g += c(0.5)
    g *= a2
    if big.any():
        s[big] = np.sin(a[big])
        g[big] = 1 - np.cos(a[big])
    return s, g


def project_on_rows(camera, pc: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) float64 of camera-frame points pc (N, 3) of the middle row's pose, each on the row
    whose pose images it (`camera.rolling_shutter` not None); NaN where no row images it."""
    if not handles(camera.intrinsics):
        return _general_solve(camera, pc, camera.intrinsics.project(pc))
    # The fast solve; the points it cannot certify to 1e-9 px take the general one.
    X, Y, Z = (np.ascontiguousarray(pc[:, i]) for i in range(3))
    u, v, bad = solve_rows(camera, X, Y, Z)
    out = np.empty((len(pc), 2))
    out[:, 0], out[:, 1] = u, v
    if bad.any():
        # Points the middle row does not image stay NaN, as in the general solve (it starts there).
        idx = np.flatnonzero(bad)
        px0 = camera.intrinsics.project(pc[idx])
        seen = np.isfinite(px0[:, 1])
        idx, px0 = idx[seen], px0[seen]
        if len(idx):
            out[idx] = _general_solve(camera, pc[idx], px0)
    return out


def rolling_pixels(camera, X, Y, Z, sigma) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (u, v), each (N,), of middle-row camera-frame points (X, Y, Z) (N,) seen from row poses
    sigma (N,)."""
    intr = camera.intrinsics
    x, y, z = camera.rolling_shutter.to_row_frame(X, Y, Z, sigma)
    xn, yn, valid = intr.normalise_xyz(x, y, z)
    with np.errstate(invalid="ignore", over="ignore"):
        xd, yd = intr.distortion.apply(xn, yn)
    u = intr.cx + intr.fx * xd + intr.skew * yd
    v = intr.cy + intr.fy * yd
    u[~valid] = np.nan
    v[~valid] = np.nan
    return u, v


def _general_solve(camera, pc: np.ndarray, px0: np.ndarray) -> np.ndarray:
    """Solve sigma = sigma(row of the point seen from the pose at sigma), per point, vectorised: the
    general solve, for the lenses `solve_rows` does not handle and the points it leaves.

    pc : (N, 3) camera-frame points of the middle row's pose; px0 : (N, 2) their projection there.
    One fixed-point step from sigma = 0, then secant steps on r(sigma) = sigma(v(sigma)) - sigma. A point
    is done when its pixel is within 1e-9 px of the solution, estimated as |d px / d sigma| times the
    distance |r / (dr/dsigma)| to the root, both from the last two steps. A drone's readout needs three
    evaluations for most points, so three run on every point before the first test (no bookkeeping),
    and the rest only on the points that need more.
    """
    half = 0.5 * camera.height
    X, Y, Z = (np.ascontiguousarray(pc[:, i]) for i in range(3))
    s_prev, u_prev, v_prev = np.zeros(len(pc)), px0[:, 0], px0[:, 1]
    r_prev = (v_prev - half) / half
    s_cur = r_prev.copy()
    out = np.full((len(pc), 2), np.nan)
    idx = None  # indices of the points still iterating, once some are done
    with np.errstate(divide="ignore", invalid="ignore"):
        for it in range(_SHUTTER_MAX_ITER):
            u, v = rolling_pixels(camera, X, Y, Z, s_cur)
            r_cur = (v - half) / half - s_cur
            step = s_cur - s_prev
            slope = (r_cur - r_prev) / step
            if it >= 2:
                motion = np.maximum(np.abs(u - u_prev), np.abs(v - v_prev)) / np.abs(step)
                done = (motion * np.abs(r_cur / slope) < _SHUTTER_TOL_PX) | (r_cur == 0) | (step == 0)
                done &= np.isfinite(v)
                if idx is None:  # the first test, on every point: contiguous writes, no gathers
                    out[:, 0], out[:, 1] = u, v
                    out[~done] = np.nan  # filled again if those converge later
                    idx = np.arange(len(pc))
                else:
                    out[idx[done], 0] = u[done]
                    out[idx[done], 1] = v[done]
                keep = np.flatnonzero(~done & np.isfinite(r_cur))
                if keep.size == 0:
                    break
                idx, X, Y, Z = idx[keep], X[keep], Y[keep], Z[keep]
                s_cur, r_cur, slope, u, v = s_cur[keep], r_cur[keep], slope[keep], u[keep], v[keep]
            secant = s_cur - r_cur / slope
            s_prev, r_prev, u_prev, v_prev = s_cur, r_cur, u, v
            s_cur = np.where(np.isfinite(secant), secant, s_cur + r_cur)
    return out


# -- the fast solve -------------------------------------------------------------------------------------
def handles(intrinsics) -> bool:
    """Whether this solve covers the lens: perspective, distortion terms k1..k4, p1, p2 only."""
    d = intrinsics.distortion
    return (intrinsics.projection == "perspective"
            and not (d.d1 or d.d2 or d.d3 or d.p3 or d.p4 or d.sx1 or d.sy1))


class _Lens:
    """The frame model's distortion (`Distortion.apply`, its k1..k4, p1, p2 terms) in float32 or float64,
    written in place (half the temporaries of the expressions in core/cameras/distortion.py: the row
    solve's cost is mostly memory traffic)."""

    def __init__(self, intr, dtype) -> None:
        d = intr.distortion
        self.k1, self.k2, self.k3, self.k4, self.p1, self.p2 = (dtype(v) for v in (d.k1, d.k2, d.k3, d.k4, d.p1, d.p2))
        self.fx, self.fy, self.cx, self.cy, self.sk = (dtype(v) for v in (intr.fx, intr.fy, intr.cx, intr.cy, intr.skew))

    def pixels(self, x, y, jacobian: bool = False):
        """Undistorted normalised x, y (N,) -> u, v (N,) and, with `jacobian`, (x, y, radial, xy, x2, y2,
        d radial / d r2) for `derivatives`, else r2 (the squared radius, for the field of view)."""
        xy, x2, y2 = x * y, x * x, y * y
        r2 = x2 + y2
        rad = r2 * (self.k4 if self.k4 else self.k3)
        if self.k4:
            rad += self.k3
            rad *= r2
        rad += self.k2
        rad *= r2
        rad += self.k1
        rad *= r2
        rad += 1
        # yd = y rad + p1 (r2 + 2 y^2) + 2 p2 x y; xd the same with x, y and p1, p2 swapped
        yd, xd = (_distorted(a, sq, r2, rad, pa, pb, xy)
                  for a, sq, pa, pb in ((y, y2, self.p1, self.p2), (x, x2, self.p2, self.p1)))
        u = xd * self.fx
        u += self.sk * yd
        u += self.cx
        yd *= self.fy
        yd += self.cy
        if not jacobian:
            return u, yd, r2
        dr = r2 * (4 * self.k4) if self.k4 else None
        if dr is None:
            dr = r2 * (3 * self.k3)
        else:
            dr += 3 * self.k3
            dr *= r2
        dr += 2 * self.k2
        dr *= r2
        dr += self.k1
        return u, yd, (x, y, rad, xy, x2, y2, dr)

    def derivatives(self, parts, dx, dy):
        """d u / ds, d v / ds (N,) float32 from d x / ds, d y / ds and `pixels`' parts (the distortion's
        Jacobian; d xd / dy = d yd / dx for this model)."""
        x, y, rad, xy, x2, y2, dr = parts
        cross = xy * dr
        cross *= 2
        cross += (2 * self.p1) * x
        cross += (2 * self.p2) * y
        # d yd / dy = rad + 2 y^2 rad' + 6 p1 y + 2 p2 x, and d xd / dx the same with x, y and p1, p2 swapped
        dyd, dxd = (_diagonal(sq, dr, rad, 6 * pa, a, 2 * pb, b)
                    for sq, pa, a, pb, b in ((y2, self.p1, y, self.p2, x), (x2, self.p2, x, self.p1, y)))
        dyd *= dy
        dyd += cross * dx
        dxd *= dx
        dxd += cross * dy
        dxd *= self.fx
        dxd += self.sk * dyd
        dyd *= self.fy
        return dxd, dyd


@lru_cache(maxsize=32)
def _lens(intr, dtype) -> _Lens:
    """`_Lens` of intrinsics `intr` (hashable: a frozen dataclass) in `dtype`, made once per lens (a
    projection solves many blocks)."""
    return _Lens(intr, dtype)


def _distorted(a, sq, r2, rad, pa, pb, xy):
    """a rad + pa (r2 + 2 sq) + 2 pb xy, (N,) float32, in place."""
    out = sq * 2
    out += r2
    out *= pa
    out += (2 * pb) * xy
    out += a * rad
    return out


def _diagonal(sq, dr, rad, ca, a, cb, b):
    """rad + 2 sq dr + ca a + cb b, (N,) float32, in place."""
    out = sq * dr
    out *= 2
    out += rad
    out += ca * a
    out += cb * b
    return out


class _Motion32:
    """The readout motion's constants in float32."""

    def __init__(self, rs) -> None:
        f32 = np.float32
        self.k = tuple(f32(v) for v in rs._axis)
        self.th = f32(rs._angle)
        self.w = tuple(self.th * k for k in self.k)  # omega = angle * axis
        self.t = tuple(f32(v) for v in rs.translation)
        self.kt = tuple(np.cross(rs._axis, rs.translation).astype(f32))
        self.ktk = f32(np.dot(rs._axis, rs.translation))


def _step0(lens: _Lens, m: _Motion32, X, Y, Z, h32, ih):
    """The middle row in float32: pixels (u0, v0) and the Newton step from s = 0 (no trigonometry:
    R_rs^0 = I, dq/ds = omega x p - t) -> u0, v0, s1, each (N,) float32."""
    (wx, wy, wz), (tx, ty, tz) = m.w, m.t
    iz = np.divide(1, Z)
    x, y = X * iz, Y * iz
    u0, v0, parts = lens.pixels(x, y, jacobian=True)
    dqz = wx * Y
    dqz -= wy * X
    dqz -= tz
    dx = wy * Z
    dx -= wz * Y
    dx -= tx
    dx -= x * dqz
    dx *= iz
    dy = wz * X
    dy -= wx * Z
    dy -= ty
    dy -= y * dqz
    dy *= iz
    _, dv = lens.derivatives(parts, dx, dy)
    dv *= ih
    dv -= 1
    s1 = v0 - h32
    s1 *= -ih
    s1 /= dv
    return u0, v0, s1


def _rate(wa, qa, wb, qb, c, t, sn, kt, gkt, k):
    """One component of dq/ds = omega x q - R^s t: wa qa - wb qb - (c t + sin kt + (1 - c)(k . t) k)."""
    out = wa * qa
    out -= wb * qb
    out -= c * t
    out -= sn * kt
    out -= gkt * k
    return out


def _step(lens: _Lens, m: _Motion32, X, Y, Z, s, h32, ih):
    """A Newton step in float32 from the row pose s (N,): the pixels there, their derivatives along s and
    the next s -> u, v, du, dv, slope (d residual / ds), s_next, each (N,) float32."""
    (kx, ky, kz), (wx, wy, wz), (tx, ty, tz), (ktx, kty, ktz) = m.k, m.w, m.t, m.kt
    sn, g = _sin_versin(s * m.th, 4, 3)
    c = np.subtract(1, g)
    px, py, pz = s * -tx, s * -ty, s * -tz
    px += X
    py += Y
    pz += Z
    gk = kx * px
    gk += ky * py
    gk += kz * pz
    gk *= g
    qx, qy, qz = ky * pz, kz * px, kx * py  # q = R^s (p - s t), Rodrigues
    qx -= kz * py
    qy -= kx * pz
    qz -= ky * px
    for q, p, k in ((qx, px, kx), (qy, py, ky), (qz, pz, kz)):
        q *= sn
        q += c * p
        q += k * gk
    iz = np.divide(1, qz, out=gk)
    x, y = qx * iz, qy * iz
    u, v, parts = lens.pixels(x, y, jacobian=True)
    # dq/ds = omega x q - R^s t, R^s t = c t + sin (k x t) + (1 - c)(k . t) k
    g *= m.ktk
    dqz = _rate(wx, qy, wy, qx, c, tz, sn, ktz, g, kz)
    dx = _rate(wy, qz, wz, qy, c, tx, sn, ktx, g, kx)
    dx -= x * dqz
    dx *= iz
    dy = _rate(wz, qx, wx, qz, c, ty, sn, kty, g, ky)
    dy -= y * dqz
    dy *= iz
    du, dv = lens.derivatives(parts, dx, dy)
    slope = dv * ih
    slope -= 1
    s_next = v - h32
    s_next *= ih
    s_next -= s
    s_next /= slope
    np.subtract(s, s_next, out=s_next)
    return u, v, du, dv, slope, s_next


def _exact_pixels(camera, X, Y, Z, s):
    """Pixels (u, v) (N,) float64 through the exact pose of row s (N,) (`rolling_pixels`, in
    place); NaN where the row's camera does not image the point (perspective: behind, or beyond the
    lens's field)."""
    intr = camera.intrinsics
    x, y, z = camera.rolling_shutter.to_row_frame(X, Y, Z, s)
    valid = z > 0
    np.divide(1.0, z, out=z)
    x *= z
    y *= z
    u, v, r2 = _lens(intr, np.float64).pixels(x, y)
    if np.isfinite(intr.max_valid_r2):
        valid &= r2 <= intr.max_valid_r2
    u[~valid] = np.nan
    v[~valid] = np.nan
    return u, v


def _certify(camera, X, Y, Z, base, s, step, ih):
    """The exact float64 projection at the float32 step's s_next and one tangent step along (du, dv).

    base: (s_b, u_b, v_b) float32, pixels at an earlier row pose (for the curvature); s: the row pose
    the step was taken at; step: `_step`'s output. -> u, v (N,) float64, ok (N,) bool where the error
    estimate is within _TOL_PX (u, v are not to be used elsewhere).
    """
    s_b, u_b, v_b = base
    u1, v1, du1, dv1, slope1, s2 = step
    half = 0.5 * camera.height
    s64 = s2.astype(np.float64)
    u, v = _exact_pixels(camera, X, Y, Z, s64)
    corr = v - half
    corr *= 1.0 / half
    corr -= s64
    corr /= slope1  # minus the step to the row
    u -= du1 * corr
    v -= dv1 * corr
    # Error of that step (float32 suffices): the tangent is taken at s, not at the root (curvature
    # times the distance; the curvature from the Taylor remainder of the float32 pixels at s_b),
    # the tangent's own float32 error, and the same slope error in the step, all times the step.
    astep = np.abs(corr).astype(np.float32)
    h = s_b - s
    cu = du1 * h
    cu -= u_b
    cu += u1
    cv = dv1 * h
    cv -= v_b
    cv += v1
    curv = np.maximum(np.abs(cu, out=cu), np.abs(cv, out=cv), out=cu)
    h *= h
    curv /= np.maximum(h, np.float32(1e-6), out=h)
    curv *= 2
    drift = s2 - s
    np.abs(drift, out=drift)
    drift += astep
    speed = np.maximum(np.abs(du1), np.abs(dv1))
    err = curv * drift
    err += np.float32(1e-6) * speed
    err *= astep
    speed *= ih
    speed /= np.abs(slope1)
    speed += 1
    err *= speed
    # A point not imaged at s_next has NaN there, hence a NaN error: the comparison is False.
    ok = err < _TOL_PX
    ok &= astep < _MAX_STEP
    return u, v, ok


def solve_rows(camera, X: np.ndarray, Y: np.ndarray, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels (u, v), each (N,) float64, of middle-row camera-frame points X, Y, Z (N,) float64, and a
    (N,) bool of the points this solve could not certify (their pixels are NaN; `project_on_rows` solves
    them the general way). NaN also where the point is not imaged (behind, outside the lens's field).

    Points far outside the image (rows well beyond the sensor, |sigma| of several) may need more than
    one float32 step from where the first left them: up to _PASSES steps, each on what is left.
    """
    lens, m = _lens(camera.intrinsics, np.float32), camera.rolling_shutter._float32
    half = 0.5 * camera.height
    h32, ih = np.float32(half), np.float32(1.0 / half)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        X32, Y32, Z32 = X.astype(np.float32), Y.astype(np.float32), Z.astype(np.float32)
        u0, v0, s = _step0(lens, m, X32, Y32, Z32, h32, ih)
        # The first pass on every point, its arrays the output (no gathers or scatters)
        st = _step(lens, m, X32, Y32, Z32, s, h32, ih)
        u_out, v_out, ok = _certify(camera, X, Y, Z, (np.zeros_like(s), u0, v0), s, st, ih)
        bad = ~ok
        u_out[bad] = np.nan
        v_out[bad] = np.nan
        idx = np.flatnonzero(bad & np.isfinite(st[5]))
        s, st = s[idx], tuple(a[idx] for a in st)  # aligned with idx from here on
        for _ in range(_PASSES - 1):
            if idx.size == 0:
                break
            # The next step from where the last one went, its Taylor base the last one's pixels
            base, s = (s, st[0], st[1]), st[5]
            st = _step(lens, m, X32[idx], Y32[idx], Z32[idx], s, h32, ih)
            u, v, ok = _certify(camera, X[idx], Y[idx], Z[idx], base, s, st, ih)
            u_out[idx[ok]], v_out[idx[ok]] = u[ok], v[ok]
            bad[idx[ok]] = False
            keep = np.flatnonzero(~ok & np.isfinite(st[5]))
            idx, s, st = idx[keep], s[keep], tuple(a[keep] for a in st)
    return u_out, v_out, bad
