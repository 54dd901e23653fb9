"""Which fragments a directional light reaches unblocked: shadow rays cast against the fibres.

A path tracer's direct light is binary per shadow ray: the ray from a point of the fibre toward
the light either leaves the groom or meets another fibre. A hair count averaged over a grid cell
cannot say which: counts blur the fibres around a point (its depth bin, its neighbour columns), so
few visible points read zero where a ray finds a gap. Measured on the 100k-strand wig under the
`front` light beside the camera: the grid gave 7% of the visible hair (by weight) a count below
0.05, where these rays find 62% of it lit.

The rays are Embree's, from the library the ``embreex`` wheel ships, called through ctypes
(:class:`FibreScene`; embreex's own classes take triangle meshes only, and copy the arrays into
Embree one Python indexing at a time). Seen along a ray, a round fibre of diameter d is a band of
width d across its projected axis, whatever its orientation: Embree's flat linear curves are that
band, facing each ray, so one structure over the whole groom serves every light's rays (the
camera's meet round tubes: fragments.py). Triangle ribbons laid across one light's direction,
built per light and culled to the fibres in front of the fragments, cost 2-3 s a light to lay
out and build; the curves' structure takes 1.5 s for all, and a ray about 1.3 us, 1.5x less.
They also agree better with the path tracer: Mitsuba's own intersector (``linearcurve``), cast
from the same points of the 100k wig toward the front light, disagrees with the curves on 0.03%
of the visible weight, with the ribbons on 0.34%.

The fragment's own fibre is not in the way of its own light: Mitsuba's round curves report no hit
from inside a fibre, and the light that crosses the own fibre is the fibre scattering function's
business (its attenuations A_p). A ray starts on the fibre's surface where the camera sees it
(seen_surface) and may cross its own band or the neighbouring ones at a joint, so hits on the
fragment's own segment and the two beside it are stepped over. The rest of its strand shadows it
as any fibre does: under a light from above and behind, along the hanging strands, stepping over
the whole own strand lit 9.2% of the visible weight of the wig where Mitsuba's rays light 2.4%.

Fibres of a groom cross into each other, and a round fibre is not met from inside either: a ray
steps over every fibre whose body contains its start (:func:`cast_past_own_fibres`; the camera's
rays meet the round tubes, fragments.py). In the 100k wig's clumps 19% of the shadow rays under
the back light met, inside their own fibre, another fibre crossing into it; stepping over those
that contain the start brought the direct light of every light of both bundled wigs nearer
Mitsuba's (blond back 0.915x -> 0.933x, brown front_left 0.939x -> 0.968x)."""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np

from ..groom.strands import Groom
from ..shading.base import WIDTH_PARTS
from .shadows import light_frame, segment_starts

STEP_OVER = 1e-6  # world units past a stepped-over hit
MAX_STEPS = 16  # own-strand hits stepped over per ray (rays still on the own strand then count as lit)
BACK_OFF = 4.0  # fibre diameters: each ray starts this far behind its origin (FibreScene.first_hits)
OWN_BAND_MARGIN = 1e-3  # Embree's flat curves place the own band within 1e-4 of the ray's closest approach

# Embree 4's C API (rtcore_*.h): the enum values and the layout of a packet of 16 rays, RTCRayHit16:
# ray fields org_x, org_y, org_z, tnear, dir_x, dir_y, dir_z, time, tfar, mask, id, flags, then hit
# fields Ng_x, Ng_y, Ng_z, u, v, primID, geomID, instID (and instPrimID in builds with instance
# arrays: room is left for it), 16 lanes each, 64-byte aligned.
GEOMETRY_ROUND_LINEAR_CURVE, GEOMETRY_FLAT_LINEAR_CURVE, BUFFER_INDEX, BUFFER_VERTEX = 16, 17, 0, 1
FORMAT_UINT, FORMAT_FLOAT4 = 0x5001, 0x9004
SCENE_FLAG_ROBUST = 1 << 2  # as embreex sets it
INVALID_ID = 0xFFFFFFFF
LANES = 16
TNEAR, TFAR, MASK, PRIM_ID, GEOM_ID, INST_ID = 3, 8, 9, 17, 18, 19  # fields, in units of LANES 4-byte words
PACKET_WORDS = (12 + 9) * LANES


