"""GeoTIFF maps of a survey for GIS and TagLab: an orthomosaic (RGB, from the mesh and the images), a DEM
(float32 heights) and a colony-id raster (int32, -1 = no colony), on one north-up pixel grid.

The map frame (`map_frame`):
- georeferenced survey (core.georef.Georeference): a projected CRS -> the rasters are in its horizontal CRS
  (a compound CRS's first part), heights in its vertical (the compound's vertical unit, else ellipsoidal
  metres); a geographic or geocentric CRS -> the WGS84 UTM zone of the survey (a metric grid, which
  TagLab's millimetres per pixel need), ellipsoidal heights in metres; a local CRS -> its own grid
  coordinates (written without a CRS: a local grid has no EPSG definition; the metadata carries its WKT).
- otherwise a local frame: the ground plane normal to the survey's up (core.lifting.measure.up_frame axes),
  in metres when the scale is known (mesh units x metres_per_unit), heights along up, no CRS; the metadata
  (`REEFLIFT_FRAME`) says which.

Each pixel is a ray cast straight down through the pixel centre (core.exchange.ortho.cast_down), so the
orthomosaic, the DEM and the colony raster show the same top surface. A colony's pixels are where its
facets are the topmost, so they lie within its outline (the projection of all its facets).
"""
from __future__ import annotations
# Deferred imports: core.exchange.ortho (Open3D's raycaster) loads with the first map rendered, so the API,
# which imports this module for its routes, starts without Open3D (~200 MB of RSS).

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import rasterio
from rasterio.crs import CRS as RasterCRS
from rasterio.transform import Affine

from core.exchange.facets import face_ids_of
from core.georef import WGS84_ECEF, Georeference, crs_linear_unit, horizontal_crs, parse_crs, transform_points
from core.lifting.measure import up_frame
from core.mesh import Mesh
from core.lifting.measure import estimate_up

COLONY_NODATA = -1


@dataclass
class MapFrame:
    """The horizontal frame of a survey's maps: `crs` (WKT, None for a local frame), `description` (for the
    metadata), `unit` / `height_unit` (names), `metres_per_unit` (of the horizontal map unit), `up` (3,)
    world, and the maps world (N, 3) <-> map (N, 3) = (x east-ish, y north-ish, height)."""

    crs: str | None
    description: str
    unit: str
    height_unit: str
    metres_per_unit: float
    up: np.ndarray
    world_to_map: Callable[[np.ndarray], np.ndarray]
    map_to_world: Callable[[np.ndarray], np.ndarray]


def utm_zone_epsg(lon: float, lat: float) -> str:
    """"EPSG:326zz" / "EPSG:327zz": the WGS84 UTM zone of a longitude, latitude (degrees)."""
    zone = int(np.floor((lon + 180.0) / 6.0)) % 60 + 1
    return f"EPSG:{32600 + zone if lat >= 0 else 32700 + zone}"


def map_frame(up: np.ndarray, georeference: Georeference | None = None,
              metres_per_unit: float | None = None) -> MapFrame:
    """The frame of the maps (module docstring). up (3,): the survey's up (used without a georeference);
    metres_per_unit: the survey's scale (None: unknown, the local frame is then in mesh units, and so is
    the resolution given to `render_maps`)."""
    geo = georeference
    if geo is None:
        f = up_frame(np.asarray(up, dtype=np.float64))
        s = float(metres_per_unit) if metres_per_unit is not None else 1.0
        unit = "m" if metres_per_unit is not None else "mesh unit"
        what = (f"local frame: reeflift ground plane of the survey (x = {_vec(f[0])}, y = {_vec(f[1])}, up = "
                f"{_vec(f[2])} in the mesh frame, origin at the mesh origin), "
                + (f"metres (metres_per_unit {s:.9g})" if metres_per_unit is not None else "mesh units (scale unknown)"))
        # map units are metres (scale known) or mesh units: a map unit is the unit `res_m` is read in
        return MapFrame(None, what, unit, unit, 1.0, f[2], lambda p: (np.asarray(p).reshape(-1, 3) @ f.T) * s,
                        lambda m: (np.asarray(m).reshape(-1, 3) / s) @ f)
    if geo.origin is None:  # a local CRS: its own grid coordinates
        unit = crs_linear_unit(geo.crs)
        name, factor = unit if unit is not None and np.isfinite(unit[1]) and unit[1] > 0 else ("metre", 1.0)
        return MapFrame(None, f"local CRS of the survey's markers (no EPSG definition; WKT: {geo.crs})", name, name,
                        factor, geo.up, geo.to_target, geo.from_target)
    if geo.kind == "projected" and horizontal_crs(geo.crs) is not None:
        horizontal = horizontal_crs(geo.crs)
        name, factor = crs_linear_unit(geo.crs) or ("metre", 1.0)
        target = geo.crs
        height_unit = _height_unit(geo.crs) or "m (ellipsoidal)"
        what = f"the survey's projected CRS {horizontal.name} (heights: {height_unit})"
        return MapFrame(horizontal.to_wkt(), what, name, height_unit, factor, geo.up,
                        lambda p: transform_points(geo.to_ecef(p), WGS84_ECEF, target),
                        lambda m: geo.from_ecef(transform_points(m, target, WGS84_ECEF)))
    lon, lat, _ = geo.origin
    utm = utm_zone_epsg(lon, lat)
    return MapFrame(RasterCRS.from_user_input(utm).to_wkt(),
                    f"WGS84 UTM zone {utm} of the survey (its CRS is {geo.kind}: degrees make no square pixels), "
                    "ellipsoidal heights", "metre", "m (ellipsoidal)", 1.0, geo.up,
                    lambda p: transform_points(geo.to_ecef(p), WGS84_ECEF, utm),
                    lambda m: geo.from_ecef(transform_points(m, utm, WGS84_ECEF)))


