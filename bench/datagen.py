"""Synthetic scene-text throughput at 512x256 on one core, side by side with what training eats.

Prints images/s of the generator alone (one process, one OpenCV thread) and, in the same run,
the samples/s one MiniNet training step consumes at the same size, so the ratio says whether
generation can starve training. Needs ../shared/data (real backgrounds, word crops, vocabulary).

    python bench/datagen.py [--seconds 20] [--size 512x256] [--batch 8]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
sys.path.insert(0, str(REPO))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="time per measurement")
    ap.add_argument("--size", default="512x256")
    ap.add_argument("--batch", type=int, default=8, help="training batch for the side-by-side step")
    args = ap.parse_args()
    if not (SHARED / "icdar2015_words_train").is_dir():
        print(f"bench/datagen.py: shared data not found at {SHARED}", file=sys.stderr)
        return 2
    import torch
    from mininet.data.synthtext import SynthTextConfig, SynthTextGenerator
    from mininet.models import MiniNet

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    w, h = (int(v) for v in args.size.lower().split("x"))
    t0 = time.perf_counter()
    gen = SynthTextGenerator.from_paths(
        [{"kind": "video", "path": str(SHARED / "videos" / "pexels_sample_video_for_motion.mp4"), "frames": 40},
         {"kind": "video", "path": str(SHARED / "videos" / "intel_car-detection.mp4"), "frames": 20},
         {"kind": "euroc", "path": str(SHARED / "euroc_v1_01_micro"), "every": 5},
         {"kind": "images", "path": str(SHARED / "drone_aerial_brighton_beach" / "images_2000px")},
         {"kind": "icdar2015", "path": str(SHARED / "icdar2015"), "ids": "1-190"}],
        words_dir=SHARED / "icdar2015_words_train", icdar_dir=SHARED / "icdar2015", icdar_ids=set(range(1, 191)),
        config=SynthTextConfig(size=(w, h)), seed=0)
    setup = time.perf_counter() - t0
    for i in range(10):  # warm the font cache
        gen[i]

    def rate(fn, seconds):
        n, t = 0, time.perf_counter()
        while time.perf_counter() - t < seconds:
            fn(n)
            n += 1
        return n / (time.perf_counter() - t)

    model = MiniNet(2)
    opt = torch.optim.Adam(model.parameters(), 1e-3)
    x = torch.randn(args.batch, 3, h, w)
    y = torch.randint(0, 2, (args.batch, h, w))

    def step(_):
        loss = torch.nn.functional.cross_entropy(model(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()

    step(0)
    # alternate the two measurements so drifting machine load hits both alike
    gen_rates, train_rates = [], []
    for _ in range(2):
        gen_rates.append(rate(lambda i: gen[1000 + i], args.seconds / 2))
        train_rates.append(args.batch * rate(step, args.seconds / 2))
    g = sum(gen_rates) / len(gen_rates)
    t = sum(train_rates) / len(train_rates)
    from edge.host_cpu import host_cpu, host_line

    print(f"bench/datagen.py: host {host_line()}", file=sys.stderr)
    print(json.dumps({
        "host": host_cpu(), "size": f"{w}x{h}", "generator_images_per_s_one_core": round(g, 1),
        "training_samples_per_s_one_core": round(t, 1), "generator_over_training": round(g / t, 2),
        "target_images_per_s": 30, "setup_s": round(setup, 1), "fonts": len(gen.fonts),
        "vocabulary": len(gen.vocabulary), "word_crops": len(gen.word_crops), "backgrounds": len(gen.backgrounds),
    }, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
