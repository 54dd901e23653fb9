"""Path-traced reference images, made with Mitsuba 3's ``hair`` BSDF (Chiang et al. 2016).

Mitsuba is an optional dependency (``pip install afhfit[reference]``): it is imported only when
one of these functions runs.
"""

from .mitsuba import (
    BLOND_HAIR,
    BROWN_HAIR,
    mitsuba_scene_dict,
    relative_rmse,
    render_reference,
    select_variant,
)

__all__ = [
    "BLOND_HAIR",
    "BROWN_HAIR",
    "mitsuba_scene_dict",
    "relative_rmse",
    "render_reference",
    "select_variant",
]
