"""Training and validation sets built from config entries, and class-frequency weights.

A training sample is a pure function of ``(seed, index)``: which source it comes from, which item,
and every augmentation draw. The training loop asks for indices ``it * batch + k``, so a resumed
run (or any rank under DDP) sees exactly the samples an uninterrupted run would have seen.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch.utils.data import Dataset

from edge.contract import preprocess
from mininet.data.augment import AugmentConfig, augment
from mininet.data.icdar2015 import IGNORE_INDEX, IcdarFolder, parse_id_ranges

__all__ = ["Source", "build_source", "MixtureDataset", "median_frequency_weights", "SOURCE_KINDS", "UnlabelledFrames",
           "WithTeacher"]

SOURCE_KINDS = ("icdar2015", "synthetic", "cocotext", "cityscapes", "frames")


class Source(Protocol):
    def __len__(self) -> int: ...
    def __getitem__(self, k: int) -> tuple[np.ndarray, np.ndarray]: ...


def _ids(spec) -> set[int] | None:
    if spec is None or isinstance(spec, (set, frozenset)):
        return spec
    if isinstance(spec, (list, tuple)):
        return {int(v) for v in spec}
    return parse_id_ranges(str(spec))


def _path(spec: dict, key: str) -> Path:
    if key not in spec:
        raise ValueError(f"data source {spec.get('kind')!r} needs {key!r}")
    return Path(spec[key])


class UnlabelledFrames:
    """Real frames with no labels (every pixel ignored): material for a teacher's targets, e.g.
    drone video, EuRoC and aerial photos. ``sources`` is a list like the synthetic backgrounds'."""

    def __init__(self, sources: list[dict], max_side: int = 1024):
        from mininet.data.synthtext import load_backgrounds

        self.images = [b.image for b in load_backgrounds(sources, max_side)]

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        image = self.images[k]
        return image, np.full(image.shape[:2], IGNORE_INDEX, np.uint8)


class WithTeacher:
    """A finite source whose masks gain a second channel: the teacher's target for that image."""

    def __init__(self, source: Source, targets: list[np.ndarray]):
        if len(targets) != len(source):
            raise ValueError(f"WithTeacher: {len(targets)} targets for {len(source)} items")
        self.source, self.targets = source, targets

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        image, mask = self.source[k]
        return image, np.dstack([mask, self.targets[k]])


def build_source(spec: dict[str, Any], size: tuple[int, int] = (512, 256), teacher=None) -> Source:
    """A source from one config entry (``kind`` plus its options; paths already resolved).

    ``teacher`` (a :class:`mininet.data.teacher.TeacherTargets`) is attached to entries that say
    ``teacher = true``; their targets are computed (or read from its cache) here, once."""
    source = _build_source(spec, size)
    if not spec.get("teacher"):
        return source
    if teacher is None:
        raise ValueError(f"data source {spec.get('kind')!r} asks for teacher targets but the recipe has no "
                         f"[teacher] cache (set teacher.cache)")
    if len(source) >= 2 ** 31 - 1:
        raise ValueError(f"data source {spec.get('kind')!r} is generated on the fly; teacher targets need a "
                         f"finite set of real images")
    from mininet.data.teacher import _progress_printer

    n = len(source)
    name = f"{spec.get('kind')} {spec.get('path') or ''} {spec.get('ids') or ''}".strip()
    targets = teacher.targets((source[k][0] for k in range(n)), n, _progress_printer(name))
    return WithTeacher(source, targets)


