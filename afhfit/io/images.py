"""Reference images in, rendered images out, through OpenImageIO. See CONTRACT.md, "Reference images".

Colour convention: every image in memory is linear RGB *associated* with its alpha (premultiplied),
as the renderer produces it over a black background and as EXR stores it. Files with straight
alpha (PNG, most TIFF) are decoded to linear first and then multiplied by alpha; the PNG writer
does the reverse. Colour is never divided by alpha on reading: where alpha is small that would
amplify noise, and the fit compares premultiplied renders with premultiplied references anyway.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import OpenImageIO as oiio

from ..errors import InputError
from .atomic import atomic_output

REC709_LUMINANCE = np.array([0.2126, 0.7152, 0.0722])  # linear RGB -> luminance, Rec. 709 primaries
_FLOAT_TYPES = (oiio.BASETYPE.HALF, oiio.BASETYPE.FLOAT, oiio.BASETYPE.DOUBLE)
_CHANNEL_NAMES = {1: ("Y",), 2: ("Y", "A"), 3: ("R", "G", "B"), 4: ("R", "G", "B", "A")}


def srgb_to_linear(encoded: np.ndarray) -> np.ndarray:
    """The sRGB decoding function (IEC 61966-2-1), values in [0, 1]."""
    encoded = np.asarray(encoded, dtype=np.float64)
    return np.where(encoded <= 0.04045, encoded / 12.92, ((encoded + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(linear: np.ndarray) -> np.ndarray:
    """The sRGB encoding function, the inverse of :func:`srgb_to_linear`; clips to [0, 1]."""
    linear = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    return np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * linear ** (1.0 / 2.4) - 0.055)


def read_reference(path: str | Path, light, width: int, height: int) -> tuple[np.ndarray, np.ndarray | None]:
    """The reference image of ``light``: (linear premultiplied RGB (H, W, 3), alpha (H, W) or None).

    ``light.colorspace`` ("linear", "srgb" or None) overrides the decoding chosen by file type.
    The image must be ``width`` x ``height`` pixels, the camera's size.
    """
    rgb, alpha = read_image(path, light.colorspace)
    image_height, image_width = rgb.shape[:2]
    if (image_width, image_height) != (width, height):
        raise InputError(
            f"{path}: reference of light '{light.name}' is {image_width}x{image_height} pixels, "
            f"but the camera is {width}x{height} (width x height)"
        )
    return rgb, alpha


def clipped_pixels(path: str | Path, saturation: float) -> np.ndarray:
    """(H, W) bool: pixels of the image file at ``path`` with a colour channel, as stored (the
    encoded value, full scale 1), at or above ``saturation``. A camera clips there: such a value
    says "at least this bright", not "this bright"."""
    pixels, spec = _read_pixels(Path(path))
    colour_channels, _ = _channel_layout(spec, Path(path))
    return np.any(pixels[..., colour_channels] >= saturation, axis=-1)


def read_matte(path: str | Path, width: int, height: int, where: str) -> np.ndarray:
    """A matte image (white = hair) as coverage (H, W) in [0, 1]: its values as stored (a matte
    is data, not colour: no sRGB decoding), the mean of its colour channels. It must be the
    camera's size and hold some hair (a pixel >= 0.5); ``where`` names the key for errors."""
    rgb, _ = read_image(path, "linear")
    image_height, image_width = rgb.shape[:2]
    if (image_width, image_height) != (width, height):
        raise InputError(f"{where}: matte {path} is {image_width}x{image_height} pixels, "
                         f"but the camera is {width}x{height} (width x height)")
    coverage = np.clip(rgb.mean(axis=-1), 0.0, 1.0)
    if not np.any(coverage >= 0.5):
        raise InputError(f"{where}: matte {path} is empty (no pixel is white, >= 0.5, where hair should be)")
    return coverage.astype(np.float32)


def read_image(path: str | Path, colorspace: str | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Any image OpenImageIO reads, as (linear premultiplied RGB (H, W, 3) float32, alpha or None).

    Float formats (EXR, HDR, float TIFF) are taken as linear, integer ones (8/16-bit PNG, JPEG,
    TIFF) as sRGB-encoded; ``colorspace`` "linear" or "srgb" says otherwise. A grey image is
    repeated into three channels.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such image file")
    pixels, spec = _read_pixels(path)
    colour_channels, alpha_channel = _channel_layout(spec, path)
    used = colour_channels + ([alpha_channel] if alpha_channel is not None else [])
    _check_finite(pixels[..., used], path)
    colour = pixels[..., colour_channels].astype(np.float64)
    alpha = pixels[..., alpha_channel].astype(np.float64) if alpha_channel is not None else None

    encoded = colorspace == "srgb" or (colorspace is None and spec.format.basetype not in _FLOAT_TYPES)
    straight = alpha is not None and spec.get_int_attribute("oiio:UnassociatedAlpha", 0) == 1
    if encoded and alpha is not None and not straight:  # sRGB applies to straight colour: divide first
        colour = np.where(alpha[..., None] > 0, colour / np.where(alpha > 0, alpha, 1.0)[..., None], 0.0)
        straight = True
    if encoded:
        colour = srgb_to_linear(colour)
    if straight:
        colour = colour * alpha[..., None]
    return colour.astype(np.float32), (alpha.astype(np.float32) if alpha is not None else None)


def _read_pixels(path: Path) -> tuple[np.ndarray, oiio.ImageSpec]:
    """All channels of the first subimage as float32 (H, W, C), exactly as stored (straight alpha kept straight)."""
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)  # OpenImageIO would premultiply in encoded space
    image = oiio.ImageInput.open(str(path), config)
    if image is None:
        raise InputError(f"{path}: cannot read image ({oiio.geterror() or 'unknown format'})")
    try:
        spec = image.spec()
        pixels = image.read_image(0, 0, 0, spec.nchannels, oiio.FLOAT)
        if pixels is None:
            raise InputError(f"{path}: cannot read image ({image.geterror() or 'truncated file'})")
    finally:
        image.close()
    pixels = np.asarray(pixels, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels)
    return pixels, spec


