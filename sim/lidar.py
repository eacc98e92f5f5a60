"""A spinning multi-beam lidar, ray cast against a world's primitives and ground heightfield, fully vectorised.

Rays are laid out as ``beams x columns`` (elevation x azimuth). Boxes and cylinders are upright extrusions, so a
ray's horizontal projection decides where it enters and leaves their footprint once per (object, column) pair;
every beam of that column then only needs a 1-D interval test against the object's height span. Objects are
culled by range and by the azimuth sector they cover, so the work grows with what the sensor actually sees, not
with the size of the world. Ellipsoids (tree crowns) get an exact 3-D quadratic per (object, column, beam).
The ground is a heightfield: each downward ray is marched until it dips under it, then the crossing is bisected.

The whole scan is taken from one pose (no rolling shutter), so scans need no deskewing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sim.errors import InvalidSimConfigError
from sim.scene import Boxes, Cylinders, Ellipsoids, Scene
from sim.surface import Surface

F = NDArray[np.float64]

# Default vertical field of view (degrees), whatever the beam count: KITTI's HDL-64E, so that simulated scans
# look like the real data the world model also sees, and few beams point above the horizon, where large smooth
# facades make KISS-ICP drift in pitch (figures in docs/measurements.md).
DEFAULT_FOV_DEG = (2.0, -24.8)
SENSOR_HEIGHT_M = 1.73  # KITTI's Velodyne above the road: the named styles' mount height
GROUND_STEP_M = 4.0  # longest step of the ground march along a ray
HEIGHT_TILE_M = 16.0


@dataclass(frozen=True)
class LidarModel:
    """Geometry and error model of the sensor."""

    beams: int = 32
    fov_up_deg: float | None = None  # None: DEFAULT_FOV_DEG
    fov_down_deg: float | None = None
    columns: int = 1800  # azimuth steps per revolution (0.2 degrees)
    max_range_m: float = 100.0
    min_range_m: float = 1.5  # the ego car's own body is closer than this
    range_noise_m: float = 0.02
    dropout: float = 0.02  # base share of rays returning nothing; far, dark targets drop more
    intensity_noise: float = 0.03
    intensity_gain: float = 1.0  # the unit's calibration: reported intensity per unit of returned light

    def __post_init__(self) -> None:
        if not 4 <= self.beams <= 128:
            raise InvalidSimConfigError(f"beams must be 4..128, got {self.beams}")
        if not 90 <= self.columns <= 8192:
            raise InvalidSimConfigError(f"azimuth columns must be 90..8192, got {self.columns}")
        if not 5.0 <= self.max_range_m <= 300.0:
            raise InvalidSimConfigError(f"max range must be 5..300 m, got {self.max_range_m}")
        up, down = self.fov_deg
        if not -60.0 <= down < up <= 60.0:
            raise InvalidSimConfigError(f"vertical field of view must satisfy -60 <= down < up <= 60, got {down}..{up}")
        if not 0.0 <= self.dropout < 1.0:
            raise InvalidSimConfigError(f"dropout must be in [0, 1), got {self.dropout}")
        if not 0.0 < self.intensity_gain <= 5.0:
            raise InvalidSimConfigError(f"intensity gain must be in (0, 5], got {self.intensity_gain}")

    @property
    def fov_deg(self) -> tuple[float, float]:
        up = DEFAULT_FOV_DEG[0] if self.fov_up_deg is None else self.fov_up_deg
        down = DEFAULT_FOV_DEG[1] if self.fov_down_deg is None else self.fov_down_deg
        return up, down

    @property
    def elevations(self) -> F:
        up, down = self.fov_deg
        return np.deg2rad(np.linspace(up, down, self.beams))

    @property
    def azimuths(self) -> F:
        return np.arange(self.columns, dtype=np.float64) * (2 * np.pi / self.columns)


@dataclass
class Scan:
    """One revolution: points in the sensor frame (x forward, y left, z up) with intensity and label."""

    xyz: NDArray[np.float32]
    intensity: NDArray[np.float32]
    label: NDArray[np.uint32]
    azimuth: NDArray[np.float64] | None = None  # each point's firing azimuth (radians, increasing over the turn)


@dataclass
class _Hits:
    """Best hit per ray so far (flat ray index = beam * columns + column)."""

    t: F  # horizontal distance to the hit; inf where nothing
    label: NDArray[np.int64]
    intensity: F

    def offer(self, ray: NDArray[np.intp], t: F, label: NDArray[np.int64], intensity: F) -> None:
        np.minimum.at(self.t, ray, t)
        won = self.t[ray] == t
        self.label[ray[won]] = label[won]
        self.intensity[ray[won]] = intensity[won]


def _sector_pairs(
    dx: F, dy: F, bound: F, yaw: float, columns: int, max_range: float
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """(object, column) pairs whose azimuth sector, seen from the sensor, may contain the object."""
    dist = np.hypot(dx, dy)
    near = np.flatnonzero(dist - bound < max_range)
    if not len(near):
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    dist, bnd = dist[near], bound[near]
    step = 2 * np.pi / columns
    phi = np.mod(np.arctan2(dy[near], dx[near]) - yaw, 2 * np.pi)
    half = np.where(dist > bnd, np.arcsin(np.minimum(bnd / np.maximum(dist, 1e-9), 1.0)), np.pi)
    lo = np.floor((phi - half) / step).astype(np.intp)
    count = np.minimum(np.ceil((phi + half) / step).astype(np.intp) - lo + 1, columns)
    obj = np.repeat(near, count)
    starts = np.repeat(np.cumsum(count) - count, count)
    col = np.mod(np.repeat(lo, count) + (np.arange(len(obj)) - starts), columns)
    return obj.astype(np.intp), col.astype(np.intp)


def _z_interval_hit(
    t_in: F, t_out: F, z0: F, z1: F, zs: float, te: F, min_t: float
) -> tuple[NDArray[np.intp], NDArray[np.intp], F]:
    """For each (pair, beam): first horizontal distance inside both [t_in, t_out] and the height span.

    ``te`` is the (pair, beam) slope of each ray. Returns (pair index, beam index, t) of the rays that hit.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (z0[:, None] - zs) / te
        b = (z1[:, None] - zs) / te
    flat = te == 0
    inside_flat = (z0[:, None] <= zs) & (zs <= z1[:, None])
    lo = np.where(flat, np.where(inside_flat, -np.inf, np.inf), np.minimum(a, b))
    hi = np.where(flat, np.where(inside_flat, np.inf, -np.inf), np.maximum(a, b))
    start = np.maximum(np.maximum(lo, t_in[:, None]), min_t)
    stop = np.minimum(hi, t_out[:, None])
    pair, beam = np.nonzero(start <= stop)
    return pair, beam, start[pair, beam]


