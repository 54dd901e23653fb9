"""Reference images in and rendered images out: formats, decoding, alpha, and every rejection."""

import numpy as np
import OpenImageIO as oiio
import pytest

from afhfit.errors import InputError
from afhfit.io import images
from afhfit.io.images import linear_to_srgb, read_image, read_reference, srgb_to_linear, write_image
from afhfit.scene import Light


def light(colorspace=None):
    return Light("front", np.array([0.0, 0.0, -1.0]), np.ones(3), colorspace=colorspace)


def premultiplied_rgba(height=6, width=5, seed=0):
    rng = np.random.default_rng(seed)
    image = rng.uniform(0.0, 1.0, (height, width, 4)).astype(np.float32)
    image[..., :3] *= image[..., 3:]
    return image


def write_raw(path, pixels, basetype, channel_names=None, straight=False):
    """A file written by OpenImageIO itself, values exactly as given."""
    height, width, channels = pixels.shape
    spec = oiio.ImageSpec(width, height, channels, basetype)
    if channel_names:
        spec.channelnames = channel_names
    if straight:
        spec.attribute("oiio:UnassociatedAlpha", 1)
    output = oiio.ImageOutput.create(str(path))
    assert output.open(str(path), spec) and output.write_image(pixels)
    output.close()


def leftovers(folder, keep):
    return sorted(p.name for p in folder.iterdir() if p.name not in keep)


def test_exr_round_trip_is_exact(tmp_path):
    image = premultiplied_rgba()
    write_image(tmp_path / "a.exr", image)
    rgb, alpha = read_reference(tmp_path / "a.exr", light(), 5, 6)
    assert rgb.dtype == np.float32 and rgb.shape == (6, 5, 3) and alpha.shape == (6, 5)
    np.testing.assert_array_equal(rgb, image[..., :3])
    np.testing.assert_array_equal(alpha, image[..., 3])
    spec = oiio.ImageInput.open(str(tmp_path / "a.exr")).spec()
    assert spec.format == oiio.FLOAT and spec.get_string_attribute("compression") == "zip"


def test_rgb_exr_has_no_alpha(tmp_path):
    write_image(tmp_path / "a.exr", premultiplied_rgba()[..., :3])
    rgb, alpha = read_image(tmp_path / "a.exr")
    assert rgb.shape == (6, 5, 3) and alpha is None


def test_png_round_trip_within_8_bits(tmp_path):
    image = premultiplied_rgba()
    write_image(tmp_path / "a.png", image)
    rgb, alpha = read_image(tmp_path / "a.png")
    np.testing.assert_allclose(alpha, image[..., 3], atol=0.5 / 255)
    np.testing.assert_allclose(rgb, image[..., :3], atol=0.01)  # premultiplied back after sRGB decoding
    assert oiio.ImageInput.open(str(tmp_path / "a.png")).spec().format == oiio.UINT8


def test_srgb_decoding_of_a_known_8_bit_value(tmp_path):
    write_raw(tmp_path / "grey.png", np.full((2, 3, 3), 188, np.uint8), oiio.UINT8)
    rgb, alpha = read_image(tmp_path / "grey.png")
    np.testing.assert_allclose(rgb, 0.50289, atol=2e-5)
    assert alpha is None
    linear, _ = read_reference(tmp_path / "grey.png", light("linear"), 3, 2)
    np.testing.assert_allclose(linear, 188 / 255, atol=1e-6)


def test_16_bit_png_is_decoded(tmp_path):
    write_raw(tmp_path / "a.png", np.full((2, 2, 3), 32768, np.uint16), oiio.UINT16)
    rgb, _ = read_image(tmp_path / "a.png")
    np.testing.assert_allclose(rgb, srgb_to_linear(32768 / 65535), rtol=1e-5)


