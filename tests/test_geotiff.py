"""GeoTIFF maps (core/exchange/geotiff.py) opened with rasterio: CRS, transform, nodata, the frame said in
the metadata, and every pixel of a colony on its outline; in a local frame and in a projected CRS."""
from __future__ import annotations

import numpy as np
import pytest
import rasterio
from shapely.geometry import Point
from shapely.ops import unary_union

from core.exchange.geotiff import map_frame, render_maps, write_survey_geotiffs
from core.georef import Georeference, WGS84_ECEF, enu_frame, geodetic_to_ecef, transform_points
from core.lifting.colony import Colony
from core.lifting.outline import facet_outline
from core.mesh import Mesh


def _reef(n: int = 40, size: float = 2.0) -> Mesh:
    """A bumpy square of n x n cells (world z up), heights up to 0.3, with a mound near (0.6, 0.5)."""
    xs = np.linspace(0, size, n + 1)
    gx, gy = np.meshgrid(xs, xs)
    gz = 0.3 * np.exp(-((gx - 0.6) ** 2 + (gy - 0.5) ** 2) / 0.05) + 0.02 * np.sin(5 * gx)
    v = np.column_stack([gx.ravel(), gy.ravel(), gz.ravel()])
    faces = []
    for r in range(n):
        for c in range(n):
            a = r * (n + 1) + c
            faces += [[a, a + 1, a + n + 2], [a, a + n + 2, a + n + 1]]
    return Mesh(v, np.array(faces), face_labels=np.ones(2 * n * n, np.int64))


def _colonies(mesh: Mesh) -> list[Colony]:
    centres = mesh.triangles.mean(axis=1)
    mound = np.flatnonzero(np.hypot(centres[:, 0] - 0.6, centres[:, 1] - 0.5) < 0.25)
    other = np.flatnonzero((centres[:, 0] > 1.3) & (centres[:, 0] < 1.7) & (centres[:, 1] > 1.2) & (centres[:, 1] < 1.5))
    return [Colony(id=7, class_id=1, class_name="coral", score=0.9, box=np.zeros(6), face_ids=mound,
                   detection_indices=[], image_ids=[]),
            Colony(id=12, class_id=1, class_name="coral", score=0.8, box=np.zeros(6), face_ids=other,
                   detection_indices=[], image_ids=[])]


def _pixels_on_outline(ds, ids, colony_id, outline_map, res) -> int:
    rows, cols = np.nonzero(ids == colony_id)
    assert len(rows) > 20
    xs, ys = rasterio.transform.xy(ds.transform, rows, cols)  # pixel centres, map coordinates
    grown = outline_map.buffer(1e-6 * res)
    assert all(grown.contains(Point(x, y)) for x, y in zip(xs, ys))
    return len(rows)


def test_local_frame_maps_in_metres_with_colonies_on_their_outlines(tmp_path):
    mesh = _reef()
    cols = _colonies(mesh)
    up = np.array([0.0, 0.0, 1.0])
    mpu = 0.5  # metres per mesh unit
    frame = map_frame(up, None, mpu)
    maps = render_maps(mesh, cols, frame, res_m=0.01)
    paths = write_survey_geotiffs(tmp_path, maps)
    with rasterio.open(paths["colonies"]) as ds:
        assert ds.crs is None and "local frame" in ds.tags()["REEFLIFT_FRAME"] and "metres" in ds.tags()["REEFLIFT_FRAME"]
        assert ds.transform.a == pytest.approx(0.01) and ds.transform.e == pytest.approx(-0.01)
        assert ds.width == 100 and ds.height == 100  # 2 units x 0.5 m / 1 cm
        assert ds.nodata == -1 and ds.dtypes[0] == "int32"
        ids = ds.read(1)
        f = frame.world_to_map
        for c in cols:
            outline = facet_outline(mesh, c.face_ids, up)  # ground plane, mesh units
            ring_map = unary_union([type(p)(f(np.column_stack([np.asarray(p.exterior.coords), np.zeros(len(p.exterior.coords))]))[:, :2])
                                    for p in outline.geoms])
            n = _pixels_on_outline(ds, ids, c.id, ring_map, 0.01)
            # and the colony's pixels cover its outline's area (to the pixels its boundary cuts)
            assert n * 1e-4 == pytest.approx(ring_map.area, rel=0.15)
        assert set(np.unique(ids)) == {-1, 7, 12}
    with rasterio.open(paths["dem"]) as ds:
        dem = ds.read(1)
        assert ds.dtypes[0] == "float32" and np.isfinite(dem).all()  # the reef covers the grid
        assert np.nanmax(dem) == pytest.approx(0.3 * mpu, rel=0.05)  # the mound's top, metres
    with rasterio.open(paths["ortho"]) as ds:
        assert ds.count == 3 and ds.dtypes[0] == "uint8" and ds.read().max() > 0


