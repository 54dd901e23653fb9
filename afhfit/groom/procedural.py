"""Generated grooms. ``wig``: long hair on a unit-sphere head, like the paper's user-study wig.

The head is the sphere of radius 1 at the origin, y up, face toward +z. Guide hairs grow from an
evenly covered scalp cap, combed away from a centre parting, and fall under gravity around the
head (a short step-by-step growth that slides along the sphere where it would enter it). Child
hairs are then interpolated from their nearest guides, pulled into clumps toward their tips, given
waves and small random offsets, and finally pushed out of the head. Everything is vectorised over
strands; the only Python loops run over growth steps and rejection-sampling batches.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from afhfit.errors import InputError
from afhfit.groom.common import groom_from_counts
from afhfit.groom.strands import Groom

HEAD_RADIUS = 1.0
HEAD_MARGIN = 0.01  # every hair point ends at least this far outside the head
GUIDE_VOLUME = 0.04  # guides slide on a sphere this much larger: hair stands off the scalp
POINTS_PER_STRAND = 20
GUIDE_STEPS = 48  # growth steps per guide (finer than the children, for the collisions)
NEIGHBOUR_GUIDES = 3  # guides blended into each child

# Hairline: the scalp is where y > HAIRLINE_MID + HAIRLINE_TILT * cos(azimuth from the face), so
# high on the forehead (y = 0.55), at ear level on the sides and low on the nape (y = -0.45).
HAIRLINE_MID = 0.05
HAIRLINE_TILT = 0.5

COMB_DOWN = 0.6  # combing direction: away from the parting, this much downward ...
COMB_BACK = 0.8  # ... and this much toward the back
PARTING_SOFTNESS = 0.08  # |x| over which the combing turns from one side to the other
LIFT = 0.3  # roots leave the scalp this much outward, giving the hair volume
GRAVITY = 2.2  # how fast the growth direction turns downward, per unit length
FLARE = 0.08  # falling hair drifts outward a little, giving an A-line silhouette
FACE_FLARE = 0.3  # ... but less toward the face, which stays uncovered

CUT_BLUNTNESS = 0.5  # 1 would give crown hair all the length it needs to end level with the rest
CHILD_LENGTH_RANGE = (0.85, 1.0)  # child length as a fraction of its guides' length
CLUMP_RANGE = (0.35, 0.75)  # per guide: how far its children's tips are pulled onto it
FRIZZ = 0.03  # standard deviation of each child's random tip offset, scene units
WAVELENGTH_RANGE = (0.8, 1.2)  # per guide; several polyline points per wave
WAVE_PHASE_JITTER = 0.5  # radians, per child around its guide's phase
TAPER_START = 0.6  # where along the strand the optional taper begins


def wig(strands: int = 100_000, guides: int = 140, length: float = 2.5, waviness: float = 0.05,
        diameter: float = 0.004, seed: int = 0, *, taper: float = 0.0) -> Groom:
    """Generate the wig: ``strands`` child hairs interpolated from ``guides`` guide hairs.

    ``length`` is the mean hair length, ``waviness`` the amplitude of the waves and ``diameter``
    the fibre diameter (scene units, head radius 1); ``taper`` in [0, 1) thins the last 40% of
    each hair by that fraction at the tip. The result depends only on the arguments.
    """
    _check_wig_arguments(strands, guides, length, waviness, diameter, seed, taper)
    rng = np.random.default_rng(seed)
    guide_set = make_guides(guides, length / np.mean(CHILD_LENGTH_RANGE), rng)
    points, along = make_children(guide_set, strands, waviness, rng)
    diameters = diameter * (1.0 - taper * _smoothstep(TAPER_START, 1.0, along))
    counts = np.full(strands, POINTS_PER_STRAND)
    return groom_from_counts(points.reshape(-1, 3), diameters.reshape(-1), counts)


@dataclass(frozen=True)
class Guides:
    """Guide hairs and the per-guide traits their children share."""

    roots: np.ndarray  # (G, 3) unit directions
    lengths: np.ndarray  # (G,)
    paths: np.ndarray  # (G, GUIDE_STEPS + 1, 3)
    clump: np.ndarray  # (G,) how far children's tips are pulled onto the guide
    wavelength: np.ndarray  # (G,)
    phase: np.ndarray  # (G,) radians


def make_guides(n: int, mean_length: float, rng: np.random.Generator) -> Guides:
    """Grow ``n`` guides, evenly spread over the scalp, of the given mean length."""
    roots = even_scalp_directions(n, rng)
    lengths = cut_lengths(roots, mean_length)
    return Guides(
        roots=roots,
        lengths=lengths,
        paths=grow_guides(roots, lengths),
        clump=rng.uniform(*CLUMP_RANGE, size=n),
        wavelength=rng.uniform(*WAVELENGTH_RANGE, size=n),
        phase=rng.uniform(0.0, 2 * np.pi, size=n),
    )


def make_children(guides: Guides, n: int, waviness: float, rng: np.random.Generator):
    """Child hair points (n, POINTS_PER_STRAND, 3) from the guides, and each point's fraction of
    the way from root to tip (n, POINTS_PER_STRAND).

    Computed in float32: the groom is stored in float32, and the arrays here are the large ones.
    """
    f32 = np.float32
    roots = random_scalp_directions(n, rng).astype(f32)
    neighbours, weights = nearest_guides(roots, guides.roots, min(NEIGHBOUR_GUIDES, len(guides.roots)))
    weights = weights.astype(f32)
    fraction = rng.uniform(*CHILD_LENGTH_RANGE, size=n).astype(f32)
    along = np.broadcast_to(np.linspace(0.0, 1.0, POINTS_PER_STRAND, dtype=f32), (n, POINTS_PER_STRAND))
    u = fraction[:, None] * along  # where each child point samples its guides, as a length fraction
    paths = guides.paths.astype(f32)
    where = PathPositions.at(u, GUIDE_STEPS)
    points = interpolate_children(roots, guides.roots.astype(f32), paths, neighbours, weights, where)

    nearest = neighbours[:, 0]
    points = clump_children(points, paths, nearest, guides.clump[nearest].astype(f32), along, where)
    arc = u * np.einsum("nk,nk->n", weights, guides.lengths[neighbours].astype(f32))[:, None]
    phase = guides.phase[nearest] + rng.normal(0.0, WAVE_PHASE_JITTER, size=n)
    points = add_waves(points, arc, waviness, guides.wavelength[nearest].astype(f32), phase.astype(f32))
    frizz = rng.standard_normal(size=(n, 1, 3), dtype=f32) * f32(FRIZZ)
    points = points + frizz * (u**2)[:, :, None]  # random offsets that grow toward the tip
    return push_out_of_head(points, HEAD_RADIUS + HEAD_MARGIN), along


def _check_wig_arguments(strands, guides, length, waviness, diameter, seed, taper) -> None:
    """Raise InputError naming the first argument that cannot make a wig."""
    where = "procedural:wig"
    for name, value in (("strands", strands), ("guides", guides)):
        if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
            raise InputError(f"{where}: {name} must be a positive integer, got {value!r}")
    for name, value, low in (("length", length, 0.0), ("diameter", diameter, 0.0)):
        if not _is_real(value) or not value > low:
            raise InputError(f"{where}: {name} must be a positive number, got {value!r}")
    if not _is_real(waviness) or waviness < 0:
        raise InputError(f"{where}: waviness must be a number >= 0, got {waviness!r}")
    if not _is_real(taper) or not 0 <= taper < 1:
        raise InputError(f"{where}: taper must be in [0, 1), got {taper!r}")
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise InputError(f"{where}: seed must be an integer >= 0, got {seed!r}")


def _is_real(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool) \
        and bool(np.isfinite(value))


def on_scalp(directions: np.ndarray) -> np.ndarray:
    """Whether each unit direction from the head's centre lies inside the hairline."""
    horizontal = np.hypot(directions[:, 0], directions[:, 2])
    toward_face = directions[:, 2] / np.maximum(horizontal, 1e-9)
    return directions[:, 1] > HAIRLINE_MID + HAIRLINE_TILT * toward_face


