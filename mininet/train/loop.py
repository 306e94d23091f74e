"""The training loop: one process, or one of N under ``torchrun`` (DDP, gloo on CPU, NCCL on CUDA).

Resume is exact: the checkpoint holds model, optimizer, LR schedule, torch RNG and iteration, and
samples are a function of their global index (see mininet.data.datasets), so stopping at
iteration k and resuming gives the same weights as never stopping.
"""

from __future__ import annotations

import inspect
import json
import math
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Sampler

from edge.contract import preprocess
from mininet.checkpoint import config_hash, read_checkpoint, release_checkpoint, save_checkpoint
from mininet.data.augment import AugmentConfig
from mininet.data.datasets import MixtureDataset, build_source, median_frequency_weights
from mininet.data.icdar2015 import IGNORE_INDEX
from mininet.evaluation import SegmentationMetrics
from mininet.models import MODELS, get_model
from mininet.train.losses import distillation_loss, segmentation_loss

__all__ = ["train", "poly_lr", "validate", "hardware_description"]


def poly_lr(it: int, iterations: int, lr: float, lr_min: float, power: float) -> float:
    """The paper's polynomial decay, stepped per iteration: (lr - min)(1 - it/N)^p + min."""
    frac = min(1.0, it / max(1, iterations))
    return (lr - lr_min) * (1.0 - frac) ** power + lr_min


class _IndexSampler(Sampler):
    """Global sample indices for iterations [start, stop) of this rank's share of each batch."""

    def __init__(self, start: int, stop: int, batch: int, rank: int, world: int):
        self.start, self.stop, self.batch, self.rank, self.world = start, stop, batch, rank, world

    def __len__(self) -> int:
        return max(0, self.stop - self.start) * self.batch

    def __iter__(self):
        for it in range(self.start, self.stop):
            base = it * self.batch * self.world + self.rank * self.batch
            yield from range(base, base + self.batch)


def _labels(mask: np.ndarray) -> np.ndarray:
    """The label channel of a sample's mask (a second channel holds teacher targets)."""
    return mask[..., 0] if mask.ndim == 3 else mask


def _teacher(config: dict, distill_weight: float, num_classes: int):
    """The recipe's distillation teacher (``[teacher]`` + ``train.distill_weight``), or None."""
    from mininet.data.teacher import teacher_from_config

    sources = config["data"]["train"]
    if distill_weight < 0:
        raise ValueError(f"train.distill_weight must be >= 0, got {distill_weight}")
    if not distill_weight:
        return None
    if num_classes != 2:
        raise ValueError("train.distill_weight: the PP-OCRv4 teacher only distils text/background models")
    teacher = teacher_from_config(config.get("teacher") or {})
    if teacher is None:
        raise ValueError("train.distill_weight > 0 needs a teacher cache folder (teacher.cache)")
    if not any(s.get("teacher") for s in sources):
        raise ValueError("train.distill_weight > 0 but no [[data.train]] source sets teacher = true")
    return teacher


