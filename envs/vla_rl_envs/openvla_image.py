"""The image OpenVLA's LIBERO evaluation feeds the policy, without TensorFlow.

OpenVLA's `experiments/robot/libero/libero_utils.py` (`get_libero_image`, `resize_image`) and
`experiments/robot/openvla_utils.py` (`get_vla_action`, `crop_and_resize`) do, on the agent-view
frame rendered at 256 x 256:

1. `img[::-1, ::-1]` (robosuite renders upside down),
2. `tf.image.encode_jpeg` (quality 95, 4:2:0 chroma) and `tf.io.decode_image` straight back,
3. `tf.image.resize(..., (224, 224), method="lanczos3", antialias=True)`, rounded half to even,
   clipped, uint8,
4. only with `center_crop=True`: `tf.image.crop_and_resize` of the central 0.9 of the area
   (side sqrt(0.9)) back to 224 x 224, bilinear, on x / 255 in float32, then x * 255.5 truncated.

Here: the JPEG round trip is PIL's encoder and simplejpeg's decoder (both libjpeg-turbo, the
library TensorFlow links, with TensorFlow's settings), the lanczos3 resize and the crop are numpy float32 transcriptions of TensorFlow's CPU
kernels (`scale_and_translate_op.cc`, `crop_and_resize_op.cc`) in the same order of operations.
How close each step is to TensorFlow itself is measured by envs/tests/test_openvla_image.py
against `tensorflow-cpu` (`make tf-reference`) and stated in envs/README.md.
"""

from __future__ import annotations

import functools
import io

import numpy as np

__all__ = ["RENDER_SIZE", "RESIZE_SIZE", "JPEG_QUALITY", "CROP_SCALE", "jpeg_roundtrip", "lanczos3_resize",
           "center_crop", "libero_image"]

#: OpenVLA renders LIBERO at 256 (run_libero_eval.py: get_libero_env(..., resolution=256)).
RENDER_SIZE = 256
#: ... and feeds OpenVLA 224 x 224 (robot_utils.py: get_image_resize_size).
RESIZE_SIZE = 224
#: tf.image.encode_jpeg's default quality.
JPEG_QUALITY = 95
#: openvla_utils.py: get_vla_action(center_crop=True) crops this fraction of the area.
CROP_SCALE = 0.9

_F = np.float32


def jpeg_roundtrip(img: np.ndarray) -> np.ndarray:
    """uint8 [H, W, 3] -> the same image JPEG-encoded as tf.image.encode_jpeg does (quality 95,
    4:2:0, baseline, standard Huffman tables; PIL's encoder gives the same entropy-coded data, only
    the JFIF density field differs) and decoded as tf.io.decode_image does: libjpeg's fast integer
    IDCT (JDCT_IFAST, TensorFlow's default) with fancy upsampling, which PIL cannot select, hence
    simplejpeg (libjpeg-turbo, `fastdct=True`)."""
    from PIL import Image
    try:
        import simplejpeg
    except ImportError as e:
        raise RuntimeError("the OpenVLA LIBERO image needs the `simplejpeg` package: run `make libero`") from e
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img)).save(buf, format="JPEG", quality=JPEG_QUALITY, subsampling="4:2:0",
                                                    optimize=False, progressive=False)
    return simplejpeg.decode_jpeg(buf.getvalue(), colorspace="RGB", fastdct=True, fastupsample=False)


def _lanczos3(x: np.ndarray) -> np.ndarray:
    """TensorFlow's LanczosKernelFunc(3) in float32 (sampling_kernels.h)."""
    radius = _F(3.0)
    pi = _F(3.14159265359)
    x = np.abs(x).astype(_F)
    a = (pi * x).astype(_F)
    b = (a / radius).astype(_F)
    # sinf, correctly rounded: float64 sine rounded to float32.
    sa = np.sin(a.astype(np.float64)).astype(_F)
    sb = np.sin(b.astype(np.float64)).astype(_F)
    num = (radius * sa).astype(_F) * sb
    den = ((_F(pi * pi) * x).astype(_F) * x).astype(_F)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = (num / den).astype(_F)
    out = np.where(x <= _F(1e-3), _F(1.0), out)
    return np.where(x > radius, _F(0.0), out).astype(_F)


@functools.lru_cache(maxsize=16)
def _spans(out_size: int, in_size: int) -> tuple[np.ndarray, np.ndarray]:
    """(starts [out], weights [out, span]) as ComputeSpansCore with antialias and translation 0."""
    scale = _F(_F(out_size) / _F(in_size))
    inv_scale = _F(1.0 / float(scale))
    kernel_scale = max(inv_scale, _F(1.0))
    one_over_kernel_scale = _F(_F(1.0) / kernel_scale)
    radius = _F(3.0)
    span = min(2 * int(np.ceil(radius * kernel_scale)) + 1, in_size)
    starts = np.zeros(out_size, dtype=np.int64)
    weights = np.zeros((out_size, span), dtype=_F)
    for x in range(out_size):
        sample = _F(_F(_F(x) + _F(0.5)) * inv_scale)  # + inv_translate (= -0.0)
        if sample < 0 or sample > in_size:
            continue
        lo = int(np.ceil(_F(_F(sample - _F(radius * kernel_scale)) - _F(0.5))))
        hi = int(np.floor(_F(_F(sample + _F(radius * kernel_scale)) - _F(0.5))))
        lo = min(max(lo, 0), in_size - 1)
        hi = min(max(hi, 0), in_size - 1) + 1
        pos = (np.arange(lo, hi, dtype=_F) + _F(0.5) - sample).astype(_F)
        # Times the reciprocal as TensorFlow does: a division changes the last bit of most weights.
        w = _lanczos3((pos * one_over_kernel_scale).astype(_F))
        total = _F(0.0)
        for v in w:  # sequential float32 sum, as the kernel accumulates
            total = _F(total + v)
        if abs(total) >= 1000.0 * np.finfo(_F).tiny:
            weights[x, :hi - lo] = (w * _F(_F(1.0) / total)).astype(_F)
        starts[x] = lo
    return starts, weights


