"""Named procedural indoor scenes: geometry, baked textures and a ground-truth walk through them.

``build_scene(name, seed)`` lays the scene out (room sizes and furniture vary with the seed),
generates one texture per surface, bakes Lambertian lighting from the ceiling lamps into it
(point lights with distance falloff, ray-traced shadows, plus ambient), packs everything into one
texture atlas and builds an Open3D ``RaycastingScene``. Nothing is built at import time.

World frame: metres, z up, floor at z = 0 (see :mod:`slam.synth.geometry`). Poses are
``T_world_cam`` with OpenCV camera axes (x right, y down, z forward).

The scenes (each walk returns to its start pose):

- ``room``: one furnished room with a kitchen island in the middle; the camera circles the
  island twice, anticlockwise at 1.55 m then clockwise at 1.35 m, always looking at it, so
  every place is seen again from the same direction and from the opposite side of the island.
- ``office``: two offices and a meeting room off a corridor. The walk starts at the table of
  office A, walks down the corridor to its end (glancing into the meeting room and office B),
  turns and walks back, and returns to the start through the other side of the table.
- ``apartment``: living room, kitchen, bedroom and study in a ring of doors. The walk goes round
  the ring once, circling the kitchen table and seeing the living-room coffee table from the
  south at the start and from the north at the end.

Deliberate perceptual aliasing: each scene has identical posters and identical cabinets
(same texture content, ``twin-*`` keys) in two different places.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np
import open3d as o3d

from slam.errors import SlamError
from slam.synth.geometry import (
    DOOR_HEIGHT,
    WALL_THICKNESS,
    Decal,
    Door,
    Light,
    Room,
    SceneBuilder,
    Surface,
    content_rng,
)
from slam.synth.textures import DECALS, EMISSIVE_DECALS, MATERIALS, TEXELS_PER_METRE
from slam.synth.trajectories import Ahead, Leg, LookAt, make_trajectory
from slam.types import Trajectory

log = logging.getLogger(__name__)

AMBIENT = 0.42
LIGHTMAP_CELL = 0.1  # metres per lightmap sample
_ATLAS_WIDTH = 8192


@dataclass(frozen=True)
class Atlas:
    """All baked textures in one uint8 RGB image, and where each surface's texture sits in it."""

    image: np.ndarray  # (H, W, 3) uint8
    x0: np.ndarray  # (S,) column of each surface's texel (0, 0)
    y0: np.ndarray
    width: np.ndarray  # (S,) texels
    height: np.ndarray


