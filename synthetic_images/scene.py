"""Scenes: the camera rig, the room, calibration boards in motion, and the marked-up subject.

Everything here is geometry in the lab frame (metres, Z up, origin at the floor board's
origin as DESIGN.md defines it: X along the board's x, Y = Z × X); the renderer
(:mod:`synthetic_images.render`) turns it into images.

- :func:`default_rig` (from :mod:`synthetic_images.rig`) places N cameras on tripods round the
  capture volume, each with its own intrinsics and OpenCV distortion.
- :func:`room` is the static background: a tiled, mottled floor and four walls.
- :func:`board_motion` is a hand-held calibration board shown to each camera in turn, and to
  neighbouring cameras together.
- :class:`MarkerSet` and :func:`marker_geometry` put ArUco tags (or coloured spheres) on the
  subject's landmark sites and three-tag cluster plates on pelvis, thighs and shanks; or, with
  ``kind="spheres"``, identical spheres on every site and three-sphere plates (the spheres where
  the tags' centres are, one radius off the plate), in 1 to 4 colour groups or retro-reflective
  (:data:`SPHERE_PAINTS`, :meth:`MarkerSet.sphere_colours`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from synthetic_images.layout import (  # noqa: F401  (re-exported: the scene's boards and volume)
    CALIBRATION_BOARD,
    FLOOR_BOARD,
    VOLUME_SIZE,
    BoardSpec,
    SceneError,
    volume_centre,
)
from synthetic_images.render import Capsule, Plane, Sphere
from synthetic_images.rig import default_rig
from synthetic_images.subject import CLUSTERS, Subject, SubjectState
from synthetic_images.textures import PAPER, Texture, compose_textures, tag_texture, uniform_texture

__all__ = [
    "SPHERE_GROUPS",
    "SPHERE_PAINTS",
    "BoardSpec",
    "MarkerSet",
    "SceneError",
    "board_motion",
    "board_plane",
    "default_rig",
    "marker_geometry",
    "room",
]

# ----------------------------------------------------------------------------- room
def _plane_pose(origin, x_axis, y_axis) -> np.ndarray:
    x = np.asarray(x_axis, float)
    y = np.asarray(y_axis, float)
    x /= np.linalg.norm(x)
    y /= np.linalg.norm(y)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = x, y, np.cross(x, y)
    T[:3, 3] = origin
    return T


def _mottled(extent, tile, seam, cell, base, rng, contrast=0.05, seam_shade=0.6) -> Texture:
    """Tiles with dark seams, each tile a slightly different shade, mottled in `cell` squares."""
    u0, u1, v0, v1 = extent
    def axis(a0, a1):
        tiles = np.arange(np.floor(a0 / tile) * tile, a1 + tile, tile)
        edges = np.concatenate([tiles, tiles + seam, np.arange(a0, a1, cell), [a0, a1]])
        edges = np.unique(np.round(edges[(edges >= a0) & (edges <= a1)], 9))
        return edges
    xs, ys = axis(u0, u1), axis(v0, v1)
    cu = 0.5 * (xs[1:] + xs[:-1])
    cv = 0.5 * (ys[1:] + ys[:-1])
    U, V = np.meshgrid(cu, cv)
    ti = np.floor(U / tile).astype(int)
    tj = np.floor(V / tile).astype(int)
    tile_shade = 1.0 + contrast * np.sin(12.9898 * ti + 78.233 * tj) * 1.3
    mottle = 1.0 + 0.6 * contrast * rng.standard_normal(U.shape)
    in_seam = ((U - ti * tile) < seam) | ((V - tj * tile) < seam)
    shade = np.where(in_seam, seam_shade, tile_shade * mottle)
    return Texture(xs, ys, np.clip(shade[..., None] * np.asarray(base, float), 0.0, 1.0))


def room(*, seed: int = 0, floor_board: BoardSpec = FLOOR_BOARD, half: float = 5.0,
         height: float = 3.0, tone: float = 1.0) -> list[Plane]:
    """The static background: a tiled floor (z = -1 mm, under the floor board) and four walls.

    `tone` scales the reflectance of floor and walls (1: a light room; e.g. 0.35: the dark
    matte walls and floor of a motion-capture lab).
    """
    rng = np.random.default_rng([seed, 11])
    c = volume_centre(floor_board)

    def toned(rgb):
        return tuple(tone * v for v in rgb)

    floor_tex = _mottled((-half, half, -half, half), 0.6, 0.006, 0.05, toned((0.50, 0.53, 0.55)), rng)
    # floor: local x = lab X, local y = lab Y, local z = +Z would point into the print from
    # below; the print faces up, so local z = -Z: x = X, y = -Y
    floor = Plane(_plane_pose(c + [0.0, 0.0, -0.001], [1, 0, 0], [0, -1, 0]), floor_tex, name="floor")
    walls = []
    wall_colour = [(0.72, 0.74, 0.70), (0.66, 0.70, 0.74), (0.70, 0.70, 0.66), (0.64, 0.66, 0.68)]
    for k in range(4):
        a = np.deg2rad(90.0 * k)
        out = np.array([np.cos(a), np.sin(a), 0.0])
        along = np.array([-np.sin(a), np.cos(a), 0.0])
        origin = c + half * out
        tex = _mottled((-half, half, -height, 0.0), 1.2, 0.01, 0.2, toned(wall_colour[k]), rng,
                       contrast=0.03, seam_shade=0.85)
        # seen from inside: local x along the wall, local y down, local z = outward (into print)
        walls.append(Plane(_plane_pose(origin, -along, [0, 0, -1]), tex, name=f"wall_{k}"))
        # a skirting board makes the floor line visible
        skirt = uniform_texture((-half, half, -0.1, 0.0), toned((0.25, 0.25, 0.28)))
        walls.append(Plane(_plane_pose(origin - 0.002 * out, -along, [0, 0, -1]), skirt,
                           name=f"skirting_{k}"))
    return [floor, *walls]


# ----------------------------------------------------------------------------- boards
def board_plane(board: BoardSpec, T_lab_board: np.ndarray, texture: Texture | None = None) -> Plane:
    """The board as a renderable plate (OpenCV board frame = the plate frame)."""
    return Plane(np.asarray(T_lab_board, float), texture or board.texture(), back=(0.3, 0.3, 0.3),
                 name="board")


def floor_board_pose() -> np.ndarray:
    """T_lab_board of the floor board: its origin is the lab origin, face up (DESIGN.md)."""
    T = np.eye(4)
    T[:3, :3] = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]
    return T


def _camera_pairs(cameras, centre) -> list[tuple[int, int]]:
    """Neighbouring cameras (in azimuth about the volume's axis) less than 100° apart."""
    az = np.array([np.arctan2(c.center[1] - centre[1], c.center[0] - centre[0]) for c in cameras])
    order = np.argsort(az)
    pairs = []
    for a, b in zip(order, np.roll(order, -1)):
        gap = np.mod(az[b] - az[a], 2 * np.pi)
        if a != b and gap < np.deg2rad(100.0):
            pairs.append((int(a), int(b)))
    return pairs


def _board_groups(cameras, centre) -> list[tuple[int, ...]]:
    """Whom the board is shown to, in turn round the room (in azimuth order): each camera on
    its own, then that camera and its next neighbour together when they are less than 100°
    apart (their shared views link them)."""
    az = np.array([np.arctan2(c.center[1] - centre[1], c.center[0] - centre[0]) for c in cameras])
    after = dict(_camera_pairs(cameras, centre))
    groups = []
    for a in np.argsort(az):
        groups.append((int(a),))
        if int(a) in after:
            groups.append((int(a), after[int(a)]))
    return groups


def _rotate(v, axis, angle):
    """Rodrigues: rotate vectors v (n, 3) about unit axes (n, 3) by angles (n,)."""
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    return v * c + np.cross(axis, v) * s + axis * np.sum(axis * v, axis=1, keepdims=True) * (1 - c)


#: Fraction of the image width the board spans when shown to one camera / to a pair.
_FILL_SINGLE, _FILL_PAIR = 0.5, 0.27
#: Lowest height (m) of the board's centre: its corners stay clear of the floor.
_LOWEST = 0.5
#: Share of the time spent walking and turning from one turn to the next.
_TURN = 0.35


def board_motion(times, cameras, board: BoardSpec = CALIBRATION_BOARD, *, seed: int = 0,
                 duration: float | None = None, floor_board: BoardSpec = FLOOR_BOARD) -> np.ndarray:
    """A hand-held board's poses T_lab_board (n, 4, 4) at `times` (s).

    A person walks round the room showing the board to each camera in turn (azimuth order):
    to the camera alone, held close (it spans about half the image width) and swept
    across the image -- corner to corner, tilted up to about 50° in pan and tilt and rolled
    -- which is what the camera's intrinsics need; then, when the next camera is less than
    100° away, to both together from a little farther, its face on the bisector of the
    directions to them, which links the two. A camera with no such neighbour gets twice the
    time on its own (it is linked to the others through the floor board). Between turns the
    board is carried and turned smoothly to the next pose, at an even pace (a third of the
    time in all, shared by the walks in proportion to their lengths).
    `seed` varies the sweeps' phases and directions.
    """
    t = np.atleast_1d(np.asarray(times, float))
    T_total = float(duration if duration is not None else max(t.max(), 1e-6))
    turns = _Turns(cameras, board, _board_groups(cameras, volume_centre(floor_board)),
                   np.random.default_rng([seed, 13]))
    k, v, w = turns.schedule(np.mod(t / T_total, 1.0))
    centre, rot = turns.carry(k, v, w)
    bw, bh = board.size
    T = np.tile(np.eye(4), (t.size, 1, 1))
    T[:, :3, :3] = rot
    T[:, :3, 3] = centre - (rot[:, :, 0] * bw / 2 + rot[:, :, 1] * bh / 2)
    return T


class _Turns:
    """The turns of :func:`board_motion`: whom the board is shown to (`groups`, in order) and
    how it is swept in each turn (directions and phases drawn from `rng`)."""

    def __init__(self, cameras, board: BoardSpec, groups, rng):
        self.cameras = cameras
        self.groups = groups
        self.n = len(groups)
        self.sign = rng.choice([-1.0, 1.0], size=(self.n, 2))
        self.ph = rng.uniform(0, 2 * np.pi, (self.n, 4))
        self.bw, self.bh = board.size
        self.eyes = np.array([cam.center for cam in cameras])

    def pose(self, g: int, vg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centre (n, 3) and rotation (n, 3, 3) of the board in turn g at sweep phases vg (n,)."""
        centre = self._centre(g, vg)
        return centre, self._rotation(g, vg, centre)

    def _centre(self, g: int, vg: np.ndarray) -> np.ndarray:
        """Held before the cameras of turn g, swept across their images and in depth."""
        bw, bh = self.bw, self.bh
        cams = [self.cameras[i] for i in self.groups[g]]
        single = len(cams) == 1
        f_over_w = np.mean([cam.matrix[0, 0] / cam.size[0] for cam in cams])
        d = f_over_w * bw / (_FILL_SINGLE if single else _FILL_PAIR)
        R = np.array([cam.rotation_matrix for cam in cams])            # rows: camera x, y, z
        anchor = np.mean([cam.center + d * r[2] for cam, r in zip(cams, R)], axis=0)
        ex, ey = R[:, 0].mean(axis=0), R[:, 1].mean(axis=0)
        ex, ey = ex / np.linalg.norm(ex), ey / np.linalg.norm(ey)
        half_w = d * np.mean([0.5 * cam.size[0] / cam.matrix[0, 0] for cam in cams])
        half_h = d * np.mean([0.5 * cam.size[1] / cam.matrix[1, 1] for cam in cams])
        reach = 1.0 if single else 0.6
        ax = reach * max(half_w - 0.4 * bw, 0.0)
        ay = reach * max(half_h - 0.4 * bh, 0.0)
        lat = self.sign[g, 0] * -np.cos(np.pi * vg)                    # one side to the other
        vert = self.sign[g, 1] * -np.cos(3 * np.pi * vg)               # down, up, down, up
        depth = 0.12 * d * np.sin(2 * np.pi * vg + self.ph[g, 0])
        centre = (anchor + (ax * lat)[:, None] * ex + (ay * vert)[:, None] * ey
                  + depth[:, None] * np.cross(ex, ey))                  # nearer, farther
        centre[:, 2] = np.maximum(centre[:, 2], _LOWEST)                # held above the floor
        return centre

    def _rotation(self, g: int, vg: np.ndarray, centre: np.ndarray) -> np.ndarray:
        """Facing the cameras of turn g from `centre`, panned, tilted and rolled."""
        ph = self.ph[g]
        dirs = [self.eyes[i] - centre for i in self.groups[g]]
        face = sum(x / np.linalg.norm(x, axis=1, keepdims=True) for x in dirs)
        face /= np.linalg.norm(face, axis=1, keepdims=True)
        pan_amp, tilt_amp, roll_amp = (50.0, 45.0, 30.0) if len(dirs) == 1 else (12.0, 18.0, 25.0)
        pan = np.deg2rad(pan_amp * np.sin(2 * np.pi * 1.25 * vg + ph[1]))
        tilt = np.deg2rad(tilt_amp * np.sin(2 * np.pi * 1.75 * vg + ph[2]))
        roll = np.deg2rad(roll_amp * np.sin(2 * np.pi * vg + ph[3]))
        up = np.broadcast_to([0.0, 0.0, 1.0], face.shape)
        face = _rotate(face, up, pan)
        side = np.cross(face, up)
        side /= np.maximum(np.linalg.norm(side, axis=1, keepdims=True), 1e-9)
        face = _rotate(face, side, tilt)
        # board frame: z into the print = -face; y (down the print) from lab down, rolled
        z = -face
        y0 = -up - np.sum(z * -up, axis=1, keepdims=True) * z
        y0 /= np.linalg.norm(y0, axis=1, keepdims=True)
        x0 = np.cross(y0, z)
        y = np.cos(roll)[:, None] * y0 + np.sin(roll)[:, None] * x0
        return np.stack([np.cross(y, z), y, z], axis=-1)

    def schedule(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """At fractions `u` (n,) of the footage: the turn k, the sweep phase v and the share w
        of the walk to the next turn done (0..1, smoothstep), each (n,).

        Each turn's sweep gets a share of (1 - _TURN) by its weight (twice for a camera with
        no neighbour), each walk to the next turn a share of _TURN by its length (at least
        0.3 m: turning the board takes time too), so the board is carried at an even pace.
        """
        groups = self.groups
        paired = {i for g in groups if len(g) == 2 for i in g}
        weight = np.array([2.0 if len(g) == 1 and g[0] not in paired else 1.0 for g in groups])
        ends = np.array([self.pose(g, np.ones(1))[0][0] for g in range(self.n)])
        starts = np.array([self.pose(g, np.zeros(1))[0][0] for g in range(self.n)])
        walk = np.maximum(np.linalg.norm(np.roll(starts, -1, axis=0) - ends, axis=1), 0.3)
        sweep_share = (1 - _TURN) * weight / weight.sum()
        walk_share = _TURN * walk / walk.sum()
        edges = np.concatenate([[0.0], np.cumsum(sweep_share + walk_share)])
        k = np.clip(np.searchsorted(edges, u, side="right") - 1, 0, self.n - 1)
        tau = u - edges[k]
        v = np.clip(tau / sweep_share[k], 0.0, 1.0)               # phase of the sweep
        w = np.clip((tau - sweep_share[k]) / walk_share[k], 0.0, 1.0)
        return k, v, w * w * (3 - 2 * w)                          # then carried to the next turn

    def carry(self, k, v, w) -> tuple[np.ndarray, np.ndarray]:
        """Centres (n, 3) and rotations (n, 3, 3): the sweep's pose, carried towards the next
        turn's first pose by w (linearly, and along the shortest rotation)."""
        from scipy.spatial.transform import Rotation

        centre = np.empty((k.size, 3))
        rot = np.empty((k.size, 3, 3))
        for g in range(self.n):
            sel = k == g
            if not sel.any():
                continue
            c0, R0 = self.pose(g, v[sel])
            c1, R1 = self.pose((g + 1) % self.n, np.zeros(sel.sum()))
            ws = w[sel]
            centre[sel] = (1 - ws)[:, None] * c0 + ws[:, None] * c1
            ra, rb = Rotation.from_matrix(R0), Rotation.from_matrix(R1)
            rot[sel] = (ra * Rotation.from_rotvec((ra.inv() * rb).as_rotvec() * ws[:, None])).as_matrix()
        return centre, rot


# ----------------------------------------------------------------------------- markers
#: Hues for colour markers: evenly spaced, the most saturated ones the detectors separate best.
def _hue_colours(n: int) -> list[tuple[int, int, int]]:
    import colorsys

    out = []
    for k in range(n):
        r, g, b = colorsys.hsv_to_rgb(k / n, 1.0, 1.0)
        out.append((round(255 * r), round(255 * g), round(255 * b)))
    return out


#: Paints of sphere markers by colour group (BGR reflectance 0..1; the groups of
#: capture.blobs.SPHERE_COLOURS): white matte spheres, four paints, and ``bright``, the
#: retro-reflective spheres under the cameras' ring lights (above 1: they saturate the image).
SPHERE_PAINTS = {"white": (0.97, 0.97, 0.97), "red": (0.12, 0.12, 0.86), "green": (0.23, 0.75, 0.16),
                 "blue": (0.86, 0.27, 0.16), "yellow": (0.12, 0.78, 0.90), "bright": (1.3, 1.3, 1.3)}
#: The colour groups of sessions with 1 to 4 sphere colours.
SPHERE_GROUPS = {1: ("white",), 2: ("red", "blue"), 3: ("red", "green", "blue"),
                 4: ("red", "green", "blue", "yellow")}
#: The suit of a subject wearing spheres (BGR 0..1): black, as motion-capture suits are, so that
#: white spheres stand out from it.
SUIT = (0.10, 0.10, 0.11)
#: Sphere cluster plates: reflectance (BGR 0..1) and the rim round the spheres' feet, metres.
SPHERE_PLATE = ((0.15, 0.15, 0.16), 0.012)


@dataclass(frozen=True)
class MarkerSet:
    """How markers are made: ArUco tags, coloured or identical spheres.

    Parameters
    ----------
    kind : {"aruco", "colour", "spheres"}
        ``"aruco"``: printed tags on the landmarks; ``"colour"``: a sphere of its own colour on
        each landmark; clusters are tag plates for both. ``"spheres"``: identical spheres on
        every landmark and three-sphere cluster plates (or tag plates with `cluster_tags`).
    dictionary : str
        OpenCV ArUco dictionary of all tags.
    tag_size : float
        Side of each tag's black square, metres.
    border : float
        White quiet zone around each tag, metres (default one bit cell).
    sphere_diameter : float
        Sphere markers, metres.
    colour_groups : int
        ``"spheres"``: 1 to 4 colours shared by the spheres (:meth:`sphere_colours`).
    reflective : bool
        ``"spheres"``: retro-reflective spheres (one colour group, ``bright``).
    cluster_tags : bool
        ``"spheres"``: the cluster plates carry ArUco tags (labelled by their ids) instead of
        spheres.
    """

    kind: str = "aruco"
    dictionary: str = "DICT_4X4_50"
    tag_size: float = 0.07
    border: float | None = None
    sphere_diameter: float = 0.03
    labels: tuple = field(default=())
    colour_groups: int = 1
    reflective: bool = False
    cluster_tags: bool = False

    def __post_init__(self):
        if self.kind not in ("aruco", "colour", "spheres"):
            raise SceneError(f"Expected markers 'aruco', 'colour' or 'spheres', got {self.kind!r}.")
        if not 0.005 <= float(self.tag_size) <= 0.3:
            raise SceneError(f"Expected a tag_size in metres (0.005..0.3), got {self.tag_size!r}; "
                             "give metres, not millimetres.")
        if not 0.005 <= float(self.sphere_diameter) <= 0.1:
            raise SceneError(f"Expected a sphere_diameter in metres (0.005..0.1), got "
                             f"{self.sphere_diameter!r}; give metres, not millimetres.")
        if self.colour_groups not in SPHERE_GROUPS:
            raise SceneError(f"Expected 1 to 4 sphere colour groups, got {self.colour_groups!r}.")
        if self.reflective and (self.kind != "spheres" or self.colour_groups != 1):
            raise SceneError("Retro-reflective markers are identical spheres of one colour: use "
                             f"kind='spheres' with one colour group (got kind={self.kind!r}, "
                             f"{self.colour_groups} groups).")

    @property
    def cell(self) -> float:
        import cv2

        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return self.tag_size / (d.markerSize + 2)

    @property
    def border_width(self) -> float:
        return self.cell if self.border is None else float(self.border)

    @property
    def tag_clusters(self) -> bool:
        """Whether the cluster plates carry tags (all kinds but spheres without `cluster_tags`)."""
        return self.kind != "spheres" or self.cluster_tags

    def ids(self, landmarks, clusters=CLUSTERS) -> dict[str, int]:
        """Tag label -> id: the landmark tags first (aruco only), then the cluster tags."""
        labels = (list(landmarks) if self.kind == "aruco" else []) + (
            [lab for labs in clusters.values() for lab in labs] if self.tag_clusters else [])
        import cv2

        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        if len(labels) > len(d.bytesList):
            raise SceneError(f"{len(labels)} tags need more ids than {self.dictionary} has "
                             f"({len(d.bytesList)}); choose e.g. DICT_4X4_100.")
        return {lab: k for k, lab in enumerate(labels)}

    def colours(self, landmarks) -> dict[str, tuple[int, int, int]]:
        """Colour marker label -> sRGB (0..255), one hue each."""
        return dict(zip(landmarks, _hue_colours(len(landmarks))))

    def sphere_colours(self, landmarks, clusters=CLUSTERS) -> dict[str, str]:
        """Sphere label -> colour group (a name of :data:`SPHERE_PAINTS`), for ``"spheres"``.

        Every sphere (the landmarks, and the cluster markers unless they are tags) is
        ``bright`` when reflective, else in one of :data:`SPHERE_GROUPS` by the side its label
        names (``L``/``R`` prefix; others are central): one group for all; left and right (the
        central ones with the right); left, right and central; or left landmarks, right (and
        central) landmarks, left clusters, right (and central) clusters. Markers near each other
        on one limb then differ in colour from the other limb's, which they pass when the legs
        cross.
        """
        if self.kind != "spheres":
            return {}
        cluster = {lab for labs in clusters.values() for lab in labs}
        labels = list(landmarks) + ([] if self.tag_clusters else [lab for labs in clusters.values()
                                                                  for lab in labs])
        names = SPHERE_GROUPS[self.colour_groups]
        out = {}
        for lab in labels:
            side = 0 if lab[:1] == "L" else 1 if lab[:1] == "R" else 2
            if self.reflective:
                out[lab] = "bright"
                continue
            k = {1: 0, 2: min(side, 1), 3: side, 4: min(side, 1) + (2 if lab in cluster else 0)}[len(names)]
            out[lab] = names[k]
        return out


def _tag_frame(normal, up) -> np.ndarray:
    """Rotation (3, 3) of a tag whose print faces `normal`, its top towards `up`."""
    n = np.asarray(normal, float)
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    up = np.asarray(up, float)
    z = -n
    y = -(up - np.sum(up * n, axis=-1, keepdims=True) * n)
    y /= np.linalg.norm(y, axis=-1, keepdims=True)
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=-1)


