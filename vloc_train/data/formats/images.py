"""Image integrity: decode the whole file and catch truncation that decoders forgive.

``cv2.imread`` returns a partial image for a truncated JPEG (and sometimes PNG) with
only a warning, so the end-of-stream marker is checked as well: PNG must end with its
IEND chunk, JPEG with the EOI marker ``FF D9`` (trailing padding bytes are tolerated).
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_IEND = b"IEND\xaeB`\x82"
JPEG_SOI = b"\xff\xd8"
JPEG_EOI = b"\xff\xd9"


def image_problem(data: bytes) -> str | None:
    """Why these bytes are not a complete image, or None if they look complete."""
    if not data:
        return "empty file"
    if data.startswith(PNG_SIGNATURE):
        if not data.rstrip(b"\x00").endswith(PNG_IEND):
            return "truncated PNG (no IEND chunk at the end)"
    elif data.startswith(JPEG_SOI):
        # Some encoders pad after EOI; a cut file never has EOI in its last bytes.
        if JPEG_EOI not in data[-64:]:
            return "truncated JPEG (no end-of-image marker FF D9)"
    return None


def decode_image(
    path: str | os.PathLike, flags: int = cv2.IMREAD_UNCHANGED
) -> tuple[np.ndarray | None, str | None]:
    """(image, None) for a complete decodable image; (None, reason) otherwise."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None, "image not found"
    except OSError as error:
        return None, f"cannot read image ({error.strerror or error})"
    problem = image_problem(data)
    if problem:
        return None, problem
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    if image is None or image.size == 0:
        return None, "cannot decode image (corrupt or unsupported format)"
    return image, None


def encode_png(image: np.ndarray) -> bytes:
    ok, buffer = cv2.imencode(".png", image)
    if not ok:
        raise ValueError(
            f"OpenCV could not encode an image of shape {image.shape} and dtype {image.dtype} as PNG"
        )
    return buffer.tobytes()
