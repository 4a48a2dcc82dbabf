"""Scenes: the arm asset plus seeded random star-polygon obstacles, exported as one MJCF string."""
from __future__ import annotations

import functools
import math
import re
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import trimesh

from arm_idp.config import REPO_ROOT

ARM_XML = REPO_ROOT / "assets" / "arm.xml"
# Geom groups, one meaning each (assets/README.md). The renderer hides ARM_GROUP for the mask;
# tests/test_assets.py checks the compiled model's geom_group against these.
ARM_GROUP = 1
OBSTACLE_GROUP = 2
WORKSPACE_HALF_WIDTH = 1.0  # the workspace image covers [-1, 1]^2 m (docs/spec.md §5)
# Default side S of that S x S image (docs/spec.md §5); a dataset records its own as `image_size`.
IMAGE_SIZE = 96

_FLOAT_FMT = "{:.9g}"  # 9 significant digits round-trip float32 exactly


@dataclass(frozen=True)
class ArmConfig:
    """Arm geometry of docs/spec.md §2: the one home of these numbers in Python (arm.xml agrees)."""

    link_lengths: tuple[float, float] = field(default=(0.42, 0.42), metadata={"help": "L1, L2 (m)"})
    link_radius: float = field(default=0.01, metadata={"help": "capsule radius of both links (m)"})


ARM = ArmConfig()


@dataclass(frozen=True)
class SceneConfig:
    """Obstacle distribution of docs/spec.md §2. Every number a scene depends on lives here."""

    shape: str = field(default="star", metadata={"help": "obstacle shape family"})
    max_obstacles: int = field(default=5, metadata={"help": "obstacle count is uniform in 0..max"})
    n_slots: int = field(default=5, metadata={"help": "angular slots around the base"})
    slot_gap_increments: tuple[float, float] = field(
        default=(3.0, 5.0), metadata={"help": "U(a,b) increments normalised into the slot gaps"})
    slot_radii: tuple[float, float] = field(
        default=(0.5, 1.0), metadata={"help": "slot radii span this range (m)"})
    slot_radius_increments: tuple[float, float] = field(
        default=(3.0, 5.0),
        metadata={"help": "U(a,b) increments, cumulated and normalised into radii"})
    n_vertices: tuple[int, int] = field(
        default=(4, 7), metadata={"help": "star-polygon vertex count range (inclusive)"})
    vertex_radius_fraction: tuple[float, float] = field(
        default=(0.3, 1.0),
        metadata={"help": "vertex radius is U(a,b) * (slot radius - clear radius)"})
    clear_radius: float = field(default=0.35, metadata={"help": "free disc around the base (m)"})
    half_height: float = field(default=0.05,
                               metadata={"help": "obstacle prisms span z in +-this (m)"})

    def __post_init__(self) -> None:
        if self.shape not in SHAPES:
            raise ValueError(f"unknown shape {self.shape!r}; choose from {sorted(SHAPES)}")
        if not 0 <= self.max_obstacles <= self.n_slots:
            raise ValueError(f"max_obstacles must be in 0..n_slots={self.n_slots}, "
                             f"got {self.max_obstacles}")
        if not 3 <= self.n_vertices[0] <= self.n_vertices[1]:
            raise ValueError(f"n_vertices must be an increasing range >= 3, got {self.n_vertices}")
        if self.slot_radii[0] <= self.clear_radius or self.slot_radii[1] < self.slot_radii[0]:
            raise ValueError(f"slot_radii {self.slot_radii} must be increasing and exceed "
                             f"clear_radius {self.clear_radius}")
        if not 0 < self.vertex_radius_fraction[0] <= self.vertex_radius_fraction[1] <= 1:
            raise ValueError("vertex_radius_fraction must be an increasing range in (0, 1], "
                             f"got {self.vertex_radius_fraction}")
        if self.clear_radius <= 0:
            raise ValueError(f"clear_radius must be > 0 (the base stays free), "
                             f"got {self.clear_radius}")
        if self.half_height <= ARM.link_radius:
            raise ValueError(f"half_height must exceed the link radius {ARM.link_radius}")


