"""Safe image handling: decode untrusted bytes, hash, fit a visual-token budget, crop, encode.

Every function here is deterministic: the same input bytes give the same output bytes
(for one Pillow version), so content hashes of derived images are stable cache keys.
"""

import ctypes
import hashlib
import io
import math
import struct
import sys
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

from isal import isal_zlib
from PIL import Image, ImageOps, _imaging

#: Formats accepted from clients and search backends (GIF: first frame only).
ALLOWED_FORMATS = ("JPEG", "PNG", "WEBP", "GIF", "BMP")
DEFAULT_MAX_PIXELS = 40_000_000
#: Qwen3-VL: 16 px patches merged 2×2, so one visual token covers 32×32 px.
QWEN3_VL_PIXELS_PER_TOKEN_SIDE = 32
DEFAULT_MAX_VISUAL_TOKENS = 1200
EXIF_ORIENTATION = 0x0112
PLAIN_METADATA_MAX_BYTES = 4096
"""Past this much metadata an image is re-encoded rather than passed on as received: the
bytes as received travel to the policy with every turn."""
CROP_MAX_SIDE = 1000
CROP_SOURCE_MAX_PIXELS = 16_000_000
"""The most of an input image a run keeps to cut crops from (48 MB as RGB)."""
SEARCH_THUMBNAIL_SIDE = 1024
SEARCH_JPEG_QUALITY = 95
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _libc() -> ctypes.CDLL | None:
    """glibc, for `malloc_trim`; None elsewhere (musl, macOS): nothing to trim there. The
    process's own symbols, which hold libc's: `ctypes.util.find_library` would run
    `ldconfig -p` (a process) at every import."""
    try:
        libc = ctypes.CDLL(None)
    except OSError:
        return None
    return libc if hasattr(libc, "malloc_trim") else None


_LIBC = _libc()


class ImageError(ValueError):
    """An image that can't be used, with a message a person can act on."""


@dataclass(frozen=True)
class DecodedImage:
    image: Image.Image
    """RGB, EXIF orientation applied."""
    format: str
    sha256: str
    """Of the bytes as received."""
    plain: bool = False
    """The bytes as received are a one-frame RGB JPEG or PNG without EXIF rotation or
    transparency: any decoder shows exactly `image`, so they may be passed on as they are."""

    @property
    def width(self) -> int:
        return self.image.width

    @property
    def height(self) -> int:
        return self.image.height


def release_memory() -> None:
    """Hand the memory of freed images back to the system. Large images leave hundreds of
    MB in Pillow's block cache and in the C allocator's free lists otherwise, held by the
    process long after the images are gone (measured: a worker at 878 MB after four runs
    of two 40 M-pixel images had ended, from 87 MB)."""
    _imaging.clear_cache()
    if _LIBC is not None:
        _LIBC.malloc_trim(0)