def _build_source(spec: dict[str, Any], size: tuple[int, int]) -> Source:
    kind = spec.get("kind")
    if kind == "frames":
        if not spec.get("sources"):
            raise ValueError("data source 'frames' needs a 'sources' list (videos, image folders, EuRoC)")
        return UnlabelledFrames(spec["sources"])
    if kind == "icdar2015":
        return IcdarFolder(_path(spec, "path"), _ids(spec.get("ids")), cache=bool(spec.get("cache", True)))
    if kind == "cocotext":
        from mininet.data.cocotext import CocoText
        return CocoText(_path(spec, "annotations"), _path(spec, "images"), spec.get("split", "train"))
    if kind == "cityscapes":
        from mininet.data.cityscapes import Cityscapes
        return Cityscapes(_path(spec, "path"), spec.get("split", "train"))
    if kind == "synthetic":
        from mininet.data.synthtext import SynthTextConfig, SynthTextGenerator
        opts = dict(spec.get("synth", {}))
        unknown = set(opts) - set(SynthTextConfig.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown synthetic option(s): {', '.join(sorted(unknown))}")
        for k in ("size", "words", "height", "crop_scale"):
            if k in opts:
                opts[k] = tuple(opts[k])
        opts.setdefault("size", tuple(size))
        backgrounds = spec.get("backgrounds")
        if not backgrounds:
            raise ValueError("synthetic source needs a 'backgrounds' list")
        return SynthTextGenerator.from_paths(
            backgrounds, words_dir=spec.get("words_dir"), words_limit=spec.get("words_limit"),
            icdar_dir=spec.get("vocab_icdar"),
            icdar_ids=_ids(spec.get("vocab_ids")), config=SynthTextConfig(**opts), seed=int(spec.get("seed", 0)))
    raise ValueError(f"unknown data source kind {kind!r}; use one of {', '.join(SOURCE_KINDS)}")


class MixtureDataset(Dataset):
    """Weighted mixture of sources, augmented and preprocessed to the input contract.

    Returns (float32 CHW tensor, int64 HW label tensor) at ``size``.
    """

    def __init__(self, sources: list[Source], weights: list[float], size: tuple[int, int],
                 augment_cfg: AugmentConfig, seed: int = 0, length: int = 2 ** 31 - 1,
                 crop: tuple[int, int] | None = None, teacher: bool = False):
        if not sources or len(sources) != len(weights):
            raise ValueError("MixtureDataset: need one weight per source")
        w = np.asarray(weights, np.float64)
        if (w < 0).any() or w.sum() <= 0:
            raise ValueError("MixtureDataset: weights must be non-negative and not all zero")
        self.sources, self.p = sources, w / w.sum()
        self.size, self.aug, self.seed, self.length = tuple(size), augment_cfg, int(seed), length
        # with a teacher, every sample carries its target as a second mask channel (NO_TEACHER
        # where its source has none), so batches from mixed sources stack
        self.teacher = bool(teacher)
        # Training on random crops of the input-size image keeps the scale the model will see at
        # run time while costing a fraction of a full-size forward/backward pass.
        self.crop = tuple(crop) if crop else None
        if self.crop and (self.crop[0] > self.size[0] or self.crop[1] > self.size[1]):
            raise ValueError(f"crop {self.crop} is larger than the input size {self.size}")

    def __len__(self) -> int:
        return self.length

    def sample(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Augmented BGR uint8 image and uint8 mask at the input size."""
        rng = np.random.default_rng([self.seed, 7, int(index)])
        s = int(rng.choice(len(self.sources), p=self.p))
        src = self.sources[s]
        n = len(src)
        item = int(rng.integers(n)) if n < 2 ** 31 - 1 else int(rng.integers(2 ** 62))
        image, mask = src[item]
        if self.teacher and mask.ndim == 2:
            from mininet.data.teacher import NO_TEACHER
            mask = np.dstack([mask, np.full(mask.shape, NO_TEACHER, np.uint8)])
        if self.crop and (image.shape[1], image.shape[0]) == self.crop:
            # generated at training scale already (synthetic sources are built at the crop size)
            return augment(image, mask, self.crop, rng, self.aug)
        image, mask = augment(image, mask, self.size, rng, self.aug)
        if self.crop and self.crop != self.size:
            cw, ch = self.crop
            x0 = int(rng.integers(0, self.size[0] - cw + 1))
            y0 = int(rng.integers(0, self.size[1] - ch + 1))
            image, mask = image[y0:y0 + ch, x0:x0 + cw], mask[y0:y0 + ch, x0:x0 + cw]
        return np.ascontiguousarray(image), np.ascontiguousarray(mask)

    def __getitem__(self, index: int):
        """(input, labels) or, with a teacher, (input, labels, uint8 teacher target)."""
        image, mask = self.sample(index)
        x = torch.from_numpy(preprocess(image, None)[0])
        if self.teacher:
            return x, torch.from_numpy(mask[..., 0].astype(np.int64)), torch.from_numpy(np.ascontiguousarray(mask[..., 1]))
        return x, torch.from_numpy(mask.astype(np.int64))


def median_frequency_weights(masks, num_classes: int, power: float) -> np.ndarray:
    """SegNet's median-frequency balancing smoothed by the paper's power: w_c = (f_med / f_c)^i.

    f_c = pixels of class c / pixels of the images in which c appears (ignore excluded). A class
    never seen gets weight 1; power 0 gives all ones.
    """
    count = np.zeros(num_classes, np.float64)
    present_total = np.zeros(num_classes, np.float64)
    for m in masks:
        m = np.asarray(m)
        valid = m[m != IGNORE_INDEX].astype(np.int64)
        if valid.size == 0:
            continue
        c = np.bincount(valid, minlength=num_classes)[:num_classes].astype(np.float64)
        count += c
        present_total[c > 0] += valid.size
    freq = np.where(present_total > 0, count / np.maximum(present_total, 1), 0.0)
    seen = freq > 0
    w = np.ones(num_classes, np.float64)
    if seen.any() and power != 0:
        med = np.median(freq[seen])
        w[seen] = (med / freq[seen]) ** power
    return w.astype(np.float32)