@dataclass
class MarkerGeometry:
    """Marker points and renderable objects of a subject over a set of times.

    Attributes
    ----------
    points : dict str -> (n, 3)
        Every marker point in lab metres: for each tag ``L`` its centre ``L`` and corners
        ``L_c0`` .. ``L_c3``; for each sphere its centre.
    normals : dict str -> (n, 3)
        Outward normal of the print carrying each point (NaN for sphere centres).
    owners : dict str -> (kind, index)
        Which plate or sphere carries each point.
    plates : list of (name, T_lab_obj (n, 4, 4), Texture)
    spheres : list of (name, centre (n, 3), radius, colour BGR 0..1)
    capsules : list of (name, a (n, 3), b (n, 3), radius, colour)
    retro : bool
        The spheres are retro-reflective (:class:`synthetic_images.render.Sphere`).
    """

    points: dict
    normals: dict
    owners: dict
    plates: list
    spheres: list
    capsules: list
    retro: bool = False

    def objects(self, i: int) -> list:
        """Renderable objects at time index `i`."""
        out = [Capsule(a[i], b[i], r, colour, name) for name, a, b, r, colour in self.capsules]
        out += [Plane(T[i], tex, name=name) for name, T, tex in self.plates]
        out += [Sphere(c[i], r, colour, name, retro=self.retro) for name, c, r, colour in self.spheres]
        return out