@functools.cache
def embree_path() -> str:
    """Embree 4, as the embreex wheel ships it (embreex.libs/), else the system's."""
    import embreex

    shipped = sorted((Path(embreex.__file__).parent.parent / "embreex.libs").glob("libembree4*"))
    name = str(shipped[0]) if shipped else ctypes.util.find_library("embree4")
    if name is None:
        raise ImportError("afhfit's shadow rays need Embree 4: install embreex (pip install embreex)")
    return name


@functools.cache
def embree() -> ctypes.CDLL:
    """Embree's functions; each call releases the GIL while it runs (ctypes.CDLL), so threads
    cast rays on every core (two lights' rays on two threads: 1.8x one thread's speed; holding
    the GIL per packet, as ctypes.PyDLL does, 1.0x)."""
    lib = ctypes.CDLL(embree_path())
    handle, uint, size = ctypes.c_void_p, ctypes.c_uint, ctypes.c_size_t
    for function, result, arguments in [
        ("rtcNewDevice", handle, [ctypes.c_char_p]), ("rtcGetDeviceError", ctypes.c_int, [handle]),
        ("rtcNewScene", handle, [handle]), ("rtcSetSceneFlags", None, [handle, ctypes.c_int]),
        ("rtcNewGeometry", handle, [handle, ctypes.c_int]),
        ("rtcSetSharedGeometryBuffer", None, [handle, ctypes.c_int, uint, ctypes.c_int, handle, size, size, size]),
        ("rtcCommitGeometry", None, [handle]), ("rtcAttachGeometry", uint, [handle, handle]),
        ("rtcReleaseGeometry", None, [handle]), ("rtcCommitScene", None, [handle]),
        ("rtcReleaseScene", None, [handle]), ("rtcIntersect16", None, [handle, handle, handle, handle]),
    ]:
        f = getattr(lib, function)
        f.restype, f.argtypes = result, arguments
    return lib


@functools.cache
def embree_device() -> int:
    """One Embree device for the process (scenes on it may be built and traced from any thread)."""
    device = embree().rtcNewDevice(None)
    if not device:
        raise RuntimeError("Embree could not create a device")
    return device