def _box_footprint(boxes: Boxes, obj: NDArray[np.intp], ox: float, oy: float, theta: F) -> tuple[F, F]:
    """Horizontal entry and exit distance of each ray through its box footprint (slab method); empty: in > out."""
    c, s = np.cos(boxes.yaw[obj]), np.sin(boxes.yaw[obj])
    rx, ry = ox - boxes.cx[obj], oy - boxes.cy[obj]
    dx, dy = np.cos(theta), np.sin(theta)
    lx, ly = c * rx + s * ry, -s * rx + c * ry  # sensor in box axes
    ux, uy = c * dx + s * dy, -s * dx + c * dy  # ray direction in box axes
    with np.errstate(divide="ignore", invalid="ignore"):
        ax0, ax1 = (-boxes.hx[obj] - lx) / ux, (boxes.hx[obj] - lx) / ux
        ay0, ay1 = (-boxes.hy[obj] - ly) / uy, (boxes.hy[obj] - ly) / uy
    # A ray parallel to a slab is inside it for all t or for none.
    inx = np.abs(lx) <= boxes.hx[obj]
    iny = np.abs(ly) <= boxes.hy[obj]
    ax_lo = np.where(ux == 0, np.where(inx, -np.inf, np.inf), np.minimum(ax0, ax1))
    ax_hi = np.where(ux == 0, np.where(inx, np.inf, -np.inf), np.maximum(ax0, ax1))
    ay_lo = np.where(uy == 0, np.where(iny, -np.inf, np.inf), np.minimum(ay0, ay1))
    ay_hi = np.where(uy == 0, np.where(iny, np.inf, -np.inf), np.maximum(ay0, ay1))
    return np.maximum(ax_lo, ay_lo), np.minimum(ax_hi, ay_hi)