@dataclass
class Scene:
    """One world: obstacle polygons in the plane (the arm is always ARM / assets/arm.xml).

    `obstacles` are (k, 2) float64 vertex loops in metres, counter-clockwise around the slot
    centre (a loop may cross itself, see `convex_pieces`) and float32-representable, so `padded()`
    / `from_padded()` round-trip exactly; `config` is the distribution the scene was drawn from.
    """

    obstacles: list[np.ndarray]
    config: SceneConfig = field(default_factory=SceneConfig)

    def convex_pieces(self) -> list[list[np.ndarray]]:
        """Per obstacle (3, 2) float64 CCW triangles whose union is the obstacle.

        An obstacle is the nonzero-winding region of its loop (the reference's). A vertex-angle gap
        over π gives a loop that may cross itself, so no fan is exact; a slab decomposition is.
        MuJoCo collides a mesh by its hull, hence a prism per triangle (docs/spec.md §2). The
        pieces depend on the vertices only: a scene rebuilt from stored ones gets them bit for bit.
        """
        return [_slab_pieces(poly) for poly in self.obstacles]

    def to_mjcf(self) -> str:
        """One self-contained MJCF string (see mjcf)."""
        return mjcf(self.convex_pieces(), self.config.half_height)

    def padded(self, max_obstacles: int = 5, max_vertices: int = 7) -> tuple[np.ndarray, int]:
        """((max_obstacles, max_vertices, 2) float32 NaN-padded vertices, n_obstacles)."""
        if len(self.obstacles) > max_obstacles:
            raise ValueError(f"scene has {len(self.obstacles)} obstacles > "
                             f"max_obstacles={max_obstacles}")
        out = np.full((max_obstacles, max_vertices, 2), np.nan, dtype=np.float32)
        for i, poly in enumerate(self.obstacles):
            if len(poly) > max_vertices:
                raise ValueError(f"obstacle {i} has {len(poly)} vertices > "
                                 f"max_vertices={max_vertices}")
            out[i, :len(poly)] = poly
        return out, len(self.obstacles)

    @classmethod
    def from_padded(cls, obstacles: np.ndarray, n_obstacles: int,
                    config: SceneConfig | None = None) -> "Scene":
        """Inverse of `padded`: obstacles (m, v, 2) NaN-padded, the first n_obstacles used."""
        polys = [p[~np.isnan(p).any(axis=1)].astype(np.float64)
                 for p in np.asarray(obstacles)[:int(n_obstacles)]]
        return cls(polys, config or SceneConfig())


def mjcf(pieces: list[list[np.ndarray]], half_height: float) -> str:
    """arm.xml plus per obstacle a body of prisms over `pieces` spanning z in ±half_height (m);
    geoms obstacle{i}_part{j} use inline meshes of the same name (from_xml_string loads it)."""
    assets, bodies = [], []
    for i, triangles in enumerate(pieces):
        geoms = []
        for j, tri in enumerate(triangles):
            mesh = _prism(tri, half_height)
            name = f"obstacle{i}_part{j}"
            verts = " ".join(_FLOAT_FMT.format(v) for v in mesh.vertices.ravel())
            faces = " ".join(str(int(f)) for f in mesh.faces.ravel())
            assets.append(f'    <mesh name="{name}" vertex="{verts}" face="{faces}"/>')
            geoms.append(f'      <geom name="{name}" mesh="{name}"/>')
        bodies.append(f'    <body name="obstacle{i}" childclass="obstacle">\n'
                      + "\n".join(geoms) + "\n    </body>")
    xml = _arm_xml()
    if assets:
        asset = "  <asset>\n" + "\n".join(assets) + "\n  </asset>\n\n"
        xml = xml.replace("  <worldbody>", asset + "  <worldbody>", 1)
    if bodies:
        xml = xml.replace("  </worldbody>", "\n".join(bodies) + "\n  </worldbody>", 1)
    return xml


