"""Safe decode, hashing, token budget, UGS crops and the search thumbnail."""

import hashlib
import io

import pytest
from PIL import Image, ImageChops, PngImagePlugin

from hypereyes import images
from hypereyes.images import ImageError


def encode(image: Image.Image, fmt: str, **params: object) -> bytes:
    out = io.BytesIO()
    image.save(out, format=fmt, **params)
    return out.getvalue()


def gradient(w: int, h: int) -> Image.Image:
    image = Image.new("RGB", (w, h))
    image.putdata(
        [((x * 7) % 256, (y * 5) % 256, (x + y) % 256) for y in range(h) for x in range(w)]
    )
    return image


@pytest.mark.parametrize("fmt", ["JPEG", "PNG", "WEBP", "GIF", "BMP"])
def test_allowed_formats_decode_to_rgb(fmt: str) -> None:
    data = encode(gradient(40, 30), fmt)
    decoded = images.decode_image(data)
    assert decoded.image.mode == "RGB"
    assert (decoded.width, decoded.height) == (40, 30)
    assert decoded.format == fmt
    assert decoded.sha256 == hashlib.sha256(data).hexdigest()


def test_gif_first_frame_is_used() -> None:
    red, blue = Image.new("RGB", (8, 8), (255, 0, 0)), Image.new("RGB", (8, 8), (0, 0, 255))
    data = encode(red, "GIF", save_all=True, append_images=[blue])
    r, _, b = images.decode_image(data).image.getpixel((4, 4))  # type: ignore[misc]
    assert r > 200 and b < 50


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"", "empty"),
        (b"definitely not an image", "allowed format"),
        (encode(gradient(8, 8), "TIFF"), "allowed format"),
        (encode(gradient(64, 64), "PNG")[:80], "truncated or corrupt"),
    ],
)
def test_unusable_bytes_get_a_clear_error(data: bytes, message: str) -> None:
    with pytest.raises(ImageError, match=message):
        images.decode_image(data)


def test_pixel_bomb_is_refused_before_decoding() -> None:
    bomb = encode(Image.new("1", (8000, 6000)), "PNG")  # 48 MP, a few kB on disk
    assert len(bomb) < 100_000
    with pytest.raises(ImageError, match="8000×6000 = 48,000,000 pixels; the limit is 40,000,000"):
        images.decode_image(bomb)


def test_byte_limit() -> None:
    with pytest.raises(ImageError, match="limit is 10 bytes"):
        images.decode_image(encode(gradient(8, 8), "PNG"), max_bytes=10)


def test_exif_orientation_is_applied() -> None:
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90° clockwise to display
    data = encode(gradient(60, 20), "JPEG", exif=exif.tobytes())
    assert images.decode_image(data).image.size == (20, 60)


def test_transparency_becomes_white() -> None:
    data = encode(Image.new("RGBA", (4, 4), (0, 0, 0, 0)), "PNG")
    assert images.decode_image(data).image.getpixel((1, 1)) == (255, 255, 255)


def _text_chunk(text: str) -> PngImagePlugin.PngInfo:
    info = PngImagePlugin.PngInfo()
    info.add_text("Comment", text)
    return info


def test_only_bytes_every_decoder_shows_alike_are_plain() -> None:
    exif = Image.Exif()
    exif[0x0112] = 6
    rgb = gradient(16, 16)
    plain = [encode(rgb, "JPEG"), encode(rgb, "PNG")]
    not_plain = [
        encode(rgb, "JPEG", exif=exif.tobytes()),  # a decoder that ignores EXIF turns it
        encode(Image.new("RGBA", (4, 4), (0, 0, 0, 0)), "PNG"),  # transparency
        encode(rgb.convert("L"), "PNG"),  # not RGB
        encode(rgb, "WEBP"),
        # Metadata that would travel to the policy every turn: a comment, a PNG text chunk.
        encode(rgb, "JPEG", comment=b"x" * 60_000),
        encode(rgb, "PNG", pnginfo=_text_chunk("x" * 100_000)),
    ]
    assert [images.decode_image(d).plain for d in plain] == [True, True]
    assert [images.decode_image(d).plain for d in not_plain] == [False] * 6
    small = encode(rgb, "PNG", pnginfo=_text_chunk("a short caption"))
    assert images.decode_image(small).plain  # a little metadata is no reason to re-encode


@pytest.mark.parametrize("size", [(4000, 3000), (1920, 1080), (20000, 300), (40, 60000)])
def test_token_budget_is_met_with_sides_on_the_token_grid(size: tuple[int, int]) -> None:
    fitted = images.fit_token_budget(Image.new("RGB", size), max_tokens=1200)
    assert images.visual_tokens(*fitted.size) <= 1200
    assert fitted.width % 32 == 0 and fitted.height % 32 == 0
    assert fitted.width <= size[0] and fitted.height <= size[1]
    # Close to the budget, not far under it (extreme aspect ratios aside).
    if max(size) / min(size) < 4:
        assert images.visual_tokens(*fitted.size) > 1000


def test_small_images_are_not_resized() -> None:
    small = Image.new("RGB", (640, 480))
    assert images.fit_token_budget(small) is small


def test_pixels_per_token_is_configurable() -> None:
    fitted = images.fit_token_budget(
        Image.new("RGB", (1000, 1000)), max_tokens=100, pixels_per_token_side=28
    )
    assert fitted.size == (280, 280)


def test_crop_uses_int_edges_clamped_to_the_image() -> None:
    image = gradient(101, 51)
    crop = images.crop_box(image, [0.5, 0.5, 1.7, 1.0])
    # int(0.5·101) = 50 .. clamp(int(1.7·101)) = 101; int(0.5·51) = 25 .. 51
    assert crop.size == (51, 26)
    assert crop.getpixel((0, 0)) == image.getpixel((50, 25))