_SKIN = {"pelvis": (0.30, 0.33, 0.40), "thigh": (0.42, 0.38, 0.33), "shank": (0.55, 0.62, 0.75),
         "foot": (0.18, 0.18, 0.2)}


def marker_geometry(subject: Subject, state: SubjectState, markers: MarkerSet, *,
                    remove=()) -> MarkerGeometry:
    """Tags / spheres on the landmark sites and cluster plates, and the body capsules.

    Parameters
    ----------
    subject, state : Subject and its poses.
    markers : MarkerSet
    remove : iterable of str
        Landmark labels not worn (e.g. the medial markers of a walking trial).
    """
    geo = MarkerGeometry({}, {}, {}, [], [], [], retro=markers.reflective)
    ids = markers.ids(subject.landmarks, subject.clusters)
    _landmark_markers(geo, subject, state, markers, ids, set(remove))
    if markers.tag_clusters:
        _cluster_plates(geo, subject, state, markers, ids)
    else:
        _sphere_plates(geo, subject, state, markers)
    for seg, (a, b, r) in subject.capsules().items():
        Ts = state.T_lab_seg[seg]
        pa = Ts[:, :3, :3] @ np.asarray(a, float) + Ts[:, :3, 3]
        pb = Ts[:, :3, :3] @ np.asarray(b, float) + Ts[:, :3, 3]
        colour = SUIT if markers.kind == "spheres" else _SKIN[seg.split("_")[0]]
        geo.capsules.append((seg, pa, pb, r, colour))
    return geo


