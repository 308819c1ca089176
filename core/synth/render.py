"""Underwater survey images by ray casting through the exact distorted camera model.

One `RayCaster.cast` per image over the sensor's cached ray grid (`RayCaster.camera_rays`), then
vectorised shading: Lambertian sun light with caustics on up-facing surfaces, per-face albedo (class
colour, per-colony and per-face variation), a procedural texture looked up in a tiling 2D noise tile
by the hit point (planar projection chosen by the face normal), per-channel attenuation and backscatter
with range (red fades first: the blue-green cast), vignetting, slight blur and sensor noise.
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from core.cameras import Camera
from core.mesh import Mesh
from core.raycast import RayCaster
from core.synth.terrain import ROCK, RUBBLE, SAND, smooth_noise

# linear-RGB base albedo by substrate material and by class id
MATERIAL_ALBEDO = {SAND: (0.46, 0.43, 0.34), RUBBLE: (0.40, 0.37, 0.30), ROCK: (0.34, 0.35, 0.26)}
CLASS_ALBEDO = {
    1: (0.66, 0.44, 0.15),   # A. palmata: mustard / golden brown
    2: (0.40, 0.38, 0.20),   # Orbicella: olive brown
    3: (0.52, 0.37, 0.25),   # Siderastrea: tan, reddish
    4: (0.60, 0.58, 0.22),   # P. astreoides: yellow-green
    5: (0.45, 0.22, 0.48),   # G. ventalina: purple
    6: (0.40, 0.31, 0.26),   # Sea Rods: grey-brown
    7: (0.52, 0.36, 0.42),   # Antillogorgia: purple-brown
}
MATERIAL_TEXTURE = {SAND: 0.22, RUBBLE: 0.45, ROCK: 0.42}
CLASS_TEXTURE = {1: 0.25, 2: 0.4, 3: 0.35, 4: 0.35, 5: 0.45, 6: 0.2, 7: 0.4}

_TEX_N = 1024          # texels per tile side (power of two)
_TEX_RES = 0.01        # metres per texel, fine octave
_BLOCK = 1 << 16       # pixels per shading block
_BETA = np.array([0.42, 0.10, 0.08], np.float32)   # attenuation (1/m), R G B
_WATER = np.array([0.012, 0.10, 0.14], np.float32)  # backscatter colour (linear)
_BETA_BACK = 0.16
_EXPOSURE = 1.7
_SUN = np.array([0.25, 0.15, 1.0]) / np.linalg.norm([0.25, 0.15, 1.0])
_AX_U = np.array([1, 0, 0])   # projection plane per dominant normal axis: x->(y,z), y->(x,z), z->(x,y)
_AX_V = np.array([2, 2, 1])


@dataclass
class Appearance:
    """Per-face shading inputs: albedo (F, 3) float32 linear RGB, normals (F, 3) float32, axis (F,) int8
    (dominant normal axis, picks the texture plane), tex_amp (F,) float32."""

    albedo: np.ndarray
    normals: np.ndarray
    axis: np.ndarray
    tex_amp: np.ndarray


def face_appearance(rng: np.random.Generator, mesh: Mesh, true_labels: np.ndarray, colony: np.ndarray,
                    material: np.ndarray) -> Appearance:
    """true_labels (F,), colony (F,) (-1 substrate), material (F,) (substrate material, ignored on colonies)."""
    f = mesh.n_faces
    alb = np.zeros((f, 3), np.float32)
    amp = np.zeros(f, np.float32)
    sub = colony < 0
    for m, col in MATERIAL_ALBEDO.items():
        sel = sub & (material == m)
        alb[sel] = col
        amp[sel] = MATERIAL_TEXTURE[m]
    n_col = int(colony.max()) + 1 if (~sub).any() else 0
    col_var = np.exp(rng.normal(0, 0.10, (max(n_col, 1), 3)) + rng.normal(0, 0.14, (max(n_col, 1), 1)))
    for c, col in CLASS_ALBEDO.items():
        sel = ~sub & (true_labels == c)
        alb[sel] = np.asarray(col, np.float32) * col_var[colony[sel]]
        amp[sel] = CLASS_TEXTURE[c]
    alb *= np.exp(rng.normal(0, np.where(sub, 0.015, 0.04)[:, None])).astype(np.float32)
    # substrate: low-frequency algae / sediment patches by position
    xy = mesh.face_centroids[:, :2]
    patch = np.sin(xy[:, 0] * 1.7 + np.sin(xy[:, 1] * 1.3) * 2.0) * np.sin(xy[:, 1] * 1.1 + 0.7)
    alb[sub] *= (1.0 + 0.12 * patch[sub, None] * np.array([[-0.5, 0.6, -0.3]])).astype(np.float32)
    n = mesh.face_normals.astype(np.float32)
    axis = np.argmax(np.abs(n), axis=1).astype(np.int8)
    return Appearance(np.clip(alb, 0, 1), n, axis, amp)


def _textures(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A tiling texture (N, N, 2) float32 (fine and coarse octave, zero mean, ~unit range) and a caustics
    tile (N, N) in [0, 1]."""
    shape = (_TEX_N, _TEX_N)
    fine = 0.6 * smooth_noise(rng, shape, 0.8, wrap=True) + 0.4 * smooth_noise(rng, shape, 2.5, wrap=True)
    coarse = 0.6 * smooth_noise(rng, shape, 7.0, wrap=True) + 0.5 * smooth_noise(rng, shape, 22.0, wrap=True)
    tex = np.stack([np.tanh(fine / 1.5), np.tanh(coarse / 1.5)], axis=-1)
    band = smooth_noise(rng, shape, 9.0, wrap=True) + 0.5 * smooth_noise(rng, shape, 4.0, wrap=True)
    caustic = np.exp(-(band / 0.22) ** 2)
    return tex.astype(np.float32), caustic.astype(np.float32)


