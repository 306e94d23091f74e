"""Do the validation (or test) images show the same places as the training images?

For each query image, the training image with the most ORB matches that fit one epipolar
geometry, as the project recognises places (`edge.evaluation.place`): the 30 training images
nearest by ORB bag of words (a 256-word vocabulary of the training images), then its same-place
test on each (`GeometricCheck`: 500 features at 640 px, ratio 0.8, RANSAC 1 px; 20 inliers
separate views of one place from other places). The
control is a degraded copy of each of ICDAR test images 1-40 (degrade_icdar2015.py), which must
find its own original among images 1-200.

    python models/mininet-text/training/v2.5/degrade_icdar2015.py ../shared/data/icdar2015 /tmp/icdar2015-degraded
    python models/mininet-text/training/v2.5/scene_overlap.py ../shared/data /tmp/icdar2015-degraded
"""

import sys
from pathlib import Path

import cv2
import numpy as np

from edge.evaluation.place import GeometricCheck, OrbVocabulary

cv2.setNumThreads(1)  # one process: OpenCV's thread pool and a forked pool deadlock


def main(data: str, degraded: str) -> None:
    d = Path(data)
    paths = ([d / "icdar2015_train" / "images" / f"img_{i}.jpg" for i in range(1, 901)]
             + [d / "icdar2015" / "images" / f"img_{i}.jpg" for i in range(1, 201)])
    n_train = len(paths)
    controls = [Path(degraded) / "images" / f"img_{i}.jpg" for i in range(1, 41)]
    queries = {"validation icdar2015_train 901-1000": [d / "icdar2015_train" / "images" / f"img_{i}.jpg" for i in range(901, 1001)],
               "test icdar2015 201-250": [d / "icdar2015" / "images" / f"img_{i}.jpg" for i in range(201, 251)]}
    paths += controls + [p for q in queries.values() for p in q]
    orb = OrbVocabulary()
    feats = []
    for p in paths:
        image = cv2.imread(str(p))
        if image is None:
            sys.exit(f"scene_overlap: cannot read {p}")
        feats.append(orb.features(image))
    orb.fit([des for _, des in feats[:n_train]])
    vecs = np.stack([orb.vector(des) for _, des in feats])
    check = GeometricCheck(feats.__getitem__)

    def best(q: int, pool: range, shortlist: int = 30) -> tuple[int, int]:
        near = [pool[j] for j in np.argsort(-(vecs[pool.start:pool.stop] @ vecs[q]))[:shortlist]]
        scores = [check.inliers(q, t) for t in near]
        j = int(np.argmax(scores))
        return scores[j], near[j]

    found = [best(n_train + k, range(900, 1100)) for k in range(len(controls))]
    print("control: a degraded copy of test images 1-40 finds its original: %d/40, median %d inliers"
          % (sum(j == 900 + k for k, (_, j) in enumerate(found)), np.median([s for s, _ in found])))
    q = n_train + len(controls)
    for name, ps in queries.items():
        s = np.array([best(q + k, range(n_train))[0] for k in range(len(ps))])
        q += len(ps)
        print(f"{name} against the 1100 training images: best-match inliers median {int(np.median(s))}; "
              f">= {check.min_inliers}: {(s >= check.min_inliers).sum()}/{len(s)}; >= 40: {(s >= 40).sum()}; >= 80: {(s >= 80).sum()}")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__.strip().splitlines()[-1].strip())
    main(sys.argv[1], sys.argv[2])