class Scene:
    """A built scene: surfaces, lights, rooms, the raycaster, the texture atlas and the walk.

    Per triangle it keeps what the renderer needs to texture a hit: ``tri_params`` (T+1, 10)
    float32 = atlas texel coordinates of vertex 0, their change per barycentric u and v, and the
    clamp box of the surface's texture (row T is a black texel for rays that hit nothing), and
    ``tri_normals`` (T+1, 3) unit normals of the visible side.
    """

    def __init__(self, name: str, seed: int, builder: SceneBuilder, legs: list[Leg], description: str) -> None:
        self.name, self.seed, self.description = name, int(seed), description
        self.surfaces: list[Surface] = builder.surfaces
        self.lights: list[Light] = builder.lights
        self.rooms: dict[str, Room] = builder.rooms
        self.doors: list[Door] = builder.doors
        self.legs = legs
        start = time.perf_counter()
        self._build_mesh()
        self.raycaster = o3d.t.geometry.RaycastingScene()
        self.raycaster.add_triangles(o3d.core.Tensor(self.vertices), o3d.core.Tensor(self.triangles))
        self.atlas = self._bake()
        self._attach_texture_coordinates()
        self._full_trajectory = make_trajectory(legs, seed=self.seed)
        log.info("built scene %r (seed %d): %d surfaces, %d triangles, atlas %dx%d, %d frames, in %.1f s",
                 name, seed, len(self.surfaces), len(self.triangles), self.atlas.image.shape[1],
                 self.atlas.image.shape[0], len(self._full_trajectory), time.perf_counter() - start)

    # -- public --------------------------------------------------------------------------------
    @property
    def n_frames(self) -> int:
        """Frames of the whole walk at 30 Hz (the default length of a rendered dataset)."""
        return len(self._full_trajectory)

    def trajectory(self, n_frames: int | None = None, start_time: float = 0.0) -> Trajectory:
        """Ground truth of the walk at 30 Hz: the first ``n_frames`` (all if None), T_world_cam.

        Timestamps are ``start_time + i / 30`` seconds. Raises ValueError if more frames are
        asked for than the walk has (:attr:`n_frames`).
        """
        full = self._full_trajectory
        n = len(full) if n_frames is None else int(n_frames)
        if n < 1 or n > len(full):
            raise ValueError(f"scene {self.name!r} has {len(full)} frames; n_frames must be 1..{len(full)}, got {n}")
        return Trajectory(timestamps=full.timestamps[:n] - full.timestamps[0] + start_time, poses=full.poses[:n].copy())

    def distance_to_surfaces(self, points: np.ndarray) -> np.ndarray:
        """(N,) distance in metres from world points (N, 3) to the nearest scene triangle."""
        pts = o3d.core.Tensor(np.asarray(points, dtype=np.float32).reshape(-1, 3))
        return self.raycaster.compute_distance(pts).numpy().astype(np.float64)

    # -- geometry --------------------------------------------------------------------------------
    def _build_mesh(self) -> None:
        verts, tris, tri_surface, tri_uv = [], [], [], []
        n_vert = 0
        for s_idx, surf in enumerate(self.surfaces):
            for poly in surf.polygons:
                k = len(poly)
                verts.append(surf.world(poly))
                fan = np.stack([np.zeros(k - 2, int), np.arange(1, k - 1), np.arange(2, k)], axis=1)
                tris.append(fan + n_vert)
                tri_uv.append(poly[fan])
                tri_surface.append(np.full(k - 2, s_idx))
                n_vert += k
        self.vertices = np.concatenate(verts).astype(np.float32)
        self.triangles = np.concatenate(tris).astype(np.uint32)
        self.tri_surface = np.concatenate(tri_surface).astype(np.int64)
        self.tri_uv = np.concatenate(tri_uv)  # (T, 3, 2) metres
        normals = np.array([s.normal for s in self.surfaces], dtype=np.float32)[self.tri_surface]
        self.tri_normals = np.concatenate([normals, np.zeros((1, 3), np.float32)])

    def _attach_texture_coordinates(self) -> None:
        a, d = self.atlas, TEXELS_PER_METRE
        s = self.tri_surface
        uv = self.tri_uv * d
        x0 = a.x0[s] + uv[:, 0, 0] - 0.5
        y0 = a.y0[s] + uv[:, 0, 1] - 0.5
        params = np.stack([
            x0, y0,
            uv[:, 1, 0] - uv[:, 0, 0], uv[:, 1, 1] - uv[:, 0, 1],
            uv[:, 2, 0] - uv[:, 0, 0], uv[:, 2, 1] - uv[:, 0, 1],
            a.x0[s], a.x0[s] + a.width[s] - 1, a.y0[s], a.y0[s] + a.height[s] - 1,
        ], axis=1)
        miss = np.array([[0.5, 0.5, 0, 0, 0, 0, 0.5, 0.5, 0.5, 0.5]])
        self.tri_params = np.concatenate([params, miss]).astype(np.float32)

    # -- textures and lighting ---------------------------------------------------------------------
    def _bake(self) -> Atlas:
        d = TEXELS_PER_METRE
        irradiance = self._lightmaps()
        textures = []
        for surf, light in zip(self.surfaces, irradiance):
            tw, th = max(1, int(np.ceil(surf.width * d))), max(1, int(np.ceil(surf.height * d)))
            albedo = MATERIALS[surf.material](th, tw, content_rng(self.seed, surf.key))
            emissive = np.zeros((th, tw), bool)
            for decal in surf.decals:
                dw, dh = max(1, int(round(decal.width * d))), max(1, int(round(decal.height * d)))
                paint = DECALS.get(decal.kind) or MATERIALS[decal.kind]
                img = paint(dh, dw, content_rng(self.seed, decal.key))
                x, y = int(round(decal.u * d)), int(round(decal.v * d))
                xa, ya, xb, yb = max(0, x), max(0, y), min(tw, x + dw), min(th, y + dh)
                if xb <= xa or yb <= ya:
                    continue
                albedo[ya:yb, xa:xb] = img[ya - y : yb - y, xa - x : xb - x]
                if decal.kind in EMISSIVE_DECALS:
                    emissive[ya:yb, xa:xb] = True
            shade = cv2.resize(light, (tw, th), interpolation=cv2.INTER_LINEAR)
            shade = np.where(emissive, 1.0, shade)
            textures.append(np.clip(albedo * shade[..., None] * 255.0, 0, 255).astype(np.uint8))
        return _pack_atlas(textures)

    def _lightmaps(self) -> list[np.ndarray]:
        """Per surface, a (nv, nu) float32 map of irradiance sampled every LIGHTMAP_CELL metres."""
        points, normals, shapes = [], [], []
        for surf in self.surfaces:
            nu = max(1, int(np.ceil(surf.width / LIGHTMAP_CELL)))
            nv = max(1, int(np.ceil(surf.height / LIGHTMAP_CELL)))
            uu, vv = np.meshgrid((np.arange(nu) + 0.5) * surf.width / nu, (np.arange(nv) + 0.5) * surf.height / nv)
            pts = surf.world(np.stack([uu.ravel(), vv.ravel()], 1)) + 0.01 * surf.normal
            points.append(pts)
            normals.append(np.broadcast_to(surf.normal, pts.shape))
            shapes.append((nv, nu))
        p = np.concatenate(points)
        n = np.concatenate(normals)
        total = np.full(len(p), AMBIENT)
        for light in self.lights:
            to_light = np.asarray(light.position) - p
            dist = np.linalg.norm(to_light, axis=1)
            direction = to_light / dist[:, None]
            cos = np.einsum("ij,ij->i", n, direction)
            lit = cos > 0
            rays = np.concatenate([p[lit], direction[lit]], axis=1).astype(np.float32)
            t_hit = self.raycaster.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
            visible = t_hit >= dist[lit] - 0.03
            contrib = np.zeros(len(p))
            contrib[np.flatnonzero(lit)[visible]] = (
                light.intensity * cos[lit][visible] / (1.0 + (dist[lit][visible] / light.falloff) ** 2)
            )
            total += contrib
        out, k = [], 0
        for nv, nu in shapes:
            out.append(total[k : k + nv * nu].reshape(nv, nu).astype(np.float32))
            k += nv * nu
        return out