def _gather(img: np.ndarray, starts: np.ndarray, weights: np.ndarray, axis: int) -> np.ndarray:
    """One separable pass along `axis` (0: rows, GatherRows; 1: columns, GatherColumns): each output
    line is the float32 sum over the span, in span order (zero weights past the image add 0)."""
    n = img.shape[axis]
    out_shape = list(img.shape)
    out_shape[axis] = len(starts)
    out = np.zeros(out_shape, dtype=_F)
    for k in range(weights.shape[1]):
        idx = np.minimum(starts + k, n - 1)
        src = np.take(img, idx, axis=axis).astype(_F)
        w = weights[:, k].reshape((-1, 1, 1) if axis == 0 else (1, -1, 1))
        out += (src * w).astype(_F)
    return out


def lanczos3_resize(img: np.ndarray, size: int) -> np.ndarray:
    """uint8 [H, W, 3] -> uint8 [size, size, 3]: tf.image.resize(method="lanczos3",
    antialias=True) (rows, then columns), then tf.round (half to even), clip, uint8."""
    h, w = img.shape[:2]
    rs, rw = _spans(size, h)
    cs, cw = _spans(size, w)
    x = _gather(img.astype(_F), rs, rw, axis=0)
    x = _gather(x, cs, cw, axis=1)
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def center_crop(img: np.ndarray, crop_scale: float = CROP_SCALE) -> np.ndarray:
    """uint8 [H, W, 3] -> uint8 [H, W, 3]: OpenVLA's center crop of `crop_scale` of the area
    resized back (tf.image.crop_and_resize, bilinear, on x * (1/255) in float32; then
    clip to [0, 1] and x * 255.5 truncated: tf.image.convert_image_dtype(saturate=True))."""
    h, w = img.shape[:2]
    x = (img.astype(_F) * _F(1.0 / 255)).astype(_F)
    side = _F(np.clip(np.sqrt(_F(crop_scale)), 0, 1))
    off = _F((_F(1) - side) / _F(2))
    y1, x1 = off, off
    y2, x2 = _F(off + side), _F(off + side)

    def coords(lo, hi, n_in, n_out):
        scale = _F(_F(_F(hi - lo) * _F(n_in - 1)) / _F(n_out - 1))
        c = (_F(lo * _F(n_in - 1)) + (np.arange(n_out, dtype=_F) * scale).astype(_F)).astype(_F)
        c0 = np.floor(c).astype(np.int64)
        c1 = np.ceil(c).astype(np.int64)
        return c0, c1, (c - c0.astype(_F)).astype(_F)

    t, b, yl = coords(y1, y2, h, h)
    l, r, xl = coords(x1, x2, w, w)
    xl = xl[None, :, None]
    top = x[t][:, l] + ((x[t][:, r] - x[t][:, l]) * xl).astype(_F)
    bot = x[b][:, l] + ((x[b][:, r] - x[b][:, l]) * xl).astype(_F)
    out = (top + ((bot - top) * yl[:, None, None]).astype(_F)).astype(_F)
    out = np.clip(out, _F(0), _F(1))
    return np.trunc((out * _F(255.5)).astype(_F)).clip(0, 255).astype(np.uint8)


def libero_image(frame: np.ndarray, size: int = RESIZE_SIZE, crop: bool = False) -> np.ndarray:
    """robosuite's agent-view frame (as rendered, upside down) -> the image OpenVLA's LIBERO
    evaluation feeds the policy: turned 180 degrees, JPEG round trip, lanczos3 to `size`, and
    with `crop` the 0.9-area center crop. C-contiguous uint8 [size, size, 3]."""
    img = np.ascontiguousarray(frame[::-1, ::-1])
    img = jpeg_roundtrip(img)
    img = lanczos3_resize(img, size)
    if crop:
        img = center_crop(img)
    return np.ascontiguousarray(img)


def tf_reference_site() -> str | None:
    """The folder `make tf-reference` installed TensorFlow into (for the parity tests), or None."""
    import os
    import sys
    cache = os.environ.get("VLA_RL_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "vla-rl")
    pointer = os.path.join(cache, "tf-reference-py%d.%d.path" % sys.version_info[:2])
    try:
        site = open(pointer).read().strip()
    except OSError:
        return None
    return site if os.path.isfile(os.path.join(os.path.dirname(site), ".complete")) else None
