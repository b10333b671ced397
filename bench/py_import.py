"""The peer baseline for `pve bench import`: the same ROS 2 bag read the usual Python way
(mcap + mcap-ros2-support's decoder), JPEG decoded by Pillow (libjpeg-turbo) with its DCT
scaling (`draft`), centre-cropped and resized with Pillow's box (area) filter to SIZE x SIZE,
in WORKERS processes. Prints frames/s from opening the bag to holding every frame.

    .venv/bin/python bench/py_import.py BAG.mcap --size 64 --workers 2
"""
import argparse
import io
import time
from multiprocessing import Pool

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from PIL import Image

SIZE = 64


def frame(data):
    img = Image.open(io.BytesIO(data))
    w, h = img.size
    s = min(w, h)
    # The largest DCT reduction that keeps the crop at least SIZE pixels.
    scale = 1
    while scale < 8 and s // (scale * 2) >= SIZE:
        scale *= 2
    img.draft("RGB", (w // scale, h // scale))
    f = img.size[0] / w
    box = ((w - s) / 2 * f, (h - s) / 2 * f, (w + s) / 2 * f, (h + s) / 2 * f)
    return np.asarray(img.convert("RGB").resize((SIZE, SIZE), Image.BOX, box=box)).tobytes()


def init(size):
    global SIZE
    SIZE = size


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("bag")
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--topic", default="/camera/image_raw/compressed")
    a = ap.parse_args()
    with Pool(a.workers, initializer=init, initargs=(a.size,)) as pool:
        pool.map(init, [a.size] * a.workers)  # workers started before the clock
        t = time.perf_counter()
        with open(a.bag, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            jpegs = [bytes(m.data) for _, _, _, m in reader.iter_decoded_messages(topics=[a.topic])]
        frames = pool.map(frame, jpegs, chunksize=64)
        elapsed = time.perf_counter() - t
    assert all(len(x) == a.size * a.size * 3 for x in frames)
    print(f"{len(frames)} frames, {a.workers} workers: {len(frames) / elapsed:.0f} frames/s")


if __name__ == "__main__":
    main()