def _pack_atlas(textures: list[np.ndarray]) -> Atlas:
    """Shelf-pack textures (each with a 1-texel replicated border) into one image."""
    n = len(textures)
    order = sorted(range(n), key=lambda i: -textures[i].shape[0])
    x0, y0 = np.zeros(n), np.zeros(n)
    shelf_y, shelf_h, x = 0, 0, 4  # texels (0..3, 0..3) stay black: the colour of "no hit"
    for i in order:
        th, tw = textures[i].shape[:2]
        if tw + 2 > _ATLAS_WIDTH:
            raise SlamError(f"a surface texture is {tw} texels wide, more than the atlas width {_ATLAS_WIDTH}")
        if x + tw + 2 > _ATLAS_WIDTH:
            shelf_y, shelf_h, x = shelf_y + shelf_h, 0, 0
        x0[i], y0[i] = x + 1, shelf_y + 1
        x += tw + 2
        shelf_h = max(shelf_h, th + 2)
    image = np.zeros((shelf_y + shelf_h, _ATLAS_WIDTH, 3), np.uint8)
    for i, tex in enumerate(textures):
        th, tw = tex.shape[:2]
        xa, ya = int(x0[i]) - 1, int(y0[i]) - 1
        image[ya : ya + th + 2, xa : xa + tw + 2] = cv2.copyMakeBorder(tex, 1, 1, 1, 1, cv2.BORDER_REPLICATE)
    widths = np.array([t.shape[1] for t in textures], float)
    heights = np.array([t.shape[0] for t in textures], float)
    return Atlas(image, x0, y0, widths, heights)


# -- furniture and decoration helpers --------------------------------------------------------------
def _bookshelf(b: SceneBuilder, wall, key: str | None = None) -> bool:
    w, d, h = float(b.rng.uniform(0.8, 1.2)), 0.35, float(b.rng.uniform(1.7, 2.0))
    spot = b.against_wall(wall, w, d, h)
    if spot is None:
        return False
    b.placed_box(*spot, w, d, 0.0, h, {"front": "books", "side": "wood", "top": "wood", "back": "wood"}, key=key)
    return True


def _cabinet(b: SceneBuilder, wall, key: str | None = None, size=None) -> bool:
    w, d, h = size or (float(b.rng.uniform(0.6, 1.2)), 0.5, float(b.rng.uniform(0.8, 1.2)))
    spot = b.against_wall(wall, w, d, h)
    if spot is None:
        return False
    b.placed_box(*spot, w, d, 0.0, h, {"front": "cabinet_front", "side": "metal", "top": "wood", "back": "metal"},
                 key=key)
    if key is None and b.rng.random() < 0.6:  # something on top
        o, f = spot
        bw = float(b.rng.uniform(0.2, 0.4))
        b.placed_box(o, f, bw, 0.25, h, h + float(b.rng.uniform(0.1, 0.3)), "cardboard",
                     offset=0.1, side=float(b.rng.uniform(-(w - bw) / 2, (w - bw) / 2)))
    return True