def _height_unit(wkt: str) -> str | None:
    """The vertical unit and CRS name of a compound CRS, None otherwise."""
    crs = parse_crs(wkt)
    if crs is not None and crs.is_compound and len(crs.sub_crs_list) > 1:
        axes = crs.sub_crs_list[1].axis_info
        if axes:
            return f"{axes[0].unit_name} ({crs.sub_crs_list[1].name})"
    return None


def _vec(v: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:.6g}" for x in v) + ")"


@dataclass(frozen=True)
class MapGrid:
    """Pixel (col, row) has its centre at map (x0 + (col + 0.5) res, y1 - (row + 0.5) res); res in map units."""

    x0: float
    y1: float
    res: float
    width: int
    height: int

    @property
    def transform(self) -> Affine:
        return Affine(self.res, 0.0, self.x0, 0.0, -self.res, self.y1)

    def centres(self) -> np.ndarray:
        """(H*W, 2) map x, y of the pixel centres, row-major."""
        cols, rows = np.meshgrid(np.arange(self.width), np.arange(self.height))
        return np.column_stack([self.x0 + (cols.ravel() + 0.5) * self.res, self.y1 - (rows.ravel() + 0.5) * self.res])


def map_grid(mesh: Mesh, frame: MapFrame, res_m: float, max_samples: int = 200_000) -> tuple[MapGrid, float]:
    """The grid covering the mesh at `res_m` metres per pixel (ground), and the median map height of the
    mesh (the plane the pixel centres are placed on before casting down). Extents from up to
    `max_samples` vertices (every k-th) mapped into the frame."""
    v = mesh.vertices[:: max(1, len(mesh.vertices) // max_samples)]
    m = frame.world_to_map(v)
    res = res_m / frame.metres_per_unit
    lo, hi = m[:, :2].min(axis=0), m[:, :2].max(axis=0)
    w = max(1, int(np.ceil((hi[0] - lo[0]) / res)))
    h = max(1, int(np.ceil((hi[1] - lo[1]) / res)))
    return MapGrid(float(lo[0]), float(hi[1]), float(res), w, h), float(np.median(m[:, 2]))


@dataclass
class SurveyMaps:
    """`ortho` (H, W, 3) uint8, `dem` (H, W) float32 (nan: off the mesh), `colonies` (H, W) int32 (-1: none)."""

    frame: MapFrame
    grid: MapGrid
    ortho: np.ndarray
    dem: np.ndarray
    colonies: np.ndarray


def render_maps(mesh: Mesh, colonies, frame: MapFrame, res_m: float, cameras=None, image_loader=None,
                vocabulary=None) -> SurveyMaps:
    """The three maps of a survey (module docstring). colonies: objects with `id`, `score`, `face_ids`."""
    grid, z0 = map_grid(mesh, frame, res_m)
    xy = grid.centres()
    ground = frame.map_to_world(np.column_stack([xy, np.full(len(xy), z0)]))
    from core.exchange.ortho import cast_down

    cast = cast_down(mesh, ground, frame.up, cameras, image_loader, vocabulary)
    hit = cast.face_ids >= 0
    dem = np.full(len(xy), np.nan, np.float32)
    if hit.any():
        dem[hit] = frame.world_to_map(cast.points[hit])[:, 2]
    colony_of_face, _ = face_ids_of(mesh.n_faces, colonies)
    ids = np.full(len(xy), COLONY_NODATA, np.int32)
    ids[hit] = colony_of_face[cast.face_ids[hit]]
    shape = (grid.height, grid.width)
    return SurveyMaps(frame, grid, cast.rgb.reshape(*shape, 3), dem.reshape(shape), ids.reshape(shape))


def _tags(frame: MapFrame, what: str, extra: dict | None) -> dict:
    return {"REEFLIFT_MAP": what, "REEFLIFT_FRAME": frame.description, "REEFLIFT_UNIT": frame.unit,
            "REEFLIFT_HEIGHT_UNIT": frame.height_unit, **{k: str(v) for k, v in (extra or {}).items()}}


def write_geotiff(path: str | Path, data: np.ndarray, grid: MapGrid, frame: MapFrame, what: str,
                  nodata=None, extra_tags: dict | None = None) -> None:
    """(H, W) or (H, W, B) array -> a tiled, deflate-compressed GeoTIFF on `grid` in `frame`'s CRS."""
    bands = data[:, :, None] if data.ndim == 2 else data
    profile = {"driver": "GTiff", "width": grid.width, "height": grid.height, "count": bands.shape[2],
               "dtype": bands.dtype.name, "transform": grid.transform, "compress": "deflate"}
    if grid.width >= 256 and grid.height >= 256:
        profile.update(tiled=True, blockxsize=256, blockysize=256)
    if frame.crs is not None:
        profile["crs"] = RasterCRS.from_wkt(frame.crs)
    if nodata is not None:
        profile["nodata"] = nodata
    if bands.shape[2] == 3:
        profile["photometric"] = "RGB"
    with rasterio.open(path, "w", **profile) as dst:
        dst.write(np.moveaxis(bands, 2, 0))
        dst.update_tags(**_tags(frame, what, extra_tags))


def write_survey_geotiffs(folder: str | Path, maps: SurveyMaps, prefix: str = "",
                          extra_tags: dict | None = None) -> dict[str, Path]:
    """Write ortho.tif, dem.tif and colonies.tif (with `prefix`) into `folder`; -> {kind: path}."""
    folder = Path(folder)
    out = {k: folder / f"{prefix}{k}.tif" for k in ("ortho", "dem", "colonies")}
    write_geotiff(out["ortho"], maps.ortho, maps.grid, maps.frame, "orthomosaic (RGB)", extra_tags=extra_tags)
    write_geotiff(out["dem"], maps.dem, maps.grid, maps.frame, f"DEM (heights, {maps.frame.height_unit})",
                  nodata=float("nan"), extra_tags=extra_tags)
    write_geotiff(out["colonies"], maps.colonies, maps.grid, maps.frame,
                  "colony ids (reeflift colony id of the topmost facet; -1 none)", nodata=COLONY_NODATA,
                  extra_tags=extra_tags)
    return out


def survey_maps(survey, colonies, res_m: float, metres_per_unit: float | None = None, images: bool = True
                ) -> SurveyMaps:
    """The maps of a loaded survey (core.survey.Survey: mesh, cameras, images) and its colonies at `res_m`
    ground metres per pixel: in its georeference's frame when its cameras carry one, else the local frame
    at `metres_per_unit` (default the survey's). images=False colours the ortho by label (faster)."""
    from core.exchange.ortho import image_loader

    cams = survey.cameras
    geo = getattr(cams, "georeference", None)
    mpu = metres_per_unit if metres_per_unit is not None else survey.metres_per_unit
    up = estimate_up(cams.values(), camera_set_up=getattr(cams, "up", None))
    frame = map_frame(up, geo, mpu)
    return render_maps(survey.mesh, colonies, frame, res_m, list(cams.values()) if images else None,
                       image_loader(survey) if images else None, survey.vocabulary)


def map_pixels(survey, res_m: float, metres_per_unit: float | None = None) -> int:
    """How many pixels `survey_maps` would draw (to refuse a resolution before rendering)."""
    cams = survey.cameras
    mpu = metres_per_unit if metres_per_unit is not None else survey.metres_per_unit
    frame = map_frame(estimate_up(cams.values(), camera_set_up=getattr(cams, "up", None)),
                      getattr(cams, "georeference", None), mpu)
    grid, _ = map_grid(survey.mesh, frame, res_m)
    return grid.width * grid.height