def content_hash(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def pixels(data: bytes) -> int | None:
    """The image's pixel count, read from its header alone (None: not an allowed image;
    `decode_image` says why). Costs no decoding, whatever the size."""
    try:
        header = peek_image(data, max_pixels=sys.maxsize)
    except ImageError:
        return None
    return header.width * header.height


@dataclass(frozen=True)
class ImageHeader:
    format: str
    width: int
    height: int


def peek_image(
    data: bytes, *, max_pixels: int = DEFAULT_MAX_PIXELS, max_bytes: int | None = None
) -> ImageHeader:
    """The image's format and size from its header alone, refused as `decode_image`
    refuses it (empty, too large, too many pixels, not an allowed format); no pixel is
    decoded, so a truncated body is only found by decoding it."""
    with _open(data, max_pixels=max_pixels, max_bytes=max_bytes) as opened:
        return ImageHeader(opened.format or "unknown", *opened.size)


def check_jpeg(data: bytes) -> None:
    """That all of a JPEG's data decodes, else ImageError: decoded at 1/8 scale, which
    reads every block but skips most of the work (a third of a full decode)."""
    try:
        with Image.open(io.BytesIO(data), formats=["JPEG"]) as opened:
            opened.draft("RGB", (max(1, opened.width // 8), max(1, opened.height // 8)))
            opened.load()
    except (OSError, SyntaxError, ValueError):
        raise ImageError("the JPEG image is truncated or corrupt") from None


def decode_image(
    data: bytes, *, max_pixels: int = DEFAULT_MAX_PIXELS, max_bytes: int | None = None
) -> DecodedImage:
    """Decode untrusted bytes into an RGB image, refusing anything unsafe or unsupported.

    The pixel count is checked from the header before any pixel is decoded, so a
    decompression bomb costs nothing.
    """
    with _open(data, max_pixels=max_pixels, max_bytes=max_bytes) as opened:
        fmt = opened.format or "unknown"
        try:
            opened.seek(0)
            plain = _plain(opened)
            # In place: otherwise an image that needs no turning is copied, for nothing.
            ImageOps.exif_transpose(opened, in_place=True)
            rgb = _to_rgb(opened)
        except (OSError, SyntaxError, ValueError, Image.DecompressionBombError):
            raise ImageError(f"the {fmt} image is truncated or corrupt") from None
    return DecodedImage(image=rgb, format=fmt, sha256=content_hash(data), plain=plain)


def _open(data: bytes, *, max_pixels: int, max_bytes: int | None) -> Image.Image:
    """The image opened, its header read and no pixel decoded; ImageError for one that is
    empty, too large, has too many pixels or is not in an allowed format."""
    if not data:
        raise ImageError("the image is empty (0 bytes)")
    if max_bytes is not None and len(data) > max_bytes:
        raise ImageError(f"the image is {len(data):,} bytes; the limit is {max_bytes:,} bytes")
    try:
        with warnings.catch_warnings():
            # Our own pixel limit below replaces Pillow's DecompressionBombWarning.
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            opened = Image.open(io.BytesIO(data), formats=ALLOWED_FORMATS)
    except Image.DecompressionBombError:
        raise ImageError(f"the image has too many pixels; the limit is {max_pixels:,}") from None
    except (OSError, SyntaxError, ValueError):
        allowed = ", ".join(ALLOWED_FORMATS)
        raise ImageError(f"the data is not an image in an allowed format ({allowed})") from None
    width, height = opened.size
    if width * height > max_pixels:
        opened.close()
        raise ImageError(
            f"the image is {width}×{height} = {width * height:,} pixels; "
            f"the limit is {max_pixels:,}"
        )
    return opened


def _plain(image: Image.Image) -> bool:
    return (
        image.format in ("JPEG", "PNG")
        and image.mode == "RGB"
        and "transparency" not in image.info
        and getattr(image, "n_frames", 1) == 1
        and image.getexif().get(EXIF_ORIENTATION, 1) == 1
        and _metadata_bytes(image.info) <= PLAIN_METADATA_MAX_BYTES
    )


def _metadata_bytes(info: dict[str | tuple[int, int], object]) -> int:
    """What the file carries besides pixels (EXIF, ICC, XMP, comments, PNG text chunks)."""
    return sum(len(v) for v in info.values() if isinstance(v, str | bytes))


_WIDE_GRAY = ("I", "I;16", "I;16L", "I;16B", "I;16N")
"""16-bit gray as PNG decodes it (and 32-bit integer gray): wider than `L`."""


def _to_rgb(image: Image.Image) -> Image.Image:
    if image.mode in _WIDE_GRAY:
        # Keep the tones in 8 bits: convert("RGB") clips every value over 255 to white.
        image = image.convert("I").point(lambda v: v / 256).convert("L")
    if image.mode == "RGB":
        image.load()
        return image
    if image.mode in ("RGBA", "LA", "PA") or "transparency" in image.info:
        # Transparent pixels become white, as a viewer shows them, not black.
        rgba = image.convert("RGBA")
        canvas = Image.new("RGB", rgba.size, (255, 255, 255))
        canvas.paste(rgba, mask=rgba.getchannel("A"))
        return canvas
    return image.convert("RGB")


def visual_tokens(
    width: int, height: int, *, pixels_per_token_side: int = QWEN3_VL_PIXELS_PER_TOKEN_SIDE
) -> int:
    """Visual tokens a Qwen-VL-style processor spends on an image of this size."""
    side = pixels_per_token_side
    return max(1, round(width / side)) * max(1, round(height / side))


def fit_token_budget(
    image: Image.Image,
    *,
    max_tokens: int = DEFAULT_MAX_VISUAL_TOKENS,
    pixels_per_token_side: int = QWEN3_VL_PIXELS_PER_TOKEN_SIDE,
) -> Image.Image:
    """Downscale so the image costs at most `max_tokens` visual tokens; never upscale.

    Like Qwen's `smart_resize`, a resized image gets sides that are multiples of the token
    side, so the model's processor keeps it as it is instead of resampling it again.
    """
    side = pixels_per_token_side
    if visual_tokens(image.width, image.height, pixels_per_token_side=side) <= max_tokens:
        return image
    beta = math.sqrt(image.width * image.height / (max_tokens * side * side))
    width = max(side, math.floor(image.width / beta / side) * side)
    height = max(side, math.floor(image.height / beta / side) * side)
    while (width // side) * (height // side) > max_tokens:  # only for extreme aspect ratios
        if width >= height:
            width -= side
        else:
            height -= side
    return image.resize((width, height), Image.Resampling.LANCZOS)


def crop_box(
    image: Image.Image, box: Sequence[float], *, max_side: int = CROP_MAX_SIDE
) -> Image.Image:
    """Crop a normalized `[x1, y1, x2, y2]` box exactly as the HyperEyes environment does.

    Pixel edges are `int(x·w)` and `int(y·h)`, clamped to the image; an empty box raises
    ImageError. A crop longer than `max_side` on its long side is resized to it (LANCZOS).
    """
    if len(box) != 4:
        raise ImageError(f"a box has 4 numbers [x1, y1, x2, y2], got {len(box)}")
    w, h = image.size
    x1, x2 = (min(max(int(v * w), 0), w) for v in (box[0], box[2]))
    y1, y2 = (min(max(int(v * h), 0), h) for v in (box[1], box[3]))
    if x2 <= x1 or y2 <= y1:
        raise ImageError(f"the box {list(box)} is empty on a {w}×{h} image")
    crop = image.crop((x1, y1, x2, y2))
    long_side = max(crop.size)
    if long_side <= max_side:
        return crop
    scale = max_side / long_side
    size = (max(1, round(crop.width * scale)), max(1, round(crop.height * scale)))
    return crop.resize(size, Image.Resampling.LANCZOS)


def crop_source(image: Image.Image, *, max_pixels: int = CROP_SOURCE_MAX_PIXELS) -> Image.Image:
    """What a run keeps of an input image to cut its crops from: the image itself, or past
    `max_pixels` (a 16 M-pixel photo and beyond) the image downscaled to that (LANCZOS,
    deterministic), so a run holds at most that much whatever it was sent. The crops of an
    image within the bound are exactly the protocol's; beyond it they are cut from the
    downscaled image (at most 1,000 px on their long side either way)."""
    if image.width * image.height <= max_pixels:
        return image
    scale = math.sqrt(max_pixels / (image.width * image.height))
    size = (max(1, math.floor(image.width * scale)), max(1, math.floor(image.height * scale)))
    return image.resize(size, Image.Resampling.LANCZOS)


def encode_png(image: Image.Image) -> bytes:
    """The image's exact pixels for the policy: an RGB PNG, unfiltered, deflated by ISA-L
    at level 1.

    The model was trained on a crop's exact pixels, so the format is lossless, and any PNG
    decoder (vLLM's loader is Pillow) reads it. Measured on the demo images' crops: 1.0 ms
    a crop and 125 kB, against Pillow's PNG level 1 at 6.5 ms and 89 kB (its adaptive
    filtering is most of that) and BMP at 0.2 ms and 190 kB, whose size costs more again
    in hashing, base64 and sending; on the benchmark's flat synthetic crops, 1.1 ms and
    45 kB (Pillow 7.3 ms and 37 kB, BMP 750 kB).
    """
    rgb = image if image.mode == "RGB" else image.convert("RGB")
    width, height = rgb.size
    raw, stride = memoryview(rgb.tobytes()), 3 * width
    # Filter type 0 (none) on every row: a zero byte before each (views: no row copied).
    rows = b"".join(
        piece for at in range(0, len(raw), stride) for piece in (b"\0", raw[at : at + stride])
    )
    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)  # 8-bit RGB
    return b"".join(
        (
            PNG_SIGNATURE,
            _png_chunk(b"IHDR", header),
            _png_chunk(b"IDAT", isal_zlib.compress(rows, 1)),
            _png_chunk(b"IEND", b""),
        )
    )


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    crc = isal_zlib.crc32(data, isal_zlib.crc32(kind))
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)


def encode_jpeg(image: Image.Image, *, quality: int = SEARCH_JPEG_QUALITY) -> bytes:
    out = io.BytesIO()
    (image if image.mode == "RGB" else image.convert("RGB")).save(
        out, format="JPEG", quality=quality
    )
    return out.getvalue()


def search_thumbnail_image(image: Image.Image) -> Image.Image:
    """The image with its long side at most 1024 px (a copy, if it was longer): what a
    search backend looks at."""
    if max(image.size) <= SEARCH_THUMBNAIL_SIDE:
        return image
    thumb = image.copy()
    thumb.thumbnail((SEARCH_THUMBNAIL_SIDE, SEARCH_THUMBNAIL_SIDE), Image.Resampling.LANCZOS)
    return thumb


def search_thumbnail(image: Image.Image) -> bytes:
    """The JPEG (quality 95, long side ≤ 1024 px) that a search backend receives."""
    return encode_jpeg(search_thumbnail_image(image))