def _desk(b: SceneBuilder, wall) -> bool:
    w, d, h = float(b.rng.uniform(1.1, 1.5)), 0.65, 0.74
    spot = b.against_wall(wall, w, d, 1.2)
    if spot is None:
        return False
    o, f = spot
    t = np.array([f[1], -f[0]])
    c = o + f * d / 2
    dims = np.abs(t) * w + np.abs(f) * d
    b.table(c, dims[0], dims[1], h, top="wood", legs="metal")
    b.placed_box(o, f, 0.55, 0.05, h, h + 0.36, {"front": "screen", "side": "metal", "back": "metal", "top": "metal"},
                 offset=0.08, side=float(b.rng.uniform(-0.2, 0.2)), bottom=True)
    b.placed_box(o, f, 0.42, 0.15, h, h + 0.025, "metal", offset=0.35)
    if b.rng.random() < 0.7:
        b.placed_box(o, f, 0.3, 0.22, h, h + float(b.rng.uniform(0.03, 0.12)), "cardboard", offset=0.2,
                     side=float(np.sign(b.rng.random() - 0.5) * (w / 2 - 0.2)))
    return True


def _sofa(b: SceneBuilder, wall) -> bool:
    w, d = float(b.rng.uniform(1.6, 2.1)), 0.85
    spot = b.against_wall(wall, w, d, 0.85)
    if spot is None:
        return False
    o, f = spot
    key = b.key("sofa")
    b.placed_box(o, f, w, d, 0.0, 0.42, "fabric", key=key + "/seat")
    b.placed_box(o, f, w, 0.22, 0.42, 0.85, "fabric", key=key + "/back")
    for s in (-1, 1):
        b.placed_box(o, f, 0.18, d - 0.22, 0.42, 0.62, "fabric", offset=0.22, side=s * (w / 2 - 0.09))
    return True


def _boxes(b: SceneBuilder, wall) -> bool:
    w = float(b.rng.uniform(0.5, 0.9))
    spot = b.against_wall(wall, w, 0.5, 1.0)
    if spot is None:
        return False
    o, f = spot
    z, side = 0.0, 0.0
    for _ in range(int(b.rng.integers(2, 4))):
        bw, bd, bh = float(b.rng.uniform(0.3, w)), float(b.rng.uniform(0.25, 0.45)), float(b.rng.uniform(0.2, 0.4))
        side = float(b.rng.uniform(-(w - bw) / 2, (w - bw) / 2))
        b.placed_box(o, f, bw, bd, z, z + bh, "cardboard", side=side)
        z += bh
        w = bw
    return True


def _plant(b: SceneBuilder, wall) -> bool:
    spot = b.against_wall(wall, 0.6, 0.6, 1.3)
    if spot is None:
        return False
    o, f = spot
    c = o + f * 0.3
    b.prism(c, 0.2, 0.0, 0.4, "tiles")
    b.prism(c, 0.3, 0.4, float(b.rng.uniform(1.0, 1.3)), "foliage")
    return True


def _counter(b: SceneBuilder, wall, length: float) -> bool:
    spot = b.against_wall(wall, length, 0.6, 2.3)
    if spot is None:
        return False
    o, f = spot
    b.placed_box(o, f, length, 0.6, 0.0, 0.9, {"front": "cabinet_front", "top": "tiles", "side": "wood"})
    b.placed_box(o, f, length, 0.35, 1.5, 2.2, {"front": "cabinet_front", "side": "wood", "top": "wood",
                                                "bottom": "wood"}, bottom=True)
    b.placed_box(o, f, 0.5, 0.4, 0.9, 1.15, "metal", offset=0.05, side=float(b.rng.uniform(-length / 3, length / 3)))
    return True


def _fridge(b: SceneBuilder, wall) -> bool:
    spot = b.against_wall(wall, 0.7, 0.7, 1.85)
    if spot is None:
        return False
    b.placed_box(*spot, 0.7, 0.7, 0.0, 1.85, {"front": "cabinet_front", "side": "metal", "top": "metal"})
    return True


def _bed(b: SceneBuilder, wall) -> bool:
    w, d = 1.6, 2.0
    spot = b.against_wall(wall, w, d, 1.0)
    if spot is None:
        return False
    o, f = spot
    b.placed_box(o, f, w, d, 0.0, 0.5, {"top": "fabric", "front": "wood", "side": "wood"})
    b.placed_box(o, f, w, 0.08, 0.5, 1.05, "wood")
    for s in (-1, 1):
        b.placed_box(o, f, 0.6, 0.35, 0.5, 0.62, "fabric", offset=0.12, side=s * 0.38)
    return True


