"""Planar, textured surfaces and a builder for rooms, doors and furniture made of them.

World frame of every synthetic scene: metres, **z up**, floor at z = 0, x and y horizontal (think
x = east, y = north). Rooms are axis-aligned rectangles of free space; walls are one-sided
surfaces facing into their room (the camera never leaves the rooms), and a door between two
rooms is an opening in both wall faces plus its jambs, lintel and threshold.

A :class:`Surface` is a plane rectangle with its own texture: ``origin`` is the world point of
texture coordinate (u, v) = (0, 0), ``eu``/``ev`` are the unit directions of u and v, both in
metres, so texture density is the same everywhere. Seen from the front (against ``normal``), u
runs to the right and v downwards, so texture images appear upright and unmirrored. The actual
geometry is a list of convex polygons in (u, v) inside that rectangle (a wall with a door is
one surface, one texture, several pieces).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field

import numpy as np

UP = np.array([0.0, 0.0, 1.0])
WALL_THICKNESS = 0.12
DOOR_HEIGHT = 2.05


def content_rng(seed: int, key: str) -> np.random.Generator:
    """The generator for one piece of texture content: same (seed, key) -> same content."""
    return np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, zlib.crc32(key.encode())]))


@dataclass
class Decal:
    """A picture painted onto a surface: kind from :data:`textures.DECALS`, top-left (u, v) and size
    in metres. Decals with the same ``key`` (and size) have identical content."""

    kind: str
    key: str
    u: float
    v: float
    width: float
    height: float


@dataclass
class Surface:
    """A textured plane rectangle (see the module docstring for the conventions)."""

    origin: np.ndarray
    eu: np.ndarray
    ev: np.ndarray
    normal: np.ndarray
    width: float
    height: float
    material: str
    key: str
    polygons: list[np.ndarray] = field(default_factory=list)
    decals: list[Decal] = field(default_factory=list)
    tag: str = ""

    def world(self, uv: np.ndarray) -> np.ndarray:
        """(K, 2) surface coordinates (metres) -> (K, 3) world points."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        return self.origin + uv[:, :1] * self.eu + uv[:, 1:] * self.ev


@dataclass(frozen=True)
class Light:
    """A point light (ceiling lamp): world position, strength (1 ~ a well lit room) and range."""

    position: tuple[float, float, float]
    intensity: float = 1.0
    falloff: float = 2.5