def _cylinder_footprint(cyl: Cylinders, obj: NDArray[np.intp], ox: float, oy: float, theta: F) -> tuple[F, F]:
    rx, ry = ox - cyl.cx[obj], oy - cyl.cy[obj]
    dx, dy = np.cos(theta), np.sin(theta)
    b = rx * dx + ry * dy
    c = rx * rx + ry * ry - cyl.r[obj] ** 2
    disc = b * b - c
    root = np.sqrt(np.maximum(disc, 0.0))
    t_in = np.where(disc >= 0, -b - root, np.inf)
    t_out = np.where(disc >= 0, -b + root, -np.inf)
    return t_in, t_out


def _tilt(pitch: float, roll: float) -> F:
    """Ry(pitch) @ Rx(roll): the sensor's attitude relative to its yaw-aligned level frame."""
    cp, sp, cr, sr = np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return ry @ rx


def _height_tiles(surface: Surface, tile_m: float) -> tuple[F, F, float]:
    """Min and max ground height per square tile of ``tile_m`` metres."""
    step = max(int(round(tile_m / surface.cell_m)), 1)
    h = surface.height
    rows = -(-h.shape[0] // step) * step
    cols = -(-h.shape[1] // step) * step
    padded = np.pad(h, ((0, rows - h.shape[0]), (0, cols - h.shape[1])), mode="edge")
    blocks = padded.reshape(rows // step, step, cols // step, step)
    return blocks.min(axis=(1, 3)).astype(np.float64), blocks.max(axis=(1, 3)).astype(np.float64), step * surface.cell_m


class LidarCaster:
    """Casts scans of one world; dynamic boxes (moving cars) are passed per scan."""

    def __init__(self, model: LidarModel, surface: Surface, scene: Scene) -> None:
        self.model = model
        self.surface = surface
        self.scene = scene
        self._base_az = model.azimuths
        # Per scan: the azimuth of every column and the world slope (tan of elevation) of every (beam, column)
        # ray, which a tilted sensor makes vary around the revolution. Set by ``_aim``.
        self._az = model.azimuths
        self._tan = np.repeat(np.tan(model.elevations)[:, None], model.columns, axis=1)
        self._height_tiles = _height_tiles(surface, HEIGHT_TILE_M)
        self._height_flat = surface.height.astype(np.float64).ravel()
        self._inv_cell = 1.0 / surface.cell_m

    def _height(self, x: F, y: F) -> F:
        """Ground height at world points, clamped to the raster (the hot loop of the ground search)."""
        rows_n, cols_n = self.surface.shape
        c = ((x - self.surface.origin_xy[0]) * self._inv_cell).astype(np.intp)  # truncation: clipped below anyway
        r = ((y - self.surface.origin_xy[1]) * self._inv_cell).astype(np.intp)
        np.clip(c, 0, cols_n - 1, out=c)
        np.clip(r, 0, rows_n - 1, out=r)
        r *= cols_n
        r += c
        return np.take(self._height_flat, r)

    def _cast_extruded(
        self, hits: _Hits, prims: Boxes | Cylinders, sensor: tuple[float, float, float], yaw: float
    ) -> None:
        if not len(prims.cx):
            return
        ox, oy, oz = sensor
        obj, col = _sector_pairs(
            prims.cx - ox, prims.cy - oy, prims.bound, yaw, self.model.columns, self.model.max_range_m
        )
        if not len(obj):
            return
        theta = yaw + self._az[col]
        if isinstance(prims, Boxes):
            t_in, t_out = _box_footprint(prims, obj, ox, oy, theta)
        else:
            t_in, t_out = _cylinder_footprint(prims, obj, ox, oy, theta)
        keep = (t_out >= np.maximum(t_in, 0.0)) & (t_in < self.model.max_range_m)
        obj, col, t_in, t_out = obj[keep], col[keep], t_in[keep], t_out[keep]
        pair, beam, t = _z_interval_hit(
            t_in, t_out, prims.z0[obj], prims.z1[obj], oz, self._tan[:, col].T, self.model.min_range_m * 0.9
        )
        o = obj[pair]
        hits.offer(beam * self.model.columns + col[pair], t, prims.label[o], prims.intensity[o])

    def _cast_ellipsoids(self, hits: _Hits, ell: Ellipsoids, sensor: tuple[float, float, float], yaw: float) -> None:
        if not len(ell.cx):
            return
        ox, oy, oz = sensor
        obj, col = _sector_pairs(ell.cx - ox, ell.cy - oy, ell.bound, yaw, self.model.columns, self.model.max_range_m)
        if not len(obj):
            return
        theta = yaw + self._az[col]
        rx, ry, rz = ox - ell.cx[obj], oy - ell.cy[obj], oz - ell.cz[obj]
        dx, dy = np.cos(theta), np.sin(theta)
        k2 = (ell.r[obj] / ell.h[obj]) ** 2
        te = self._tan[:, col].T
        a = 1.0 + k2[:, None] * te * te
        b = 2.0 * ((rx * dx + ry * dy)[:, None] + (k2 * rz)[:, None] * te)
        c = (rx * rx + ry * ry + k2 * rz * rz - ell.r[obj] ** 2)[:, None]
        disc = b * b - 4 * a * c
        pair, beam = np.nonzero(disc >= 0)
        root = np.sqrt(disc[pair, beam])
        t = (-b[pair, beam] - root) / (2 * a[pair, beam])
        ok = t >= self.model.min_range_m * 0.9
        pair, beam, t = pair[ok], beam[ok], t[ok]
        o = obj[pair]
        hits.offer(beam * self.model.columns + col[pair], t, ell.label[o], ell.intensity[o])

    def _cast_ground(self, hits: _Hits, sensor: tuple[float, float, float], yaw: float) -> None:
        """First crossing of each downward ray with the heightfield: bracket, bisect, then interpolate.

        The local height range around the sensor bounds where each beam can meet the ground; a coarse scan of
        that bracket finds the first sign change of (ray height - ground height), bisection narrows it, and a
        final secant step places the hit to well under a centimetre. A fixed-point iteration would not do:
        beams flatter than the terrain slope make it diverge, and the ground would then ride along with the
        sensor (scan matching sees that as vertical drift).
        """
        ray = np.flatnonzero(self._tan.ravel() < -1e-4)
        if not len(ray):
            return
        m = self.model
        ox, oy, oz = sensor
        h_lo, h_hi = self._local_height_range(ox, oy)
        col = ray % m.columns
        slope = -self._tan.ravel()[ray]
        dx, dy = np.cos(yaw + self._az[col]), np.sin(yaw + self._az[col])
        t_lo = np.maximum((oz - h_hi) / slope, m.min_range_m * 0.9)
        # Nothing beyond the nearest object can be seen: rays already blocked need no ground search at all.
        t_hi = np.minimum(np.minimum((oz - h_lo) / slope, m.max_range_m), hits.t[ray])
        live = t_lo < t_hi
        ray = ray[live]
        slope, dx, dy, t_lo, t_hi = (np.asarray(v[live], dtype=np.float64) for v in (slope, dx, dy, t_lo, t_hi))
        height = self._height

        def above(t: F, slope: F, dx: F, dy: F) -> F:  # ray height minus ground height at horizontal distance t
            return oz - slope * t - height(ox + t * dx, oy + t * dy)

        # March each ray in steps of at most GROUND_STEP_M until it first dips under the ground; rays drop out
        # as soon as they cross or leave their bracket, so steep beams cost one or two lookups.
        a = t_lo.copy()
        fa = above(a, slope, dx, dy)
        b = np.zeros_like(a)
        fb = np.zeros_like(a)
        found = np.zeros(len(a), dtype=bool)
        act = np.flatnonzero(fa > 0)  # a ray already under the ground at its bracket start is left out
        while len(act):
            t_next = np.minimum(a[act] + GROUND_STEP_M, t_hi[act])
            f_next = above(t_next, slope[act], dx[act], dy[act])
            crossed = f_next <= 0
            hit = act[crossed]
            b[hit], fb[hit], found[hit] = t_next[crossed], f_next[crossed], True
            go = ~crossed & (t_next < t_hi[act])
            moving = act[go]
            a[moving], fa[moving] = t_next[go], f_next[go]
            act = moving
        keep = np.flatnonzero(found)
        ray, slope, dx, dy = ray[keep], slope[keep], dx[keep], dy[keep]
        a, b, fa, fb = a[keep], b[keep], fa[keep], fb[keep]
        # Bisect until every bracket is within about one raster cell: the heightfield is flat inside a cell, so
        # the final secant step is then exact (or lands on the step between two cells).
        act = np.flatnonzero(b - a > self.surface.cell_m)
        while len(act):
            mid = 0.5 * (a[act] + b[act])
            fm = above(mid, slope[act], dx[act], dy[act])
            up = fm > 0
            lo, hi = act[up], act[~up]
            a[lo], fa[lo] = mid[up], fm[up]
            b[hi], fb[hi] = mid[~up], fm[~up]
            act = act[b[act] - a[act] > self.surface.cell_m]
        t = a + (b - a) * fa / np.maximum(fa - fb, 1e-12)
        ok = t < hits.t[ray]
        ray, t, b, slope, dx, dy = ray[ok], t[ok], b[ok], slope[ok], dx[ok], dy[ok]
        # A ray that ends on the vertical face of a step (a curb) sits exactly on the cell boundary; the face
        # belongs to the raised cell it runs into, so take the material from there, not from the cell below.
        on_face = np.abs(above(t, slope, dx, dy)) > 1e-6
        at = np.where(on_face, b, t)
        rows, cc = self.surface.cell_index(ox + at * dx, oy + at * dy)
        hits.t[ray] = t
        hits.label[ray] = self.surface.labels[rows, cc]
        hits.intensity[ray] = self.surface.intensity[rows, cc]

    def _aim(self, rng: np.random.Generator, pitch: float, roll: float) -> None:
        """Column azimuths and per-ray world slopes of this revolution.

        A spinning sensor does not fire at the same azimuths every turn (a random phase per revolution), and a
        tilted one sweeps each beam up and down around the turn. Rays are cast exactly along the tilted
        directions' world elevation at the nominal column azimuth; the points are then rotated into the tilted
        sensor frame, so they are exact either way (the firing pattern is only nominal to second order).
        """
        m = self.model
        self._az = self._base_az + rng.uniform(0.0, 2 * np.pi / m.columns)
        if pitch == 0.0 and roll == 0.0:
            self._tan = np.repeat(np.tan(m.elevations)[:, None], m.columns, axis=1)
            return
        # World elevation of a nominal (e, a) ray after Ry(pitch) Rx(roll): sin E = R[2] . u.
        e = m.elevations[:, None]
        a = self._az[None, :]
        u = (np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e) + 0.0 * a)
        r = _tilt(pitch, roll)
        sin_el = r[2, 0] * u[0] + r[2, 1] * u[1] + r[2, 2] * u[2]
        el = np.arcsin(np.clip(sin_el, -1.0, 1.0))
        self._tan = np.tan(el)

    def _local_height_range(self, ox: float, oy: float) -> tuple[float, float]:
        """Lowest and highest ground within sensor range (from 16 m tiles, padded a little)."""
        tiles_lo, tiles_hi, tile_m = self._height_tiles
        r0, c0 = self.surface.cell_index(
            np.array([ox - self.model.max_range_m]), np.array([oy - self.model.max_range_m])
        )
        r1, c1 = self.surface.cell_index(
            np.array([ox + self.model.max_range_m]), np.array([oy + self.model.max_range_m])
        )
        step = int(round(tile_m / self.surface.cell_m))
        rs, re = int(r0[0]) // step, int(r1[0]) // step + 1
        cs, ce = int(c0[0]) // step, int(c1[0]) // step + 1
        return float(tiles_lo[rs:re, cs:ce].min()) - 0.05, float(tiles_hi[rs:re, cs:ce].max()) + 0.05

    def scan(
        self,
        sensor: tuple[float, float, float],
        yaw: float,
        rng: np.random.Generator,
        dynamic: Boxes | None = None,
        pitch: float = 0.0,
        roll: float = 0.0,
    ) -> Scan:
        """One revolution from ``sensor`` (world x, y, z) with attitude yaw, pitch, roll (radians, ROS: z-y-x;
        positive pitch tips the nose down); points come back in the sensor frame (x forward, y left, z up)."""
        m = self.model
        n_rays = m.beams * m.columns
        self._aim(rng, pitch, roll)
        hits = _Hits(np.full(n_rays, np.inf), np.zeros(n_rays, dtype=np.int64), np.zeros(n_rays))
        self._cast_extruded(hits, self.scene.boxes, sensor, yaw)
        if dynamic is not None:
            self._cast_extruded(hits, dynamic, sensor, yaw)
        self._cast_extruded(hits, self.scene.cylinders, sensor, yaw)
        self._cast_ellipsoids(hits, self.scene.ellipsoids, sensor, yaw)
        self._cast_ground(hits, sensor, yaw)

        ray = np.flatnonzero(np.isfinite(hits.t))
        beam, col = np.divmod(ray, m.columns)
        tan = self._tan.ravel()[ray]
        slant = hits.t[ray] * np.sqrt(1.0 + tan * tan)
        slant = slant + m.range_noise_m * rng.standard_normal(len(ray))
        refl = hits.intensity[ray]
        # Far and dark targets return too little light more often: dropout grows with range, falls with brightness.
        p_drop = m.dropout + 0.3 * (slant / m.max_range_m) ** 2 * (1.0 - refl)
        keep = (rng.random(len(ray)) >= p_drop) & (slant <= m.max_range_m) & (slant >= m.min_range_m)
        col, slant, refl, tan = col[keep], slant[keep], refl[keep], tan[keep]
        label = hits.label[ray[keep]]
        az = self._az[col]
        horiz = slant / np.sqrt(1.0 + tan * tan)
        level = np.stack([horiz * np.cos(az), horiz * np.sin(az), horiz * tan], axis=1)  # yaw-aligned, level
        xyz = (level @ _tilt(pitch, roll)).astype(np.float32)  # row vectors: p @ R == R^T p, into the sensor frame
        returned = refl * (1.0 - 0.25 * slant / m.max_range_m)
        if m.intensity_gain != 1.0:  # dropout above depends on the light returned, not on the unit's gain
            returned = returned * m.intensity_gain
        intensity = returned + m.intensity_noise * rng.standard_normal(len(refl))
        return Scan(xyz, np.clip(intensity, 0.0, 1.0).astype(np.float32), label.astype(np.uint32), az)
