"""Everything about a scene that does not depend on the shading controls, computed once and cached.

prepare_scene: groom -> fragments (camera rays: visibility and coverage, fragments.py) -> per light the fibres
between each fragment and the light, behind it, which parts of its width the light reaches and at what angle the first fibres in the way cross it
(shadow_rays.py, shadows.py) -> shading angles (geometry.py), placed on the
local JAX devices with the fragment axis sharded. The fragments and each light's hair counts are
cached on disk (cache.py: npz under $AFHFIT_CACHE, default ~/.cache/afhfit), keyed by everything they
depend on: camera, groom (settings and file, or the arrays themselves), render settings, the
light's direction and the source of the modules that compute them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ..errors import InputError
from ..groom.strands import Groom
from ..scene import Light, Scene
from ..shading.base import WIDTH_PARTS, ShadingGeometry
from . import camera as camera_module
from . import fragments as fragments_module
from . import gather as gather_module
from . import shadow_rays as shadow_rays_module
from . import shadows as shadows_module
from .cache import LIGHT_ROWS, Cache, cache_directory
from .camera import direction_to_camera
from .fragments import Fragments, visible_fragments
from .gather import GATHER_ROWS, GatherHits, GatherRows, gather_hits, gather_rows, neighbour_rows
from .geometry import shading_geometry
from .shadow_rays import FibreScene, blockers_across_width, inclination_per_turn2, seen_surface, width_rays
from .shadows import look_up_counts, shadow_grid

FRAGMENT_AXIS = "fragments"
PROGRESS_SEGMENTS = 200_000  # grooms of at least this many points report each step on stderr


class PreparedScene(eqx.Module):
    """A scene ready to shade: F weighted fragments (padded to a multiple of the local device
    count with zero-weight ones) and their geometry under each of L lights.

    ``pixel`` is sorted ascending (row * width + col); ``geometry`` holds (F, L) arrays (theta_r
    and strand_random (F, 1)); ``gathered`` is None, or where the scene gathers its multiple
    scattering the fibres its fragments' gather rays meet (gather.GatherRows, padded and sharded
    as the fragments are); ``irradiance`` is (L, 3); ``alpha`` (H, W) is the hair coverage.
    """

    pixel: jax.Array
    weight: jax.Array
    geometry: ShadingGeometry
    gathered: GatherRows | None
    irradiance: jax.Array
    alpha: jax.Array
    light_names: tuple[str, ...] = eqx.field(static=True)
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)
    background: tuple[float, float, float] = eqx.field(static=True)
    stats_items: tuple[tuple[str, float], ...] = eqx.field(static=True)

    @property
    def stats(self) -> dict:
        """Fragment counts, camera rays, dropped weight, timings (see fragments.visible_fragments and prepare_scene)."""
        return dict(self.stats_items)


def prepare_scene(scene: Scene, groom: Groom | None = None, light_names=None) -> PreparedScene:
    """Prepare ``scene`` for rendering the lights named in ``light_names`` (default: all).

    ``groom`` overrides loading ``scene.groom``. Cached on disk unless ``scene.render.cache`` is
    False.
    """
    lights = select_lights(scene, light_names)
    settings = scene.render
    cache = Cache(cache_directory()) if settings.cache else None
    loaded = GroomSource(scene, groom)
    key = scene_key(scene, loaded)
    timings = {}

    light_keys = [_digest(key, light.direction.astype(np.float64).tobytes()) for light in lights]
    counts = [cache.load_counts(k) if cache else None for k in light_keys]
    missing = [j for j, count in enumerate(counts) if count is None]

    # numpy and Embree release the GIL, so work in threads shares the cores: the lights' fibre
    # structure and shadow grids, which need only the groom, are built while the visibility is
    # computed
    cores = os.cpu_count() or 1
    pool, beside = ThreadPoolExecutor(cores), ThreadPoolExecutor(max(1, cores - 1))
    try:
        start = time.perf_counter()
        frags = cache.load_fragments(key) if cache else None
        grids, flat_curves, fibres = {}, None, None  # the groom's flat curves for the lights' rays (shadow_rays.py), being built
        if missing:
            g = loaded.groom()
            flat_curves = beside.submit(FibreScene, g)
            grids = {j: beside.submit(shadow_grid, g, lights[j].direction, settings.shadow_resolution) for j in missing}
        if frags is None:
            g = loaded.groom()
            with progress(f"visibility of {g.n_strands} strands at {scene.camera.width}x{scene.camera.height}", is_big(g)):
                frags = visible_fragments(scene.camera, g, settings.antialias, settings.min_weight)
            if cache:
                cache.save_fragments(key, frags)
        for grid in grids.values():  # not started yet: built below on every core
            grid.cancel()
        timings["fragments_s"] = time.perf_counter() - start

        start = time.perf_counter()
        to_camera = direction_to_camera(scene.camera, frags.position)  # omega_r: the rays' origins and the angles
        share_seen = seen_share(frags.seen_across)  # (F, parts): the light on a part the camera does not see weighs 0
        if missing:
            g = loaded.groom()
            weighed = share_seen.T > 0  # only these parts' light rays are cast
            rays = width_rays(g, frags.position, frags.tangent, frags.diameter, frags.segment, to_camera, weighed)
            fibres = flat_curves.result()

            def counts_toward(j):
                grid = shadow_grid(g, lights[j].direction, settings.shadow_resolution) if grids[j].cancelled() else grids[j].result()
                in_front, behind = look_up_counts(grid, grid.layout.grid_coordinates(frags.position).T, frags.tangent, frags.diameter)
                blockers = blockers_across_width(fibres, lights[j].direction, rays, weighed)
                turn = inclination_per_turn2(g, frags.tangent, -lights[j].direction, blockers, share_seen)
                return np.concatenate([np.stack([in_front, behind]), (blockers < 0) & weighed, turn[None]])  # LIGHT_ROWS

            with progress(f"hairs between {len(frags.weight)} fragments and {len(missing)} light(s)", is_big(g)):
                for j, count in zip(missing, pool.map(counts_toward, missing)):
                    counts[j] = count
                    if cache:
                        cache.save_counts(light_keys[j], count)
        timings["shadows_s"] = time.perf_counter() - start  # after the visibility, beside which it started
    finally:  # on an error or Ctrl-C, grids not yet started are not built
        for executor in (beside, pool):
            executor.shutdown(cancel_futures=True)

    start = time.perf_counter()
    to_lights = -np.stack([light.direction for light in lights])
    per_light = np.stack(counts, axis=-1) if counts else np.zeros((LIGHT_ROWS, len(frags.weight), 0))  # (rows, F, L)
    in_front, behind, lit, crossing = per_light[0], per_light[1], per_light[2:-1], per_light[-1]
    lit_across = np.moveaxis(lit, 0, -1) * share_seen[:, None, :]  # (F, L, parts)
    geometry = shading_geometry(frags.tangent, to_camera, to_lights, in_front, behind, frags.strand_id, lit_across, crossing)
    timings["angles_s"] = time.perf_counter() - start
    if settings.gather_directions:
        start = time.perf_counter()
        hits, rows = gather_samples(scene, loaded, frags, to_camera, geometry.theta_r[:, 0], lights, cache, key, light_keys, fibres)
        gathered = gather_rows(geometry, frags.pixel, frags.weight, frags.tangent, to_camera, to_lights, hits, rows)
        timings["gather_s"] = time.perf_counter() - start
        timings.update(gather_directions=settings.gather_directions, gathered_fibres=len(gathered.pixel))
    else:
        gathered = None
    return place_on_devices(frags, geometry, gathered, lights, scene, {**frags.stats, **timings})


def gather_samples(scene: Scene, loaded: "GroomSource", frags: Fragments, to_camera: np.ndarray, theta_r: np.ndarray, lights,
                   cache: Cache | None, key: str, light_keys: list[str], fibres: FibreScene | None = None
                   ) -> tuple[GatherHits, np.ndarray]:
    """The fibres the fragments' gather rays meet (gather.gather_hits; cached per scene and number
    of directions) and what each light does at them, (L, GATHER_ROWS, S) (gather.neighbour_rows;
    cached per light), computed where the cache does not have them; ``fibres``: the groom's flat
    curves where the lights' shadow rays already built them."""
    settings = scene.render
    hits_key = _digest(key, settings.gather_directions, Path(gather_module.__file__).read_bytes())
    row_keys = [_digest(k, hits_key) for k in light_keys]
    stored = cache.load_arrays("gather", hits_key, require=GatherHits.FIELDS) if cache else None
    hits = GatherHits(**{name: stored[name] for name in GatherHits.FIELDS}) if stored else None
    rows = [None] * len(lights)
    if hits is not None and cache:
        for j, row_key in enumerate(row_keys):
            stored = cache.load_arrays("gather_rows", row_key, require=("rows",))
            if stored is not None and stored["rows"].shape == (GATHER_ROWS, len(hits.fragment)):
                rows[j] = stored["rows"]
    missing = [j for j, r in enumerate(rows) if r is None]
    if not missing:
        return hits, np.stack(rows)
    g = loaded.groom()
    fibres = fibres if fibres is not None else FibreScene(g)
    if hits is None:
        origin = seen_surface(frags.position, frags.tangent, frags.diameter, to_camera)
        with progress(f"gather rays of {len(frags.weight)} fragments in {settings.gather_directions} directions", is_big(g)):
            hits = gather_hits(fibres, origin, frags.segment.astype(np.int64), frags.tangent.astype(np.float64), theta_r,
                               settings.gather_directions)
        if cache:
            cache.save_arrays("gather", hits_key, **{name: getattr(hits, name) for name in GatherHits.FIELDS})

    def rows_toward(j):
        grid = shadow_grid(g, lights[j].direction, settings.shadow_resolution)
        return neighbour_rows(fibres, grid, hits, lights[j].direction)

    with progress(f"light at {len(hits.fragment)} gathered fibres for {len(missing)} light(s)", is_big(g)), \
            ThreadPoolExecutor(os.cpu_count() or 1) as pool:
        for j, r in zip(missing, pool.map(rows_toward, missing)):
            rows[j] = r
            if cache:
                cache.save_arrays("gather_rows", row_keys[j], rows=r)
    return hits, np.stack(rows)


