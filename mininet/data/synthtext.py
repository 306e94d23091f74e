"""Synthetic scene text: real words in real TrueType fonts composited onto real photographs.

Each sample is a pure function of ``(seed, index)``: the same generator settings give the same
image and mask on any machine, in any worker, in any order (this is what makes resumed training
exact). A sample is a BGR uint8 image at ``size`` and a uint8 mask (0 background, 1 text,
:data:`IGNORE_INDEX` where a background may hold unlabelled text).

The mask is either ``"box"`` (the warped quad around each word: what ICDAR 2015 and COCO-Text
annotate, so what the model is judged against) or ``"glyph"`` (exact rendered pixels).
"""

from __future__ import annotations

import glob
import io
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, ImageDraw, ImageFont

from mininet.data.icdar2015 import IGNORE_INDEX, icdar_pairs, rasterize_words, read_icdar_gt, read_image

__all__ = ["SynthTextConfig", "SynthTextGenerator", "find_fonts", "load_vocabulary", "load_backgrounds", "video_frames"]

# Fonts that hold symbols or math rather than letters.
_BAD_FONT = re.compile(r"(sym|math|emoji|cmex|cmsy|cmmi|lastresort|nonuni|display)", re.IGNORECASE)


def find_fonts(extra_dirs: list[str] | None = None, system: bool = True) -> list[str]:
    """TrueType/OpenType text fonts: Debian's (/usr/share/fonts) plus, so a pip-only install works,
    the DejaVu and STIX fonts bundled in the matplotlib wheel."""
    dirs = list(extra_dirs or []) + (["/usr/share/fonts", "/usr/local/share/fonts"] if system else [])
    try:
        import matplotlib
        dirs.append(os.path.join(os.path.dirname(matplotlib.__file__), "mpl-data", "fonts", "ttf"))
    except ImportError:
        pass
    fonts = []
    for d in dirs:
        for ext in ("ttf", "otf", "TTF"):
            fonts += glob.glob(os.path.join(d, "**", f"*.{ext}"), recursive=True)
    fonts = sorted({f for f in fonts if not _BAD_FONT.search(os.path.basename(f))})
    # One copy per font name: Debian's DejaVu and matplotlib's would otherwise count twice.
    by_name: dict[str, str] = {}
    for f in fonts:
        by_name.setdefault(os.path.basename(f).lower(), f)
    return sorted(by_name.values())


def load_vocabulary(words_dir: str | Path | None = None, icdar_dir: str | Path | None = None,
                    icdar_ids: set[int] | None = None, words_limit: int | None = None) -> list[str]:
    """Words from real transcriptions: ``icdar2015_words_train/gt.txt`` (its first ``words_limit``
    lines) and the cared-for words of an ICDAR folder (only ``icdar_ids``: keep held-out images out
    of training)."""
    vocab: list[str] = []
    if words_dir and (Path(words_dir) / "gt.txt").is_file():
        lines = (Path(words_dir) / "gt.txt").read_text(encoding="utf-8-sig").splitlines()
        for line in lines[:words_limit]:
            _, _, text = line.partition(",")
            text = text.strip()
            if len(text) >= 2 and text[0] == '"' and text[-1] == '"':
                text = text[1:-1]
            if text and text != "###":
                vocab.append(text)
    if icdar_dir:
        for _, _, gt in icdar_pairs(icdar_dir, icdar_ids):
            vocab += [w.text for w in read_icdar_gt(gt) if not w.ignore and w.text]
    return vocab


@dataclass
class Background:
    image: np.ndarray                    # BGR uint8
    mask: np.ndarray | None = None       # labels if the background is annotated (0/1/IGNORE)


def video_frames(path: Path, count: int) -> list[np.ndarray]:
    """``count`` frames spread evenly over a video (fewer if some cannot be read)."""
    cap = cv2.VideoCapture(str(path))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) or 0
    frames = []
    for k in range(count):
        if n:
            cap.set(cv2.CAP_PROP_POS_FRAMES, int((k + 0.5) * n / count))
        ok, frame = cap.read()
        if ok:
            frames.append(frame)
    cap.release()
    return frames