def _tv(b: SceneBuilder, wall) -> bool:
    w = float(b.rng.uniform(1.3, 1.8))
    spot = b.against_wall(wall, w, 0.45, 1.3)
    if spot is None:
        return False
    o, f = spot
    b.placed_box(o, f, w, 0.45, 0.0, 0.5, {"front": "cabinet_front", "top": "wood", "side": "wood"})
    b.placed_box(o, f, 1.0, 0.06, 0.55, 1.15, {"front": "screen", "side": "metal", "back": "metal", "top": "metal"},
                 offset=0.08, bottom=True)
    return True


_FURNITURE: dict[str, Callable] = {
    "bookshelf": _bookshelf, "cabinet": _cabinet, "desk": _desk, "sofa": _sofa, "boxes": _boxes,
    "plant": _plant, "fridge": _fridge, "bed": _bed, "tv": _tv,
}


def _furnish(b: SceneBuilder, room: str, plan: dict[str, list[str]]) -> None:
    """Place named furniture against the walls of a room, side -> list of item names."""
    for side, items in plan.items():
        wall = b.wall(room, side)
        for item in items:
            _FURNITURE[item](b, wall)


def _decorate(b: SceneBuilder, room: str, sides: str, per_wall: tuple[int, int] = (1, 3)) -> None:
    """Posters, paintings, notice boards and switches on the given walls of a room."""
    for side in sides:
        wall = b.wall(room, side)
        for a, _, _ in wall.openings:  # a light switch next to each door
            b.decal_on_wall(wall, "switch", 0.08, 0.12, 1.05, u_centre=max(0.1, a - 0.2))
        for _ in range(int(b.rng.integers(per_wall[0], per_wall[1] + 1))):
            kind = str(b.rng.choice(["poster", "poster", "painting", "notice_board"]))
            w = float(b.rng.uniform(0.5, 1.1))
            h = float(b.rng.uniform(0.6, 0.9)) if kind != "painting" else w * float(b.rng.uniform(0.6, 0.8))
            b.decal_on_wall(wall, kind, w, h, float(b.rng.uniform(1.25, 1.55)))


def _wall_materials(b: SceneBuilder, accent: bool = True) -> dict[str, str]:
    """One paint for the room and (usually) an accent wall of brick, wallpaper, tiles or concrete."""
    main = str(b.rng.choice(["plaster", "plaster", "wallpaper", "concrete"]))
    mats = {side: main for side in "nsew"}
    if accent:
        mats[str(b.rng.choice(list("nsew")))] = str(b.rng.choice(["brick", "wallpaper", "tiles", "concrete"]))
    return mats


def _ellipse(centre, rx: float, ry: float, degrees) -> list[tuple[float, float]]:
    a = np.radians(np.asarray(degrees, float))
    return [(float(centre[0] + rx * np.cos(t)), float(centre[1] + ry * np.sin(t))) for t in a]


# -- the scenes ----------------------------------------------------------------------------------
def _room(seed: int) -> Scene:
    b = SceneBuilder("room", seed)
    rng = b.rng
    lx, ly, h = float(rng.uniform(5.6, 6.4)), float(rng.uniform(4.8, 5.4)), float(rng.uniform(2.6, 2.8))
    room = b.room(Room("room", 0.0, 0.0, lx, ly, h), _wall_materials(b),
                  floor=str(rng.choice(["wood_floor", "tiles", "carpet"])))
    cx, cy = room.centre
    south, north, east, west = (b.wall("room", side) for side in "snew")
    b.decal_on_wall(south, "door", 0.9, DOOR_HEIGHT, 0.0)
    b.decal_on_wall(north, "window", 1.3, 1.1, 0.95)
    b.decal_on_wall(north, "window", 1.0, 1.1, 0.95)
    # twin cabinets on opposite walls, twin posters on the other two
    _cabinet(b, east, key="twin-cabinet", size=(0.9, 0.5, 1.0))
    _cabinet(b, west, key="twin-cabinet", size=(0.9, 0.5, 1.0))
    for wall in (south, north):
        b.decal_on_wall(wall, "poster", 0.6, 0.85, 1.3, key="twin-poster")
    _furnish(b, "room", {"e": ["bookshelf", "plant"], "w": ["desk", "boxes"], "n": ["sofa"],
                         "s": ["bookshelf", "cabinet"]})
    _decorate(b, "room", "nsew", (1, 2))
    # the central island with things on it, and a pillar near a corner
    iw, idp, ih = 0.9, 0.55, 0.85
    b.box((cx - iw / 2, cy - idp / 2, 0.0), (cx + iw / 2, cy + idp / 2, ih),
          {"front": "cabinet_front", "back": "cabinet_front", "side": "wood", "top": "concrete"})
    b.tabletop_clutter((cx, cy), iw, idp, ih, 4)
    px_, py_ = (0.95, ly - 0.95) if rng.random() < 0.5 else (lx - 0.95, 0.95)
    b.box((px_ - 0.18, py_ - 0.18, 0.0), (px_ + 0.18, py_ + 0.18, h), "concrete")

    target = (cx, cy, ih + 0.2)
    rx, ry = 1.42, 1.2
    start = -90.0
    loop1 = _ellipse((cx, cy), rx, ry, np.arange(start, start + 375.1, 22.5))
    turn = _ellipse((cx, cy), rx + 0.06, ry + 0.06, [start + 382.0])
    loop2 = _ellipse((cx, cy), rx + 0.12, ry + 0.12, np.arange(start + 370.0, start + 10.0, -22.5))
    legs = [
        Leg(tuple(loop1), LookAt(target), speed=0.72, height=1.55),
        Leg(tuple(turn), LookAt(target), speed=0.4, height=1.45),
        Leg(tuple(loop2), LookAt((cx, cy, ih)), speed=0.72, height=1.35),
        Leg(tuple(_ellipse((cx, cy), rx, ry, [start])), LookAt(target), speed=0.5, height=1.55),
    ]
    return Scene("room", seed, b, legs, "one furnished room, island circled twice in opposite senses")


