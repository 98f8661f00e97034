"""From the project CRS to the adjustment's local Cartesian frame and back (issue 7's wiring).

`topocentric` (default): a local East-North-Up frame at the block centre (adjustment/frames.py), so no map
distortion or earth curvature enters the collinearity equations; GNSS heights are ellipsoidal, GCP heights
orthometric unless declared otherwise, and a geoid (a user grid or an explicit constant) links them.
`projected`: the naive alternative, the project CRS shifted to a rounded origin, heights as given; kept for
blocks simulated in a map plane and to show what the naive adjustment costs."""

from __future__ import annotations


from dataclasses import dataclass
from pathlib import Path

import numpy as np

from adjustment.frames import FrameError, Geoid, LocalFrame, check_lat_lon_deg, check_projected_xy

from .errors import InputError


def read_geoid_grid(path: Path) -> Geoid:
    """A geoid undulation grid (GeoTIFF in geographic degrees) read with rasterio."""
    import rasterio

    try:
        with rasterio.open(path) as ds:
            if ds.crs is not None and not ds.crs.is_geographic:
                raise InputError("the geoid grid must be in geographic (lat/lon) degrees", path)
            return Geoid.from_grid(ds.read(1).astype(float), ds.transform, Path(path).name, ds.nodata)
    except rasterio.errors.RasterioIOError as e:
        raise InputError(f"cannot read the geoid grid: {e}", path) from None


@dataclass
class Conversion:
    """The local frame chosen for a project and the converted positions and attitudes."""

    kind: str
    frame: LocalFrame | None  # None in 'projected' mode
    origin_m: np.ndarray  # projected-mode origin (zeros in topocentric mode)
    geoid: Geoid
    description: dict


def _geoid_for(conf, geoid_path: Path | None) -> Geoid:
    if geoid_path is not None and conf.geoid_undulation_m is not None:
        raise InputError("give either [inputs] geoid (a grid) or [import] geoid_undulation_m, not both")
    if geoid_path is not None:
        return read_geoid_grid(geoid_path)
    if conf.geoid_undulation_m is not None:
        return Geoid.constant(conf.geoid_undulation_m)
    return Geoid.none()