@dataclass(frozen=True)
class Slot:
    """Where the generator placed one obstacle: its vertices lie in the disc of radius `size`
    around `centre` (at U(vertex_radius_fraction) * size, sorted angles)."""

    centre: tuple[float, float]
    size: float


def sample_scene(seed_or_rng: int | np.random.Generator,
                 config: SceneConfig | None = None) -> Scene:
    """One scene of docs/spec.md §2's distribution from a seed or a Generator (advanced)."""
    return sample_scene_slots(seed_or_rng, config)[0]


def sample_scene_slots(seed_or_rng: int | np.random.Generator,
                       config: SceneConfig | None = None) -> tuple[Scene, list[Slot]]:
    """`sample_scene` (the same draws, the same scene) and each obstacle's `Slot`, in order."""
    cfg = config or SceneConfig()
    rng = np.random.default_rng(seed_or_rng)
    count = int(rng.integers(0, cfg.max_obstacles + 1))
    # slots: random global phase, gaps from normalised U(a,b) increments (docs/spec.md §2)
    phase = rng.uniform(0.0, 2 * math.pi)
    inc = rng.uniform(*cfg.slot_gap_increments, size=cfg.n_slots)
    angles = phase + 2 * math.pi * np.concatenate([[0.0], np.cumsum(inc)[:-1]]) / inc.sum()
    # radii: normalised cumulative increments spanning [r_min, r_max], shuffled against the angles
    rinc = rng.uniform(*cfg.slot_radius_increments, size=cfg.n_slots - 1)
    frac = np.concatenate([[0.0], np.cumsum(rinc)]) / rinc.sum()
    radii = rng.permutation(cfg.slot_radii[0] + (cfg.slot_radii[1] - cfg.slot_radii[0]) * frac)
    sampler = SHAPES[cfg.shape]
    polys, slots = [], []
    for k in rng.permutation(cfg.n_slots)[:count]:  # used slots: a random subset, as the reference
        centre = radii[k] * np.array([math.cos(angles[k]), math.sin(angles[k])])
        size = float(radii[k] - cfg.clear_radius)
        poly = sampler(rng, centre, size, cfg)
        polys.append(poly.astype(np.float32).astype(np.float64))
        slots.append(Slot((float(centre[0]), float(centre[1])), size))
    return Scene(polys, cfg), slots


def _sample_star(rng: np.random.Generator, centre: np.ndarray, size: float,
                 cfg: SceneConfig) -> np.ndarray:
    """The reference's obstacle: k vertices at sorted U[0, 2π) angles around `centre`, radii
    U(a,b)*size. (k, 2), counter-clockwise around the centre; nothing is redrawn."""
    k = int(rng.integers(cfg.n_vertices[0], cfg.n_vertices[1] + 1))
    theta = np.sort(rng.uniform(0.0, 2 * math.pi, size=k))
    r = rng.uniform(*cfg.vertex_radius_fraction, size=k) * size
    return centre + r[:, None] * np.stack([np.cos(theta), np.sin(theta)], axis=1)


# Shape registry (new shapes go here only): name -> sampler(rng, slot centre (2,), size s (m),
# config) -> (k, 2) vertex loop inside the disc of radius s around the centre.
SHAPES: dict[str, Callable[..., np.ndarray]] = {"star": _sample_star}


def pixel_centers(size: int) -> tuple[np.ndarray, np.ndarray]:
    """(x (size,), y (size,)) float64 metres of pixel-centre columns and rows: row 0 is the +y
    edge, column 0 the -x edge."""
    step = 2 * WORKSPACE_HALF_WIDTH / size
    centres = -WORKSPACE_HALF_WIDTH + (np.arange(size) + 0.5) * step
    return centres, centres[::-1].copy()


