"""WGS-84 written out from its definition, for tests to hold the code's geodesy against: a
geodetic point's ECEF and a point's east-north-up at a geodetic site, by the rotation matrix."""

import numpy as np

A, F = 6378137.0, 1 / 298.257223563  # WGS-84: semi-major axis, flattening
E2 = F * (2 - F)


def ecef(lat_deg: float, lon_deg: float, h: float) -> np.ndarray:
    """Geodetic -> ECEF."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    n = A / np.sqrt(1 - E2 * np.sin(lat) ** 2)
    return np.array(
        [
            (n + h) * np.cos(lat) * np.cos(lon),
            (n + h) * np.cos(lat) * np.sin(lon),
            (n * (1 - E2) + h) * np.sin(lat),
        ]
    )


def enu(p: np.ndarray, site: tuple[float, float, float]) -> np.ndarray:
    """ECEF -> east-north-up at a geodetic site (lat, lon degrees, height m)."""
    lat, lon = np.radians(site[0]), np.radians(site[1])
    rot = np.array(
        [
            [-np.sin(lon), np.cos(lon), 0.0],
            [-np.sin(lat) * np.cos(lon), -np.sin(lat) * np.sin(lon), np.cos(lat)],
            [np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)],
        ]
    )
    return rot @ (p - ecef(*site))