def _office(seed: int) -> Scene:
    b = SceneBuilder("office", seed)
    rng = b.rng
    t = WALL_THICKNESS
    length, cw = float(rng.uniform(10.2, 10.8)), 1.5
    depth_a = float(rng.uniform(4.2, 4.6))
    b.door(Door("y", -t, 0.0, 3.2, 4.1))  # office A <-> corridor
    b.door(Door("y", -t, 0.0, 8.3, 9.2))  # office B <-> corridor
    b.door(Door("y", cw, cw + t, 5.6, 6.5))  # corridor <-> meeting room
    b.door(Door("x", length, length + t, 0.1, cw - 0.1, 2.2))  # corridor <-> lobby
    b.room(Room("corridor", 0.0, 0.0, length, cw, 2.5), _wall_materials(b), floor="tiles", lights=3)
    b.room(Room("office_a", 0.0, -depth_a, 4.6, -t, 2.7), _wall_materials(b), floor="carpet")
    b.room(Room("office_b", 4.6 + t, -depth_a, length, -t, 2.7), _wall_materials(b), floor="carpet")
    b.room(Room("meeting", 3.4, cw + t, length, cw + t + 4.6, 2.7), _wall_materials(b), floor="wood_floor")
    b.room(Room("lobby", length + t, -1.0, length + t + 2.7, cw + 1.0, 2.8), _wall_materials(b), floor="tiles")

    # office A: a table in the middle, desks, shelves, one of the twin cabinets
    table_a = (2.1, -depth_a / 2 - 0.05)
    b.table(table_a, 1.1, 0.7, 0.75)
    b.tabletop_clutter(table_a, 1.1, 0.7, 0.75, 3)
    _cabinet(b, b.wall("office_a", "e"), key="twin-cabinet", size=(0.9, 0.5, 1.1))
    _furnish(b, "office_a", {"s": ["desk", "desk"], "w": ["bookshelf", "bookshelf"], "e": ["boxes"]})
    b.decal_on_wall(b.wall("office_a", "w"), "window", 1.2, 1.1, 0.95)
    b.decal_on_wall(b.wall("office_a", "n"), "poster", 0.6, 0.85, 1.3, key="twin-poster")
    _decorate(b, "office_a", "nse", (1, 2))
    # office B, seen through its door
    _furnish(b, "office_b", {"s": ["desk", "desk", "cabinet"], "e": ["bookshelf"], "w": ["bookshelf", "plant"],
                             "n": ["boxes"]})
    table_b = ((4.6 + t + length) / 2, -depth_a / 2)
    b.table(table_b, 1.4, 0.8, 0.75)
    b.tabletop_clutter(table_b, 1.4, 0.8, 0.75, 3)
    _decorate(b, "office_b", "nsew", (1, 2))
    # meeting room: a long table, a whiteboard-like notice board, windows
    meet = b.rooms["meeting"]
    mc = meet.centre
    b.table(mc, 1.8, 0.9, 0.75, top="wood")
    b.tabletop_clutter(mc, 1.8, 0.9, 0.75, 4)
    b.decal_on_wall(b.wall("meeting", "n"), "window", 1.4, 1.2, 0.9)
    b.decal_on_wall(b.wall("meeting", "n"), "window", 1.4, 1.2, 0.9)
    b.decal_on_wall(b.wall("meeting", "e"), "notice_board", 1.6, 1.0, 1.0)
    _furnish(b, "meeting", {"w": ["cabinet", "plant"], "n": ["bookshelf"], "s": ["cabinet"]})
    _decorate(b, "meeting", "nsw", (1, 2))
    # corridor: closed doors to other rooms, posters, the other twin cabinet and poster
    corridor_n, corridor_s = b.wall("corridor", "n"), b.wall("corridor", "s")
    for _ in range(2):
        b.decal_on_wall(corridor_n, "door", 0.9, DOOR_HEIGHT, 0.0)
    lobby_e = b.wall("lobby", "e")
    b.decal_on_wall(lobby_e, "window", 1.2, 1.3, 0.8)
    b.decal_on_wall(lobby_e, "window", 1.2, 1.3, 0.8)
    _furnish(b, "lobby", {"n": ["plant", "boxes"], "s": ["cabinet", "plant"]})
    _decorate(b, "lobby", "nsw", (1, 2))
    b.decal_on_wall(b.wall("corridor", "w"), "door", 0.9, DOOR_HEIGHT, 0.0)
    _cabinet(b, corridor_s, key="twin-cabinet", size=(0.9, 0.5, 1.1))
    b.decal_on_wall(corridor_s, "poster", 0.6, 0.85, 1.3, key="twin-poster")
    _decorate(b, "corridor", "nsew", (2, 4))

    ta = (*table_a, 0.75)
    yc = cw / 2
    legs = [
        Leg(((2.1, table_a[1] - 1.1), (1.05, table_a[1] - 0.4), (1.0, table_a[1] + 0.8)), LookAt(ta), 0.55, 1.5),
        Leg(((2.3, -0.95), (3.65, -0.75), (3.65, -0.06), (3.8, yc)), Ahead(-10.0), 0.7, 1.5),
        Leg(((4.7, yc), (5.6, yc)), Ahead(-4.0), 0.7, 1.5),
        Leg(((6.05, yc), (6.6, yc)), LookAt((*mc, 1.0)), 0.6, 1.5),
        Leg(((7.6, yc), (8.7, yc)), Ahead(-4.0, yaw_deg=-25.0), 0.7, 1.5),
        Leg(((length - 0.3, yc), (length + 1.0, yc + 0.6), (length + 1.7, yc), (length + 1.0, yc - 0.6),
             (length - 0.4, yc - 0.05)), Ahead(-4.0), 0.5, 1.5),
        Leg(((8.2, yc - 0.05), (7.0, yc - 0.05)), Ahead(-4.0), 0.7, 1.5),
        Leg(((6.1, yc - 0.05), (5.2, yc)), Ahead(-4.0, yaw_deg=-25.0), 0.7, 1.5),
        Leg(((4.4, yc), (3.7, 0.4), (3.65, -0.3)), Ahead(-12.0), 0.55, 1.5),
        Leg(((3.4, -1.05), (3.25, table_a[1] + 0.2), (2.9, table_a[1] - 0.85)), LookAt(ta), 0.55, 1.5),
        Leg(((2.1, table_a[1] - 1.1),), LookAt(ta), 0.45, 1.5),
    ]
    return Scene("office", seed, b, legs, "two offices and a meeting room off a corridor walked out and back")