def test_srgb_colorspace_forces_decoding_of_floats(tmp_path):
    write_image(tmp_path / "a.exr", np.full((2, 2, 3), 0.5, np.float32))
    rgb, _ = read_reference(tmp_path / "a.exr", light("srgb"), 2, 2)
    np.testing.assert_allclose(rgb, srgb_to_linear(0.5), rtol=1e-6)


def test_straight_png_alpha_is_read_and_colour_premultiplied_after_decoding(tmp_path):
    pixels = np.zeros((2, 2, 4), np.uint8)
    pixels[..., :3], pixels[..., 3] = 188, 128
    write_raw(tmp_path / "a.png", pixels, oiio.UINT8, straight=True)
    rgb, alpha = read_image(tmp_path / "a.png")
    np.testing.assert_allclose(alpha, 128 / 255, atol=1e-6)
    np.testing.assert_allclose(rgb, 0.50289 * 128 / 255, atol=2e-5)


def test_grey_image_fills_three_channels(tmp_path):
    write_image(tmp_path / "a.exr", np.full((3, 4, 1), 0.25, np.float32))
    rgb, alpha = read_image(tmp_path / "a.exr")
    assert rgb.shape == (3, 4, 3) and alpha is None
    np.testing.assert_array_equal(rgb, 0.25)


def test_srgb_functions_invert_each_other():
    x = np.linspace(0.0, 1.0, 101)
    np.testing.assert_allclose(srgb_to_linear(linear_to_srgb(x)), x, atol=1e-12)


def test_size_mismatch_names_file_and_both_sizes(tmp_path):
    write_image(tmp_path / "small.exr", premultiplied_rgba(height=6, width=5))
    with pytest.raises(InputError) as info:
        read_reference(tmp_path / "small.exr", light(), 64, 48)
    message = str(info.value)
    assert "small.exr" in message and "5x6" in message and "64x48" in message and "'front'" in message


def test_nan_pixel_is_rejected(tmp_path):
    image = premultiplied_rgba()
    image[2, 3, 1] = np.nan
    image[4, 0, 0] = np.inf
    write_image(tmp_path / "nan.exr", image)
    with pytest.raises(InputError, match=r"nan\.exr: 2 pixels are NaN or infinite \(first at column 3, row 2\)"):
        read_image(tmp_path / "nan.exr")


def test_missing_and_unreadable_files_are_named(tmp_path):
    with pytest.raises(InputError, match=r"missing\.exr: no such image file"):
        read_image(tmp_path / "missing.exr")
    (tmp_path / "junk.exr").write_bytes(b"not an image at all")
    with pytest.raises(InputError, match=r"junk\.exr: cannot read image"):
        read_image(tmp_path / "junk.exr")


def test_unknown_output_type_writes_nothing(tmp_path):
    with pytest.raises(InputError, match=r"a\.bmp: cannot write images of type '\.bmp'"):
        write_image(tmp_path / "a.bmp", premultiplied_rgba())
    assert leftovers(tmp_path, keep=()) == []


def test_failed_write_leaves_no_file_and_keeps_the_old_one(tmp_path, monkeypatch):
    write_image(tmp_path / "a.exr", np.zeros((2, 2, 3), np.float32))
    before = (tmp_path / "a.exr").read_bytes()

    def fail(temporary, spec, pixels, path):
        temporary.write_bytes(b"half an image")
        raise OSError("disk full")

    monkeypatch.setattr(images, "_write_pixels", fail)
    with pytest.raises(OSError, match="disk full"):
        write_image(tmp_path / "a.exr", np.ones((2, 2, 3), np.float32))
    with pytest.raises(OSError, match="disk full"):
        write_image(tmp_path / "b.exr", np.ones((2, 2, 3), np.float32))
    assert (tmp_path / "a.exr").read_bytes() == before
    assert leftovers(tmp_path, keep=("a.exr",)) == []


def test_writing_into_a_missing_folder_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="no such directory"):
        write_image(tmp_path / "nope" / "a.exr", np.zeros((2, 2, 3), np.float32))
