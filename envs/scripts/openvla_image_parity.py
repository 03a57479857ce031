"""How far vla_rl_envs.openvla_image is from OpenVLA's TensorFlow preprocessing on real LIBERO
frames: the first frame (init state 0, after the 10 wait steps) of the first task of each suite,
rendered at 256. Needs `make libero` and `make tf-reference`.

    MUJOCO_GL=egl .venv/bin/python envs/scripts/openvla_image_parity.py [--suites libero_spatial ...]
"""

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
from vla_rl_envs import libero, openvla_image as O  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--suites", nargs="+", default=list(libero.SUITE_NAMES))
    ap.add_argument("--render-to", help=argparse.SUPPRESS)
    args = ap.parse_args()
    site = O.tf_reference_site()
    if site is None:
        sys.exit("TensorFlow reference not installed: run `make tf-reference`")
    if args.render_to:
        frames = {}
        for suite in args.suites:
            name = libero.suites()[suite][0]
            env = libero.make(name, image_size=256, protocol="native")
            env.reset(init_state=0)
            frames[name] = env._raw["agentview_image"].copy()
            env.close()
        np.savez(args.render_to, **{k.replace("/", "|"): v for k, v in frames.items()})
        return
    # TensorFlow and robosuite's EGL renderer in one process crash: render in a child process.
    import subprocess
    import tempfile
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "frames.npz")
        subprocess.run([sys.executable, __file__, "--render-to", path, "--suites", *args.suites], check=True)
        with np.load(path) as z:
            frames = {k.replace("|", "/"): z[k] for k in z.files}
    sys.path.insert(0, site)
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    import tensorflow as tf
    from test_openvla_image import tf_libero_image
    print(f"tensorflow {tf.__version__}; per frame: JPEG round trip, resize, crop vs TensorFlow")
    print("| task | JPEG: differing values | lanczos3 224: max, differing | + center crop: max, differing |")
    print("|---|---|---|---|")
    tot = np.zeros(3)
    n = 0
    for name, frame in frames.items():
        jpeg, want = tf_libero_image(tf, frame, crop=False)
        _, want_crop = tf_libero_image(tf, frame, crop=True)
        mine_jpeg = O.jpeg_roundtrip(np.ascontiguousarray(frame[::-1, ::-1]))
        got, got_crop = O.libero_image(frame), O.libero_image(frame, crop=True)
        dj = (mine_jpeg != jpeg).sum()
        d = np.abs(got.astype(int) - want.astype(int))
        dc = np.abs(got_crop.astype(int) - want_crop.astype(int))
        print(f"| {name} | {dj} of {jpeg.size} | {d.max()}, {(d > 0).sum()} of {d.size} "
              f"| {dc.max()}, {(dc > 0).sum()} of {dc.size} |")
        tot += [dj, (d > 0).sum(), (dc > 0).sum()]
        n += d.size
    print(f"total differing values: JPEG {int(tot[0])}, resized {int(tot[1])} of {n}, cropped {int(tot[2])} of {n}")


if __name__ == "__main__":
    main()
