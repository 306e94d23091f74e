"""Do the validation (or test) images show the same places as the training images?

For each query image, the training image with the most ORB matches consistent with one
homography (ratio test 0.75, RANSAC 5 px, 400 features at 640x360): two photos of one sign or
shop front share tens to hundreds of such inliers, unrelated photos under 10. The control is a
degraded copy of each of ICDAR test images 1-40 (degrade_icdar2015.py), which must find its own
original among images 1-200.

    python models/mininet-text/training/v2.5/degrade_icdar2015.py ../shared/data/icdar2015 /tmp/icdar2015-degraded
    python models/mininet-text/training/v2.5/scene_overlap.py ../shared/data /tmp/icdar2015-degraded
"""

import sys
from pathlib import Path

import cv2
import numpy as np

cv2.setNumThreads(1)  # one process, no fork: OpenCV's pool and fork deadlock
ORB = cv2.ORB_create(400)
MATCHER = cv2.BFMatcher(cv2.NORM_HAMMING)


def features(path: Path):
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        sys.exit(f"scene_overlap: cannot read {path}")
    image = cv2.resize(image, (640, 360), interpolation=cv2.INTER_AREA)
    keys, desc = ORB.detectAndCompute(image, None)
    return np.float32([k.pt for k in keys]), desc


def inliers(a, b) -> int:
    if a[1] is None or b[1] is None:
        return 0
    good = [m[0] for m in MATCHER.knnMatch(a[1], b[1], k=2) if len(m) == 2 and m[0].distance < 0.75 * m[1].distance]
    if len(good) < 8:
        return 0
    src = a[0][[m.queryIdx for m in good]]
    dst = b[0][[m.trainIdx for m in good]]
    _, mask = cv2.findHomography(src, dst, cv2.RANSAC, 5.0)
    return 0 if mask is None else int(mask.sum())


def best(query, pool) -> tuple[int, int]:
    scores = [inliers(query, p) for p in pool]
    j = int(np.argmax(scores))
    return scores[j], j


def main(data: str, degraded: str) -> None:
    d = Path(data)
    train = [features(d / "icdar2015_train" / "images" / f"img_{i}.jpg") for i in range(1, 901)]
    test_train = [features(d / "icdar2015" / "images" / f"img_{i}.jpg") for i in range(1, 201)]
    found = [best(features(Path(degraded) / "images" / f"img_{i}.jpg"), test_train) for i in range(1, 41)]
    print("control: a degraded copy of test images 1-40 finds its original: %d/40, median %d inliers"
          % (sum(j == i for i, (_, j) in enumerate(found)), np.median([s for s, _ in found])))
    pool = train + test_train
    for name, folder, ids in (("validation icdar2015_train 901-1000", "icdar2015_train", range(901, 1001)),
                              ("test icdar2015 201-250", "icdar2015", range(201, 251))):
        r = [best(features(d / folder / "images" / f"img_{i}.jpg"), pool) for i in ids]
        s = np.array([x for x, _ in r])
        print(f"{name} against the 1100 training images: best-match inliers median {int(np.median(s))}; "
              f">= 20: {(s >= 20).sum()}/{len(s)}; >= 40: {(s >= 40).sum()}; >= 80: {(s >= 80).sum()}")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__.strip().splitlines()[-1].strip())
    main(sys.argv[1], sys.argv[2])
