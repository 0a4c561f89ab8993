"""Fixed obstacles as geometry: the nearest surface point, signed distance and outward normal.

The seed (Section 3.1, Remark 2) avoids the *nearest point* of an obstacle, which is what an
onboard range sensor measures, so irregular shapes need nothing but this query. Every shape
answers, for points q (N,3) in the fleet ENU frame (metres):

* ``point``  (N,3): the nearest point q_o of the obstacle's surface;
* ``signed`` (N,):  ‖q − q_o‖ outside, −‖q − q_o‖ inside (penetration depth), 0 on the surface;
* ``normal`` (N,3): the outward unit normal at q_o. Outside it equals (q − q_o)/‖q − q_o‖,
  exactly the Jacobian row of (15); on or inside the surface, where that quotient is 0/0 or
  points inwards, it is the surface's own outward normal, so the push-out is always defined.

Shapes: a sphere, and vertical extrusions of a 2-D footprint between z_min and z_max (±inf
allowed): a column (circle), an axis-aligned box (rectangle) and a prism over any simple
polygon (the irregular obstacles of Section 4.3).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
_EPS = 1e-12


@dataclass(frozen=True)
class Nearest:
    point: FloatArray  # (N,3) nearest surface point, ENU m
    signed: FloatArray  # (N,) signed distance, m (negative inside)
    normal: FloatArray  # (N,3) outward unit normal


def _unit(v: FloatArray, fallback: FloatArray) -> FloatArray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.where(n > _EPS, v / np.maximum(n, _EPS), fallback)


@dataclass(frozen=True)
class Sphere:
    center_enu_m: tuple[float, float, float]
    radius_m: float

    def nearest(self, q: FloatArray) -> Nearest:
        c = np.asarray(self.center_enu_m, dtype=np.float64)
        d = q - c
        dist = np.linalg.norm(d, axis=1)
        up = np.broadcast_to(np.array([0.0, 0.0, 1.0]), q.shape)
        n = _unit(d, up)
        return Nearest(point=c + n * self.radius_m, signed=dist - self.radius_m, normal=n)


# ----- 2-D footprints -------------------------------------------------------------------------
@dataclass(frozen=True)
class _Foot:
    boundary: FloatArray  # (N,2) nearest boundary point
    dist: FloatArray  # (N,) unsigned distance to the boundary
    inside: NDArray[np.bool_]  # (N,)
    normal: FloatArray  # (N,2) outward normal at the boundary point


def _circle_foot(xy: FloatArray, center: FloatArray, radius: float) -> _Foot:
    d = xy - center
    r = np.linalg.norm(d, axis=1)
    n = _unit(d, np.broadcast_to(np.array([1.0, 0.0]), xy.shape))
    return _Foot(center + n * radius, np.abs(r - radius), r < radius, n)


def _polygon_foot(xy: FloatArray, verts: FloatArray) -> _Foot:
    a = verts  # (V,2)
    b = np.roll(verts, -1, axis=0)
    ab = b - a
    len2 = np.maximum(np.einsum("vk,vk->v", ab, ab), _EPS)
    ap = xy[:, None, :] - a[None, :, :]  # (N,V,2)
    t = np.clip(np.einsum("nvk,vk->nv", ap, ab) / len2, 0.0, 1.0)
    proj = a[None] + t[..., None] * ab[None]  # (N,V,2)
    d = np.linalg.norm(xy[:, None, :] - proj, axis=2)  # (N,V)
    k = np.argmin(d, axis=1)
    rows = np.arange(xy.shape[0])
    bnd = proj[rows, k]
    dist = d[rows, k]
    # even-odd crossing test
    ay, by = a[:, 1][None], b[:, 1][None]
    y = xy[:, 1:2]
    x = xy[:, 0:1]
    straddle = (ay > y) != (by > y)
    denom = np.where(np.abs(by - ay) > _EPS, by - ay, _EPS)
    x_cross = a[:, 0][None] + (y - ay) * ab[:, 0][None] / denom
    inside = (np.count_nonzero(straddle & (x < x_cross), axis=1) % 2) == 1
    # outward edge normal, for the orientation of the polygon
    area2 = np.sum(a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1])
    edge_n = np.stack([ab[:, 1], -ab[:, 0]], axis=1) / np.sqrt(len2)[:, None]
    if area2 < 0:
        edge_n = -edge_n
    diff = np.where(inside[:, None], bnd - xy, xy - bnd)
    n = _unit(diff, edge_n[k])
    return _Foot(bnd, dist, inside, n)


@dataclass(frozen=True)
class Extrusion:
    """A vertical prism: a 2-D footprint swept from z_min to z_max (either may be infinite)."""

    kind: str  # "circle" | "polygon"
    params: tuple  # circle: ((cx, cy), r); polygon: (((x, y), ...),)
    z_min_m: float = -np.inf
    z_max_m: float = np.inf

    def _foot(self, xy: FloatArray) -> _Foot:
        if self.kind == "circle":
            (cx, cy), r = self.params
            return _circle_foot(xy, np.array([cx, cy], dtype=np.float64), float(r))
        (verts,) = self.params
        return _polygon_foot(xy, np.asarray(verts, dtype=np.float64))

    def nearest(self, q: FloatArray) -> Nearest:
        xy, z = q[:, :2], q[:, 2]
        f = self._foot(xy)
        z0, z1 = self.z_min_m, self.z_max_m
        n_pts = q.shape[0]
        zc = np.clip(z, z0, z1)
        # outside the footprint: nearest is (boundary, clamped z)
        p_out = np.column_stack([f.boundary, zc])
        d_out = q - p_out
        s_out = np.linalg.norm(d_out, axis=1)
        n_out = _unit(d_out, np.column_stack([f.normal, np.zeros(n_pts)]))
        # inside the footprint, above or below: straight to the cap
        above, below = z > z1, z < z0
        # inside the footprint and the slab: the shallowest way out
        depth_side = f.dist
        depth_top = z1 - z
        depth_bot = z - z0
        side_first = (depth_side <= depth_top) & (depth_side <= depth_bot)
        top_first = ~side_first & (depth_top <= depth_bot)

        point = p_out.copy()
        signed = s_out.copy()
        normal = n_out.copy()
        ez = np.array([0.0, 0.0, 1.0])
        ins = f.inside
        for mask, p, s, n in (
            (ins & above, np.column_stack([xy, np.full(n_pts, z1)]), z - z1, ez),
            (ins & below, np.column_stack([xy, np.full(n_pts, z0)]), z0 - z, -ez),
        ):
            point[mask], signed[mask], normal[mask] = p[mask], s[mask], n
        slab = ins & ~above & ~below
        m = slab & side_first
        point[m] = np.column_stack([f.boundary, z])[m]
        signed[m] = -depth_side[m]
        normal[m] = np.column_stack([f.normal, np.zeros(n_pts)])[m]
        m = slab & top_first
        point[m] = np.column_stack([xy, np.full(n_pts, z1)])[m]
        signed[m], normal[m] = -depth_top[m], ez
        m = slab & ~side_first & ~top_first
        point[m] = np.column_stack([xy, np.full(n_pts, z0)])[m]
        signed[m], normal[m] = -depth_bot[m], -ez
        return Nearest(point=point, signed=signed, normal=normal)


def column(center_xy_m: tuple[float, float], radius_m: float,
           z_min_m: float = -np.inf, z_max_m: float = np.inf) -> Extrusion:
    """A vertical cylinder (the seed's columns)."""
    return Extrusion("circle", (tuple(center_xy_m), float(radius_m)), z_min_m, z_max_m)


def box(min_enu_m: tuple[float, float, float], max_enu_m: tuple[float, float, float]) -> Extrusion:
    """An axis-aligned box."""
    (x0, y0, z0), (x1, y1, z1) = min_enu_m, max_enu_m
    verts = ((x0, y0), (x1, y0), (x1, y1), (x0, y1))
    return Extrusion("polygon", (verts,), z0, z1)


def prism(vertices_xy_m: tuple[tuple[float, float], ...],
          z_min_m: float = -np.inf, z_max_m: float = np.inf) -> Extrusion:
    """A vertical prism over a simple polygon (either orientation)."""
    return Extrusion("polygon", (tuple(tuple(v) for v in vertices_xy_m),), z_min_m, z_max_m)


def segments_intersect(p1, p2, p3, p4) -> bool:
    """Do the closed segments p1p2 and p3p4 intersect? (for simple-polygon checks)"""

    def orient(a, b, c) -> float:
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])

    def on_seg(a, b, c) -> bool:
        return min(a[0], b[0]) - 1e-12 <= c[0] <= max(a[0], b[0]) + 1e-12 and \
            min(a[1], b[1]) - 1e-12 <= c[1] <= max(a[1], b[1]) + 1e-12

    d1, d2 = orient(p3, p4, p1), orient(p3, p4, p2)
    d3, d4 = orient(p1, p2, p3), orient(p1, p2, p4)
    if ((d1 > 0) != (d2 > 0)) and ((d3 > 0) != (d4 > 0)) and d1 * d2 != 0 and d3 * d4 != 0:
        return True
    return any(
        abs(d) < 1e-12 and on_seg(a, b, c)
        for d, a, b, c in ((d1, p3, p4, p1), (d2, p3, p4, p2), (d3, p1, p2, p3), (d4, p1, p2, p4))
    )