def hardware_description(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {torch.get_num_threads()} torch threads"


def _model_options(mcfg: dict) -> dict:
    """Training-time architecture options from [model]: ``dropout`` (None keeps the architecture's
    rate; dropout is off at inference, so checkpoints stay interchangeable)."""
    if mcfg.get("dropout") is None:
        return {}
    rate = float(mcfg["dropout"])
    if not 0.0 <= rate < 1.0:
        raise ValueError(f"model.dropout must be in [0, 1), got {rate}")
    builder = MODELS.get(str(mcfg["arch"]).lower())
    if builder is not None and "dropout" not in inspect.signature(builder).parameters:
        raise ValueError(f"model.dropout is not an option of {mcfg['arch']}")
    return {"dropout": rate}


@torch.no_grad()
def validate(model: torch.nn.Module, source, size: tuple[int, int], num_classes: int, device,
             limit: int = 0, class_names: list[str] | None = None) -> dict[str, Any]:
    """Same protocol as ``edge-eval-seg``: predict at the input size, resize the labels back to the
    image's own size (nearest), accumulate over the whole set."""
    import cv2
    was_training = model.training
    model.eval()
    metrics = SegmentationMetrics(max(2, num_classes))
    n = len(source) if not limit else min(limit, len(source))
    for k in range(n):
        image, mask = source[k]
        x = torch.from_numpy(preprocess(image, size)).to(device)
        pred = model(x).argmax(1)[0].to("cpu", torch.uint8).numpy()
        pred = cv2.resize(pred, (image.shape[1], image.shape[0]), interpolation=cv2.INTER_NEAREST)
        metrics.update(pred, mask)
    model.train(was_training)
    out = metrics.summary(class_names)
    out["images"] = n
    return {k: (round(v, 3) if isinstance(v, float) else v) for k, v in out.items()}


class WeightAverage:
    """Exponential moving average of the weights (``train.ema_decay``; 0 = off, the paper's recipe).

    With batches of 8 on a CPU the weights wander from step to step (validation IoU on 10 images
    moved by ±6 points between checkpoints 500 iterations apart); the average is the steadier
    model, so it is what validation scores and what the checkpoint ships as ``model``. The decay
    warms up as min(d, (1 + k) / (10 + k)) so early averages are not dominated by the start."""

    def __init__(self, model: torch.nn.Module, decay: float, state: dict | None = None):
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"train.ema_decay must be in [0, 1), not {decay}")
        self.enabled = decay > 0
        self.decay = decay
        self._model = model
        self._eval: torch.nn.Module | None = None
        self._avg = {k: v.detach().clone() for k, v in (state or model.state_dict()).items()} if self.enabled else {}

    @torch.no_grad()
    def update(self, step: int) -> None:
        if not self.enabled:
            return
        d = min(self.decay, (1 + step) / (10 + step))
        for k, v in self._model.state_dict().items():
            if v.dtype.is_floating_point:
                self._avg[k].mul_(d).add_(v.detach(), alpha=1 - d)
            else:
                self._avg[k].copy_(v)

    def state_dict(self) -> dict:
        return {k: v.clone() for k, v in self._avg.items()}

    def model(self) -> torch.nn.Module:
        if self._eval is None:
            import copy
            self._eval = copy.deepcopy(self._model)
        self._eval.load_state_dict(self._avg)
        return self._eval


