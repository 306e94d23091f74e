"""Word sizes at the model's 512x256 input, per ICDAR 2015 split that may be read (never test
201-250): a diagnostic of this folder's test look (README.md). '###' words are left out, as
edge-eval-seg's rule ignores them; a word's height is the mean of its quad's two shorter sides.

    python models/mininet-text/training/v2.6/word_sizes.py
"""

from pathlib import Path

import cv2
import numpy as np

from mininet.data.icdar2015 import icdar_pairs, read_icdar_gt, read_image

SPLITS = (("../shared/data/icdar2015_train", range(1, 901)),
          ("../shared/data/icdar2015_train", range(901, 1001)),
          ("../shared/data/icdar2015", range(1, 201)))


def word_sizes(folder: Path, ids: range, size=(512, 256)) -> tuple[np.ndarray, np.ndarray]:
    """(heights in input pixels, areas in input pixels) of the cared-for words."""
    heights, areas = [], []
    for _, image_path, gt_path in icdar_pairs(folder, set(ids)):
        image = read_image(image_path)
        scale = np.array([size[0] / image.shape[1], size[1] / image.shape[0]])
        for word in read_icdar_gt(gt_path):
            if word.text == "###":
                continue
            q = word.quad.reshape(4, 2).astype(np.float64) * scale
            sides = [np.linalg.norm(q[(k + 1) % 4] - q[k]) for k in range(4)]
            heights.append(min((sides[0] + sides[2]) / 2, (sides[1] + sides[3]) / 2))
            areas.append(cv2.contourArea(q.astype(np.float32)))
    return np.array(heights), np.array(areas)


def main() -> None:
    for folder, ids in SPLITS:
        try:
            h, a = word_sizes(Path(folder), ids)
        except ValueError as e:  # a missing folder or image, in one line
            raise SystemExit(f"word_sizes: {e}") from None
        print(f"{Path(folder).name} {ids.start}-{ids.stop - 1}: {len(h)} words ({len(h) / len(ids):.1f} per image), "
              f"median height {np.median(h):.1f} px, text pixels per image {a.sum() / len(ids):.0f}, "
              f"words under 6 px {np.mean(h < 6) * 100:.0f} %, text pixels in words under 10 px "
              f"{a[h < 10].sum() / a.sum() * 100:.1f} %")


if __name__ == "__main__":
    main()