def _shrink(img: np.ndarray, max_side: int) -> np.ndarray:
    s = max_side / max(img.shape[:2])
    return cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA) if s < 1 else img


def load_backgrounds(sources: list[dict], max_side: int = 1024) -> list[Background]:
    """Backgrounds from a list of ``{"kind": ..., "path": ...}``: ``images`` (a folder of photos),
    ``video`` (``frames`` evenly spaced frames), ``euroc`` (an ASL cam0 folder, ``every``-th frame)
    and ``icdar2015`` (annotated: its words stay labelled, ``###`` stays ignored; ``ids`` restricts)."""
    out: list[Background] = []
    for src in sources:
        kind, path = src.get("kind"), Path(src.get("path", ""))
        if kind == "images":
            files = sorted(p for p in path.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
            out += [Background(_shrink(read_image(p), max_side)) for p in files]
        elif kind == "video":
            if not path.is_file():
                raise ValueError(f"background video not found: {path}")
            out += [Background(_shrink(f, max_side)) for f in video_frames(path, int(src.get("frames", 30)))]
        elif kind == "euroc":
            files = sorted((path / "mav0" / "cam0" / "data").glob("*.png"))[:: int(src.get("every", 5))]
            out += [Background(_shrink(read_image(p), max_side)) for p in files]
        elif kind == "icdar2015":
            from mininet.data.icdar2015 import parse_id_ranges
            ids = src.get("ids")
            ids = parse_id_ranges(ids) if isinstance(ids, str) else ids
            for _, img_p, gt_p in icdar_pairs(path, ids):
                img = read_image(img_p)
                mask = rasterize_words(read_icdar_gt(gt_p), img.shape)
                s = min(1.0, max_side / max(img.shape[:2]))
                if s < 1:
                    img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
                    mask = cv2.resize(mask, (img.shape[1], img.shape[0]), interpolation=cv2.INTER_NEAREST)
                out.append(Background(img, mask))
        else:
            raise ValueError(f"unknown background kind {kind!r}; use images, video, euroc or icdar2015")
    if not out:
        raise ValueError("no background images found in the configured sources")
    return out


def _load_word_crops(words_dir: Path, limit: int) -> list[np.ndarray]:
    files = sorted(words_dir.glob("word_*.png"), key=lambda p: int(re.sub(r"\D", "", p.stem) or 0))[:limit]
    crops = []
    for p in files:
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is not None and min(img.shape[:2]) >= 6:
            crops.append(img)
    return crops


@dataclass
class SynthTextConfig:
    size: tuple[int, int] = (512, 256)          # (W, H) of the emitted sample
    words: tuple[int, int] = (1, 8)             # words per image, inclusive
    height: tuple[float, float] = (6.0, 48.0)   # word height in output pixels (log-uniform)
    real_crop_prob: float = 0.25                # share of words that are real ICDAR word crops
    rotation: float = 12.0                      # degrees, uniform +-
    perspective: float = 0.12                   # corner jitter, fraction of the word height
    outline_prob: float = 0.2
    shadow_prob: float = 0.2
    blur_prob: float = 0.4
    noise_prob: float = 0.5
    lighting_prob: float = 0.4
    jpeg_prob: float = 0.5
    mask: str = "box"                           # "box" or "glyph"
    crop_scale: tuple[float, float] = (0.35, 1.0)  # background crop, fraction of the source


class SynthTextGenerator:
    """Indexable, infinite source of (image, mask) pairs; ``generator[i]`` is deterministic."""

    def __init__(self, backgrounds: list[Background], vocabulary: list[str], fonts: list[str] | None = None,
                 word_crops: list[np.ndarray] | None = None, config: SynthTextConfig | None = None, seed: int = 0):
        self.cfg = config or SynthTextConfig()
        if self.cfg.mask not in ("box", "glyph"):
            raise ValueError(f"synthetic mask must be 'box' or 'glyph', not {self.cfg.mask!r}")
        self.backgrounds = backgrounds
        if not backgrounds:
            raise ValueError("synthetic text needs at least one background")
        self.vocabulary = [w for w in vocabulary if w.strip()] or ["TEXT"]
        self.fonts = fonts if fonts is not None else find_fonts()
        if not self.fonts:
            raise ValueError("no TrueType fonts found (install fonts-dejavu-core or matplotlib)")
        self.word_crops = word_crops or []
        self.seed = int(seed)
        self._font_cache: dict[tuple[int, int], ImageFont.FreeTypeFont] = {}

    @classmethod
    def from_paths(cls, backgrounds: list[dict], words_dir: str | Path | None = None,
                   icdar_dir: str | Path | None = None, icdar_ids: set[int] | None = None,
                   config: SynthTextConfig | None = None, seed: int = 0, words_limit: int | None = None):
        """``words_limit``: use only the first N word crops and transcriptions of ``words_dir``.
        ICDAR 2015's word set lists the cared-for words of training images 1, 2, ... in order, so
        3960 keeps exactly those of images 1-900 (images 901-1000 are the validation set)."""
        words_dir = Path(words_dir) if words_dir else None
        vocab = load_vocabulary(words_dir, icdar_dir, icdar_ids, words_limit)
        crops = _load_word_crops(words_dir, words_limit or 5000) if words_dir and words_dir.is_dir() else []
        config = config or SynthTextConfig()
        # sources a bit larger than the output are enough; bigger ones only slow every crop down
        max_side = max(256, int(2.5 * max(config.size)))
        return cls(load_backgrounds(backgrounds, max_side), vocab, None, crops, config, seed)

    def __len__(self) -> int:  # effectively infinite; a large length keeps samplers happy
        return 2 ** 31 - 1

    def font(self, k: int, px: int) -> ImageFont.FreeTypeFont:
        key = (k, px)
        f = self._font_cache.get(key)
        if f is None:
            if len(self._font_cache) > 2000:
                self._font_cache.clear()
            f = self._font_cache[key] = ImageFont.truetype(self.fonts[k], px)
        return f

    # -- pieces ---------------------------------------------------------------------------------

    def _background(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        W, H = self.cfg.size
        bg = self.backgrounds[int(rng.integers(len(self.backgrounds)))]
        h, w = bg.image.shape[:2]
        # crop with the output aspect ratio, then resize with the contract's INTER_AREA
        lo, hi = self.cfg.crop_scale
        # annotated photos are only cropped a little: their text is already at the judged scale
        s = rng.uniform(lo, hi) if bg.mask is None else rng.uniform(max(lo, min(0.75, hi)), hi)
        cw = min(w, int(round(w * s)))
        ch = min(h, int(round(cw * H / W)))
        if ch > h:
            ch, cw = h, int(round(h * W / H))
        x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
        img = cv2.resize(bg.image[y0:y0 + ch, x0:x0 + cw], (W, H), interpolation=cv2.INTER_AREA)
        if bg.mask is not None:
            mask = cv2.resize(bg.mask[y0:y0 + ch, x0:x0 + cw], (W, H), interpolation=cv2.INTER_NEAREST)
        else:
            mask = np.zeros((H, W), np.uint8)
        if rng.random() < 0.5:
            img, mask = img[:, ::-1], mask[:, ::-1]
        return np.ascontiguousarray(img), np.ascontiguousarray(mask)

    def _word(self, rng: np.random.Generator) -> str:
        r = rng.random()
        if r < 0.08:
            return str(int(rng.integers(0, 10 ** int(rng.integers(1, 6)))))
        word = self.vocabulary[int(rng.integers(len(self.vocabulary)))]
        if r < 0.25:
            word = word.upper()
        elif r < 0.32:
            word = word.lower()
        return word

    def _render(self, rng: np.random.Generator, text: str, height: float):
        """Alpha mask (float32 0..1) of ``text`` with a tight box, font chosen at random."""
        # font sizes on a coarse grid keep the font cache small; the stretch below varies width
        px = max(6, 2 * int(round(height * 0.625)))
        font = self.font(int(rng.integers(len(self.fonts))), px)
        try:
            x0, y0, x1, y1 = font.getbbox(text)
        except Exception:
            return None
        if x1 - x0 < 2 or y1 - y0 < 2:
            return None
        pad = max(2, px // 4)
        canvas = Image.new("L", (x1 - x0 + 2 * pad, y1 - y0 + 2 * pad), 0)
        ImageDraw.Draw(canvas).text((pad - x0, pad - y0), text, fill=255, font=font)
        alpha = np.asarray(canvas, dtype=np.float32) / 255.0
        if alpha.max() < 0.5:  # font lacks these glyphs
            return None
        # optional letter-spacing stretch
        sx = rng.uniform(0.85, 1.25)
        if abs(sx - 1) > 0.05:
            alpha = cv2.resize(alpha, (max(3, int(alpha.shape[1] * sx)), alpha.shape[0]), interpolation=cv2.INTER_LINEAR)
        return alpha, pad

    def _homography(self, rng: np.random.Generator, w: int, h: int, cx: float, cy: float) -> np.ndarray:
        src = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
        a = np.deg2rad(rng.uniform(-self.cfg.rotation, self.cfg.rotation))
        rot = np.float32([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        centred = (src - [w / 2, h / 2]) @ rot.T
        jitter = rng.uniform(-1, 1, (4, 2)).astype(np.float32) * self.cfg.perspective * h
        dst = centred + jitter + [cx, cy]
        return cv2.getPerspectiveTransform(src, dst.astype(np.float32))

    def _text_colour(self, rng: np.random.Generator, local: np.ndarray) -> np.ndarray:
        """A colour that stands out from the local background by luminance (text is made to be read)."""
        mean = float(local.mean()) if local.size else 128.0
        for _ in range(8):
            c = rng.integers(0, 256, 3).astype(np.float32)
            if abs(c.mean() - mean) > 60:
                return c
        return np.full(3, 255.0 if mean < 128 else 0.0, np.float32)

    def _paste(self, rng, img: np.ndarray, mask: np.ndarray, occupied: np.ndarray, alpha: np.ndarray,
               colour_img: np.ndarray | None, pad: int) -> bool:
        """Warp ``alpha`` (and ``colour_img`` if a real crop) onto ``img`` at a free random spot."""
        H, W = mask.shape
        h, w = alpha.shape
        if w >= W * 0.95 or h >= H * 0.95:  # a word taller or wider than the image has no spot
            return False
        cx = rng.uniform(w / 2, W - w / 2)
        cy = rng.uniform(h / 2, H - h / 2)
        M = self._homography(rng, w, h, cx, cy)
        inner = np.float32([[pad, pad], [w - pad, pad], [w - pad, h - pad], [pad, h - pad]])
        quad = cv2.perspectiveTransform(inner[None], M)[0]
        x0, y0 = np.floor(quad.min(0)).astype(int) - 2
        x1, y1 = np.ceil(quad.max(0)).astype(int) + 2
        if x0 < 0 or y0 < 0 or x1 > W or y1 > H:
            return False
        if occupied[y0:y1, x0:x1].any():
            return False
        # warp only into the bounding window to keep this cheap
        T = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], np.float64) @ M
        size = (x1 - x0, y1 - y0)
        a = cv2.warpPerspective(alpha, T, size, flags=cv2.INTER_LINEAR)
        region = img[y0:y1, x0:x1].astype(np.float32)
        if colour_img is not None:
            fg = cv2.warpPerspective(colour_img.astype(np.float32), T, size, flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REPLICATE)
            # feather the crop's edges so its rectangle does not give the game away
            a = cv2.GaussianBlur(a, (0, 0), max(0.6, 0.04 * min(h, w)))
        else:
            colour = self._text_colour(rng, region)
            fg = np.empty_like(region)
            fg[:] = colour
            if rng.random() < self.cfg.shadow_prob:
                shift = np.float32([[1, 0, rng.uniform(-2, 2)], [0, 1, rng.uniform(1, 3)]])
                sh = cv2.warpAffine(a, shift, size) * rng.uniform(0.4, 0.8)
                region = region * (1 - sh[..., None]) + (255 - colour) * 0.2 * sh[..., None]
            if rng.random() < self.cfg.outline_prob:
                k = 3 if h < 30 else 5
                ring = np.clip(cv2.dilate(a, np.ones((k, k), np.uint8)) - a, 0, 1)
                region = region * (1 - ring[..., None]) + (255 - colour) * ring[..., None]
            # per-word gradient of the fill colour
            if rng.random() < 0.3:
                g = np.linspace(rng.uniform(0.7, 1.0), rng.uniform(0.7, 1.0), size[0], dtype=np.float32)
                fg = fg * g[None, :, None]
        a3 = a[..., None]
        img[y0:y1, x0:x1] = np.clip(region * (1 - a3) + fg * a3, 0, 255).astype(np.uint8)
        if self.cfg.mask == "glyph" and colour_img is None:
            mask[y0:y1, x0:x1][a > 0.5] = 1
        else:
            cv2.fillPoly(mask, [np.round(quad).astype(np.int32)], 1)
        occupied[max(0, y0 - 2):y1 + 2, max(0, x0 - 2):x1 + 2] = True
        return True

    def _effects(self, rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
        cfg = self.cfg
        H, W = img.shape[:2]
        if rng.random() < cfg.lighting_prob:
            # a smooth brightness ramp: sun, vignetting, shade
            gx = np.linspace(-1, 1, W, dtype=np.float32)[None, :] * rng.uniform(-0.35, 0.35)
            gy = np.linspace(-1, 1, H, dtype=np.float32)[:, None] * rng.uniform(-0.35, 0.35)
            gain = 1.0 + gx + gy
            img = np.clip(img.astype(np.float32) * gain[..., None], 0, 255).astype(np.uint8)
        if rng.random() < cfg.blur_prob:
            if rng.random() < 0.5:
                s = rng.uniform(0.3, 1.3)
                img = cv2.GaussianBlur(img, (0, 0), s)
            else:  # motion blur, as from a moving drone
                k = int(rng.integers(3, 6))
                kern = np.zeros((k, k), np.float32)
                kern[k // 2, :] = 1.0 / k
                M = cv2.getRotationMatrix2D((k / 2 - 0.5, k / 2 - 0.5), rng.uniform(0, 180), 1.0)
                kern = cv2.warpAffine(kern, M, (k, k))
                kern /= max(kern.sum(), 1e-6)
                img = cv2.filter2D(img, -1, kern)
        if rng.random() < cfg.noise_prob:
            sigma = rng.uniform(2, 9)
            noise = (rng.standard_normal((H, W, 1), dtype=np.float32) * sigma)
            img = np.clip(img.astype(np.float32) + noise, 0, 255).astype(np.uint8)
        if rng.random() < cfg.jpeg_prob:
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(25, 90))])
            if ok:
                img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        return img

    # -- public ---------------------------------------------------------------------------------

    def __getitem__(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        rng = np.random.default_rng([self.seed, int(index)])
        img, mask = self._background(rng)
        img = img.copy()
        occupied = mask > 0  # never paste over labelled text or don't-care regions
        n_words = int(rng.integers(self.cfg.words[0], self.cfg.words[1] + 1))
        lo, hi = np.log(self.cfg.height[0]), np.log(self.cfg.height[1])
        placed = tries = 0
        while placed < n_words and tries < n_words * 3:
            tries += 1
            height = float(np.exp(rng.uniform(lo, hi)))
            if self.word_crops and rng.random() < self.cfg.real_crop_prob:
                crop = self.word_crops[int(rng.integers(len(self.word_crops)))]
                s = height / crop.shape[0]
                cw = max(3, int(round(crop.shape[1] * s)))
                ch = max(3, int(round(height)))
                colour = cv2.resize(crop, (cw, ch), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
                alpha = np.ones((ch, cw), np.float32)
                ok = self._paste(rng, img, mask, occupied, alpha, colour, 0)
            else:
                r = self._render(rng, self._word(rng), height)
                if r is None:
                    continue
                ok = self._paste(rng, img, mask, occupied, r[0], None, r[1])
            placed += int(ok)
        img = self._effects(rng, img)
        return img, mask