def seen_share(seen_across: np.ndarray) -> np.ndarray:
    """(F, WIDTH_PARTS): each part's share of the width the camera sees (Fragments.seen_across),
    times WIDTH_PARTS (1 on every part of a fragment that holds none). ShadingGeometry.lit_across
    is the light reaching each part times this, so that the shaders average over the parts the
    camera sees."""
    seen = seen_across.T.astype(np.float32)
    total = seen.sum(axis=1, keepdims=True)
    return np.where(total > 0, WIDTH_PARTS * seen / np.where(total > 0, total, 1.0), 1.0).astype(np.float32)


def select_lights(scene: Scene, light_names) -> tuple[Light, ...]:
    """The scene's lights named in ``light_names`` (in that order), or all of them."""
    if light_names is None:
        return scene.lights
    by_name = {light.name: light for light in scene.lights}
    names = list(light_names)
    if not names:
        raise InputError("no lights asked for: give at least one light name")
    for name in names:
        if name not in by_name:
            raise InputError(f"unknown light '{name}' (the scene has: {', '.join(by_name)})")
    return tuple(by_name[name] for name in names)


def lights_of(prepared: PreparedScene, light_names) -> PreparedScene:
    """The part of ``prepared`` that renders the lights named in ``light_names`` (in that order):
    the fragments are shared, so one preparation serves any split of its lights."""
    index = np.asarray([prepared.light_names.index(name) for name in light_names], np.int32)
    per_light = lambda leaf: leaf[:, index] if leaf.shape[1] > 1 else leaf  # (F, L) leaves; (F, 1) are shared
    gathered = prepared.gathered
    if gathered is not None:  # the fibres met are lit by each light; the fragments' own rows are shared
        gathered = dataclasses.replace(gathered, sender=jax.tree.map(per_light, gathered.sender))
    return dataclasses.replace(
        prepared,
        geometry=jax.tree.map(per_light, prepared.geometry),
        gathered=gathered,
        irradiance=prepared.irradiance[index],
        light_names=tuple(light_names),
    )