def _add_tag(geo: MarkerGeometry, label: str, T_lab_tag: np.ndarray, plate_index: int,
             tag_size: float) -> None:
    """A tag's centre and corners ``<label>_c0`` .. ``_c3`` (OpenCV order), carried by a plate."""
    half = tag_size / 2
    corners_local = np.array([[-half, -half, 0.0], [half, -half, 0.0], [half, half, 0.0],
                              [-half, half, 0.0]])
    geo.points[label] = T_lab_tag[:, :3, 3]
    n = -T_lab_tag[:, :3, 2]
    geo.normals[label] = n
    geo.owners[label] = ("plate", plate_index)
    for k in range(4):
        geo.points[f"{label}_c{k}"] = T_lab_tag[:, :3, :3] @ corners_local[k] + T_lab_tag[:, :3, 3]
        geo.normals[f"{label}_c{k}"] = n
        geo.owners[f"{label}_c{k}"] = ("plate", plate_index)


def _landmark_markers(geo: MarkerGeometry, subject: Subject, state: SubjectState, markers: MarkerSet,
                      ids: dict, removed: set) -> None:
    """A tag (or a sphere) on every landmark site worn, facing out of the skin."""
    ts = markers.tag_size
    colours = markers.colours(subject.landmarks)
    groups = markers.sphere_colours(subject.landmarks)
    for label, site in subject.sites.items():
        if label in removed:
            continue
        Ts = state.T_lab_seg[site.segment]
        R_seg = Ts[:, :3, :3]
        n_lab = R_seg @ np.asarray(site.normal, float)
        n_lab /= np.linalg.norm(n_lab, axis=-1, keepdims=True)
        p_lab = R_seg @ np.asarray(site.local, float) + Ts[:, :3, 3]
        axis = 0 if abs(np.asarray(site.normal) @ [0, 1, 0]) / np.linalg.norm(site.normal) > 0.6 else 1
        up = R_seg[:, :, axis]
        if markers.kind == "aruco":
            Tt = np.tile(np.eye(4), (p_lab.shape[0], 1, 1))
            Tt[:, :3, :3] = _tag_frame(n_lab, up)
            Tt[:, :3, 3] = p_lab
            tex = tag_texture(markers.dictionary, ids[label], ts, border=markers.border_width)
            geo.plates.append((label, Tt, tex))
            _add_tag(geo, label, Tt, len(geo.plates) - 1, ts)
        else:
            r = markers.sphere_diameter / 2
            if markers.kind == "spheres":
                bgr = SPHERE_PAINTS[groups[label]]
            else:
                bgr = tuple(c / 255.0 for c in colours[label][::-1])
            geo.spheres.append((label, p_lab + r * n_lab, r, bgr))
            geo.points[label] = p_lab + r * n_lab
            geo.normals[label] = np.full(p_lab.shape, np.nan)
            geo.owners[label] = ("sphere", len(geo.spheres) - 1)