def simple_polygon_problem(vertices: list[tuple[float, float]]) -> str | None:
    """None for a simple polygon with non-zero area, else what is wrong with it."""
    v = [tuple(map(float, p)) for p in vertices]
    n = len(v)
    if n < 3:
        return "a polygon needs at least 3 vertices"
    for i in range(n):
        for j in range(i + 1, n):
            if j == i or (j + 1) % n == i or (i + 1) % n == j:
                continue
            if segments_intersect(v[i], v[(i + 1) % n], v[j], v[(j + 1) % n]):
                return f"edges {i} and {j} cross: the polygon is not simple"
    area2 = sum(v[i][0] * v[(i + 1) % n][1] - v[(i + 1) % n][0] * v[i][1] for i in range(n))
    if abs(area2) < 1e-12:
        return "the polygon has zero area"
    return None


class ObstacleSet:
    """Many fixed obstacles queried at once: signed distance and outward normal, (N,K).

    Columns and spheres are evaluated together as arrays (the common case, and the hot path of
    the simulator); other shapes one by one through their own ``nearest``. The answers are the
    same as each shape's ``nearest`` (a test holds them to it).
    """

    def __init__(self, shapes: list):
        self.shapes = list(shapes)
        self.k = len(self.shapes)
        circ = [(i, s) for i, s in enumerate(self.shapes)
                if isinstance(s, Extrusion) and s.kind == "circle"]
        sph = [(i, s) for i, s in enumerate(self.shapes) if isinstance(s, Sphere)]
        self._circ_idx = np.array([i for i, _ in circ], dtype=np.int64)
        self._circ_c = np.array([s.params[0] for _, s in circ], dtype=np.float64).reshape(-1, 2)
        self._circ_r = np.array([s.params[1] for _, s in circ], dtype=np.float64)
        self._circ_z0 = np.array([s.z_min_m for _, s in circ], dtype=np.float64)
        self._circ_z1 = np.array([s.z_max_m for _, s in circ], dtype=np.float64)
        self._sph_idx = np.array([i for i, _ in sph], dtype=np.int64)
        self._sph_c = np.array([s.center_enu_m for _, s in sph], dtype=np.float64).reshape(-1, 3)
        self._sph_r = np.array([s.radius_m for _, s in sph], dtype=np.float64)
        self._all_columns = self._circ_idx.size == self.k
        # the fast path's forms: centres as complex numbers, and whether any column is bounded
        self._circ_w = self._circ_c[:, 0] + 1j * self._circ_c[:, 1]
        self._z_lo = float(self._circ_z0.max()) if self._circ_idx.size else -np.inf
        self._z_hi = float(self._circ_z1.min()) if self._circ_idx.size else np.inf
        batched = set(self._circ_idx.tolist()) | set(self._sph_idx.tolist())
        self._other = [(i, s) for i, s in enumerate(self.shapes) if i not in batched]

    def query(self, q: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(signed (N,K) m, normal (N,K,3)) for points q (N,3)."""
        if self._all_columns:
            fast = self._columns_side(q)
            if fast is not None:
                return fast
        n = q.shape[0]
        signed = np.empty((n, self.k))
        normal = np.empty((n, self.k, 3))
        if self._circ_idx.size:
            s, nm = self._columns(q)
            signed[:, self._circ_idx], normal[:, self._circ_idx] = s, nm
        if self._sph_idx.size:
            d = q[:, None, :] - self._sph_c[None]
            dist = np.sqrt((d * d).sum(axis=2))
            ok = dist > _EPS
            nm = np.where(ok[..., None], d / np.where(ok, dist, 1.0)[..., None], [0.0, 0.0, 1.0])
            signed[:, self._sph_idx], normal[:, self._sph_idx] = dist - self._sph_r, nm
        for i, shape in self._other:
            m = shape.nearest(q)
            signed[:, i], normal[:, i] = m.signed, m.normal
        return signed, normal

    def nearest_each(self, q: FloatArray) -> tuple[NDArray[np.int64], FloatArray, FloatArray]:
        """Per point, the nearest obstacle: (index (N,), signed distance (N,), normal (N,3))."""
        if self._all_columns:
            fast = self._columns_fast(q)
            if fast is not None:
                return fast
        n = q.shape[0]
        rows = np.arange(n)
        signed, normal = self.query(q)
        k = signed.argmin(axis=1)
        return k.astype(np.int64), signed[rows, k], normal[rows, k]

    def _columns_fast(self, q: FloatArray):
        """`nearest_each` when every point is beside every column (not above, below or in):
        the nearest is the one of least radial distance. The simulator's hot path, written
        with as few numpy calls as it takes (x–y as complex numbers); None when it does not
        apply."""
        if not self._level(q):
            return None
        got = _nearest_beside(q, self._circ_w, self._circ_r)
        return None if got is None else (self._circ_idx[got[0]], *got[1:])

    def columns_nearest(self, q: FloatArray, count: int
                        ) -> tuple[NDArray[np.int64], FloatArray] | None:
        """Where every obstacle is a column: per point, its `count` columns of least radial
        distance (N, count; positions in the columns' tables) and the least radial distance
        of any other (N,). None for other obstacles, or no more columns than `count`."""
        if not self._all_columns or self.k <= count:
            return None
        radial = np.abs((q[:, 0] + 1j * q[:, 1])[:, None] - self._circ_w) - self._circ_r
        rows = _rows(q.shape[0])
        listed = np.empty((q.shape[0], count), np.int64)
        for i in range(count):  # a few argmins: several times cheaper than an argpartition
            listed[:, i] = radial.argmin(axis=1)
            radial[rows, listed[:, i]] = np.inf
        return listed, radial.min(axis=1)

    def columns_among(self, q: FloatArray, listed: NDArray[np.int64]):
        """`nearest_each` among each point's `listed` columns (`columns_nearest`), for points
        level with every column and outside them all (`_columns_fast`'s arithmetic); None
        where that does not apply."""
        if not self._level(q):
            return None
        got = _nearest_beside(q, self._circ_w[listed], self._circ_r[listed])
        if got is None:
            return None
        return self._circ_idx[listed[_rows(q.shape[0]), got[0]]], *got[1:]

    def _level(self, q: FloatArray) -> bool:
        """Some points, every one strictly between every column's ends (the columns' fast
        paths; no points go the general way)."""
        if not q.shape[0]:
            return False
        if self._z_lo == -np.inf and self._z_hi == np.inf:  # no column is bounded in z
            return True
        z = q[:, 2]
        return not (z.min() <= self._z_lo or z.max() >= self._z_hi)

    def _columns_side(self, q: FloatArray) -> tuple[FloatArray, FloatArray] | None:
        """`_columns` where every point is level with every column's span and outside its
        footprint (a flight's usual case: the nearest surface point is on the side), with the
        same arithmetic in a third of its numpy calls, so the same bits. None where any point
        is not (then `_columns` decides), and for no points at all."""
        if not self._level(q):
            return None
        dx = q[:, None, 0] - self._circ_c[None, :, 0]  # (N,K)
        dy = q[:, None, 1] - self._circ_c[None, :, 1]
        r = np.sqrt(dx * dx + dy * dy)
        radial = r - self._circ_r[None]
        if not (radial > _EPS).all():
            return None
        s_out = np.sqrt(radial * radial)  # `_columns`' distance to the side, dz = 0
        normal = np.zeros((q.shape[0], self.k, 3))
        normal[..., 0] = dx / r * radial / s_out
        normal[..., 1] = dy / r * radial / s_out
        return s_out, normal

    def _columns(self, q: FloatArray) -> tuple[FloatArray, FloatArray]:
        dx = q[:, None, 0] - self._circ_c[None, :, 0]  # (N,K)
        dy = q[:, None, 1] - self._circ_c[None, :, 1]
        z = q[:, None, 2]
        r = np.sqrt(dx * dx + dy * dy)
        ok = r > _EPS
        rs = np.where(ok, r, 1.0)
        nx = np.where(ok, dx / rs, 1.0)
        ny = np.where(ok, dy / rs, 0.0)
        rad, z0, z1 = self._circ_r[None], self._circ_z0[None], self._circ_z1[None]
        radial = r - rad  # > 0 outside the footprint
        zc = np.clip(z, z0, z1)
        dz = z - zc
        # outside the footprint (or level with it): to the rim or side
        s_out = np.sqrt(np.maximum(radial, 0.0) ** 2 + dz * dz)
        so = np.where(s_out > _EPS, s_out, 1.0)
        pos_rad = np.maximum(radial, 0.0)
        inside_foot = radial < 0.0
        tiny = s_out <= _EPS  # on the surface: the side's or the cap's own normal
        cap = tiny & inside_foot
        out_n = np.stack([np.where(tiny, np.where(cap, 0.0, nx), nx * pos_rad / so),
                          np.where(tiny, np.where(cap, 0.0, ny), ny * pos_rad / so),
                          np.where(tiny, np.where(cap, np.sign(dz), 0.0), dz / so)], axis=-1)
        # inside the footprint: above/below → to the cap (s_out = |dz|, normal ±z already);
        # within the slab → the shallowest way out
        slab = inside_foot & (dz == 0.0)
        d_side, d_top, d_bot = -radial, z1 - z, z - z0
        side = (d_side <= d_top) & (d_side <= d_bot)
        top = ~side & (d_top <= d_bot)
        s_in = -np.minimum(d_side, np.minimum(d_top, d_bot))
        in_n = np.where(side[..., None], np.stack([nx, ny, np.zeros_like(nx)], axis=-1),
                        np.where(top[..., None], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0]))
        signed = np.where(slab, s_in, s_out)
        normal = np.where(slab[..., None], in_n, out_n)
        return signed, normal


@lru_cache(maxsize=16)
def _rows(n: int) -> NDArray[np.int64]:
    r = np.arange(n)
    r.setflags(write=False)
    return r


def _nearest_beside(q: FloatArray, centres: np.ndarray, radii: np.ndarray):
    """Per point, the column of least radial distance among `centres` (x + iy, (K,) or (N,K))
    and `radii`: (its position there, that distance, the unit normal); None if a point is in
    one (a radial distance ≤ 0). x–y as complex numbers: as few numpy calls as it takes."""
    d = (q[:, 0] + 1j * q[:, 1])[:, None] - centres
    radial = np.abs(d) - radii
    k = radial.argmin(axis=1)
    rows = _rows(q.shape[0])
    rad_k = radial[rows, k]
    if rad_k.min() <= 0.0:
        return None
    d_k = d[rows, k]
    unit = d_k / np.abs(d_k)
    normal = np.zeros((q.shape[0], 3))
    normal[:, 0] = unit.real
    normal[:, 1] = unit.imag
    return k, rad_k, normal