class Renderer:
    """Render survey images of one mesh. `render(camera, rng)` -> (rgb (H, W, 3) uint8, face_ids (H, W) int64).

    Shading runs in float32 over blocks of `_BLOCK` pixels (temporaries stay in cache) spread over
    `threads` worker threads (numpy, OpenCV and Open3D release the GIL); the blocks write disjoint
    slices, so the image does not depend on the thread count or scheduling.
    """

    def __init__(self, mesh: Mesh, appearance: Appearance, rng: np.random.Generator, sensor_noise: float = 0.012,
                 caster: RayCaster | None = None, threads: int | None = None):
        self.mesh = mesh
        self.app = appearance
        self.caster = caster or RayCaster(mesh)
        tex, self.caustic = _textures(rng)
        # the shader only uses 0.6 fine + 0.7 coarse at one texel: combine once (the same float32 values)
        self.tex = tex
        self._tex_mix = np.ascontiguousarray(0.6 * tex[..., 0] + 0.7 * tex[..., 1]).ravel()
        self._caustic_flat = np.ascontiguousarray(self.caustic).ravel()
        self.sensor_noise = float(sensor_noise)
        self.threads = max(1, min(4, os.cpu_count() or 1)) if threads is None else max(1, int(threads))
        self._grids: dict = {}
        # per-face light: two-sided Lambert from the sun plus ambient; caustic weight on up-facing faces
        nrm = appearance.normals
        lam = 0.22 + 0.85 * np.abs(nrm @ _SUN.astype(np.float32))
        up = 0.28 * np.abs(nrm[:, 2])
        table = np.column_stack([lam, up, appearance.tex_amp, appearance.albedo, appearance.axis]).astype(np.float32)
        self._face_table = np.vstack([table, np.zeros((1, 7), np.float32)])  # last row: misses (index -1)
        self._face_rows = np.ascontiguousarray(self._face_table.T)  # (7, F + 1), gathered per row
        self._coef = -np.array([*_BETA, _BETA_BACK], np.float32)
        self._noise_rng = np.random.default_rng(rng.integers(0, 2**63))

    def _grid(self, camera: Camera) -> np.ndarray:
        """Camera-frame unit ray directions (H*W, 3) float64 of the sensor, computed once per intrinsics
        through `RayCaster.camera_rays` (which caches the exact undistortion per sensor)."""
        key = camera.intrinsics
        g = self._grids.get(key)
        if g is None:
            _, d = self.caster.camera_rays(Camera("grid", key, np.eye(4)))
            g = self._grids[key] = np.ascontiguousarray(d, dtype=np.float64)
        return g

    def shade(self, origins: np.ndarray, face_ids: np.ndarray, dist: np.ndarray, dirs: np.ndarray,
              out: np.ndarray | None = None) -> np.ndarray:
        """Linear RGB (N, 3) float32 for rays from origins ((3,) or (N, 3) world: a rolling-shutter camera's
        rays start at the centre of their row) with hit face ids (N,) int (-1 miss), distances (N,), unit
        directions (N, 3) (float32 or float64); written into `out` (N, 3) float32 when given.

        Works channel-planar ((k, N) float32 rows): numpy is slow on (N, 3) arrays with a 3-long inner loop.
        """
        miss = face_ids < 0
        any_miss = bool(miss.any())
        t = dist.astype(np.float32)  # a copy: misses are zeroed below
        if any_miss:
            t[miss] = 0.0
        c = np.asarray(origins, dtype=np.float32).T  # (3,) or (3, n): either adds per row below
        d = dirs.T.astype(np.float32)  # (3, n)
        px, py, pz = d * t[None, :]
        px += c[0]
        py += c[1]
        pz += c[2]
        face = np.take(self._face_rows, face_ids, axis=1)  # (7, n): lam, up, amp, r, g, b, axis (-1 -> dummy)
        lam, up, amp, alb, ax = face[0], face[1], face[2], face[3:6], face[6]
        mask = _TEX_N - 1
        # caustics in the (x, y) plane
        ic = (py * (1 / 0.012)).astype(np.int32)
        ic &= mask
        ic *= _TEX_N
        k = (px * (1 / 0.012)).astype(np.int32)
        k &= mask
        ic += k
        light = np.take(self._caustic_flat, ic)
        light *= up
        light += lam
        # texture in the plane picked by the dominant normal axis: x->(y,z), y->(x,z), z->(x,y)
        u = np.where(ax == 0, py, px)
        v = np.where(ax == 2, py, pz)
        i1 = (v * (1 / _TEX_RES)).astype(np.int32)
        i1 &= mask
        i1 *= _TEX_N
        k = (u * (1 / _TEX_RES)).astype(np.int32)
        k &= mask
        i1 += k
        tx = np.take(self._tex_mix, i1)
        tx *= amp
        tx += 1.0
        light *= tx
        ex = cv2.exp(self._coef[:, None] * t[None, :])  # (4, n): attenuation R G B, backscatter
        col = alb * ex[:3]
        col *= light[None, :]
        back = 1.0 - ex[3]
        col += _WATER[:, None] * back[None, :]
        if any_miss:
            dz = np.clip(d[2, miss], -1, 1)  # looking up: brighter water
            col[:, miss] = _WATER[:, None] * (1.1 + 0.8 * dz[None, :])
        if out is None:
            return np.ascontiguousarray(col.T)
        out[...] = col.T
        return out

    def render(self, camera: Camera, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        h, w = camera.height, camera.width
        # Exactly the rays of RayCaster.render_face_ids (same camera_rays, same cast), so the instance map
        # is what any stage re-renders.
        o, d = self.caster.camera_rays(camera)
        hits = self.caster.cast(o, d)
        fid = hits.face_ids
        # Open3D's hit parameter in units of the direction's length: the metric range for these unit rays
        t = hits._t
        vig = self._vignette(camera).ravel()
        lin = np.empty((h * w, 3), np.float32)

        def block(s: int) -> None:
            e = min(s + _BLOCK, h * w)
            out = lin[s:e]
            self.shade(o if o.ndim == 1 else o[s:e], fid[s:e], t[s:e], d[s:e], out=out)
            out *= vig[s:e, None]

        starts = range(0, h * w, _BLOCK)
        if self.threads > 1:
            with ThreadPoolExecutor(self.threads) as pool:
                list(pool.map(block, starts))
        else:
            for s in starts:
                block(s)
        lin = cv2.GaussianBlur(lin.reshape(h, w, 3), (0, 0), 0.6)
        if self.sensor_noise > 0:
            noise = self._noise(camera)
            oy, ox = rng.integers(0, noise.shape[0] - h + 1), rng.integers(0, noise.shape[1] - w + 1)
            lin += noise[oy:oy + h, ox:ox + w]
        np.clip(lin, 0, 1, out=lin)
        rgb = cv2.convertScaleAbs(cv2.pow(lin, 1 / 2.2), alpha=255.0)
        return rgb, fid.reshape(h, w)

    def _noise(self, camera: Camera) -> np.ndarray:
        """A sensor-noise field larger than the image, drawn once per sensor; each image takes a random crop."""
        key = ("noise", camera.intrinsics)
        v = self._grids.get(key)
        if v is None:
            shape = (camera.height + 97, camera.width + 131, 3)
            v = self._grids[key] = (self._noise_rng.standard_normal(shape, dtype=np.float32) * self.sensor_noise)
        return v

    def _vignette(self, camera: Camera) -> np.ndarray:
        key = ("vig", camera.intrinsics)
        v = self._grids.get(key)
        if v is None:
            cosang = self._grid(camera)[:, 2].reshape(camera.height, camera.width).astype(np.float32)
            v = self._grids[key] = ((0.35 + 0.65 * cosang ** 3) * _EXPOSURE).astype(np.float32)
        return v


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    """RGB (H, W, 3) uint8 -> JPEG bytes (deterministic for a fixed quality)."""
    ok, buf = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def instance_boxes(colony_map: np.ndarray, min_pixels: int = 30, min_side: int = 4, step: int = 1,
                   size: tuple[int, int] | None = None) -> list[tuple[int, tuple[int, int, int, int], int]]:
    """Visible extent of each colony in an instance map (H, W) int64 (colony id, -1 none).

    Returns [(colony_id, (x0, y0, x1, y1) pixel edges, pixel count)] sorted by colony id, for colonies with at
    least `min_pixels` pixels and both sides at least `min_side` px. A pixel at column i spans [i, i+1].
    With `step` > 1 the map holds every step-th pixel of an image of `size` (width, height) px
    (`RayCaster.render_face_ids`): each sample stands for a step x step block, edges and counts are in
    the image's pixels (edges clipped to it; within `step` px of the full render's).
    """
    from scipy import ndimage

    ids = colony_map + 1
    counts = np.bincount(ids.ravel()) * (step * step)
    w, h = size if size is not None else (colony_map.shape[1] * step, colony_map.shape[0] * step)
    out = []
    for k, sl in enumerate(ndimage.find_objects(ids.astype(np.int32)), start=1):
        if sl is None or counts[k] < min_pixels:
            continue
        y0, y1, x0, x1 = sl[0].start * step, sl[0].stop * step, sl[1].start * step, sl[1].stop * step
        x1, y1 = min(x1, w), min(y1, h)
        if x1 - x0 < min_side or y1 - y0 < min_side:
            continue
        out.append((k - 1, (int(x0), int(y0), int(x1), int(y1)), int(counts[k])))
    return out
