"""How well the teacher's cached targets match the ground truth, split by split.

The teacher (PP-OCRv4 det at its own size, ``[teacher]`` of the recipe) gives each training image a
soft word mask (``mininet.data.teacher``). Scored against the word quads by edge-eval-seg's rule
(its boxes' pixels, ``###`` ignored, pixels summed), per split: training images 1-900, the
validation images 901-1000 (not in the cache: computed into ``CACHE``), test images 1-200.

    python models/mininet-text/training/teacher-fit/teacher_fit.py [CACHE] [DATA]

CACHE defaults to a copy of the recipe's cache folder (copy ``runs/teacher-cache`` there first to
reuse it), DATA to ../shared/data.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[4]
sys.path.insert(0, str(REPO))

from mininet.data.icdar2015 import IcdarFolder, parse_id_ranges  # noqa: E402
from mininet.data.teacher import teacher_from_config  # noqa: E402
from mininet.evaluation import SegmentationMetrics, binary_scores  # noqa: E402
from mininet.train.config import load_config  # noqa: E402

SPLITS = [("icdar2015_train", "1-900", "training"), ("icdar2015_train", "901-1000", "validation"),
          ("icdar2015", "1-200", "training (test split)")]


def main() -> int:
    cache = sys.argv[1] if len(sys.argv) > 1 else "/tmp/teacher-fit-cache"
    data = Path(sys.argv[2]) if len(sys.argv) > 2 else REPO.parent / "shared" / "data"
    tcfg = dict(load_config(REPO / "configs" / "mininet-text-v2.toml")["teacher"], cache=cache)
    teacher = teacher_from_config(tcfg)
    print(f"teacher {teacher.describe()}")
    for folder, ids, role in SPLITS:
        images = IcdarFolder(data / folder, parse_id_ranges(ids))
        counts = np.zeros(3, np.int64)
        for k in range(len(images)):
            image, gt = images[k]
            m = SegmentationMetrics(2)
            m.update((teacher.target(image) > 0).astype(np.uint8), gt)
            b = m.binary(1)
            counts += (b["tp"], b["fp"], b["fn"])
        s = binary_scores(*(int(v) for v in counts))
        print(f"{folder} {ids} ({role}, {len(images)} images): teacher IoU {s['iou']:.2f} "
              f"(P {s['precision']:.2f} / R {s['recall']:.2f})", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