def test_projected_crs_maps_carry_the_crs_and_a_north_up_transform(tmp_path):
    mesh = _reef()
    cols = _colonies(mesh)
    utm = "EPSG:32617"
    lon, lat, h = -80.1, 25.2, -6.0
    # world -> ENU metres at (lon, lat): 0.5 x a rotation about the vertical
    a = np.radians(30.0)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    matrix = np.eye(4)
    matrix[:3, :3] = 0.5 * rot
    from pyproj import CRS

    geo = Georeference(matrix, CRS.from_user_input(utm).to_wkt(version="WKT1_GDAL"), "projected", (lon, lat, h))
    frame = map_frame(np.array([0, 0, 1.0]), geo, None)
    maps = render_maps(mesh, cols, frame, res_m=0.02)
    paths = write_survey_geotiffs(tmp_path, maps)
    with rasterio.open(paths["colonies"]) as ds:
        assert ds.crs.to_epsg() == 32617
        assert ds.transform.b == 0 and ds.transform.d == 0  # north-up
        assert ds.transform.a == pytest.approx(0.02) and ds.transform.e == pytest.approx(-0.02)
        centre = transform_points(geodetic_to_ecef(np.array([lon]), np.array([lat]), np.array([h])), WGS84_ECEF, utm)[0]
        # the grid's corner is the reef's bounding box in UTM, within a pixel of where the similarity puts it
        corners = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0], [2, 2, 0.0]])
        east_north = transform_points(geo.to_ecef(corners), WGS84_ECEF, utm)
        assert ds.transform.c == pytest.approx(east_north[:, 0].min(), abs=0.02)
        assert ds.transform.f == pytest.approx(east_north[:, 1].max(), abs=0.02)
        assert np.hypot(*(east_north[0, :2] - centre[:2])) < 1e-3  # world origin = the ENU origin
        ids = ds.read(1)
        for c in cols:
            outline = facet_outline(mesh, c.face_ids, np.array([0, 0, 1.0]))
            parts = []
            for p in outline.geoms:
                ring = np.asarray(p.exterior.coords)
                parts.append(type(p)(frame.world_to_map(np.column_stack([ring, np.zeros(len(ring))]))[:, :2]))
            _pixels_on_outline(ds, ids, c.id, unary_union(parts), 0.02)
    with rasterio.open(paths["dem"]) as ds:
        assert ds.crs.to_epsg() == 32617 and "ellipsoidal" in ds.tags()["REEFLIFT_HEIGHT_UNIT"]
        assert np.nanmax(ds.read(1)) == pytest.approx(h + 0.5 * 0.3, abs=0.01)


def test_cli_writes_the_three_maps_and_taglab_points_at_geotiffs(tmp_path, tiny_dir):
    """`reeflift export geotiff` on a run of the `tiny` survey (its true colonies as the run's colonies), and the
    TagLab project's channels: the ortho and DEM GeoTIFFs, on its map's pixel grid."""
    import json
    import zipfile

    from core.exchange.export import taglab_export
    from core.exchange.taglab import read_taglab_project
    from core.lifting.colony import colonies_to_json
    from core.survey import load_survey
    from reeflift.cli import main
    from tests.test_exchange import _true_colonies

    survey = load_survey(tiny_dir)
    cols = _true_colonies(survey)
    run = tmp_path / "run"
    run.mkdir()
    (run / "colonies.json").write_text(json.dumps({"survey": str(tiny_dir), "colonies": colonies_to_json(cols)}))
    assert main(["export", "geotiff", str(run), "--out", str(tmp_path / "maps"), "--res-mm", "20", "--no-images",
                 "--metres-per-unit", "1"]) == 0
    with rasterio.open(tmp_path / "maps" / "colonies.tif") as ds:
        assert ds.crs is None and ds.transform.a == pytest.approx(0.02) and "local frame" in ds.tags()["REEFLIFT_FRAME"]
        found = set(np.unique(ds.read(1))) - {-1}
        assert len(found) >= 0.8 * len(cols) and found <= {c.id for c in cols}
    for name in ("ortho.tif", "dem.tif"):
        with rasterio.open(tmp_path / "maps" / name) as ds:
            assert ds.transform.a == pytest.approx(0.02)
    taglab_export(tmp_path / "p.zip", [survey], [cols], ["2025-01-01"], ["reef"], res=0.02, images=False)
    project = read_taglab_project(tmp_path / "p.zip")
    image = json.loads(zipfile.ZipFile(tmp_path / "p.zip").read("project.json"))["images"][0]
    assert [c["type"] for c in image["channels"]] == ["RGB", "DEM"]
    assert [c["filename"] for c in image["channels"]] == ["ortho_map1.tif", "dem_map1.tif"]
    with zipfile.ZipFile(tmp_path / "p.zip") as z, rasterio.MemoryFile(z.read("dem_map1.tif")) as mem, mem.open() as ds:
        assert (ds.width, ds.height) == (image["width"], image["height"]) and ds.dtypes[0] == "float32"
        assert ds.transform.a == pytest.approx(0.02)  # the map's mm_per_px, in metres
    assert project["maps"]
    assert main(["export", "geotiff", str(run), "--out", str(tmp_path / "m2"), "--res-mm", "0"]) == 2