def convert_inputs(crs: str, conf, pos, gcps, geoid_path: Path | None) -> tuple[Conversion, dict]:
    """Local-frame positions (m) and attitudes (rad) of the POS and GCP tables; raises InputError on bad frames."""
    geoid = _geoid_for(conf, geoid_path)
    needs_geoid = (gcps is not None and conf.gcp_heights == "orthometric") != \
        (pos is not None and conf.pos_heights == "orthometric")
    if conf.local_frame == "topocentric":
        needs_geoid = (gcps is not None and conf.gcp_heights == "orthometric") or \
                      (pos is not None and conf.pos_heights == "orthometric")
    if needs_geoid and geoid.kind == "none":
        raise InputError("heights are orthometric but no geoid is given: PROJ has no geoid grid here, so give "
                         "[inputs] geoid (a GeoTIFF of undulations) or [import] geoid_undulation_m (a constant), "
                         "or declare the heights ellipsoidal ([import] gcp_heights / pos_heights)")
    out: dict = {}
    if pos is None and gcps is None:
        # no ground coordinates at all (e.g. orthorectify with given orientations): nothing to place a frame on,
        # and nothing is expressed in one; the project CRS itself serves
        desc = {"kind": "projected", "crs": crs, "origin_m": [0.0, 0.0, 0.0], "geoid": geoid.description,
                "note": "no POS and no GCPs: the project CRS itself (no ground coordinates in the inputs)"}
        return Conversion("projected", None, np.zeros(3), geoid, desc), out
    if conf.local_frame == "projected":
        ref = pos.position if pos is not None and pos.position_kind == "projected" else (
            gcps.xyz if gcps is not None else np.zeros((1, 3)))
        if pos is not None and pos.position_kind == "geodetic":
            raise InputError("local_frame = 'projected' needs POS positions in the project CRS (x_m, y_m, z_m); "
                             "use local_frame = 'topocentric' for lat/lon", pos.path, pos.header_line)
        c = ref.mean(axis=0)
        origin = np.array([np.round(c[0], -2), np.round(c[1], -2), 0.0])

        def height_shift(xy, kind):
            if geoid.kind == "none" or kind == "ellipsoidal":
                return 0.0
            lat, lon = _geodetic_of_projected(crs, xy)
            return geoid.undulation_m(lat, lon)

        if pos is not None:
            _check_projected(crs, pos.position[:, 0], pos.position[:, 1], pos.path, "x_m/y_m")
            z = pos.position[:, 2] + height_shift(pos.position[:, :2], conf.pos_heights)
            out["pos_xyz"] = np.column_stack([pos.position[:, :2] - origin[:2], z])
            out["pos_angles"] = pos.angles_rad.copy()
        if gcps is not None:
            _check_projected(crs, gcps.xyz[:, 0], gcps.xyz[:, 1], gcps.path, "x_m/y_m")
            z = gcps.xyz[:, 2] + height_shift(gcps.xyz[:, :2], conf.gcp_heights)
            out["gcp_xyz"] = np.column_stack([gcps.xyz[:, :2] - origin[:2], z])
        desc = {"kind": "projected", "crs": crs, "origin_m": origin.tolist(), "geoid": geoid.description,
                "note": "naive: the project CRS shifted to the origin; map scale and earth curvature are not "
                        "corrected"}
        return Conversion("projected", None, origin, geoid, desc), out

    # topocentric
    try:
        if pos is not None and pos.position_kind == "geodetic":
            check_lat_lon_deg(pos.position[:, 0], pos.position[:, 1], f"{pos.path} columns lat_deg/lon_deg", crs)
            lat, lon = np.radians(pos.position[:, 0]), np.radians(pos.position[:, 1])
            frame = LocalFrame.from_geodetic_block(crs, lat, lon)
        elif pos is not None:
            _check_projected(crs, pos.position[:, 0], pos.position[:, 1], pos.path, "x_m/y_m")
            frame = LocalFrame.from_projected_block(crs, pos.position[:, 0], pos.position[:, 1])
        elif gcps is not None:
            _check_projected(crs, gcps.xyz[:, 0], gcps.xyz[:, 1], gcps.path, "x_m/y_m")
            frame = LocalFrame.from_projected_block(crs, gcps.xyz[:, 0], gcps.xyz[:, 1])
        else:
            raise InputError("a topocentric frame needs POS or GCP positions to place its origin; give them or "
                             "set [import] local_frame = 'projected'")
        if pos is not None:
            if pos.position_kind == "geodetic":
                h = pos.position[:, 2]
                if conf.pos_heights == "orthometric":
                    h = geoid.ellipsoidal_from_orthometric(h, lat, lon)
            else:
                lat, lon = frame.geodetic_from_projected(pos.position[:, 0], pos.position[:, 1])
                h = pos.position[:, 2]
                if conf.pos_heights == "orthometric":
                    h = geoid.ellipsoidal_from_orthometric(h, lat, lon)
            out["pos_xyz"] = frame.local_from_geodetic(lat, lon, h)
            a = pos.angles_rad
            if pos.angle_kind == "none":  # positions only
                out["pos_angles"] = np.full((len(a), 3), np.nan)
            elif pos.angle_kind == "roll_pitch_heading":
                out["pos_angles"] = np.column_stack(frame.local_angles_from_navigation(
                    lat, lon, a[:, 0], a[:, 1], a[:, 2], conv=conf.pos_angles))
            else:
                if pos.position_kind == "geodetic":
                    raise InputError("phi/omega/kappa with lat/lon positions are ambiguous (which mapping frame?); "
                                     "give roll/pitch/heading, or x_m/y_m/z_m in the project CRS", pos.path,
                                     pos.header_line)
                out["pos_angles"] = np.column_stack(frame.local_from_grid_angles(
                    lat, lon, a[:, 0], a[:, 1], a[:, 2], conf.pos_angles))
        if gcps is not None:
            glat, glon = frame.geodetic_from_projected(gcps.xyz[:, 0], gcps.xyz[:, 1])
            h = gcps.xyz[:, 2]
            if conf.gcp_heights == "orthometric":
                h = geoid.ellipsoidal_from_orthometric(h, glat, glon)
            out["gcp_xyz"] = frame.local_from_geodetic(glat, glon, h)
    except FrameError as e:
        raise InputError(str(e)) from None
    desc = {"kind": "topocentric", "local_frame": frame.to_dict(), "geoid": geoid.description,
            "gcp_heights": conf.gcp_heights, "pos_heights": conf.pos_heights}
    return Conversion("topocentric", frame, np.zeros(3), geoid, desc), out


def _geodetic_of_projected(crs: str, xy: np.ndarray):
    frame = LocalFrame(crs_input=crs, lat0_rad=0.0, lon0_rad=0.0)
    return frame.geodetic_from_projected(xy[:, 0], xy[:, 1])


def _check_projected(crs, x, y, path, cols) -> None:
    try:
        check_projected_xy(crs, x, y, f"{path} columns {cols}")
    except FrameError as e:
        raise InputError(str(e)) from None


def projected_from_local(description: dict, xyz_local_m: np.ndarray, geoid: Geoid | None = None,
                         heights: str = "orthometric") -> np.ndarray:
    """Project-CRS coordinates (n, 3) of local-frame points, heights orthometric (with the geoid) or ellipsoidal."""
    xyz = np.asarray(xyz_local_m, float).reshape(-1, 3)
    if description["kind"] == "projected":
        return xyz + np.asarray(description["origin_m"])
    frame = LocalFrame.from_dict(description["local_frame"])
    x, y, h = frame.projected_from_local(xyz)
    if heights == "orthometric" and geoid is not None and geoid.kind != "none":
        lat, lon, _ = frame.geodetic_from_local(xyz)
        h = geoid.orthometric_from_ellipsoidal(h, lat, lon)
    return np.column_stack([x, y, h])