def place_on_devices(frags: Fragments, geometry: ShadingGeometry, gathered: GatherRows | None, lights, scene: Scene,
                     stats: dict) -> PreparedScene:
    """Pad the fragment axis (and the gathered fibres') to a multiple of the local device count
    and shard it over them.

    Padding rows have weight 0 and the last row's pixel (``pixel`` stays sorted).
    """
    devices = jax.local_devices()

    def on_devices(pixel, weight, rows):
        """(pixel, weight, rows) padded to a multiple of the device count and sharded."""
        count = len(weight)
        padded = max(1, -(-count // len(devices))) * len(devices)

        def per_row(array, fill=0):
            array = jnp.asarray(array)
            widths = [(0, padded - count)] + [(0, 0)] * (array.ndim - 1)
            array = jnp.pad(array, widths, constant_values=fill) if padded > count else array
            if len(devices) > 1:
                return jax.device_put(array, NamedSharding(Mesh(devices, (FRAGMENT_AXIS,)), PartitionSpec(FRAGMENT_AXIS)))
            return array

        return per_row(np.asarray(pixel, np.int32), int(pixel[-1]) if count else 0), per_row(np.asarray(weight, np.float32)), \
            jax.tree.map(per_row, rows)

    pixel, weight, geometry = on_devices(frags.pixel, frags.weight, geometry)
    if gathered is not None:
        rows_pixel, rows_weight, rows = on_devices(gathered.pixel, gathered.weight, gathered)
        gathered = dataclasses.replace(rows, pixel=rows_pixel, weight=rows_weight)  # the last row's pixel, weight 0
    return PreparedScene(
        pixel=pixel,
        weight=weight,
        geometry=geometry,
        gathered=gathered,
        irradiance=jnp.asarray(np.stack([light.irradiance for light in lights]), jnp.float32),
        alpha=jnp.asarray(frags.alpha, jnp.float32),
        light_names=tuple(light.name for light in lights),
        width=scene.camera.width,
        height=scene.camera.height,
        background=tuple(float(b) for b in scene.render.background),
        stats_items=tuple(sorted(stats.items())),
    )


class GroomSource:
    """The groom of a scene: given, or loaded (only when something has to be computed)."""

    def __init__(self, scene: Scene, groom: Groom | None):
        self.settings = scene.groom
        self._groom = groom

    def groom(self) -> Groom:
        if self._groom is None:
            from ..groom import load_groom

            self._groom = load_groom(self.settings)
        return self._groom

    def identity(self) -> str:
        """What the groom's content depends on: its arrays if given, else settings and file."""
        if self._groom is not None:
            g = self._groom
            return _digest(*(np.ascontiguousarray(a).tobytes() for a in (g.points, g.diameters, g.offsets)))
        settings = json.dumps(dataclasses.asdict(self.settings), sort_keys=True)
        if self.settings.path.startswith("procedural:"):
            from ..groom import procedural

            return _digest(settings, Path(procedural.__file__).read_bytes())
        try:
            stat = os.stat(self.settings.path)
        except OSError:
            raise InputError(f"{self.settings.path}: no such groom file") from None
        return _digest(settings, f"{stat.st_size}:{stat.st_mtime_ns}")


def is_big(groom: Groom) -> bool:
    """Whether a step on this groom takes long enough to report."""
    return groom.n_points >= PROGRESS_SEGMENTS


def scene_key(scene: Scene, groom: GroomSource) -> str:
    """Hash of everything the fragments depend on (the lights are added per light)."""
    camera = scene.camera
    settings = scene.render
    return _digest(
        np.concatenate([camera.origin, camera.target, camera.up]).astype(np.float64).tobytes(),
        f"{camera.fov!r}:{camera.width}:{camera.height}",
        f"{settings.antialias}:{settings.min_weight!r}:{settings.shadow_resolution}:{WIDTH_PARTS}",
        groom.identity(),
        *(Path(m.__file__).read_bytes() for m in (camera_module, fragments_module, shadows_module, shadow_rays_module)),
    )


def _digest(*parts) -> str:
    h = hashlib.sha256()
    for part in parts:
        data = part if isinstance(part, bytes) else str(part).encode()
        h.update(len(data).to_bytes(8, "little"))
        h.update(data)
    return h.hexdigest()[:32]


@contextmanager
def progress(label: str, enabled: bool):
    """One line on stderr: ``afhfit: LABEL ... 3.2 s``."""
    if not enabled:
        yield
        return
    print(f"afhfit: {label} ...", end="", file=sys.stderr, flush=True)
    start = time.perf_counter()
    try:
        yield
    finally:
        print(f" {time.perf_counter() - start:.1f} s", file=sys.stderr, flush=True)