def _apartment(seed: int) -> Scene:
    b = SceneBuilder("apartment", seed)
    rng = b.rng
    t = WALL_THICKNESS
    xm, ym, xe, ye = 5.2, 4.4, 10.2, 8.6 + float(rng.uniform(-0.2, 0.2))
    b.door(Door("x", xm, xm + t, 2.9, 3.8))  # living <-> kitchen
    b.door(Door("y", ym, ym + t, 6.3, 7.2))  # kitchen <-> bedroom
    b.door(Door("x", xm, xm + t, 6.9, 7.8))  # study <-> bedroom
    b.door(Door("y", ym, ym + t, 1.0, 1.9))  # living <-> study
    h = float(rng.uniform(2.55, 2.7))
    b.room(Room("living", 0.0, 0.0, xm, ym, h), _wall_materials(b), floor="wood_floor")
    b.room(Room("kitchen", xm + t, 0.0, xe, ym, h), _wall_materials(b), floor="tiles")
    b.room(Room("bedroom", xm + t, ym + t, xe, ye, h), _wall_materials(b), floor="carpet")
    b.room(Room("study", 0.0, ym + t, xm, ye, h), _wall_materials(b), floor="wood_floor")

    # living room: coffee table on a rug, sofa, TV, shelves
    coffee = (2.8, 2.0)
    floor = next(s for s in b.surfaces if s.tag == "floor")  # the living room's, built first
    floor.decals.append(Decal("carpet", b.key("rug"), coffee[0] - 1.1, ym - coffee[1] - 0.8, 2.2, 1.6))
    b.table(coffee, 1.0, 0.6, 0.45, top="wood", legs="wood")
    b.tabletop_clutter(coffee, 1.0, 0.6, 0.45, 3)
    _furnish(b, "living", {"w": ["sofa"], "e": ["tv"], "n": ["bookshelf"], "s": ["plant", "boxes"]})
    b.decal_on_wall(b.wall("living", "s"), "window", 1.3, 1.1, 0.95)
    b.decal_on_wall(b.wall("living", "n"), "poster", 0.6, 0.85, 1.3, key="twin-poster")
    _decorate(b, "living", "nsew", (1, 2))
    # kitchen: dining table, counter and fridge along the east wall
    dining = (7.3, 2.1)
    b.table(dining, 1.2, 0.8, 0.75)
    b.tabletop_clutter(dining, 1.2, 0.8, 0.75, 4)
    kitchen_e = b.wall("kitchen", "e")
    _fridge(b, kitchen_e)
    _counter(b, kitchen_e, float(rng.uniform(2.2, 2.8)))
    _furnish(b, "kitchen", {"n": ["bookshelf"]})
    b.decal_on_wall(b.wall("kitchen", "s"), "window", 1.2, 1.1, 1.0)
    _decorate(b, "kitchen", "nsw", (1, 2))
    # bedroom: bed against the east wall, the twin wardrobe, boxes
    _furnish(b, "bedroom", {"e": ["bed"], "s": ["boxes", "plant"]})
    _cabinet(b, b.wall("bedroom", "n"), key="twin-cabinet", size=(1.1, 0.55, 1.9))
    b.decal_on_wall(b.wall("bedroom", "w"), "poster", 0.6, 0.85, 1.3, key="twin-poster")
    _decorate(b, "bedroom", "nsew", (1, 2))
    # study: desk, shelves, the other twin wardrobe, a plant stand in the middle
    _furnish(b, "study", {"w": ["desk"], "n": ["bookshelf", "bookshelf"]})
    _cabinet(b, b.wall("study", "e"), key="twin-cabinet", size=(1.1, 0.55, 1.9))
    b.prism((3.3, 5.9), 0.22, 0.0, 0.7, "concrete")
    b.prism((3.3, 5.9), 0.3, 0.7, 1.2, "foliage")
    b.decal_on_wall(b.wall("study", "n"), "window", 1.2, 1.1, 1.0)
    _decorate(b, "study", "nsew", (1, 2))

    ct, dt = (*coffee, 0.6), (*dining, 0.85)
    legs = [
        Leg(((2.8, 0.95), (3.95, 1.4), (4.15, 2.45)), LookAt(ct), 0.5, 1.5),
        Leg(((4.5, 3.3), (5.26, 3.35), (6.05, 3.3)), Ahead(-10.0), 0.65, 1.5),
        Leg(((6.0, 2.2), (6.45, 1.1), (7.3, 0.92), (8.2, 1.1), (8.6, 2.1), (8.15, 3.15), (7.3, 3.35)),
            LookAt(dt), 0.6, 1.5),
        Leg(((6.75, 3.85), (6.75, 4.46), (6.8, 5.2), (7.5, 6.1), (7.2, 7.15), (6.2, 7.35), (5.26, 7.35),
             (4.3, 7.35), (3.0, 7.3), (2.0, 6.7), (1.45, 5.6), (1.45, 4.46), (1.45, 3.75)), Ahead(-10.0), 0.7, 1.5),
        Leg(((2.0, 3.1), (2.8, 3.1), (3.7, 2.9)), LookAt(ct), 0.5, 1.5),
        Leg(((3.95, 2.0),), LookAt(ct), 0.5, 1.5),
        Leg(((3.9, 1.3), (2.8, 0.95)), LookAt(ct), 0.5, 1.5),
    ]
    return Scene("apartment", seed, b, legs, "four rooms in a ring of doors, walked round once")


SCENES: dict[str, Callable[[int], Scene]] = {"room": _room, "office": _office, "apartment": _apartment}
"""Scene builders by name: ``seed -> Scene`` (nothing is built until one is called)."""


def build_scene(name: str, seed: int = 0) -> Scene:
    """Lay out, texture and light the named scene for ``seed`` (deterministic).

    Raises SlamError naming the valid scenes for an unknown name.
    """
    try:
        builder = SCENES[name]
    except KeyError:
        raise SlamError(f"unknown synthetic scene {name!r}; choose one of: {', '.join(sorted(SCENES))}") from None
    return builder(int(seed))