def _channel_layout(spec: oiio.ImageSpec, path: Path) -> tuple[list[int], int | None]:
    """Indices of the colour channels (three, a grey one repeated) and of alpha (None if absent)."""
    names = list(spec.channelnames)
    alpha = spec.alpha_channel if spec.alpha_channel >= 0 else None
    if all(c in names for c in "RGB"):
        return [names.index(c) for c in "RGB"], alpha
    others = [k for k in range(len(names)) if k != alpha]
    if len(others) == 1:
        return others * 3, alpha
    if len(others) >= 3:
        return others[:3], alpha
    raise InputError(f"{path}: expected RGB(A) or grey(+alpha) channels, got {', '.join(names)}")


def _check_finite(pixels: np.ndarray, path: Path) -> None:
    bad = ~np.isfinite(pixels)
    if bad.any():
        row, col = np.argwhere(bad.any(axis=-1))[0]
        raise InputError(
            f"{path}: {int(bad.any(axis=-1).sum())} pixels are NaN or infinite (first at column {col}, row {row})"
        )


def write_image(path: str | Path, image: np.ndarray) -> None:
    """Write an (H, W, C) linear premultiplied image, C = 1, 2 (grey, alpha), 3 (RGB) or 4 (RGBA), atomically.

    The extension chooses the format: ``.exr`` float32 with zip compression, exactly as given;
    ``.png`` 8-bit sRGB with straight alpha (the PNG convention).
    """
    path = Path(path)
    image = np.asarray(image, dtype=np.float32)
    if image.ndim != 3 or image.shape[2] not in _CHANNEL_NAMES:
        raise ValueError(f"write_image: expected an (H, W, 1..4) array, got shape {image.shape}")
    suffix = path.suffix.lower()
    if suffix == ".exr":
        pixels, spec = image, oiio.ImageSpec(image.shape[1], image.shape[0], image.shape[2], oiio.FLOAT)
        spec.attribute("compression", "zip")
    elif suffix == ".png":
        pixels, spec = _png_pixels(image), oiio.ImageSpec(image.shape[1], image.shape[0], image.shape[2], oiio.UINT8)
        spec.attribute("oiio:UnassociatedAlpha", 1)  # the pixels are straight already
    else:
        raise InputError(f"{path}: cannot write images of type '{path.suffix}' (use .exr or .png)")
    spec.channelnames = _CHANNEL_NAMES[image.shape[2]]
    if image.shape[2] in (2, 4):
        spec.alpha_channel = image.shape[2] - 1
    with atomic_output(path) as temporary:
        _write_pixels(temporary, spec, pixels, path)


def write_exr_channels(path: str | Path, channels: dict[str, np.ndarray]) -> None:
    """Write named (H, W) planes to the EXR file ``path`` as float32 channels (zip compression),
    atomically, e.g. {"direct.R": ..., "A": ...}; "A" is marked as the alpha channel. (OpenEXR
    lists a file's channels in name order, whatever order they are given in.)"""
    path = Path(path)
    names = list(channels)
    planes = [np.asarray(channels[name], dtype=np.float32) for name in names]
    if path.suffix.lower() != ".exr" or not planes or any(p.ndim != 2 or p.shape != planes[0].shape for p in planes):
        raise ValueError(f"write_exr_channels: expected a .exr path and (H, W) planes of one shape, got {path}, "
                         f"{[p.shape for p in planes]}")
    height, width = planes[0].shape
    spec = oiio.ImageSpec(width, height, len(names), oiio.FLOAT)
    spec.attribute("compression", "zip")
    spec.channelnames = tuple(names)
    if "A" in names:
        spec.alpha_channel = names.index("A")
    with atomic_output(path) as temporary:
        _write_pixels(temporary, spec, np.stack(planes, axis=-1), path)


def _png_pixels(image: np.ndarray) -> np.ndarray:
    """Premultiplied linear float -> straight sRGB uint8."""
    image = np.nan_to_num(image.astype(np.float64), nan=0.0, posinf=1.0, neginf=0.0)
    if image.shape[2] in (2, 4):
        colour, alpha = image[..., :-1], np.clip(image[..., -1:], 0.0, 1.0)
        straight = np.where(alpha > 0, colour / np.where(alpha > 0, alpha, 1.0), 0.0)
        encoded = np.concatenate([linear_to_srgb(straight), alpha], axis=-1)
    else:
        encoded = linear_to_srgb(image)
    return np.round(encoded * 255.0).astype(np.uint8)


def _write_pixels(temporary: Path, spec: oiio.ImageSpec, pixels: np.ndarray, path: Path) -> None:
    output = oiio.ImageOutput.create(str(temporary))
    if output is None or not output.open(str(temporary), spec):
        raise OSError(f"{path}: cannot write image ({oiio.geterror()})")
    try:
        if not output.write_image(pixels):
            raise OSError(f"{path}: cannot write image ({output.geterror()})")
    finally:
        output.close()