def segment_point_distance(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Distances (...,) from points p (..., 2) to segments a->b (..., 2), broadcast."""
    ab, ap = b - a, p - a
    t = np.clip((ab * ap).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
    return np.linalg.norm(ap - t[..., None] * ab, axis=-1)


def signed_distance_px(obstacles: list[np.ndarray], image: np.ndarray, cap: float) -> np.ndarray:
    """(S, S) float32 distance in pixels from each pixel centre of `image` (S, S) to the nearest
    polygon edge, clipped to +-cap and negative on the image's obstacle pixels (the sign a mapper
    sees): what the raster hides of where edges pass (the kinematic mapper's sub-pixel target)."""
    size = image.shape[-1]
    px = 2 * WORKSPACE_HALF_WIDTH / size
    xs, ys = pixel_centers(size)
    d = np.full((size, size), float(cap))
    for loop in obstacles:  # only the pixels within cap of the polygon's box can come nearer
        lo, hi = loop.min(0) - cap * px, loop.max(0) + cap * px
        cols = np.flatnonzero((xs >= lo[0]) & (xs <= hi[0]))
        rows = np.flatnonzero((ys >= lo[1]) & (ys <= hi[1]))
        if not (len(rows) and len(cols)):
            continue
        p = np.stack(np.meshgrid(xs[cols], ys[rows]), -1)[:, :, None]  # (r, c, 1, 2)
        near = segment_point_distance(loop, np.roll(loop, -1, 0), p).min(-1) / px  # edges
        block = np.ix_(rows, cols)
        d[block] = np.minimum(d[block], near)
    s = np.where(np.asarray(image) > 0.5, -d, d)
    return np.clip(s, -cap, cap).astype(np.float32)


def forward_kinematics(q: np.ndarray, arm: ArmConfig = ARM) -> tuple[np.ndarray, np.ndarray]:
    """Returns (elbow (..., 2), tip (..., 2)) in metres for joint angles q (..., 2) in radians."""
    q = np.asarray(q, dtype=np.float64)
    a1, a12 = q[..., 0], q[..., 0] + q[..., 1]
    l1, l2 = arm.link_lengths
    elbow = np.stack([l1 * np.cos(a1), l1 * np.sin(a1)], axis=-1)
    tip = elbow + np.stack([l2 * np.cos(a12), l2 * np.sin(a12)], axis=-1)
    return elbow, tip


@functools.lru_cache(maxsize=1)
def _arm_xml() -> str:
    """assets/arm.xml without its comments: they explain the file to a reader, and a scene's
    stored MJCF (whose digests `verify` checks) should not change when they do."""
    return re.sub(r"\n[ \t]*<!--.*?-->", "", ARM_XML.read_text(), flags=re.S)


def arm_xml_config() -> ArmConfig:
    """Reads link lengths and radius from assets/arm.xml's text (cross-checked by tests)."""
    xml = _arm_xml()
    fromto = re.findall(r'<geom name="link\d" fromto="([^"]+)"', xml)
    ends = [np.array(text.split(), dtype=float).reshape(2, 3) for text in fromto]
    lengths = tuple(float(np.linalg.norm(e[1] - e[0])) for e in ends)
    radius = re.search(r'class="arm">.*?<geom type="capsule" size="([^"]+)"', xml, re.S).group(1)
    return ArmConfig(link_lengths=lengths, link_radius=float(radius))


_SLAB_EPS = 1e-12  # m: slabs narrower than this hold no area worth a piece
_MIN_PIECE_AREA = 1e-10  # m²: smaller triangles are slivers (MuJoCo meshes need volume)


def _slab_pieces(poly: np.ndarray) -> list[np.ndarray]:
    """CCW triangles (list of (3, 2)) covering the nonzero-winding region of a vertex loop (k, 2).

    Vertical lines through every vertex and edge crossing cut the plane into slabs where no two
    edges cross; in a slab, a run of nonzero-winding bands between a lower and an upper edge is a
    convex trapezoid, continued into the next slab while its two edges stay (fewer pieces), and
    split into two triangles (degenerate ones dropped).
    """
    a, b = poly, np.roll(poly, -1, axis=0)
    k = len(poly)
    crossings = (_crossing_x(a[e], b[e], a[f], b[f])  # non-adjacent edge pairs only
                 for e in range(k) for f in range(e + 2, k - (e == 0)))
    xs = np.unique([*poly[:, 0], *(x for x in crossings if x is not None)])
    dx = b[:, 0] - a[:, 0]
    slope = np.divide(b[:, 1] - a[:, 1], dx, out=np.zeros(k), where=dx != 0)
    lo, hi = np.minimum(a[:, 0], b[:, 0]), np.maximum(a[:, 0], b[:, 0])

    def y_at(edge: int, x: float) -> float:
        return a[edge, 1] + (x - a[edge, 0]) * slope[edge]

    trapezoids, open_runs = [], {}  # (lower edge, upper edge) -> x where the trapezoid starts
    x_prev = xs[0]
    for x0, x1 in zip(xs[:-1], xs[1:]):
        if x1 - x0 < _SLAB_EPS:
            continue
        xm = 0.5 * (x0 + x1)
        edges = [e for e in range(k) if lo[e] <= x0 + _SLAB_EPS and hi[e] >= x1 - _SLAB_EPS
                 and a[e, 0] != b[e, 0]]
        edges.sort(key=lambda e: y_at(e, xm))
        runs, winding, lower = set(), 0, None
        for e in edges:
            winding += 1 if b[e, 0] > a[e, 0] else -1
            if winding != 0 and lower is None:
                lower = e
            elif winding == 0 and lower is not None:
                runs.add((lower, e))
                lower = None
        for run in [r for r in open_runs if r not in runs]:
            trapezoids.append((run, open_runs.pop(run), x_prev))
        for run in runs:
            open_runs.setdefault(run, x0)
        x_prev = x1
    trapezoids += [(run, start, x_prev) for run, start in open_runs.items()]
    pieces = []
    for (low, up), x0, x1 in sorted(trapezoids, key=lambda t: (t[1], y_at(t[0][0], t[1]))):
        bl, br = np.array([x0, y_at(low, x0)]), np.array([x1, y_at(low, x1)])
        tr, tl = np.array([x1, y_at(up, x1)]), np.array([x0, y_at(up, x0)])
        pieces += [tri for tri in (np.stack([bl, br, tr]), np.stack([bl, tr, tl]))
                   if _twice_area(tri) > 2 * _MIN_PIECE_AREA]
    return pieces


def _crossing_x(p: np.ndarray, q: np.ndarray, r: np.ndarray, s: np.ndarray) -> float | None:
    """x of the proper crossing of segments p-q and r-s, or None when they do not cross."""
    d1, d2 = q - p, s - r
    denom = d1[0] * d2[1] - d1[1] * d2[0]
    if denom == 0:
        return None
    w = r - p
    t = (w[0] * d2[1] - w[1] * d2[0]) / denom
    u = (w[0] * d1[1] - w[1] * d1[0]) / denom
    return float(p[0] + t * d1[0]) if 0 < t < 1 and 0 < u < 1 else None


def _twice_area(tri: np.ndarray) -> float:
    (ax, ay), (bx, by), (cx, cy) = tri
    return float((bx - ax) * (cy - ay) - (by - ay) * (cx - ax))


def prism_vertices(tri: np.ndarray, half_height: float) -> np.ndarray:
    """(6, 3) vertices of the vertical prism over a triangle (3, 2): bottom (z = -h) then top."""
    z = np.full((3, 1), half_height)
    return np.vstack([np.hstack([tri, -z]), np.hstack([tri, z])])


# The 8 outward faces of `prism_vertices`' layout: bottom (-z), top (+z), then the three walls.
_PRISM_FACES = np.array([[0, 2, 1], [3, 4, 5],
                         [0, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4], [2, 0, 3], [2, 3, 5]])


def _prism(tri: np.ndarray, half_height: float) -> trimesh.Trimesh:
    """Convex triangular prism (6 vertices, 8 outward faces) over a CCW triangle (3, 2)."""
    return trimesh.Trimesh(vertices=prism_vertices(tri, half_height), faces=_PRISM_FACES,
                           process=False)
