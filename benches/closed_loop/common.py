"""Shared pieces of the episode workers: image preprocessing (OFT LIBERO conventions), the gripper rule,
and the chunk loop's client side (ChunkPolicy). numpy at import time; Pillow only inside
`jpeg_round_trip` / `resize_lanczos3`; the cleangate client only inside `ChunkPolicy`.
"""

import io
import time
from typing import List, Optional, Sequence

import numpy as np

# ---------------------------------------------------------------------------------------------------
# images


def rotate_180(img: np.ndarray) -> np.ndarray:
    """OFT LIBERO: both views are rotated 180° (`img[::-1, ::-1]`); LIBERO renders upside down."""
    return np.ascontiguousarray(img[::-1, ::-1])


def jpeg_round_trip(img: np.ndarray, quality: int = 95) -> np.ndarray:
    """JPEG encode + decode, as OFT's `resize_image_for_policy` does with tf.image.encode_jpeg (quality 95).

    Pillow (libjpeg, 4:2:0 chroma subsampling, the default of both TF's encoder and Pillow's at q95; islow
    DCT on decode). Not bit-identical to TF's libjpeg-turbo build, within a few LSB."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=quality)
    buf.seek(0)
    return np.asarray(Image.open(buf).convert("RGB"))


def resize_lanczos3(img: np.ndarray, size: int = 224) -> np.ndarray:
    """Lanczos3 resize with antialiasing (TF `tf.image.resize(method="lanczos3", antialias=True)`), via
    Pillow's LANCZOS filter (a = 3, kernel widened by the downscale factor = antialiased). Pillow rounds
    to uint8 between its horizontal and vertical passes; TF rounds once at the end: ≤ 1-2 LSB apart."""
    from PIL import Image

    if img.shape[0] == size and img.shape[1] == size:
        return img
    return np.asarray(Image.fromarray(img).resize((size, size), Image.LANCZOS))


def oft_libero_view(img: np.ndarray, size: int = 224, jpeg: bool = True) -> np.ndarray:
    """One LIBERO camera image as OFT's eval feeds it: rotate 180°, JPEG q95 round trip, lanczos3 to 224.
    (OFT's center crop to 0.9 area happens in the policy's own preprocessing, i.e. in the service.)"""
    out = rotate_180(img)
    if jpeg:
        out = jpeg_round_trip(out, 95)
    return resize_lanczos3(out, size)


# ---------------------------------------------------------------------------------------------------
# actions


def oft_gripper(g: float) -> float:
    """OFT LIBERO gripper post-processing: [0,1] -> [-1,1], binarize, invert: -sign(2g-1) (-1 open, +1 close)."""
    s = float(np.sign(2.0 * g - 1.0))
    return -s if s != 0.0 else -1.0  # g == 0.5 exactly: sign 0 -> open (LIBERO -1)


# ---------------------------------------------------------------------------------------------------
# the chunk loop's client side


class ChunkPolicy:
    """Queries cleangate for one action chunk per call and records every chunk's metadata."""

    def __init__(self, service: str, timeout_ms: float, episode_id: int, actuation_ms: Optional[float]):
        import cleangate

        self._cleangate = cleangate
        self.client = cleangate.Client(service, timeout_ms=timeout_ms, connect_timeout_ms=max(timeout_ms, 10000))
        self.episode_id = episode_id
        self.actuation_ms = actuation_ms
        self.chunks: List[dict] = []
        self._first = True

    def __call__(self, views: Sequence[np.ndarray], proprio: np.ndarray, instruction: str) -> Optional[np.ndarray]:
        """The chunk (chunk_len, action_dim), or None when the service answered an error (recorded)."""
        cg = self._cleangate
        t0 = time.perf_counter()
        try:
            r = self.client.infer(
                views, proprio, instruction, episode=self.episode_id, reset=self._first,
                actuation_ms=self.actuation_ms,
            )
        except cg.StatusError as e:
            rec = e.result.as_record() if e.result is not None else {"status": e.status.wire_name}
            rec["status"] = e.status.wire_name
            rec["error"] = str(e)
            self.chunks.append(rec)
            return None
        except cg.CleangateError as e:
            self.chunks.append({"status": type(e).__name__, "error": str(e),
                                "round_trip_us": round((time.perf_counter() - t0) * 1e6, 1)})
            return None
        self._first = False
        self.chunks.append(r.as_record())
        return r.actions

    def close(self):
        self.client.close()