def _plate_layouts(subject: Subject, state: SubjectState, markers: MarkerSet):
    """Each cluster plate's segment, labels, pose T_lab_plate (n, 4, 4) and the in-plate offsets
    (u, v) of its three tag centres, metres."""
    ts = markers.tag_size
    bw = markers.border_width
    pitch = ts + 2 * bw + 0.004
    for seg, (centre, normal, up_local) in subject.cluster_mounts().items():
        labels = subject.clusters[seg]
        if seg == "pelvis":
            offsets = [(-pitch, 0.0), (0.0, -0.4 * pitch), (pitch, 0.0)]
        else:
            offsets = [(0.0, -pitch), (0.4 * pitch, 0.0), (0.0, pitch)]
        Ts = state.T_lab_seg[seg]
        R_seg = Ts[:, :3, :3]
        n_lab = R_seg @ (np.asarray(normal, float) / np.linalg.norm(normal))
        up = R_seg @ np.asarray(up_local, float)
        Tp = np.tile(np.eye(4), (Ts.shape[0], 1, 1))
        Tp[:, :3, :3] = _tag_frame(n_lab, up)
        Tp[:, :3, 3] = R_seg @ np.asarray(centre, float) + Ts[:, :3, 3]
        yield seg, labels, Tp, offsets


