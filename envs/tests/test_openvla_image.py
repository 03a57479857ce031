"""OpenVLA's LIBERO image (vla_rl_envs.openvla_image) against independent references.

Always: float64 numpy references of the lanczos3 resize and the bilinear center crop, PIL's
JPEG decoder, and PIL's own lanczos resize (~2 s). With `make tf-reference`: TensorFlow itself,
the library OpenVLA's evaluation preprocesses with, in a child process (~14 s, mostly importing
TensorFlow); skipped without it, naming the command.
    MUJOCO_GL=egl .venv/bin/python -m pytest envs/tests/test_openvla_image.py -q
"""

import io
import sys

import numpy as np
import pytest
from PIL import Image

from vla_rl_envs import openvla_image as O


def _images():
    """Synthetic 256 x 256 frames: noise (JPEG's worst case), a smooth gradient, and flat
    rectangles with hard edges on a textured floor (a rendered scene's kind of content)."""
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)
    yy, xx = np.mgrid[:256, :256]
    smooth = np.stack([xx, yy, (xx + yy) // 2], -1).astype(np.uint8)
    scene = (96 + 24 * np.sin(xx / 5.0)[..., None] * np.array([1.0, 0.8, 0.6])).astype(np.uint8)
    scene = np.repeat(scene, 1, axis=0)
    for _ in range(12):
        y, x = rng.integers(0, 220, 2)
        h, w = rng.integers(8, 60, 2)
        scene[y:y + h, x:x + w] = rng.integers(0, 256, 3)
    return {"noise": noise, "smooth": smooth, "scene": scene}


def _lanczos_reference(img, size):
    """Antialiased lanczos3 (kernel stretched by in/out when shrinking, weights normalised per
    output pixel, pixel centres at +0.5), in float64 with a dense weight matrix."""
    def matrix(n_in, n_out):
        scale = n_in / n_out
        ks = max(scale, 1.0)
        centre = (np.arange(n_out) + 0.5) * scale
        pos = (np.arange(n_in)[None, :] + 0.5 - centre[:, None]) / ks
        w = np.where(np.abs(pos) < 3, np.sinc(pos) * np.sinc(pos / 3), 0.0)
        return w / w.sum(1, keepdims=True)
    x = np.einsum("oh,hwc->owc", matrix(img.shape[0], size), img.astype(np.float64))
    x = np.einsum("pw,owc->opc", matrix(img.shape[1], size), x)
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def _crop_reference(img, crop_scale=0.9):
    """Bilinear samples of the central sqrt(crop_scale) box (corners on pixel centres, as
    tf.image.crop_and_resize), float64, then x * 255.5 / 255 truncated."""
    h, w = img.shape[:2]
    s = np.sqrt(crop_scale)
    o = (1 - s) / 2
    ys = o * (h - 1) + np.arange(h) * (s * (h - 1) / (h - 1))
    xs = o * (w - 1) + np.arange(w) * (s * (w - 1) / (w - 1))
    y0, x0 = np.floor(ys).astype(int), np.floor(xs).astype(int)
    y1, x1 = np.ceil(ys).astype(int), np.ceil(xs).astype(int)
    fy, fx = (ys - y0)[:, None, None], (xs - x0)[None, :, None]
    f = img.astype(np.float64) / 255
    top = f[y0][:, x0] * (1 - fx) + f[y0][:, x1] * fx
    bot = f[y1][:, x0] * (1 - fx) + f[y1][:, x1] * fx
    return np.trunc(np.clip(top * (1 - fy) + bot * fy, 0, 1) * 255.5).astype(np.uint8)


def _diff(a, b):
    d = np.abs(a.astype(int) - b.astype(int))
    return int(d.max()), float((d > 0).mean())


@pytest.mark.parametrize("name", ["noise", "smooth", "scene"])
def test_lanczos3_resize_matches_a_float64_reference(name):
    img = _images()[name]
    got = O.lanczos3_resize(img, 224)
    assert got.shape == (224, 224, 3) and got.dtype == np.uint8
    worst, frac = _diff(got, _lanczos_reference(img, 224))
    # float32 against float64: only values within rounding distance of .5 may differ, by 1 (a
    # smooth ramp through symmetric weights lands on exact halves often: a few percent there).
    assert worst <= 1 and frac < 0.05, (worst, frac)
    if name == "smooth":
        # PIL's LANCZOS is the same filter in 8-bit fixed point, clipping between its two passes
        # (so not comparable where lanczos overshoots, at edges and in noise): close, not equal.
        pil = np.asarray(Image.fromarray(img).resize((224, 224), Image.Resampling.LANCZOS))
        assert _diff(got, pil)[0] <= 2
    # Weights are normalised: a flat image stays flat; upsizing works too.
    flat = np.full((256, 256, 3), 77, np.uint8)
    assert np.all(O.lanczos3_resize(flat, 224) == 77)
    assert O.lanczos3_resize(img[:64, :64], 96).shape == (96, 96, 3)


@pytest.mark.parametrize("name", ["noise", "smooth", "scene"])
def test_center_crop_matches_a_float64_reference(name):
    img = O.lanczos3_resize(_images()[name], 224)
    got = O.center_crop(img)
    assert got.shape == img.shape and got.dtype == np.uint8
    worst, frac = _diff(got, _crop_reference(img))
    assert worst <= 1 and frac < 0.01, (worst, frac)
    assert not np.array_equal(got, img)
    flat = np.full((224, 224, 3), 200, np.uint8)
    assert np.all(O.center_crop(flat) == 200)


def test_jpeg_roundtrip_is_quality_95_420_with_the_fast_idct():
    img = _images()["scene"]
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=95, subsampling="4:2:0")
    with Image.open(io.BytesIO(buf.getvalue())) as im:
        from PIL import JpegImagePlugin
        assert JpegImagePlugin.get_sampling(im) == 2  # 4:2:0
        islow = np.asarray(im.convert("RGB"))
    got = O.jpeg_roundtrip(img)
    assert got.shape == img.shape and got.dtype == np.uint8 and got.flags["C_CONTIGUOUS"]
    # Same coefficients as PIL's own decode, another IDCT: a few levels apart, and not identical
    # (the fast IDCT is what TensorFlow's decode_image uses; the accurate one is PIL's).
    worst, frac = _diff(got, islow)
    assert 0 < worst <= 16 and frac > 0.01, (worst, frac)
    assert np.abs(got.astype(int) - img.astype(int)).mean() < 3  # quality 95: near the original


def test_libero_image_is_turn_then_jpeg_then_resize_then_crop():
    frame = _images()["scene"]
    turned = np.ascontiguousarray(frame[::-1, ::-1])
    want = O.lanczos3_resize(O.jpeg_roundtrip(turned), 224)
    got = O.libero_image(frame)
    assert np.array_equal(got, want) and got.flags["C_CONTIGUOUS"]
    assert np.array_equal(O.libero_image(frame, crop=True), O.center_crop(want))
    assert O.libero_image(frame, size=64).shape == (64, 64, 3)


# --- TensorFlow itself (make tf-reference) -------------------------------------------------------
# TensorFlow runs in a child process: loaded into this one, it crashes the MuJoCo/EGL renderer
# of every later test (and of the envs' own tests after this file).
_TF_CHILD = """
import os, sys
import numpy as np
sys.path.insert(0, sys.argv[1])
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
import tensorflow as tf
sys.path.insert(0, sys.argv[2])
from test_openvla_image import _images, tf_libero_image
out = {}
for name, frame in _images().items():
    out[name + ".jpeg"], out[name + ".resized"] = tf_libero_image(tf, frame, crop=False)
    out[name + ".cropped"] = tf_libero_image(tf, frame, crop=True)[1]
np.savez(sys.argv[3], **out)
"""


@pytest.fixture(scope="module")
def tf_outputs(tmp_path_factory):
    import os
    import subprocess
    site = O.tf_reference_site()
    if site is None:
        pytest.skip("TensorFlow reference not installed: run `make tf-reference` (274 MB download, ~1 min)")
    path = tmp_path_factory.mktemp("tf") / "tf.npz"
    subprocess.run([sys.executable, "-c", _TF_CHILD, site, os.path.dirname(__file__), str(path)], check=True)
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def tf_libero_image(tf, frame, crop):
    """OpenVLA's code (libero_utils.get_libero_image + resize_image; openvla_utils.get_vla_action
    with center_crop + crop_and_resize), transcribed with its TensorFlow calls."""
    img = frame[::-1, ::-1]
    img = tf.image.encode_jpeg(img)
    img = tf.io.decode_image(img, expand_animations=False, dtype=tf.uint8)
    jpeg = img.numpy()
    img = tf.image.resize(img, (224, 224), method="lanczos3", antialias=True)
    img = tf.cast(tf.clip_by_value(tf.round(img), 0, 255), tf.uint8).numpy()
    if not crop:
        return jpeg, img
    image = tf.image.convert_image_dtype(tf.convert_to_tensor(np.array(Image.fromarray(img).convert("RGB"))), tf.float32)
    image = tf.expand_dims(image, axis=0)
    side = tf.reshape(tf.clip_by_value(tf.sqrt(0.9), 0, 1), shape=(1,))
    off = (1 - side) / 2
    boxes = tf.stack([off, off, off + side, off + side], axis=1)
    image = tf.image.crop_and_resize(image, boxes, tf.range(1), (224, 224))[0]
    image = tf.image.convert_image_dtype(tf.clip_by_value(image, 0, 1), tf.uint8, saturate=True)
    return jpeg, image.numpy()


@pytest.mark.parametrize("name", ["noise", "smooth", "scene"])
def test_parity_with_tensorflow(tf_outputs, name):
    frame = _images()[name]
    jpeg, want = tf_outputs[name + ".jpeg"], tf_outputs[name + ".resized"]
    # JPEG round trip: bit-exact.
    assert np.array_equal(O.jpeg_roundtrip(np.ascontiguousarray(frame[::-1, ::-1])), jpeg)
    # Lanczos3: a few of TensorFlow's weights differ from ours in the last bit (its sine), so a
    # value within ~1e-5 of .5 may round the other way: at most 1 level, on a few values in 10^4.
    got = O.libero_image(frame)
    worst, frac = _diff(got, want)
    assert worst <= 1 and frac < 2e-4, (worst, frac)
    # Center crop: bit-exact on the same input.
    want_crop = tf_outputs[name + ".cropped"]
    assert np.array_equal(O.center_crop(want), want_crop)
    worst, frac = _diff(O.libero_image(frame, crop=True), want_crop)
    assert worst <= 1 and frac < 2e-4, (worst, frac)


def test_the_protocol_is_a_checked_choice_and_builtin_tasks_ignore_it():
    import vla_rl_envs as V
    from vla_rl_envs import libero
    assert libero.PROTOCOLS == ("openvla", "openvla_center_crop", "native")
    assert libero.DEFAULT_PROTOCOL == "openvla"
    for bad in ("tensorflow", "OpenVLA", ""):
        with pytest.raises(ValueError, match="openvla_center_crop"):
            libero.LiberoEnv("libero_spatial/anything", protocol=bad)  # refused before LIBERO is touched
    # The Rust worker passes libero_protocol for every task; the built-in suite ignores it.
    env = V.make("tabletop_goal/lift_blue_can", image_size=32, libero_protocol="openvla")
    assert env.reset(init_state=0)["image"].shape == (32, 32, 3)
