"""Survey cameras: GoPro-like intrinsics, a diver's lawn-mower pattern, the chunk transform, SfM pose noise."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from core.cameras import Camera, Distortion, Intrinsics, look_at
from core.cameras import RollingShutter


def gopro_intrinsics(width: int, height: int, focal_fraction: float = 0.5,
                     distortion: tuple[float, ...] = (-0.25, 0.08, -0.004, 0.0006, -0.0004),
                     principal_offset: tuple[float, float] = (3.7, -2.1), projection: str = "perspective"
                     ) -> Intrinsics:
    """Wide-angle action-camera intrinsics: fx = fy = focal_fraction * width, principal point a few px off
    centre (scaled with the width), Brown-Conrady k1..k3, p1, p2 (OpenCV order). `projection`
    "equidistant" or "equisolid" makes a fisheye lens (core/cameras/intrinsics.py), the k terms then in theta^2."""
    k1, k2, k3, p1, p2 = distortion
    f = focal_fraction * width
    sc = width / 1352.0
    intr = Intrinsics(width=width, height=height, fx=f, fy=f, cx=width / 2 + principal_offset[0] * sc,
                      cy=height / 2 + principal_offset[1] * sc, distortion=Distortion(k1=k1, k2=k2, k3=k3, p1=p1, p2=p2),
                      projection=projection)
    corner = np.array([[0.0, 0.0], [width, height], [0.0, height], [width, 0.0]])
    x, y = intr.undistort_pixels(corner)
    if not np.all(np.isfinite(x)):
        raise ValueError("distortion folds inside the image: choose smaller k terms")
    return intr


def footprint(intr: Intrinsics, altitude: float) -> tuple[float, float]:
    """Ground footprint (across = image x, along = image y) in metres of a nadir camera at `altitude`.

    A fisheye's footprint is taken out to 75 degrees off-axis at most (beyond, the ground recedes to the
    horizon)."""
    x, _ = intr.undistort_pixels(np.array([[0.0, intr.cy], [intr.width, intr.cy]]))
    _, y = intr.undistort_pixels(np.array([[intr.cx, 0.0], [intr.cx, intr.height]]))
    if intr.is_fisheye:
        limit = np.tan(np.radians(75.0))
        dx = intr.directions(x, np.zeros(2))
        dy = intr.directions(np.zeros(2), y)
        with np.errstate(divide="ignore", invalid="ignore"):
            x = np.clip(np.where(dx[:, 2] > 0, dx[:, 0] / dx[:, 2], np.sign(dx[:, 0]) * limit), -limit, limit)
            y = np.clip(np.where(dy[:, 2] > 0, dy[:, 1] / dy[:, 2], np.sign(dy[:, 1]) * limit), -limit, limit)
    return float((x[1] - x[0]) * altitude), float((y[1] - y[0]) * altitude)


def lawnmower(rng: np.random.Generator, bounds: tuple[float, float, float, float], height_fn, intr: Intrinsics,
              altitude: tuple[float, float], forward_overlap: float, side_overlap: float, tilt_deg: float,
              pitch_bias_deg: float, label_prefix: str) -> list[Camera]:
    """Serpentine lines along x over bounds (xmin, ymin, xmax, ymax); the image top faces the direction of
    travel; altitude above the local reef varies smoothly within `altitude`; pitch/roll jitter `tilt_deg`.
    height_fn(x (N,), y (N,)) -> (N,) reef height. Labels `{prefix}{line}{index}` in capture order."""
    xmin, ymin, xmax, ymax = bounds
    alt0 = float(np.mean(altitude))
    across, along = footprint(intr, alt0)
    d_line = across * (1 - side_overlap)
    d_shot = along * (1 - forward_overlap)
    n_lines = max(1, int(np.ceil((ymax - ymin - 0.5 * across) / d_line)) + 1)
    ys = np.linspace(ymin + 0.25 * across, ymax - 0.25 * across, n_lines) if n_lines > 1 else np.array([(ymin + ymax) / 2])
    n_shots = max(2, int(np.ceil((xmax - xmin - 0.3 * along) / d_shot)) + 1)
    cams = []
    k = 0
    for li, y in enumerate(ys):
        xs = np.linspace(xmin + 0.15 * along, xmax - 0.15 * along, n_shots)
        direction = 1.0 if li % 2 == 0 else -1.0
        if direction < 0:
            xs = xs[::-1]
        phase = rng.uniform(0, 2 * np.pi, 2)
        for si, x in enumerate(xs):
            px = x + rng.normal(0, 0.04)
            py = y + rng.normal(0, 0.06) + 0.08 * np.sin(si * 0.7 + phase[0])
            # local reef height: the max over a small neighbourhood (divers keep clear of tall colonies)
            gx, gy = np.meshgrid(np.linspace(-0.5, 0.5, 5), np.linspace(-0.5, 0.5, 5))
            ground = float(np.max(height_fn(px + gx.ravel(), py + gy.ravel())))
            a = altitude[0] + (altitude[1] - altitude[0]) * (0.5 + 0.5 * np.sin(si * 0.45 + phase[1]))
            eye = np.array([px, py, ground + a])
            heading = np.array([direction, 0.0, 0.0])
            pose = look_at(eye, eye - np.array([0, 0, 1.0]), up=heading)
            tilt = Rotation.from_euler("xyz", [np.radians(pitch_bias_deg) * 1.0 + rng.normal(0, np.radians(tilt_deg)),
                                               rng.normal(0, np.radians(tilt_deg)), rng.normal(0, np.radians(4))])
            # pitch about camera x: positive tilts the view towards the image top (forward)
            pose[:3, :3] = pose[:3, :3] @ tilt.as_matrix().T
            k += 1
            cams.append(Camera(f"{label_prefix}{k:04d}", intr, pose, sensor="gopro"))
    return cams


def oblique_strip(rng: np.random.Generator, bounds: tuple[float, float, float, float], height_fn, intr: Intrinsics,
                  altitude: tuple[float, float], forward_overlap: float, angle_deg: float, label_prefix: str,
                  first_index: int) -> list[Camera]:
    """One strip along x across the plot's middle, every camera looking `angle_deg` sideways (towards -y
    and +y on alternate shots), as divers add to see under ledges. Labels continue the plot's numbering."""
    xmin, ymin, xmax, ymax = bounds
    alt0 = float(np.mean(altitude))
    _, along = footprint(intr, alt0)
    d_shot = along * (1 - forward_overlap)
    n_shots = max(2, int(np.ceil((xmax - xmin - 0.3 * along) / d_shot)) + 1)
    y = 0.5 * (ymin + ymax)
    cams = []
    for si, x in enumerate(np.linspace(xmin + 0.15 * along, xmax - 0.15 * along, n_shots)):
        px, py = x + rng.normal(0, 0.04), y + rng.normal(0, 0.06)
        gx, gy = np.meshgrid(np.linspace(-0.5, 0.5, 5), np.linspace(-0.5, 0.5, 5))
        ground = float(np.max(height_fn(px + gx.ravel(), py + gy.ravel())))
        eye = np.array([px, py, ground + alt0])
        pose = look_at(eye, eye - np.array([0, 0, 1.0]), up=np.array([1.0, 0.0, 0.0]))
        side = 1.0 if si % 2 == 0 else -1.0
        tilt = Rotation.from_euler("xyz", [rng.normal(0, np.radians(3)),
                                           side * np.radians(angle_deg) + rng.normal(0, np.radians(3)), 0.0])
        pose[:3, :3] = pose[:3, :3] @ tilt.as_matrix().T
        cams.append(Camera(f"{label_prefix}{first_index + si:04d}", intr, pose, sensor="gopro"))
    return cams


