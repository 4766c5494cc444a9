"""Pixel buffers of ROS image messages <-> numpy, without ROS.

The functions take and return the raw fields of ``sensor_msgs/Image`` and ``CompressedImage`` so that
both rclpy messages (nodes) and rosbags messages (bag tools) share one implementation.

Depth policy (documented in the README): NaN, +-inf, negative values and 0 all mean "no
measurement" and become 0.0 in metric depth; 16-bit depth is millimetres.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np
import numpy.typing as npt

from unpose_core.io.errors import ImageError

if TYPE_CHECKING:
    from unpose_core.interfaces import Float32Array, UInt8Array, UInt16Array


@dataclass(frozen=True)
class PixelFormat:
    """Layout of one ROS image encoding."""

    dtype: str
    """numpy dtype letter code of one channel, native byte order (u1, u2, f4)."""
    channels: int


ENCODINGS: dict[str, PixelFormat] = {
    "rgb8": PixelFormat("u1", 3),
    "bgr8": PixelFormat("u1", 3),
    "rgba8": PixelFormat("u1", 4),
    "bgra8": PixelFormat("u1", 4),
    "mono8": PixelFormat("u1", 1),
    "8UC1": PixelFormat("u1", 1),
    "mono16": PixelFormat("u2", 1),
    "16UC1": PixelFormat("u2", 1),
    "32FC1": PixelFormat("f4", 1),
}
"""Supported ``sensor_msgs/Image.encoding`` values."""

DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
LABEL_ENCODINGS = ("mono8", "8UC1", "mono16", "16UC1")
COLOR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")


def pixel_format(encoding: str) -> PixelFormat:
    """Layout of ``encoding``, or ImageError naming the supported ones."""
    try:
        return ENCODINGS[encoding]
    except KeyError:
        msg = f"unsupported image encoding {encoding!r}; supported: {', '.join(ENCODINGS)}"
        raise ImageError(msg) from None


def decode_raw(
    encoding: str, height: int, width: int, step: int, is_bigendian: bool, data: bytes | npt.ArrayLike,
) -> npt.NDArray[np.generic]:
    """Pixels of a raw image as an (H, W) or (H, W, C) array in the message's own encoding.

    Honours row padding (``step`` > width * pixel size) and byte order. Returns a copy that owns its
    memory, in native byte order.
    """
    fmt = pixel_format(encoding)
    item = np.dtype(fmt.dtype).itemsize
    row_bytes = width * fmt.channels * item
    if height < 0 or width < 0:
        msg = f"image size {width}x{height} is negative"
        raise ImageError(msg)
    if step < row_bytes:
        msg = f"step {step} is smaller than width*pixel size {row_bytes} for {encoding} {width}x{height}"
        raise ImageError(msg)
    buf = np.frombuffer(data, dtype=np.uint8) if isinstance(data, (bytes, bytearray, memoryview)) \
        else np.asarray(data, dtype=np.uint8).reshape(-1)
    if buf.size != height * step:
        msg = (f"image data has {buf.size} bytes, expected height*step = {height}*{step} = "
               f"{height * step} for {encoding} {width}x{height}")
        raise ImageError(msg)
    rows = buf.reshape(height, step)[:, :row_bytes]
    dtype = np.dtype(fmt.dtype).newbyteorder(">" if is_bigendian else "<")
    pixels = np.ascontiguousarray(rows).view(dtype).astype(np.dtype(fmt.dtype), copy=True)
    shape = (height, width) if fmt.channels == 1 else (height, width, fmt.channels)
    return pixels.reshape(shape)


def encode_raw(
    array: npt.NDArray[np.generic], encoding: str, *, step: int | None = None, is_bigendian: bool = False,
) -> tuple[int, bytes]:
    """Pack ``array`` as the data of a raw image; returns ``(step, data)``.

    ``step`` larger than the row size pads each row with zeros (as some drivers do).
    """
    fmt = pixel_format(encoding)
    expected_ndim = 2 if fmt.channels == 1 else 3
    if array.ndim != expected_ndim or (fmt.channels > 1 and array.shape[2] != fmt.channels):
        msg = f"array of shape {array.shape} does not fit encoding {encoding} ({fmt.channels} channels)"
        raise ImageError(msg)
    height = array.shape[0]
    dtype = np.dtype(fmt.dtype).newbyteorder(">" if is_bigendian else "<")
    rows = np.ascontiguousarray(array, dtype=dtype).reshape(height, -1).view(np.uint8)
    row_bytes = rows.shape[1]
    step = row_bytes if step is None else step
    if step < row_bytes:
        msg = f"step {step} is smaller than the row size {row_bytes}"
        raise ImageError(msg)
    if step == row_bytes:
        return step, rows.tobytes()
    padded = np.zeros((height, step), dtype=np.uint8)
    padded[:, :row_bytes] = rows
    return step, padded.tobytes()


def to_rgb(pixels: npt.NDArray[np.generic], encoding: str) -> UInt8Array:
    """Colour pixels of any COLOR_ENCODINGS as HxWx3 uint8 RGB."""
    if encoding not in COLOR_ENCODINGS:
        msg = f"encoding {encoding!r} is not a colour encoding; expected one of {COLOR_ENCODINGS}"
        raise ImageError(msg)
    px = np.asarray(pixels, dtype=np.uint8)
    if encoding == "rgb8":
        return px
    if encoding == "bgr8":
        return np.ascontiguousarray(px[..., ::-1])
    if encoding == "rgba8":
        return np.ascontiguousarray(px[..., :3])
    if encoding == "bgra8":
        return np.ascontiguousarray(px[..., 2::-1])
    return np.repeat(px[..., None], 3, axis=2)


def to_depth_metres(pixels: npt.NDArray[np.generic], encoding: str) -> Float32Array:
    """Depth pixels as float32 metres; NaN, inf, negative and 0 become 0 (= no measurement)."""
    if encoding not in DEPTH_ENCODINGS:
        msg = f"encoding {encoding!r} is not a depth encoding; expected one of {DEPTH_ENCODINGS}"
        raise ImageError(msg)
    if encoding == "32FC1":
        depth = np.asarray(pixels, dtype=np.float32).copy()
        depth[~np.isfinite(depth) | (depth < 0)] = 0.0
        return depth
    return np.asarray(pixels, dtype=np.float32) * np.float32(1e-3)


def depth_to_millimetres(depth_m: Float32Array) -> UInt16Array:
    """Metric depth as 16UC1 millimetres (rounded; no measurement and > 65.535 m become 0)."""
    mm = np.rint(np.nan_to_num(depth_m, nan=0.0, posinf=0.0, neginf=0.0) * 1000.0)
    mm[(mm < 0) | (mm > 65535)] = 0
    millimetres: UInt16Array = mm.astype(np.uint16)
    return millimetres


def to_labels(pixels: npt.NDArray[np.generic], encoding: str) -> UInt16Array:
    """Instance-label pixels (mono8/mono16) as HxW uint16."""
    if encoding not in LABEL_ENCODINGS:
        msg = f"encoding {encoding!r} is not a label encoding; expected one of {LABEL_ENCODINGS}"
        raise ImageError(msg)
    return np.asarray(pixels).astype(np.uint16)


# ----------------------------------------------------------------------------------------------
# sensor_msgs/CompressedImage: image_transport's "compressed" and "compressedDepth" formats.

_DEPTH_HEADER = struct.Struct("<iff")  # compressedDepth ConfigHeader: format enum, depthParam[2]
_INV_DEPTH = 0  # compression_common.h: compressionFormat INV_DEPTH


def encode_compressed(pixels: npt.NDArray[np.generic], encoding: str, codec: str = "jpeg",
                      quality: int = 90) -> tuple[str, bytes]:
    """Compress a colour or mono image as image_transport's ``compressed`` transport does.

    Returns ``(format, data)`` with ``format`` like ``"rgb8; jpeg compressed bgr8"``.
    """
    if codec not in ("jpeg", "png"):
        msg = f"codec {codec!r} not supported; use 'jpeg' or 'png'"
        raise ImageError(msg)
    fmt = pixel_format(encoding)
    if fmt.channels == 1:
        cv_img, target = np.asarray(pixels), encoding
    else:
        cv_img, target = cv2.cvtColor(to_rgb(pixels, encoding), cv2.COLOR_RGB2BGR), "bgr8"
    if codec == "jpeg" and cv_img.dtype != np.uint8:
        msg = f"jpeg cannot hold {encoding}; use png"
        raise ImageError(msg)
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if codec == "jpeg" else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    ok, buf = cv2.imencode("." + ("jpg" if codec == "jpeg" else "png"), cv_img, params)
    if not ok:
        msg = f"OpenCV failed to encode {encoding} as {codec}"
        raise ImageError(msg)
    return f"{encoding}; {codec} compressed {target}", buf.tobytes()


def encode_compressed_depth(pixels: npt.NDArray[np.generic], encoding: str, *, depth_max: float = 10.0,
                            depth_quantization: float = 100.0, png_level: int = 3) -> tuple[str, bytes]:
    """Compress depth as image_transport's ``compressedDepth`` transport (PNG) does.

    16UC1 is stored losslessly; 32FC1 as quantized inverse depth (lossy, finer close up). ``png_level``
    0-9 trades time for size (the transport's own default is 9; 3 is ~3x faster and ~15 % larger).
    """
    if encoding in ("16UC1", "mono16"):
        header = _DEPTH_HEADER.pack(_INV_DEPTH, 0.0, 0.0)
        img = np.asarray(pixels, dtype=np.uint16)
    elif encoding == "32FC1":
        quant_a = depth_quantization * (depth_quantization + 1.0)
        quant_b = 1.0 - quant_a / depth_max
        depth = np.asarray(pixels, dtype=np.float32)
        valid = np.isfinite(depth) & (depth > 0) & (depth < depth_max)
        inv = np.zeros(depth.shape, dtype=np.float64)
        inv[valid] = quant_a / depth[valid] + quant_b
        inv[inv > 65535] = 0  # too close to represent
        img = inv.astype(np.uint16)
        header = _DEPTH_HEADER.pack(_INV_DEPTH, quant_a, quant_b)
    else:
        msg = f"compressedDepth supports 16UC1 and 32FC1, not {encoding!r}"
        raise ImageError(msg)
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, png_level])
    if not ok:
        msg = "OpenCV failed to encode depth as png"
        raise ImageError(msg)
    return f"{encoding}; compressedDepth png", header + buf.tobytes()


def decode_compressed(format_: str, data: bytes | npt.ArrayLike) -> tuple[npt.NDArray[np.generic], str]:
    """Decompress a CompressedImage; returns ``(pixels, encoding)`` in the original encoding.

    Understands plain ``"jpeg"``/``"png"`` and image_transport's ``"<enc>; <codec> compressed <enc>"``
    and ``"<enc>; compressedDepth [png]"`` formats.
    """
    raw = bytes(data) if isinstance(data, (bytes, bytearray, memoryview)) \
        else np.asarray(data, dtype=np.uint8).tobytes()
    original = format_.split(";", 1)[0].strip() if ";" in format_ else ""
    if "compressedDepth" in format_:
        return _decode_compressed_depth(original or "16UC1", raw), original or "16UC1"
    if not raw:
        msg = f"compressed image ({format_!r}) has no data"
        raise ImageError(msg)
    img = cv2.imdecode(np.frombuffer(raw, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        msg = f"compressed image data ({format_!r}, {len(raw)} bytes) could not be decoded"
        raise ImageError(msg)
    if img.ndim == 2:
        if original in ENCODINGS and ENCODINGS[original].channels == 1:
            return img, original
        return img, "mono16" if img.dtype == np.uint16 else "mono8"
    rgb = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    if original == "bgr8":
        return np.ascontiguousarray(rgb[..., ::-1]), "bgr8"
    return rgb, "rgb8"


def _decode_compressed_depth(encoding: str, raw: bytes) -> npt.NDArray[np.generic]:
    if len(raw) <= _DEPTH_HEADER.size:
        msg = f"compressedDepth data of {len(raw)} bytes is shorter than its {_DEPTH_HEADER.size}-byte header"
        raise ImageError(msg)
    _, quant_a, quant_b = _DEPTH_HEADER.unpack_from(raw)
    img = cv2.imdecode(np.frombuffer(raw[_DEPTH_HEADER.size:], dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16 or img.ndim != 2:
        msg = "compressedDepth payload is not a 16-bit single-channel png"
        raise ImageError(msg)
    if encoding in ("16UC1", "mono16"):
        return img
    if encoding != "32FC1":
        msg = f"compressedDepth supports 16UC1 and 32FC1, not {encoding!r}"
        raise ImageError(msg)
    inv = img.astype(np.float64)
    depth = np.zeros(img.shape, dtype=np.float32)
    valid = img != 0
    depth[valid] = (quant_a / (inv[valid] - quant_b)).astype(np.float32)
    depth[~valid] = np.nan  # as image_transport does; to_depth_metres maps it to 0
    return depth