def _sphere_plates(geo: MarkerGeometry, subject: Subject, state: SubjectState, markers: MarkerSet) -> None:
    """Sphere cluster plates: the tag plates' layout (:func:`_cluster_plates`), a sphere resting
    on the plate where each tag's centre is (its centre one radius off the plate), on a plain
    plate just larger than the spheres' feet."""
    r = markers.sphere_diameter / 2
    groups = markers.sphere_colours(subject.landmarks)
    colour, rim = SPHERE_PLATE
    for seg, labels, Tp, offsets in _plate_layouts(subject, state, markers):
        ou = [o[0] for o in offsets]
        ov = [o[1] for o in offsets]
        ext = (min(ou) - r - rim, max(ou) + r + rim, min(ov) - r - rim, max(ov) + r + rim)
        geo.plates.append((f"plate_{seg}", Tp, uniform_texture(ext, colour)))
        out = -Tp[:, :3, 2]                                  # the plate's outward normal
        for lab, off in zip(labels, offsets):
            c = Tp[:, :3, 3] + Tp[:, :3, 0] * off[0] + Tp[:, :3, 1] * off[1] + r * out
            geo.spheres.append((lab, c, r, SPHERE_PAINTS[groups[lab]]))
            geo.points[lab] = c
            geo.normals[lab] = np.full(c.shape, np.nan)
            geo.owners[lab] = ("sphere", len(geo.spheres) - 1)