def random_scalp_directions(n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` unit directions uniformly distributed over the scalp (rejection sampling)."""
    found, have = [], 0
    while have < n:
        batch = rng.normal(size=(2 * (n - have) + 16, 3))
        batch /= np.linalg.norm(batch, axis=1, keepdims=True)
        batch = batch[on_scalp(batch)]
        found.append(batch)
        have += len(batch)
    return np.concatenate(found)[:n]


def even_scalp_directions(n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` unit directions covering the scalp evenly: a Fibonacci lattice, randomly turned."""
    turn = rng.uniform(0.0, 2 * np.pi)
    lattice_size = 2 * n
    while True:
        lattice = _fibonacci_sphere(lattice_size, turn)
        inside = lattice[on_scalp(lattice)]
        if len(inside) >= n:
            break
        lattice_size = int(np.ceil(lattice_size * n / max(len(inside), 1))) + 1
    keep = np.sort(rng.choice(len(inside), size=n, replace=False))  # drops the few extras
    return inside[keep]


def _fibonacci_sphere(n: int, turn: float) -> np.ndarray:
    """``n`` nearly evenly spaced unit vectors (golden-angle spiral), turned by ``turn`` about y."""
    i = np.arange(n) + 0.5
    y = 1.0 - 2.0 * i / n
    azimuth = np.pi * (3.0 - np.sqrt(5.0)) * i + turn
    r = np.sqrt(1.0 - y**2)
    return np.stack([r * np.sin(azimuth), y, r * np.cos(azimuth)], axis=1)


def cut_lengths(roots: np.ndarray, mean_length: float) -> np.ndarray:
    """Guide lengths with the given mean, longer for roots higher on the head.

    Hair from the crown travels over the head before it falls; giving it part of the extra length
    it needs (CUT_BLUNTNESS) brings its ends down toward the others', a softly layered cut.
    """
    over_the_head = np.arcsin(np.clip(roots[:, 1], 0.0, 1.0))  # arc from the root to the equator
    need = 2.0 + CUT_BLUNTNESS * over_the_head
    return mean_length * need / need.mean()


def comb_directions(roots: np.ndarray) -> np.ndarray:
    """Unit directions in which hair leaves each root: away from the centre parting, down and back,
    tangent to the scalp and then lifted off it."""
    side = np.tanh(roots[:, 0] / PARTING_SOFTNESS)
    combed = np.stack([side, np.full_like(side, -COMB_DOWN), np.full_like(side, -COMB_BACK)], axis=1)
    tangent = combed - np.einsum("gc,gc->g", combed, roots)[:, None] * roots
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    return _normalised(tangent + LIFT * roots)


def grow_guides(roots: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Grow guide paths (G, GUIDE_STEPS + 1, 3) from scalp ``roots`` under gravity.

    Each step bends the direction toward 'down' (with a slight outward flare) and advances a
    fixed length; a step that would enter the enlarged head sphere is put back onto it, so the
    hair slides around the head instead of through it.
    """
    collision_radius = HEAD_RADIUS + GUIDE_VOLUME
    step = (lengths / GUIDE_STEPS)[:, None]
    paths = np.empty((len(roots), GUIDE_STEPS + 1, 3))
    position = roots * HEAD_RADIUS
    direction = comb_directions(roots)
    paths[:, 0] = position
    for i in range(1, GUIDE_STEPS + 1):
        outward = position * np.array([1.0, 0.0, 1.0])
        outward[:, 2] *= np.where(outward[:, 2] > 0, FACE_FLARE, 1.0)
        outward /= np.maximum(np.linalg.norm(outward, axis=1, keepdims=True), 1e-9)
        fall = np.array([0.0, -1.0, 0.0]) + FLARE * outward
        direction = _normalised(direction + GRAVITY * step * fall)
        target = position + step * direction
        target = push_out_of_head(target, collision_radius)
        direction = _normalised(target - position)
        position = position + step * direction  # keep the step length after sliding
        paths[:, i] = position
    return paths


def nearest_guides(children: np.ndarray, guides: np.ndarray, k: int):
    """The ``k`` guides nearest each child root, nearest first, and inverse-distance weights.

    Children look only at guides on their side of the parting (the plane x = 0): those across it
    are combed the other way, and blending the two would send hair straight down over the face.
    """
    neighbours = np.empty((len(children), k), dtype=np.int64)
    weights = np.empty((len(children), k))
    child_side = children[:, 0] >= 0
    guide_side = guides[:, 0] >= 0
    for side in (False, True):
        pool = np.flatnonzero(guide_side == side)
        if len(pool) < k:  # too few guides to keep the sides apart
            pool = np.arange(len(guides))
        rows = np.flatnonzero(child_side == side)
        local, weights[rows] = _nearest_in_pool(children[rows], guides[pool], k)
        neighbours[rows] = pool[local]
    return neighbours, weights


def _nearest_in_pool(children: np.ndarray, guides: np.ndarray, k: int):
    """Indices of the ``k`` nearest of ``guides`` to each child (nearest first) and their weights."""
    closeness = children.astype(np.float32) @ guides.T.astype(np.float32)  # larger is nearer
    if k < guides.shape[0]:
        candidates = np.argpartition(-closeness, k - 1, axis=1)[:, :k]
    else:
        candidates = np.broadcast_to(np.arange(k), (len(children), k))
    order = np.argsort(-np.take_along_axis(closeness, candidates, axis=1), axis=1)
    nearest = np.take_along_axis(candidates, order, axis=1)
    cosine = np.einsum("nc,nkc->nk", children, guides[nearest])
    chord = np.sqrt(np.maximum(2.0 - 2.0 * cosine, 0.0))
    weights = 1.0 / (chord + 0.02) ** 2
    return nearest, weights / weights.sum(axis=1, keepdims=True)


@dataclass(frozen=True)
class PathPositions:
    """Where child points sample the guide paths: the path point before each sample and the
    fraction of the way to the next one. Shared by every guide a child samples."""

    before: np.ndarray  # (N, n) int64
    t: np.ndarray  # (N, n, 1) float32

    @classmethod
    def at(cls, u: np.ndarray, steps: int) -> "PathPositions":
        """Positions at fractions ``u`` (N, n) of paths made of ``steps`` equal steps."""
        x = np.clip(u, 0.0, 1.0) * np.float32(steps)
        before = np.minimum(x.astype(np.int64), steps - 1)
        return cls(before, (x - before.astype(x.dtype))[:, :, None])


def interpolate_children(child_roots, guide_roots, guide_paths, neighbours, weights,
                         where: PathPositions) -> np.ndarray:
    """Child points (N, n, 3): the child root plus the weighted offsets of its guides from their
    roots, each guide sampled at ``where``."""
    offsets = guide_paths - guide_roots[:, None, :] * HEAD_RADIUS
    points = np.broadcast_to(child_roots[:, None, :] * HEAD_RADIUS, where.t.shape[:2] + (3,)).copy()
    for j in range(neighbours.shape[1]):
        points += weights[:, j, None, None] * sample_paths(offsets, neighbours[:, j], where)
    return points


def sample_paths(paths: np.ndarray, which: np.ndarray, where: PathPositions) -> np.ndarray:
    """Points of ``paths[which]`` (one path per child) at ``where``, linearly interpolated."""
    flat = paths.reshape(-1, 3)
    first = which[:, None] * paths.shape[1] + where.before  # row of the point before, in ``flat``
    a, b = flat.take(first, axis=0), flat.take(first + 1, axis=0)
    return a + where.t * (b - a)


def clump_children(points, guide_paths, clump_guides, strength, along, where: PathPositions):
    """Pull each child toward its clump guide (sampled at ``where``): not at all at the root, by
    ``strength`` at the tip (``along`` = 1)."""
    pull = (strength[:, None] * along**1.5)[:, :, None]
    return points + pull * (sample_paths(guide_paths, clump_guides, where) - points)


def add_waves(points, arc, amplitude, wavelength, phase) -> np.ndarray:
    """Displace strands sideways within the hair sheet by a sine of arc length ``arc`` (N, n).

    'Sideways' is across the strand and along the head's surface (tangent x radial direction), so
    the hair waves as a sheet; the waves grow in over the first 0.3 units from the root.
    """
    if amplitude == 0:
        return points
    tangent = _normalised(np.gradient(points, axis=1))
    radial = points * np.array([1.0, 0.0, 1.0])
    sideways = _normalised(_cross(tangent, radial))
    wave = np.sin(2 * np.pi * arc / wavelength[:, None] + phase[:, None])
    envelope = _smoothstep(0.0, 0.3, arc)
    return points + (amplitude * envelope * wave)[:, :, None] * sideways


def push_out_of_head(points: np.ndarray, radius: float) -> np.ndarray:
    """Move points inside the sphere of ``radius`` radially onto it; leave the others."""
    distance = np.linalg.norm(points, axis=-1, keepdims=True)
    inside = distance < radius
    return np.where(inside, points * (radius / np.maximum(distance, 1e-12)), points)


def _normalised(v: np.ndarray) -> np.ndarray:
    """Unit vectors along ``v`` (last axis); zero vectors stay zero."""
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(norm, 1e-12)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis (np.cross is several times slower on large arrays)."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


def _smoothstep(edge0: float, edge1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - edge0) / (edge1 - edge0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)