class FibreScene:
    """The groom's fibres as an Embree scene of linear curves (one per segment, the radius
    interpolated along it), on buffers shared with Embree, not copied (kept here for the scene's
    life); ``groom`` is the groom it holds.

    Flat curves (bands facing each ray) for the shadow rays, which start on a fibre and step over
    their own band (module docstring); ``round_tubes`` for the camera's rays (fragments.py), which
    must meet the surface Mitsuba's camera rays meet where fibres cross into each other: round
    tubes with spheres at the joints and ends."""

    def __init__(self, groom: Groom, round_tubes: bool = False):
        lib, device = embree(), embree_device()
        self.groom = groom
        self.segment = segment_starts(groom)  # Embree's primitive k: the segment from point segment[k]
        self.strand_of_point = np.repeat(np.arange(groom.n_strands), np.diff(groom.offsets))
        self.back_off = BACK_OFF * float(groom.diameters.max(initial=0.0))
        # rows (x, y, z, radius), and a spare row at the end: Embree reads 16 bytes past a vertex
        self._vertices = np.zeros((groom.n_points + 1, 4), np.float32)
        self._vertices[:-1, :3] = groom.points
        self._vertices[:-1, 3] = 0.5 * groom.diameters
        self._indices = self.segment.astype(np.uint32)
        self.scene = lib.rtcNewScene(device)
        lib.rtcSetSceneFlags(self.scene, SCENE_FLAG_ROBUST)
        if len(self._indices):
            geometry = lib.rtcNewGeometry(device, GEOMETRY_ROUND_LINEAR_CURVE if round_tubes else GEOMETRY_FLAT_LINEAR_CURVE)
            lib.rtcSetSharedGeometryBuffer(geometry, BUFFER_VERTEX, 0, FORMAT_FLOAT4, self._vertices.ctypes.data, 0, 16, groom.n_points)
            lib.rtcSetSharedGeometryBuffer(geometry, BUFFER_INDEX, 0, FORMAT_UINT, self._indices.ctypes.data, 0, 4, len(self._indices))
            lib.rtcCommitGeometry(geometry)
            lib.rtcAttachGeometry(self.scene, geometry)
            lib.rtcReleaseGeometry(geometry)
        lib.rtcCommitScene(self.scene)  # the build, on Embree's threads
        if (error := lib.rtcGetDeviceError(device)) != 0:
            raise RuntimeError(f"Embree failed to build the fibres' scene (error {error})")

    def __del__(self):
        if getattr(self, "scene", None):
            embree().rtcReleaseScene(self.scene)

    def first_hits(self, origin: np.ndarray, direction: np.ndarray, end: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The first segment (its first point's index, -1 if none) each ray origin + t direction,
        t in [0, end] (default [0, inf)), meets, and its t (``end`` where none); rays from (N, 3)
        ``origin`` along the unit ``direction``, (3,) for all or (N, 3), ``end`` (N,).

        Embree's flat curves are not met within about two radii of a ray's origin (measured: no
        hit from 2 radii, every hit from 3), which would step over fibres touching the start; so
        each ray starts ``back_off`` behind its origin, with tnear = back_off (hits nearer than
        that lie behind the origin: not reported)."""
        n = len(origin)
        direction = np.broadcast_to(np.asarray(direction, np.float64), (n, 3))
        packets = max(1, -(-n // LANES))
        words = np.zeros(packets * PACKET_WORDS + LANES, np.float32)
        start = (-words.ctypes.data % 64) // 4
        rays = words[start:start + packets * PACKET_WORDS].reshape(packets, PACKET_WORDS // LANES, LANES)
        lanes = np.zeros((3, packets * LANES), np.float32)
        lanes[:, :n] = (origin - self.back_off * direction).T
        rays[:, 0:3] = lanes.reshape(3, packets, LANES).transpose(1, 0, 2)
        lanes[:, :n] = direction.T
        rays[:, 4:7] = lanes.reshape(3, packets, LANES).transpose(1, 0, 2)
        rays[:, TNEAR] = self.back_off
        if end is None:
            rays[:, TFAR] = 1e37  # as embreex: no end
        else:
            lanes[0, :n] = np.minimum(np.asarray(end, np.float64) + self.back_off, 1e37)
            rays[:, TFAR] = lanes[0].reshape(packets, LANES)
        ids = rays.view(np.uint32)
        ids[:, MASK] = INVALID_ID  # every mask bit: the ray meets every geometry
        ids[:, PRIM_ID:INST_ID + 1] = INVALID_ID
        valid = np.zeros(packets * LANES + LANES, np.int32)
        offset = (-valid.ctypes.data % 64) // 4
        valid = valid[offset:offset + packets * LANES]
        valid[:n] = -1
        intersect, scene = embree().rtcIntersect16, self.scene
        valid_at, rays_at = valid.ctypes.data, rays.ctypes.data  # each .ctypes costs microseconds
        for p in range(packets):
            intersect(valid_at + 4 * LANES * p, scene, rays_at + 4 * PACKET_WORDS * p, None)
        primitive = ids[:, PRIM_ID].reshape(-1)[:n].astype(np.int64)
        missed = ids[:, GEOM_ID].reshape(-1)[:n] == INVALID_ID
        segment = np.full(n, -1, np.int64)
        segment[~missed] = self.segment[primitive[~missed]]
        return segment, rays[:, TFAR].reshape(-1)[:n] - np.float32(self.back_off)


def seen_surface(position: np.ndarray, tangent: np.ndarray, diameter: np.ndarray, to_camera: np.ndarray,
                 h: float = 0.0) -> np.ndarray:
    """The point of each fibre the camera sees at offset ``h`` across its width (the research
    shader's h: +1 on the side of t x the camera's direction, research.visibility_across): the
    axis point moved by the radius to the surface there. Mitsuba's shadow ray starts where its
    camera ray met the fibre; from the axis, a fibre touching this one on the camera's side would
    block light it does not block (front light on the wig: 49.7% of the visible weight lit from the
    axis, 53.6% from h = 0, 52.8% by Mitsuba's own rays from its hits)."""
    t = tangent / np.linalg.norm(tangent, axis=1, keepdims=True)
    toward = to_camera - np.sum(to_camera * t, axis=1, keepdims=True) * t
    toward /= np.maximum(np.linalg.norm(toward, axis=1, keepdims=True), 1e-12)
    surface = math.sqrt(1.0 - h * h) * toward + h * np.cross(t, toward)
    return (position + 0.5 * diameter[:, None] * surface).astype(np.float32)


@dataclass(frozen=True)
class RayStarts:
    """N points on fibres that rays start from: ``origin`` (N, 3) float32, ``own_segment`` (N,),
    the segment each lies on (fragments.Fragments.segment), and what every light's rays need of it
    (:func:`own_band_distance`): ``own_axis`` (N, 3), its unit axis, and ``from_axis`` (N, 3), the
    origin's offset across that axis. Built by :func:`ray_starts`, once for all lights."""

    origin: np.ndarray
    own_segment: np.ndarray
    own_axis: np.ndarray
    from_axis: np.ndarray


def ray_starts(groom: Groom, origin: np.ndarray, own_segment: np.ndarray) -> RayStarts:
    """The :class:`RayStarts` of points ``origin`` (N, 3) on the segments ``own_segment`` (N,)."""
    p0 = groom.points[own_segment]
    axis = groom.points[own_segment + 1] - p0
    axis /= np.maximum(np.sqrt(_dot(axis, axis)), 1e-30)[:, None]
    offset = origin - p0
    offset -= _dot(offset, axis)[:, None] * axis
    return RayStarts(origin, own_segment, axis, offset)


def width_rays(groom: Groom, position: np.ndarray, tangent: np.ndarray, diameter: np.ndarray,
               segment: np.ndarray, to_camera: np.ndarray, parts: np.ndarray | None = None) -> RayStarts:
    """Where the rays of F fragments at ``position`` on ``segment`` start: the middle of each of
    the WIDTH_PARTS equal parts of each fibre's width as the camera sees it, from h = -1 to 1
    (:func:`seen_surface`), for the ``parts`` (WIDTH_PARTS, F) bool asked for (default all), part
    by part. They depend on the camera alone: one set serves every light's rays."""
    ask = np.ones((WIDTH_PARTS, len(position)), bool) if parts is None else np.asarray(parts, bool)
    middles = (np.arange(WIDTH_PARTS) + 0.5) * 2.0 / WIDTH_PARTS - 1.0
    origin = np.concatenate([seen_surface(position[k], tangent[k], diameter[k], to_camera[k], h) for h, k in zip(middles, ask)])
    return ray_starts(groom, origin, np.concatenate([segment[k] for k in ask]))


def blockers_across_width(fibres: FibreScene, direction: np.ndarray, rays: RayStarts, parts: np.ndarray | None = None) -> np.ndarray:
    """The first other fibre a ray toward the light meets from each of the WIDTH_PARTS equal parts
    of each fibre's width as the camera sees it: (WIDTH_PARTS, F) segments (their first point's
    index), -1 where the light reaches the part unblocked, by one shadow ray from the middle of
    each part (:func:`first_blockers`), ``rays`` those of :func:`width_rays` for the same ``parts``
    (default all); the parts not asked for read -1 (the caller knows which it asked for).

    Why per part: the light a fibre passes on under a light from behind or beside leaves it
    mostly from one side (under ``back_left`` on the 100k wig, 78% of Mitsuba's direct light
    from h > 0.25), and the shadow there is not the shadow in the middle (shading.base.WIDTH_PARTS
    has what one, two, four and eight parts measured). Which fibre blocks tells how the light it
    scatters forward arrives (inclination_per_turn2).
    """
    ask = np.ones((WIDTH_PARTS, len(rays.origin) // WIDTH_PARTS), bool) if parts is None else np.asarray(parts, bool)
    blockers = np.full(ask.shape, -1, np.int64)
    blockers[ask] = first_blockers(fibres, direction, rays)
    return blockers


def first_blockers(fibres: FibreScene, direction: np.ndarray, starts: RayStarts) -> np.ndarray:
    """The first other fibre the ray from each point of a fibre in ``starts`` (the one its camera
    ray meets: seen_surface) toward the light travelling along ``direction`` meets: (N,) segments,
    -1 where the ray leaves the groom unblocked. Its own segment and the neighbours on the strand
    are stepped over (module docstring)."""
    origin, own_segment = starts.origin, starts.own_segment
    toward = -np.asarray(direction, np.float64) / np.linalg.norm(direction)
    # A ray into its own fibre meets the own band first (on the wig under the back light, 98% of
    # the rays), and casting again past it doubled the cost. Whether a ray is clear does not
    # depend on the order of its hits (each is stepped over or blocks, by its own rule), so the
    # stretch beyond the own band is cast first, and the stretch before it only for the rays
    # found clear beyond it: a ray blocked in both stretches reports the fibre beyond its band
    # (both are within a few diameters of the start).
    split = own_band_distance(starts, toward)
    blockers = cast_past_own_fibres(fibres, origin, toward, own_segment, start=split)
    near = np.flatnonzero((blockers < 0) & (split > 0))
    blockers[near] = cast_past_own_fibres(fibres, origin[near], toward, own_segment[near], end=split[near])
    return blockers


def inclination_per_turn2(groom: Groom, tangent: np.ndarray, toward_light: np.ndarray, blockers: np.ndarray,
                          share_seen: np.ndarray) -> np.ndarray:
    """ShadingGeometry.inclination_per_turn2 of F fragments of unit ``tangent`` (F, 3) under the
    light toward the unit ``toward_light`` (3,): (d theta / d phi)^2, the squared change in the
    light's inclination theta to the fragment's fibre per radian of turn phi about the first fibre
    each blocked part's shadow ray meets (``blockers``, (WIDTH_PARTS, F), -1 where none), averaged
    over the blocked parts weighed by the camera's ``share_seen`` (F, WIDTH_PARTS); 0 where no part
    the camera sees is blocked.

    A turn d phi about the blocker's axis b moves the light's direction w by d phi (b x w), so
    cos(theta) d theta = t . (b x w) d phi with t the fragment's axis:

        (d theta / d phi)^2 = (w . (t x b))^2 / (1 - (w . t)^2),

    sin^2 of the angle between the fibres where the light crosses both at right angles, 0 for
    parallel fibres; it never exceeds |b x w|^2 = 1 - (w . b)^2 (the length of the turn, all of
    it in theta), which bounds it where w runs along t."""
    out = np.zeros(len(tangent), np.float32)
    _inclination_per_turn2(groom.points, np.ascontiguousarray(tangent, np.float32), np.asarray(toward_light, np.float64),
                           np.ascontiguousarray(blockers), np.ascontiguousarray(share_seen, np.float32), out)
    return out


@numba.njit(cache=True, nogil=True)
def _inclination_per_turn2(points, tangent, w, blockers, share_seen, out):
    """:func:`inclination_per_turn2`, compiled: the blockers' segments are gathered at random from
    the whole groom, which numpy did in 0.57 s a light on the 100k wig (8 parts of 324k fragments)."""
    w = w / math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    for f in range(tangent.shape[0]):
        t0, t1, t2 = tangent[f, 0], tangent[f, 1], tangent[f, 2]
        along = w[0] * t0 + w[1] * t1 + w[2] * t2
        across2 = max(1.0 - along * along, 1e-12)  # cos^2 theta
        total, weighed = 0.0, 0.0
        for part in range(blockers.shape[0]):
            s = blockers[part, f]
            if s < 0:
                continue
            b0, b1, b2 = points[s + 1, 0] - points[s, 0], points[s + 1, 1] - points[s, 1], points[s + 1, 2] - points[s, 2]
            norm = math.sqrt(max(b0 * b0 + b1 * b1 + b2 * b2, 1e-30))
            b0, b1, b2 = b0 / norm, b1 / norm, b2 / norm
            turn = w[0] * (t1 * b2 - t2 * b1) + w[1] * (t2 * b0 - t0 * b2) + w[2] * (t0 * b1 - t1 * b0)  # w . (t x b)
            w_along_b = w[0] * b0 + w[1] * b1 + w[2] * b2
            value = min(turn * turn / across2, max(1.0 - w_along_b * w_along_b, 0.0))
            weight = share_seen[f, part]
            weighed += weight * value
            total += weight
        if total > 0.0:
            out[f] = min(max(weighed / total, 0.0), 1.0)


def own_band_distance(starts: RayStarts, toward: np.ndarray) -> np.ndarray:
    """How far the rays from ``starts`` along the unit ``toward`` (3,) run to where they cross
    the band of their own fibre, as Embree's flat curves place it: the ray's closest approach to
    the fibre's axis, a little beyond it (OWN_BAND_MARGIN) so that the band falls before; 0 for
    rays that leave the fibre (closest approach behind the origin)."""
    axis = starts.own_axis
    across = toward[None, :] - (axis @ toward.astype(np.float32))[:, None] * axis  # the ray's direction across the axis
    closest = -_dot(starts.from_axis, across) / np.maximum(_dot(across, across), 1e-30)
    return np.maximum(closest, 0.0).astype(np.float64) * (1.0 + OWN_BAND_MARGIN)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products of (N, 3) arrays (einsum: numpy's sum over a short axis is slow)."""
    return np.einsum("ij,ij->i", a, b)


def cast_past_own_fibres(fibres: FibreScene, origin: np.ndarray, toward: np.ndarray, own_segment: np.ndarray,
                         start: np.ndarray | None = None, end: np.ndarray | None = None) -> np.ndarray:
    """Whether rays from ``origin`` (N, 3) along the unit ``toward`` ((3,), a light's, or one per ray (N, 3)) pass
    through ``fibres`` without meeting another fibre over the stretch [start, end] of each ((N,)
    distances, default [0, inf)): the first other fibre each meets, (N,) segments (their first
    point's index), -1 where none. They step over the fibres they start in: their own
    segment and the two beside it on the strand, any part of the own strand met before the ray
    can have left the own fibre (within d / sin(angle to the fibre) of the start: a ray nearly
    along a fibre runs inside it for that long), and any fibre whose round body contains the
    origin (Mitsuba's round fibres are not met from inside)."""
    if len(origin) == 0:
        return np.zeros(0, np.int64)
    groom, strand_of_point = fibres.groom, fibres.strand_of_point
    toward = np.asarray(toward, np.float64)
    along = np.broadcast_to(toward, origin.shape)
    first = origin.astype(np.float64)
    travelled = np.zeros(len(origin)) if start is None else np.asarray(start, np.float64).copy()
    origin = first + travelled[:, None] * along
    end = None if end is None else np.asarray(end, np.float64)
    own_strand_of = strand_of_point[own_segment]
    blockers = np.full(len(origin), -1, np.int64)
    open_rays = coherent_order(origin, toward if toward.ndim == 1 else np.array([0.0, 0.0, 1.0]))  # rays spread: any frame
    for _ in range(MAX_STEPS):
        left = None if end is None else end[open_rays] - travelled[open_rays]
        segment, distance = fibres.first_hits(origin[open_rays], along[open_rays], left)
        blocked = segment >= 0
        segment, distance = np.maximum(segment, 0), distance.astype(np.float64)
        same_strand = blocked & (strand_of_point[segment] == own_strand_of[open_rays])
        own = same_strand & (np.abs(segment - own_segment[open_rays]) <= 1)
        farther = np.flatnonzero(same_strand & ~own)  # rare: the test of the run inside comes after
        rays_on = open_rays[farther]
        own[farther] = travelled[rays_on] + distance[farther] <= run_inside(groom, own_segment[rays_on], along[rays_on])
        other = np.flatnonzero(blocked & ~own)
        within = np.zeros(len(open_rays), bool)
        within[other] = inside_fibre(groom, first[open_rays[other]], segment[other])
        step = own | within
        stopped = blocked & ~step
        blockers[open_rays[stopped]] = segment[stopped]
        open_rays, distance = open_rays[step], distance[step]
        if open_rays.size == 0:
            break
        travelled[open_rays] += distance + STEP_OVER
        origin[open_rays] += (distance + STEP_OVER)[:, None] * along[open_rays]
    return blockers  # rays still meeting the own fibre after MAX_STEPS: nothing else was met (-1)


def run_inside(groom: Groom, segment: np.ndarray, along: np.ndarray) -> np.ndarray:
    """The longest run of a ray along the unit ``along`` (N, 3) inside the fibre of ``segment``
    (N,): d / sin(angle between them) (a ray nearly along a fibre runs inside it for long)."""
    axis = groom.points[segment + 1].astype(np.float64) - groom.points[segment]
    sine = np.linalg.norm(np.cross(axis, along), axis=1) / np.maximum(np.linalg.norm(axis, axis=1), 1e-30)
    return groom.diameters[segment] / np.maximum(sine, 1e-12)


def nearest_on_axis(groom: Groom, point: np.ndarray, segment: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The point of the axis of each ``segment`` (N,) (its first point's index) nearest each
    ``point`` (N, 3), float64, and its place along the segment, in [0, 1]."""
    p0, p1 = groom.points[segment].astype(np.float64), groom.points[segment + 1].astype(np.float64)
    axis = p1 - p0
    t = np.clip(np.sum((point - p0) * axis, axis=1) / np.maximum(np.sum(axis * axis, axis=1), 1e-30), 0.0, 1.0)
    return p0 + t[:, None] * axis, t


def inside_fibre(groom: Groom, point: np.ndarray, segment: np.ndarray) -> np.ndarray:
    """Whether each point (N, 3) lies inside the round fibre of ``segment`` (N,), its first point's
    index: closer to the segment's axis than its radius there."""
    nearest, t = nearest_on_axis(groom, point, segment)
    radius = 0.5 * ((1 - t) * groom.diameters[segment] + t * groom.diameters[segment + 1])
    return np.sum((nearest - point) ** 2, axis=1) < radius * radius


def coherent_order(origin: np.ndarray, toward: np.ndarray) -> np.ndarray:
    """The rays in Z-order (Morton order, 16 bits a coordinate) of their origins projected across
    their direction ``toward`` (3,), so that the 16 rays of a packet run through the same nodes of the
    ray-tracing structure. The fragments' own order (by pixel, then depth) spreads a pixel's rays
    along the camera's view across the light: on the 100k wig, casting in this order took 17%
    less time under the front light and 10% less under the back light."""
    across = light_frame(toward)[:2]
    code = np.zeros(len(origin), np.uint64)
    for axis, shift in zip(across, (0, 1)):
        x = origin @ axis
        cells = ((x - x.min()) * (0xFFFF / max(float(np.ptp(x)), 1e-30))).astype(np.uint64)
        for bits, mask in ((8, 0x00FF00FF), (4, 0x0F0F0F0F), (2, 0x33333333), (1, 0x55555555)):
            cells = (cells | (cells << np.uint64(bits))) & np.uint64(mask)  # spread: a zero bit between
        code |= cells << np.uint64(shift)
    return np.argsort(code, kind="stable")