def _cluster_plates(geo: MarkerGeometry, subject: Subject, state: SubjectState, markers: MarkerSet,
                    ids: dict) -> None:
    """Cluster plates: three tags in a staggered column along a limb (a staggered row across the
    sacrum), so that their centres are not collinear."""
    ts = markers.tag_size
    bw = markers.border_width
    rim = 0.006
    for seg, labels, Tp, offsets in _plate_layouts(subject, state, markers):
        hp = ts / 2 + bw + rim
        ou = [o[0] for o in offsets]
        ov = [o[1] for o in offsets]
        ext = (min(ou) - hp, max(ou) + hp, min(ov) - hp, max(ov) + hp)
        base = uniform_texture(ext, (0.2, 0.2, 0.2))
        inner = uniform_texture((ext[0] + rim, ext[1] - rim, ext[2] + rim, ext[3] - rim),
                                (PAPER,) * 3)
        layers = [(inner, (0.0, 0.0))]
        for lab, off in zip(labels, offsets):
            layers.append((tag_texture(markers.dictionary, ids[lab], ts, border=bw), off))
        geo.plates.append((f"plate_{seg}", Tp, compose_textures(base, layers)))
        for lab, off in zip(labels, offsets):
            Tt = Tp.copy()
            Tt[:, :3, 3] = Tp[:, :3, 3] + Tp[:, :3, 0] * off[0] + Tp[:, :3, 1] * off[1]
            _add_tag(geo, lab, Tt, len(geo.plates) - 1, ts)


def landmark_positions(subject: Subject, state: SubjectState) -> dict[str, np.ndarray]:
    """True positions (n, 3) of every landmark site (tag centres), including medial ones."""
    out = {}
    for label, site in subject.sites.items():
        Ts = state.T_lab_seg[site.segment]
        out[label] = Ts[:, :3, :3] @ np.asarray(site.local, float) + Ts[:, :3, 3]
    return out

