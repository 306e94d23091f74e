"""Write ICDAR 2015 test-split images 1-200 as icdar2015_train's images were stored: resized to
960x640, then to 768x432, JPEG q90, quads x0.6 (../shared/data/README.md). A diagnostic of the
v2.5 test look: does the heavier teacher's model prefer that processing? (README.md here.)

    python models/mininet-text/training/v2.5/degrade_icdar2015.py ../shared/data/icdar2015 /tmp/icdar2015-degraded
"""

import sys
from pathlib import Path

import cv2

from mininet.data.icdar2015 import read_icdar_gt


def main(src: str, dst: str, ids: range = range(1, 201)) -> None:
    s, d = Path(src), Path(dst)
    (d / "images").mkdir(parents=True, exist_ok=True)
    (d / "gt").mkdir(parents=True, exist_ok=True)
    for i in ids:
        image = cv2.imread(str(s / "images" / f"img_{i}.jpg"))
        if image is None:
            sys.exit(f"degrade_icdar2015: cannot read {s / 'images' / f'img_{i}.jpg'}")
        image = cv2.resize(image, (960, 640), interpolation=cv2.INTER_AREA)
        image = cv2.resize(image, (768, 432), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(d / "images" / f"img_{i}.jpg"), image, [cv2.IMWRITE_JPEG_QUALITY, 90])
        lines = [",".join([str(round(int(v) * 0.6)) for v in w.quad.ravel()] + [w.text])
                 for w in read_icdar_gt(s / "gt" / f"gt_img_{i}.txt")]
        (d / "gt" / f"gt_img_{i}.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__.strip().splitlines()[-1].strip())
    main(sys.argv[1], sys.argv[2])