def _plot(log_path: Path, png_path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    train_pts: dict[int, float] = {}
    val_pts: dict[int, float] = {}
    key = "iou"
    for line in log_path.read_text().splitlines():
        try:
            r = json.loads(line)
        except json.JSONDecodeError:
            continue
        if r.get("kind") == "train":
            train_pts[r["iteration"]] = r["loss"]
        elif r.get("kind") == "val":
            key = "iou" if "iou" in r else "miou"
            val_pts[r["iteration"]] = r.get(key, 0.0)
    if not train_pts:
        return
    fig, ax = plt.subplots(figsize=(7, 4))
    its = sorted(train_pts)
    loss = np.array([train_pts[i] for i in its])
    ax.plot(its, loss, color="tab:blue", alpha=0.3, lw=0.8)
    if len(loss) >= 10:
        k = max(1, len(loss) // 50)
        smooth = np.convolve(loss, np.ones(k) / k, mode="valid")
        ax.plot(its[k - 1:], smooth, color="tab:blue", lw=1.5, label="train loss")
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss", color="tab:blue")
    if val_pts:
        ax2 = ax.twinx()
        vi = sorted(val_pts)
        ax2.plot(vi, [val_pts[i] for i in vi], "o-", color="tab:red", label=f"val {key}")
        ax2.set_ylabel(f"validation {key} (%)", color="tab:red")
    fig.tight_layout()
    import io

    from edge.durable import write_atomic

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    write_atomic(png_path, buf.getvalue())


def _rng_state(device: torch.device) -> dict:
    state = {"torch": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _pick_device(name: str, local_rank: int) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError("device 'cuda' requested but no CUDA GPU is available; use --device cpu")
        return torch.device("cuda", local_rank if name == "cuda" else int(name.split(":")[1]))
    if name != "cpu":
        raise ValueError(f"unknown device {name!r}; use auto, cpu or cuda")
    return torch.device("cpu")


def train(config: dict, out_dir: str | Path, resume: str | Path | None = None,
          progress: bool = True, stop_at: int | None = None) -> dict[str, Any]:
    """Run (or resume) the recipe in ``config``; returns a summary. Checkpoints ``last.pt`` and
    ``best.pt`` (by validation text IoU, or mIoU for multi-class), ``log.jsonl`` and ``curve.png``
    go to ``out_dir``. ``resume="auto"`` continues from ``out_dir/last.pt`` when it exists.
    ``stop_at`` ends this run early at that iteration (checkpointed; the schedule still spans
    ``train.iterations``), for training in time slots."""
    import cv2
    # OpenCV single-threaded before any image work: a thread pool inherited by forked loader
    # workers can deadlock them (seen on resume), and on a shared CPU pools only fight each other
    cv2.setNumThreads(1)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    tcfg, mcfg, dcfg = config["train"], config["model"], config["data"]
    device = _pick_device(str(tcfg["device"]), local_rank)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if tcfg.get("threads"):
        torch.set_num_threads(int(tcfg["threads"]))
    main = rank == 0
    out_dir = Path(out_dir)
    if main:
        out_dir.mkdir(parents=True, exist_ok=True)

    iterations, batch = int(tcfg["iterations"]), int(tcfg["batch_size"])
    if batch % world:
        raise ValueError(f"batch_size {batch} is not divisible by the {world} processes")
    local_batch = batch // world
    size = tuple(int(v) for v in mcfg["input_size"])
    num_classes = int(mcfg["num_classes"])
    class_names = list(mcfg.get("class_names") or [str(i) for i in range(num_classes)])
    if len(class_names) != num_classes:
        raise ValueError(f"model.class_names has {len(class_names)} names for {num_classes} classes")

    torch.manual_seed(int(tcfg["seed"]))
    model = get_model(mcfg["arch"], num_classes, **_model_options(mcfg)).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=float(tcfg["lr"]))
    lr_at = lambda it: poly_lr(it, iterations, float(tcfg["lr"]), float(tcfg["lr_min"]), float(tcfg["poly_power"]))  # noqa: E731
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda it: lr_at(it) / float(tcfg["lr"]))

    crop = tuple(int(v) for v in tcfg["crop_size"]) if tcfg.get("crop_size") else None
    distill_weight = float(tcfg.get("distill_weight") or 0.0)
    teacher = _teacher(config, distill_weight, num_classes)
    # synthetic images are generated straight at the crop size: same scale, a quarter of the work
    source_specs = dcfg["train"]
    if teacher is None and any(s.get("kind") == "frames" for s in source_specs):
        # unlabelled frames carry only teacher targets: without a teacher they teach nothing, so
        # the same recipe with train.distill_weight = 0 is its own no-teacher ablation
        if main:
            print("edge-train: train.distill_weight is 0: the unlabelled 'frames' sources are left out", file=sys.stderr)
        source_specs = [s for s in source_specs if s.get("kind") != "frames"]
        if not source_specs:
            raise ValueError("only unlabelled 'frames' sources: set train.distill_weight > 0 and a teacher")
    train_sources = [build_source(s if teacher else {k: v for k, v in s.items() if k != "teacher"}, crop or size,
                                  teacher) for s in source_specs]
    weights = [float(s.get("weight", 1.0)) for s in source_specs]
    dataset = MixtureDataset(train_sources, weights, size, AugmentConfig.from_dict(config["augment"]),
                             seed=int(dcfg["seed"]), crop=crop, teacher=teacher is not None)
    val_source = build_source(dcfg["val"], size) if (dcfg.get("val") and main) else None

    start, best, best_it, elapsed = 0, -math.inf, -1, 0.0
    ema_resume = None
    resume_path = None
    if resume == "auto":
        resume_path = out_dir / "last.pt" if (out_dir / "last.pt").is_file() else None
    elif resume:
        resume_path = Path(resume)
    if resume_path is not None:
        ck = read_checkpoint(resume_path, map_location=device)
        if ck.get("config_hash") != config_hash(config):
            print(f"edge-train: warning: resuming {resume_path} with a config that differs from the one it was "
                  f"trained with", file=sys.stderr)
        # with EMA, "model" holds the averaged weights (what is validated and shipped) and
        # "model_train" the optimiser's own; without, "model" is both
        model.load_state_dict(ck.get("model_train") or ck["model"])
        if ck.get("model_train") is not None:
            ema_resume = ck["model"]
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        class_weights = np.asarray(ck["class_weights"], np.float32)
        start, best, best_it = int(ck["iteration"]), float(ck.get("best_metric", -math.inf)), int(ck.get("best_iteration", -1))
        elapsed = float(ck.get("train_seconds", 0.0))
        torch.set_rng_state(ck["rng"]["torch"].cpu())
        if device.type == "cuda" and "cuda" in ck["rng"]:
            torch.cuda.set_rng_state(ck["rng"]["cuda"].cpu(), device)
    else:
        if tcfg.get("init_from"):
            # fine-tuning: weights from another run, fresh optimizer and schedule
            src = read_checkpoint(tcfg["init_from"], map_location=device)
            # another architecture may initialise this one when its layers are the same
            # (mininet -> mininet-relu) or when it factors them (mininet-relu -> mininet-relu-lr,
            # by truncated SVD); a mismatch is an error, never a partial load
            state = src["model"]
            if src["arch"] != mcfg["arch"] and hasattr(model, "adapt_state_dict"):
                state = model.adapt_state_dict(state, str(src["arch"]).lower())
            fits = int(src["num_classes"]) == num_classes
            if fits:
                try:
                    model.load_state_dict(state)
                except RuntimeError:
                    fits = False
            if not fits:
                raise ValueError(f"train.init_from {tcfg['init_from']}: a {src['arch']} with {src['num_classes']} "
                                 f"classes cannot initialise a {mcfg['arch']} with {num_classes}")
            elapsed = float(src.get("train_seconds", 0.0))  # wall time includes the pre-training
        # class frequencies from the training distribution itself (augmented samples far past
        # the indices training uses, so counting does not touch the training stream)
        n = int(tcfg["class_weight_samples"])
        masks = (_labels(dataset.sample(2 ** 40 + k)[1]) for k in range(n))
        class_weights = median_frequency_weights(masks, num_classes, float(tcfg["class_weight_power"]))

    stop = min(iterations, int(stop_at)) if stop_at else iterations
    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    cw = torch.tensor(class_weights, device=device)
    iou_weight = float(tcfg.get("iou_loss_weight") or 0.0)
    ema = WeightAverage(model, float(tcfg.get("ema_decay") or 0.0), ema_resume)

    loader = DataLoader(
        dataset, batch_size=local_batch, sampler=_IndexSampler(start, stop, local_batch, rank, world),
        num_workers=int(tcfg["num_workers"]), pin_memory=device.type == "cuda",
        # the loader's own generator keeps worker seeding from consuming the model's RNG stream
        generator=torch.Generator().manual_seed(0), persistent_workers=False,
        prefetch_factor=4 if int(tcfg["num_workers"]) > 0 else None)

    log_path, png_path = out_dir / "log.jsonl", out_dir / "curve.png"
    hardware = hardware_description(device)
    if world > 1:
        hardware = f"{world} x [{hardware}]"

    def log(rec: dict) -> None:
        if main:
            with open(log_path, "a", encoding="utf-8") as f:
                f.write(json.dumps(rec) + "\n")

    def checkpoint(it: int, metrics: dict, path: Path) -> None:
        save_checkpoint(path, {
            "arch": mcfg["arch"], "num_classes": num_classes, "class_names": class_names,
            "input_size": list(size), "model": ema.state_dict() if ema.enabled else model.state_dict(),
            "model_train": model.state_dict() if ema.enabled else None, "config": config,
            "config_hash": config_hash(config), "metrics": metrics, "iteration": it,
            "optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "rng": _rng_state(device),
            "class_weights": [float(v) for v in class_weights], "best_metric": best, "best_iteration": best_it,
            "train_seconds": elapsed, "hardware": hardware, "world_size": world,
            "torch_version": str(torch.__version__),
        })

    if main and start == 0:
        log({"kind": "start", "iterations": iterations, "batch_size": batch, "world_size": world,
             "device": str(device), "hardware": hardware, "class_weights": [float(v) for v in class_weights],
             "config_hash": config_hash(config), "init_from": tcfg.get("init_from") or None})
    bar = None
    if main and progress:
        from tqdm import tqdm
        tty = sys.stderr.isatty()
        bar = tqdm(total=iterations, initial=start, unit="it", dynamic_ncols=True, mininterval=0.5 if tty else 30)

    metric_key = "iou" if num_classes == 2 else "miou"
    snapshot_every = int(tcfg.get("snapshot_every") or 0)
    last_metrics: dict = {}
    net.train()
    t_last, it_last = time.perf_counter(), start
    for it, batch_data in enumerate(loader, start):
        t0 = time.perf_counter()
        x, y = batch_data[0].to(device, non_blocking=True), batch_data[1].to(device, non_blocking=True)
        logits = net(x)
        loss = segmentation_loss(logits, y, cw, IGNORE_INDEX, iou_weight)
        if teacher is not None:
            loss = loss + distill_weight * distillation_loss(logits, batch_data[2].to(device, non_blocking=True), cw)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        done = it + 1
        ema.update(done)
        elapsed += time.perf_counter() - t0
        lval = float(loss.detach())
        if not math.isfinite(lval):
            raise RuntimeError(f"loss became {lval} at iteration {done}; lower train.lr")
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{lval:.4f}", lr=f"{sched.get_last_lr()[0]:.2e}", refresh=False)
        if done % int(tcfg["log_every"]) == 0 or done == iterations:
            now = time.perf_counter()
            ips = (done - it_last) / max(1e-9, now - t_last)
            t_last, it_last = now, done
            log({"kind": "train", "iteration": done, "loss": round(lval, 5), "lr": sched.get_last_lr()[0],
                 "it_per_s": round(ips, 3), "time": round(time.time(), 1)})
        do_val = val_source is not None and (done % int(tcfg["val_every"]) == 0 or done == iterations)
        do_ckpt = (done % int(tcfg["checkpoint_every"]) == 0 or done in (iterations, stop) or do_val
                   or (snapshot_every and done % snapshot_every == 0))
        if main and do_val:
            last_metrics = validate(ema.model() if ema.enabled else model, val_source, size, num_classes, device,
                                    int(dcfg.get("val_limit") or 0), class_names)
            log({"kind": "val", "iteration": done, **{k: v for k, v in last_metrics.items()}})
            if last_metrics.get(metric_key, -1) > best:
                best, best_it = last_metrics[metric_key], done
                checkpoint(done, last_metrics, out_dir / "best.pt")
            if bar is not None:
                bar.write(f"iteration {done}: val {metric_key} {last_metrics.get(metric_key)} (best {best} @ {best_it})")
        if main and do_ckpt:
            checkpoint(done, last_metrics, out_dir / "last.pt")
            if snapshot_every and done % snapshot_every == 0:
                # weights at fixed iterations, for comparing runs at equal training (ablations)
                release_checkpoint(out_dir / "last.pt", out_dir / f"iter{done}.pt")
            try:
                _plot(log_path, png_path)
            except Exception as e:  # a plot must never stop training
                print(f"edge-train: warning: training curve not written: {e}", file=sys.stderr)
        if world > 1 and do_ckpt:
            dist.barrier()
    if bar is not None:
        bar.close()
    if main:
        log({"kind": "end" if stop == iterations else "stop", "iteration": max(stop, start),
             "train_seconds": round(elapsed, 1), "best_metric": best, "best_iteration": best_it})
    if world > 1:
        dist.barrier()
        dist.destroy_process_group()
    return {"iterations": iterations, "start": start, "stopped_at": max(stop, start), "train_seconds": elapsed, "best_metric": best,
            "best_iteration": best_it, "metrics": last_metrics, "out_dir": str(out_dir),
            "class_weights": [float(v) for v in class_weights]}