def readout_motion(rng: np.random.Generator, cameras: list[Camera], readout_ms: float, swim_speed: float,
                   turn_rate_deg: float) -> list[Camera]:
    """Each camera with a rolling shutter: its motion while the rows are read (`RollingShutter`).

    The diver swims along the horizontal direction the image top faces (survey_plan's lines and strips
    both face the image top forward) at N(swim_speed, 10 %) m/s, bobbing N(0, 0.05) m/s vertically, and
    the camera turns at N(0, turn_rate_deg) deg/s about each of its axes. Row 0 is read readout_ms / 2
    before the middle row, the last row as long after: t_rs is the camera-frame travel over that half and
    R_rs the inverse of the half's turn (the last row's pose is pose @ [R_rs^-1 | t_rs]).
    """
    half_s = 0.5e-3 * readout_ms
    out = []
    for cam in cameras:
        rot = cam.pose[:3, :3]
        ahead = -rot[:, 1]  # the image top, in the world
        ahead = np.array([ahead[0], ahead[1], 0.0]) / max(np.hypot(ahead[0], ahead[1]), 1e-9)
        velocity = rng.normal(swim_speed, 0.1 * swim_speed) * ahead + np.array([0.0, 0.0, rng.normal(0.0, 0.05)])
        turn = rng.normal(0.0, np.radians(turn_rate_deg), 3) * half_s
        motion = RollingShutter(Rotation.from_rotvec(-turn).as_matrix(), rot.T @ velocity * half_s)
        out.append(Camera(cam.label, cam.intrinsics, cam.pose, cam.sensor, motion))
    return out


def chunk_transform(rng: np.random.Generator) -> np.ndarray:
    """A non-trivial similarity [s R | t] (4, 4): world = T @ chunk, as Metashape stores it."""
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    rot = Rotation.from_rotvec(axis * rng.uniform(np.radians(25), np.radians(70))).as_matrix()
    m = np.eye(4)
    m[:3, :3] = rot * rng.uniform(0.3, 3.0)
    m[:3, 3] = rng.uniform(-50, 50, 3)
    return m


def perturb_poses(rng: np.random.Generator, cameras: list[Camera], rot_deg: float, trans_m: float) -> list[Camera]:
    """SfM-like pose error: each camera rotated by ~N(0, rot_deg) about a random axis and moved ~N(0, trans_m)."""
    if rot_deg <= 0 and trans_m <= 0:
        return list(cameras)
    out = []
    for cam in cameras:
        r = Rotation.from_rotvec(rng.normal(0, np.radians(rot_deg), 3)).as_matrix()
        pose = cam.pose.copy()
        pose[:3, :3] = pose[:3, :3] @ r
        pose[:3, 3] += rng.normal(0, trans_m, 3)
        out.append(cam.with_pose(pose))
    return out