@pytest.mark.parametrize(
    "box", [[0.5, 0.1, 0.5, 0.9], [0.6, 0.1, 0.4, 0.9], [0.1, 0.1, 0.9, 0.101]]
)
def test_empty_boxes_are_refused(box: list[float]) -> None:
    with pytest.raises(ImageError, match="empty"):
        images.crop_box(gradient(100, 100), box)


def test_box_needs_four_numbers() -> None:
    with pytest.raises(ImageError, match="4 numbers"):
        images.crop_box(gradient(10, 10), [0.1, 0.2, 0.3])


def test_large_crops_are_resized_to_1000_on_the_long_side() -> None:
    crop = images.crop_box(Image.new("RGB", (3000, 2000)), [0, 0, 1, 0.5])
    assert crop.size == (1000, 333)


def test_search_thumbnail_is_a_1024px_q95_jpeg_and_deterministic() -> None:
    image = gradient(2048, 1024)
    first, second = images.search_thumbnail(image), images.search_thumbnail(image.copy())
    assert first == second
    thumb = Image.open(io.BytesIO(first))
    assert thumb.format == "JPEG" and thumb.size == (1024, 512)
    assert image.size == (2048, 1024)  # the original is untouched


def test_derived_images_are_deterministic() -> None:
    data = encode(gradient(300, 200), "PNG")
    box = [0.1, 0.1, 0.8, 0.9]
    crops = [
        images.encode_png(images.crop_box(images.decode_image(data).image, box)) for _ in range(2)
    ]
    assert crops[0] == crops[1]
    # Lossless: the policy sees the crop's exact pixels.
    decoded = Image.open(io.BytesIO(crops[0]))
    assert decoded.tobytes() == images.crop_box(images.decode_image(data).image, box).tobytes()


@pytest.mark.parametrize("size", [(1, 1), (333, 17), (17, 333), (1000, 1000)])
def test_the_policys_png_holds_the_exact_pixels_for_any_decoder(size: tuple[int, int]) -> None:
    image = gradient(*size)
    png = images.encode_png(image)
    decoded = Image.open(io.BytesIO(png), formats=["PNG"])
    assert decoded.format == "PNG" and decoded.mode == "RGB" and decoded.size == size
    assert decoded.tobytes() == image.tobytes()
    assert images.decode_image(png).plain  # our own decoder takes it as it is, too


def _highest(band: Image.Image) -> float:
    _, high = band.getextrema()
    assert isinstance(high, int | float)
    return high


def _gray() -> Image.Image:
    return Image.linear_gradient("L").resize((64, 64))


def _tones(mode: str) -> tuple[Image.Image, Image.Image]:
    """An image in `mode` and the RGB image a viewer shows for it."""
    gray = _gray()
    if mode == "I;16":  # 16-bit gray: 0…255 spread over 0…65535
        return gray.convert("I").point(lambda v: v * 257).convert("I;16"), gray.convert("RGB")
    if mode == "P;transparency":
        palette = gray.convert("RGB").convert("P", palette=Image.Palette.ADAPTIVE, colors=64)
        palette.info["transparency"] = palette.getpixel((0, 0))
        shown = palette.convert("RGBA")
        canvas = Image.new("RGB", shown.size, (255, 255, 255))
        canvas.paste(shown, mask=shown.getchannel("A"))
        return palette, canvas
    if mode == "CMYK":
        color = Image.merge("RGB", (gray, gray.rotate(90), gray.rotate(180)))
        return color.convert("CMYK"), color
    if mode in ("LA", "RGBA"):
        opaque = gray.convert(mode)  # alpha 255 everywhere: the tones as they are
        return opaque, gray.convert("RGB")
    image = gray.convert(mode)
    return image, image.convert("RGB")


@pytest.mark.parametrize(
    ("mode", "fmt", "tolerance"),
    [
        ("1", "PNG", 0),
        ("L", "PNG", 0),
        ("L", "JPEG", 6),
        ("P", "GIF", 0),
        ("P;transparency", "PNG", 0),
        ("LA", "PNG", 0),
        ("RGBA", "WEBP", 0),
        ("CMYK", "JPEG", 12),
        ("I;16", "PNG", 1),
    ],
)
def test_every_mode_reaches_the_model_with_its_tones(mode: str, fmt: str, tolerance: int) -> None:
    image, shown = _tones(mode)
    out = io.BytesIO()
    save = {"lossless": True} if fmt == "WEBP" else {}
    image.save(out, fmt, **save)
    decoded = images.decode_image(out.getvalue()).image
    assert decoded.mode == "RGB" and decoded.size == shown.size
    difference = ImageChops.difference(decoded, shown)
    worst = max(_highest(difference.getchannel(band)) for band in "RGB")
    assert worst <= tolerance, f"{mode} as {fmt}: tones off by up to {worst}"


def test_a_run_keeps_at_most_its_crop_source_of_an_image() -> None:
    photo = Image.new("RGB", (4000, 3000))  # 12 M pixels: kept as it is, crops exact
    assert images.crop_source(photo) is photo
    huge = Image.effect_noise((6324, 6324), 40).convert("RGB")  # 40 M pixels
    source = images.crop_source(huge)
    assert source.width * source.height <= images.CROP_SOURCE_MAX_PIXELS
    assert abs(source.width / source.height - 1) < 0.01  # the same picture, smaller
    again = images.crop_source(huge)
    assert source.tobytes() == again.tobytes()  # deterministic: a resumed run recuts alike
    crop = images.crop_box(source, [0.25, 0.25, 0.75, 0.75])
    assert max(crop.size) == images.CROP_MAX_SIDE  # crops are bounded by the protocol anyway