@dataclass(frozen=True)
class Room:
    """Free space of a room: x0 <= x <= x1, y0 <= y <= y1, 0 <= z <= height (metres, world)."""

    name: str
    x0: float
    y0: float
    x1: float
    y1: float
    height: float

    @property
    def centre(self) -> np.ndarray:
        return np.array([(self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2])

    def contains(self, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        xy = np.asarray(xy).reshape(-1, 2)
        return ((xy[:, 0] >= self.x0 + margin) & (xy[:, 0] <= self.x1 - margin)
                & (xy[:, 1] >= self.y0 + margin) & (xy[:, 1] <= self.y1 - margin))


@dataclass(frozen=True)
class Door:
    """An opening between two rooms through a wall perpendicular to ``axis`` ("x": the wall is
    the slab plane_lo <= x <= plane_hi; "y": likewise in y), spanning span_lo..span_hi along the
    other axis, from the floor to ``height``."""

    axis: str
    plane_lo: float
    plane_hi: float
    span_lo: float
    span_hi: float
    height: float = DOOR_HEIGHT

    @property
    def centre(self) -> np.ndarray:
        mid_plane, mid_span = (self.plane_lo + self.plane_hi) / 2, (self.span_lo + self.span_hi) / 2
        return np.array([mid_plane, mid_span]) if self.axis == "x" else np.array([mid_span, mid_plane])


def rect_surface(centre, normal, width: float, height: float, material: str, key: str,
                 tag: str = "") -> Surface:
    """A full rectangle of ``width`` (along u) x ``height`` (along v) centred at ``centre``."""
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    if abs(n @ UP) < 0.9:
        eu = np.cross(-n, UP)
        eu /= np.linalg.norm(eu)
    else:
        eu = np.array([1.0, 0.0, 0.0])
    ev = np.cross(eu, n)
    origin = np.asarray(centre, dtype=np.float64) - eu * width / 2 - ev * height / 2
    poly = np.array([[0, 0], [width, 0], [width, height], [0, height]], dtype=np.float64)
    return Surface(origin, eu, ev, n, float(width), float(height), material, key, [poly], [], tag)


class _Wall:
    """One wall face of a room, with its openings and what stands against it (in u, metres)."""

    def __init__(self, room: Room, side: str) -> None:
        self.room, self.side = room, side
        r = room
        # (start, end) as seen from inside, left to right; normal points into the room.
        spec = {
            "s": ((r.x1, r.y0), (r.x0, r.y0), (0, 1)),
            "n": ((r.x0, r.y1), (r.x1, r.y1), (0, -1)),
            "w": ((r.x0, r.y0), (r.x0, r.y1), (1, 0)),
            "e": ((r.x1, r.y1), (r.x1, r.y0), (-1, 0)),
        }[side]
        self.start, self.end = np.array(spec[0], float), np.array(spec[1], float)
        self.normal2 = np.array(spec[2], float)
        self.length = float(np.linalg.norm(self.end - self.start))
        self.tangent2 = (self.end - self.start) / self.length
        self.openings: list[tuple[float, float, float]] = []  # (u0, u1, top z)
        self.blocked: list[tuple[float, float, float, float]] = []  # (u0, u1, z0, z1)
        self.surface: Surface | None = None

    def u_of(self, xy) -> float:
        return float((np.asarray(xy, float) - self.start) @ self.tangent2)

    def point(self, u: float, offset: float = 0.0) -> np.ndarray:
        """World xy of wall coordinate u, ``offset`` metres into the room."""
        return self.start + u * self.tangent2 + offset * self.normal2

    def free_spans(self, z0: float, z1: float, margin: float = 0.15) -> list[tuple[float, float]]:
        """Intervals of u where nothing blocks the height band z0..z1."""
        cuts = [(a - 0.25, b + 0.25) for a, b, _ in self.openings]
        cuts += [(a - 0.05, b + 0.05) for a, b, lo, hi in self.blocked if lo < z1 and hi > z0]
        spans = [(margin, self.length - margin)]
        for a, b in cuts:
            nxt = []
            for s0, s1 in spans:
                if b <= s0 or a >= s1:
                    nxt.append((s0, s1))
                    continue
                if a > s0:
                    nxt.append((s0, a))
                if b < s1:
                    nxt.append((b, s1))
            spans = nxt
        return [s for s in spans if s[1] - s[0] > 1e-6]


class SceneBuilder:
    """Collects surfaces, lights, rooms and doors; layout randomness comes from ``self.rng``.

    Texture content keys default to ``"<scene>/<n>"`` (unique per surface); pass an explicit key
    to repeat identical content elsewhere (deliberate perceptual aliasing).
    """

    def __init__(self, name: str, seed: int) -> None:
        self.name, self.seed = name, int(seed)
        self.rng = content_rng(seed, f"layout/{name}")
        self.surfaces: list[Surface] = []
        self.lights: list[Light] = []
        self.rooms: dict[str, Room] = {}
        self.doors: list[Door] = []
        self.walls: dict[tuple[str, str], _Wall] = {}
        self.obstacles: list[tuple[np.ndarray, np.ndarray]] = []  # world AABBs of furniture
        self._count = 0

    # -- keys and surfaces -----------------------------------------------------------------------
    def key(self, hint: str = "") -> str:
        self._count += 1
        return f"{self.name}/{self._count}{'/' + hint if hint else ''}"

    def add(self, surface: Surface) -> Surface:
        self.surfaces.append(surface)
        return surface

    def rect(self, centre, normal, width, height, material, key=None, tag="") -> Surface:
        return self.add(rect_surface(centre, normal, width, height, material, key or self.key(material), tag))

    # -- rooms and doors ---------------------------------------------------------------------------
    def door(self, door: Door) -> Door:
        """Declare a door before the rooms it joins are built."""
        self.doors.append(door)
        return door

    def room(self, room: Room, walls: dict[str, str], floor: str, ceiling: str = "ceiling",
             lights: int | None = None) -> Room:
        """Floor, ceiling, four walls (materials by side "n","s","e","w") with door openings,
        the jambs of doors on its west/south walls, and ceiling lights."""
        self.rooms[room.name] = room
        h = room.height
        w, d = room.x1 - room.x0, room.y1 - room.y0
        cx, cy = room.centre
        self.rect((cx, cy, 0.0), (0, 0, 1), w, d, floor, tag="floor")
        ceil = self.rect((cx, cy, h), (0, 0, -1), w, d, ceiling, tag="ceiling")
        for side in "nsew":
            wall = _Wall(room, side)
            self.walls[(room.name, side)] = wall
            for dr in self.doors:
                if self._door_on_wall(dr, room, side):
                    lo = wall.u_of(self._door_xy(dr, dr.span_lo, room, side))
                    hi = wall.u_of(self._door_xy(dr, dr.span_hi, room, side))
                    wall.openings.append((min(lo, hi), max(lo, hi), dr.height))
            wall.openings.sort()
            wall.surface = self._wall_surface(wall, walls[side])
        for dr in self.doors:  # jambs once per door: built with the room on its low side
            if (dr.axis == "x" and abs(dr.plane_lo - room.x1) < 1e-6) or (
                    dr.axis == "y" and abs(dr.plane_lo - room.y1) < 1e-6):
                self._door_frame(dr)
        n_lights = lights if lights is not None else (2 if max(w, d) > 5.0 else 1)
        for k in range(n_lights):
            if w >= d:
                pos = (room.x0 + w * (k + 0.5) / n_lights, cy)
            else:
                pos = (cx, room.y0 + d * (k + 0.5) / n_lights)
            self.lights.append(Light((pos[0], pos[1], h - 0.08), float(self.rng.uniform(0.85, 1.1))))
            size = 0.45
            ceil.decals.append(Decal("light", self.key("light"), pos[0] - room.x0 - size / 2,
                                     pos[1] - room.y0 - size / 2, size, size))
        return room

    @staticmethod
    def _door_on_wall(dr: Door, room: Room, side: str) -> bool:
        planes = (dr.plane_lo, dr.plane_hi)
        if dr.axis == "x" and side in "ew":
            coord = room.x1 if side == "e" else room.x0
            lo, hi = room.y0, room.y1
        elif dr.axis == "y" and side in "ns":
            coord = room.y1 if side == "n" else room.y0
            lo, hi = room.x0, room.x1
        else:
            return False
        return any(abs(coord - p) < 1e-6 for p in planes) and dr.span_lo >= lo - 1e-6 and dr.span_hi <= hi + 1e-6

    @staticmethod
    def _door_xy(dr: Door, s: float, room: Room, side: str) -> np.ndarray:
        coord = {"e": room.x1, "w": room.x0, "n": room.y1, "s": room.y0}[side]
        return np.array([coord, s]) if dr.axis == "x" else np.array([s, coord])

    def _wall_surface(self, wall: _Wall, material: str) -> Surface:
        h = wall.room.height
        start3 = np.array([*wall.start, h])
        n = np.array([*wall.normal2, 0.0])
        eu = np.array([*wall.tangent2, 0.0])
        surf = Surface(start3, eu, -UP.copy(), n, wall.length, h, material, self.key("wall"), [], [], "wall")
        u = 0.0
        polys = []
        for a, b, top in wall.openings:
            if a > u:
                polys.append(_box_uv(u, 0, a, h))
            polys.append(_box_uv(a, 0, b, h - top))
            u = b
        if u < wall.length:
            polys.append(_box_uv(u, 0, wall.length, h))
        surf.polygons = polys
        return self.add(surf)

    def _door_frame(self, dr: Door) -> None:
        depth = dr.plane_hi - dr.plane_lo
        width = dr.span_hi - dr.span_lo
        mid_p = (dr.plane_lo + dr.plane_hi) / 2
        mid_s = (dr.span_lo + dr.span_hi) / 2
        frame = "wood" if self.rng.random() < 0.5 else "metal"

        def xy(p, s):
            return (p, s) if dr.axis == "x" else (s, p)

        s_axis = np.array([0.0, 1.0, 0.0]) if dr.axis == "x" else np.array([1.0, 0.0, 0.0])
        for s, sign in ((dr.span_lo, 1.0), (dr.span_hi, -1.0)):
            self.rect((*xy(mid_p, s), dr.height / 2), sign * s_axis, depth, dr.height, frame, tag="door")
        if dr.axis == "x":
            self.rect((*xy(mid_p, mid_s), dr.height), (0, 0, -1), depth, width, frame, tag="door")
            self.rect((*xy(mid_p, mid_s), 0.0), (0, 0, 1), depth, width, "wood", tag="door")
        else:
            self.rect((*xy(mid_p, mid_s), dr.height), (0, 0, -1), width, depth, frame, tag="door")
            self.rect((*xy(mid_p, mid_s), 0.0), (0, 0, 1), width, depth, "wood", tag="door")

    # -- placing things against walls -----------------------------------------------------------
    def wall(self, room: str, side: str) -> _Wall:
        return self.walls[(room, side)]

    def find_spot(self, wall: _Wall, width: float, z0: float, z1: float) -> float | None:
        """A random u (centre) on the wall where a ``width``-wide thing fits at heights z0..z1."""
        spans = [(a, b) for a, b in wall.free_spans(z0, z1) if b - a >= width]
        if not spans:
            return None
        weights = np.array([b - a - width + 1e-3 for a, b in spans])
        a, b = spans[int(self.rng.choice(len(spans), p=weights / weights.sum()))]
        return float(self.rng.uniform(a + width / 2, b - width / 2))

    def decal_on_wall(self, wall: _Wall, kind: str, width: float, height: float, z_bottom: float,
                      key: str | None = None, u_centre: float | None = None) -> bool:
        """Paint a decal on a wall where it is not hidden; False if there is no room for it."""
        if u_centre is None:
            u_centre = self.find_spot(wall, width, z_bottom, z_bottom + height)
            if u_centre is None:
                return False
        top_v = wall.room.height - (z_bottom + height)
        wall.surface.decals.append(Decal(kind, key or self.key(kind), u_centre - width / 2, top_v, width, height))
        wall.blocked.append((u_centre - width / 2, u_centre + width / 2, z_bottom, z_bottom + height))
        return True

    def against_wall(self, wall: _Wall, width: float, depth: float, height: float,
                     u_centre: float | None = None, gap: float = 0.02) -> tuple[np.ndarray, np.ndarray] | None:
        """Reserve a footprint against a wall; returns (origin xy at the back centre, front dir)."""
        if u_centre is None:
            u_centre = self.find_spot(wall, width, 0.0, height)
            if u_centre is None:
                return None
        wall.blocked.append((u_centre - width / 2, u_centre + width / 2, 0.0, height))
        return wall.point(u_centre, gap), wall.normal2.copy()

    # -- furniture (all boxes are axis aligned; 'front' is the face looking along ``front``) ------
    def box(self, lo, hi, materials: dict[str, str] | str, front=(0.0, -1.0), key: str | None = None,
            bottom: bool = False, tag: str = "furniture") -> None:
        """An axis-aligned box; ``materials`` by face name front/back/side/top/bottom (or one
        for all). With ``key``, face textures use keys ``<key>/<face>`` (identical boxes)."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        size, mid = hi - lo, (lo + hi) / 2
        f = np.array([front[0], front[1], 0.0])
        self.obstacles.append((lo, hi))
        faces = [(np.array(n, float)) for n in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1))]
        for n in faces:
            if n[2] < 0 and not bottom:
                continue
            if n[2] > 0.5:
                face = "top"
            elif n[2] < -0.5:
                face = "bottom"
            elif n @ f > 0.5:
                face = "front"
            elif n @ f < -0.5:
                face = "back"
            else:
                face = "side" + ("_l" if np.cross(f, n)[2] > 0 else "_r")
            mat = materials if isinstance(materials, str) else materials.get(face, materials.get(face[:4], "wood"))
            centre = mid + n * size / 2
            probe = rect_surface(centre, n, 1.0, 1.0, mat, "")  # only for its axes
            w, h = abs(probe.eu @ size), abs(probe.ev @ size)
            face_key = f"{key}/{face}" if key else self.key(face)
            self.rect(centre, n, w, h, mat, face_key, tag)

    def placed_box(self, origin2, front2, width, depth, z0, z1, materials, key=None, offset=0.0, side=0.0,
                   bottom=False) -> None:
        """A box against a wall: back centre at ``origin2`` (+ ``offset`` forward, ``side`` right)."""
        f = np.asarray(front2, float)
        t = np.array([f[1], -f[0]])  # right-hand side when facing the front... seen from the room
        c = origin2 + f * (offset + depth / 2) + t * side
        half = np.abs(t) * width / 2 + np.abs(f) * depth / 2
        self.box((c[0] - half[0], c[1] - half[1], z0), (c[0] + half[0], c[1] + half[1], z1), materials,
                 front=tuple(f), key=key, bottom=bottom)

    def prism(self, centre2, radius: float, z0: float, z1: float, material: str, sides: int = 8,
              top: str | None = None, key: str | None = None) -> None:
        """A vertical regular prism (round pot, bowl, column), ``sides`` flat faces."""
        a = np.pi / sides
        face_w = 2 * radius * np.sin(a)
        apothem = radius * np.cos(a)
        for k in range(sides):
            ang = 2 * a * k
            n = np.array([np.cos(ang), np.sin(ang), 0.0])
            c = np.array([centre2[0], centre2[1], (z0 + z1) / 2]) + apothem * n
            self.rect(c, n, face_w, z1 - z0, material, f"{key}/side{k}" if key else None, "furniture")
        surf = rect_surface((centre2[0], centre2[1], z1), (0, 0, 1), 2 * radius, 2 * radius, top or material,
                            f"{key}/top" if key else self.key("top"), "furniture")
        angs = 2 * a * np.arange(sides) + a
        surf.polygons = [np.stack([radius + radius * np.cos(angs), radius - radius * np.sin(angs)], 1)]
        self.add(surf)
        self.obstacles.append((np.array([centre2[0] - radius, centre2[1] - radius, z0]),
                               np.array([centre2[0] + radius, centre2[1] + radius, z1])))

    def table(self, centre2, width, depth, height, top="wood", legs="metal", key=None) -> None:
        """A table (x extent ``width``, y extent ``depth``): a 4 cm slab on four legs."""
        cx, cy = centre2
        self.box((cx - width / 2, cy - depth / 2, height - 0.04), (cx + width / 2, cy + depth / 2, height),
                 {"top": top, "side": top, "front": top, "back": top, "bottom": top}, bottom=True,
                 key=f"{key}/slab" if key else None)
        leg = 0.05
        for sx in (-1, 1):
            for sy in (-1, 1):
                lx, ly = cx + sx * (width / 2 - 0.06), cy + sy * (depth / 2 - 0.06)
                self.box((lx - leg / 2, ly - leg / 2, 0.0), (lx + leg / 2, ly + leg / 2, height - 0.04), legs,
                         key=f"{key}/leg{sx}{sy}" if key else None)

    def tabletop_clutter(self, centre2, width, depth, z: float, count: int) -> None:
        """Small objects on a table top: boxes, a bowl, a book stack, a potted plant."""
        cx, cy = centre2
        placed: list[tuple[float, float, float]] = []
        for _ in range(count * 6):
            if len(placed) >= count:
                break
            kind = int(self.rng.integers(4))
            r = float(self.rng.uniform(0.08, 0.16))
            x = float(self.rng.uniform(cx - width / 2 + r + 0.03, cx + width / 2 - r - 0.03))
            y = float(self.rng.uniform(cy - depth / 2 + r + 0.03, cy + depth / 2 - r - 0.03))
            if any(np.hypot(x - px_, y - py_) < r + pr + 0.04 for px_, py_, pr in placed):
                continue
            placed.append((x, y, r))
            if kind == 0:
                h = float(self.rng.uniform(0.08, 0.3))
                self.box((x - r, y - r * 0.8, z), (x + r, y + r * 0.8, z + h), "cardboard")
            elif kind == 1:
                self.prism((x, y), r, z, z + float(self.rng.uniform(0.05, 0.1)), "metal", top="tiles")
            elif kind == 2:
                self.box((x - r, y - r * 0.7, z), (x + r, y + r * 0.7, z + float(self.rng.uniform(0.04, 0.15))),
                         {"top": "poster", "side": "books", "front": "books", "back": "books"})
            else:
                self.prism((x, y), r * 0.6, z, z + 0.14, "tiles")
                self.prism((x, y), r, z + 0.14, z + 0.14 + float(self.rng.uniform(0.15, 0.3)), "foliage")

    def obstacle_distance(self, xy: np.ndarray) -> np.ndarray:
        """Horizontal distance from points (K, 2) to the nearest furniture footprint (metres)."""
        xy = np.asarray(xy).reshape(-1, 2)
        best = np.full(len(xy), np.inf)
        for lo, hi in self.obstacles:
            dx = np.maximum(np.maximum(lo[0] - xy[:, 0], 0), xy[:, 0] - hi[0])
            dy = np.maximum(np.maximum(lo[1] - xy[:, 1], 0), xy[:, 1] - hi[1])
            best = np.minimum(best, np.hypot(dx, dy))
        return best


def _box_uv(u0: float, v0: float, u1: float, v1: float) -> np.ndarray:
    return np.array([[u0, v0], [u1, v0], [u1, v1], [u0, v1]], dtype=np.float64)
