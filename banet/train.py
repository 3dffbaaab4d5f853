"""Training BA-Net: a frozen `TrainConfig` and a `Trainer` with small overridable hooks.

AdamW with a one-cycle learning rate (paper Section III-B), loss 1 - soft DSC + BCE, mixed
precision (on CUDA bf16 where supported, else fp16 with a GradScaler; bf16 on request on CPU),
validation DSC and TPR each epoch, a checkpoint every epoch (model, optimizer, scheduler,
scaler, epoch, config, history), written atomically, from which ``resume=True`` continues
exactly where the run stopped. ``correspondence_noise`` perturbs the training inputs the way a
registered correspondence would (`banet.augment`); ``symmetries`` mirrors and turns them
(`banet.symmetry`). ``ema_decay`` keeps an exponential moving average of the weights beside
them, validated and saved on its own (``ema_best.pt``).

Files in ``out_dir``: ``last.pt`` with ``last.optim-<epoch>-<k>.pt`` and ``last.ema-<epoch>-<k>.pt``
(the checkpoint, every epoch; the optimizer state and the moving average in side files of at
most 15 MiB each, so that every file fits the 16 MiB a GPU call brings back),
``best.pt`` (float32 weights of the epoch with the best median validation DSC, read by
`banet.model.load_weights`), ``ema_best.pt`` and ``ema_last.pt`` (with ``ema_decay``: the
weights' moving average at its best validation and after the latest epoch), ``log.csv`` (one
row per epoch), ``config.json``, and ``tb/`` when TensorBoard is installed.

Determinism: the weights are initialized from ``seed``; each epoch reseeds torch (dropout) and
the shuffling generator from (seed, epoch), so a resumed run draws the same numbers as an
uninterrupted one, and CPU runs are bitwise reproducible. On CUDA, trilinear upsampling's
backward pass accumulates with atomics, so GPU runs agree only to rounding.
"""

from __future__ import annotations

import contextlib
import csv
import functools
import io
import json
import math
import os
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from banet.augment import CorrespondenceNoise, NoiseConfig
from banet.calibrate import calibration_batches, recalibrate_batchnorm
from banet.data import stack_dataset
from banet.losses import DiceBCELoss
from banet.metrics import dice_from_counts, summarize, tpr_from_counts
from banet.model import UNet, UNetConfig, load_weights, save_weights
from banet.symmetry import random_symmetry
from dissect_env.fileio import atomic_write_bytes, atomic_write_text

__all__ = [
    "CHECKPOINT_FORMAT",
    "EMA_LOG_COLUMNS",
    "HELP",
    "LOG_COLUMNS",
    "TrainConfig",
    "Trainer",
    "checkpoint_files",
]

CHECKPOINT_FORMAT = "banet-train-checkpoint/2"
_READABLE_FORMATS = ("banet-train-checkpoint/1", CHECKPOINT_FORMAT)
_AMP = ("auto", "bf16", "fp16", "off")
# Fields that may differ when a run is resumed: they change where the run goes, not its math.
_RUNTIME_FIELDS = ("device", "num_workers", "deterministic", "preload")
LOG_COLUMNS = (
    "epoch",
    "lr",
    "train_loss",
    "train_dice",
    "train_bce",
    "val_loss",
    "val_dice",
    "val_bce",
    "val_dsc_median",
    "val_dsc_q25",
    "val_dsc_q75",
    "val_dsc_mean",
    "val_tpr_median",
    "val_tpr_q25",
    "val_tpr_q75",
    "val_tpr_mean",
    "time_s",
)
# Appended to LOG_COLUMNS when the run keeps a moving average of the weights (`ema_decay`).
EMA_LOG_COLUMNS = ("ema_val_loss", "ema_val_dsc_median", "ema_val_tpr_median")


@dataclass(frozen=True)
class TrainConfig:
    """Hyperparameters of one training run (every field has a ``--flag`` in ``banet train``).

    Defaults are the paper's where it gives them (AdamW, one-cycle, batch 32); the rest are
    common choices for a BatchNorm UNet: peak learning rate 3e-3 (AdamW tolerates it with
    BatchNorm and the one-cycle warm-up), weight decay 1e-2 (AdamW's own default), 30 % warm-up
    and PyTorch's one-cycle divisions, 60 epochs (about 8,500 steps on the paper's 4,500
    training samples). `HELP` describes each field.
    """

    model: UNetConfig = field(default_factory=UNetConfig)
    epochs: int = 60
    batch_size: int = 32
    lr: float = 3e-3
    weight_decay: float = 1e-2
    pct_start: float = 0.3
    div_factor: float = 25.0
    final_div_factor: float = 1e4
    dice_smooth: float = 1.0
    output_prior: float = 1e-3
    """Initial attachment probability of every voxel (the head's bias is its log-odds)."""
    threshold: float = 0.5
    amp: str = "auto"
    channels_last: bool = True
    compile: bool = False
    deterministic: bool = True
    device: str = "cpu"
    num_workers: int = 0
    preload: bool = False
    seed: int = 0
    init_weights: str = ""
    """Weights to start from (`save_weights` file or checkpoint) instead of a random init."""
    correspondence_noise: float = 0.0
    """Largest mean correspondence error (m) added to training inputs (`banet.augment`); 0: none."""
    noise_share: float = 0.5
    """Share of the training items that get correspondence noise."""
    symmetries: bool = False
    """Put each training item under a random one of the grid's 8 symmetries (`banet.symmetry`)."""
    calibrate_samples: int = 512
    """Training items over which BatchNorm statistics are averaged before each validation
    (`banet.calibrate`); 0: the running averages of training."""
    ema_decay: float = 0.0
    """Per-step decay of an exponential moving average of the weights; 0: none kept."""

    def __post_init__(self) -> None:
        if isinstance(self.model, dict):
            object.__setattr__(self, "model", UNetConfig.from_dict(self.model))
        checks = {
            "epochs": self.epochs >= 1,
            "batch_size": self.batch_size >= 1,
            "lr": self.lr > 0,
            "weight_decay": self.weight_decay >= 0,
            "pct_start": 0 < self.pct_start < 1,
            "div_factor": self.div_factor > 0,
            "final_div_factor": self.final_div_factor > 0,
            "dice_smooth": self.dice_smooth > 0,
            "output_prior": 0 < self.output_prior < 1,
            "threshold": 0 < self.threshold < 1,
            "num_workers": self.num_workers >= 0,
            "correspondence_noise": 0 <= self.correspondence_noise < 0.05,
            "noise_share": 0 < self.noise_share <= 1,
            "calibrate_samples": self.calibrate_samples >= 0,
            "ema_decay": 0 <= self.ema_decay < 1,
        }
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"{name}: invalid value {getattr(self, name)!r}")
        if self.amp not in _AMP:
            raise ValueError(f"amp must be one of {_AMP}, got {self.amp!r}")
        if self.device not in ("cpu", "cuda"):
            raise ValueError(f"device must be 'cpu' or 'cuda', got {self.device!r}")
        if self.device == "cpu" and self.amp == "fp16":
            raise ValueError("amp='fp16' is for CUDA only; on CPU use 'bf16' or 'off'")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        d = dict(d)
        d["model"] = UNetConfig.from_dict(d["model"])
        return cls(**d)


HELP = {
    "model": "network architecture (banet.model.UNetConfig)",
    "epochs": "training epochs (the one-cycle schedule spans all of them)",
    "batch_size": "samples per optimizer step (paper: 32)",
    "lr": "peak learning rate of the one-cycle schedule",
    "weight_decay": "AdamW decoupled weight decay",
    "pct_start": "share of the steps spent warming the learning rate up",
    "div_factor": "initial learning rate = lr / div_factor",
    "final_div_factor": "final learning rate = initial learning rate / final_div_factor",
    "dice_smooth": "soft Dice smoothing term (voxels)",
    "output_prior": "initial probability of every voxel (head bias = its log-odds; ~ label share)",
    "threshold": "probability at or above which a cell counts as attached in the metrics",
    "amp": "mixed precision: auto (on CUDA bf16 if supported, else fp16 + GradScaler; off on "
    "CPU), bf16 (also on a CPU with AMX or AVX512-BF16: 1.6x faster steps than float32 "
    "on this project's 2-core Xeon), fp16 (CUDA) or off",
    "channels_last": "channels-last (NDHWC) tensors (2.5x faster epochs on an H200, 1.5x "
    "faster float32 steps on a 2-core Xeon)",
    "compile": "torch.compile the network for training",
    "deterministic": "cuDNN deterministic algorithms on CUDA; off enables cudnn.benchmark "
    "(faster, not bitwise reproducible)",
    "device": "cpu or cuda",
    "num_workers": "DataLoader worker processes",
    "preload": "read both datasets once into the device's memory (GPU memory on CUDA, about "
    "2.4 MB per 64^3 sample) instead of decoding every sample every epoch",
    "seed": "seed of the initialization, dropout and shuffling",
    "init_weights": "start from these weights (best.pt or last.pt of an earlier run, or shipped "
    "weights) instead of a random initialization; the optimizer and the one-cycle schedule start "
    "afresh (a warm restart), and output_prior is not applied. Empty: random",
    "correspondence_noise": "largest mean error (m) of a smooth random error field added to the "
    "visible displacement of training inputs, which are splatted again (banet.augment), so that "
    "the network tolerates registered correspondences (a few mm); 0: exact inputs",
    "noise_share": "share of the training items that get correspondence noise",
    "symmetries": "augment: each training item mirrored in x and/or y and/or with x and y "
    "swapped, at random (8 equally likely; gravity and the attachments' side keep their "
    "direction, banet.symmetry), on the device after loading",
    "calibrate_samples": "before each validation, average the BatchNorm statistics over this "
    "many training items (a fixed random subset, without noise or symmetries, dropout on; "
    "banet.calibrate), so that validation, best.pt and the checkpoints use them instead of "
    "the running averages of the epoch's last batches, which made the validation DSC of a "
    "mid-run checkpoint 0.24 where its weights give 0.67; 0: off",
    "ema_decay": "also keep an exponential moving average of the weights, updated after every "
    "step with this decay (0.999: an average over about the last 1000 steps, 7 epochs of the "
    "paper's training set), which smooths the noise of the last steps out of the weights. It is "
    "calibrated (calibrate_samples; its BatchNorm statistics are otherwise averaged like the "
    "weights) and validated after the model each epoch (ema_val_* columns of log.csv) and "
    "saved to ema_best.pt when its median DSC is its best so far, and to ema_last.pt after "
    "every epoch; 0: none",
}


class _Preloaded:
    """A dataset's inputs (float16) and labels (uint8) held in one tensor each on the device."""

    def __init__(self, dataset: Dataset, trainer: Trainer, tqdm) -> None:
        bar = functools.partial(tqdm, desc="preload", disable=not trainer.progress, leave=False)
        self.x, self.y = stack_dataset(
            dataset,
            device=trainer.device,
            num_workers=trainer.config.num_workers,
            progress=bar,
        )

    def batches(self, batches: list[list[int]]):
        for idx in batches:
            ix = torch.as_tensor(idx, device=self.x.device)
            yield {"input": self.x[ix], "label": self.y[ix], "index": ix}


def _epoch_seed(seed: int, epoch: int, stream: int = 0) -> int:
    """Seed of one epoch's random stream: 0 torch's global generator and the shuffle, 1 the
    symmetries (a stream of its own, so that an item's symmetry does not follow its place),
    2 and 3 (epoch 0 only) the BatchNorm calibration's items and dropout."""
    entropy = [seed, epoch] if stream == 0 else [seed, epoch, stream]
    return int(np.random.SeedSequence(entropy).generate_state(1, np.uint64)[0] >> 1)


def _tensor_bytes(value) -> int:
    """Bytes of ``value`` if it is a tensor, else 0 (small Python values)."""
    return value.numel() * value.element_size() if isinstance(value, torch.Tensor) else 0


def _split_by_bytes(items: dict, limit: int) -> list[dict]:
    """Consecutive groups of ``items`` of at most ``limit`` tensor bytes each (an item larger
    than ``limit`` alone in its group); always at least one group, so an empty state saves."""
    groups: list[dict] = [{}]
    size = 0
    for key, value in items.items():
        n = _tensor_bytes(value)
        if groups[-1] and size + n > limit:
            groups.append({})
            size = 0
        groups[-1][key] = value
        size += n
    return groups


def _load_main_file(path: Path, map_location) -> dict:
    """A checkpoint's main file, refused unless of a format this module reads."""
    state = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(state, dict) or state.get("format") not in _READABLE_FORMATS:
        raise ValueError(f"{path} is not a checkpoint of {' or '.join(_READABLE_FORMATS)}")
    return state


def checkpoint_files(path: str | os.PathLike) -> list[Path]:
    """The files of the checkpoint ``path`` (``last.pt``): itself, then the side files it names.

    To copy a checkpoint while a run may write the next one, copy ``path`` first and ask this
    of the copy: the side files it names stay until the next save is complete.
    """
    path = Path(path)
    state = _load_main_file(path, "cpu")
    names = state.get("optimizer_files", []) + state.get("ema_files", [])
    if "optimizer_file" in state:  # format 1
        names = [state["optimizer_file"]]
    return [path] + [path.parent / n for n in names]


class Trainer:
    """Trains a `UNet` on datasets of ``{"input": (C, D, D, D), "label": (1, D, D, D)}`` items.

    Hooks to override: `build_model`, `build_optimizer`, `build_scheduler`, `build_loss`,
    `make_loader`, `train_step`, `evaluate`, `on_epoch_end`. `fit` runs the epochs; per epoch:
    train, validate, checkpoint, log, then `on_epoch_end`.
    """

    checkpoint_file_bytes = 15 * 2**20
    """Tensor bytes per checkpoint side file (the pickling adds a few kB: under 16 MiB)."""

    def __init__(
        self,
        config: TrainConfig,
        train_set: Dataset,
        val_set: Dataset,
        out_dir: str | os.PathLike,
        *,
        resume: bool = False,
        progress: bool = True,
        log_epochs: bool | None = None,
    ) -> None:
        if not isinstance(config, TrainConfig):
            raise ValueError(f"config must be a TrainConfig, got {type(config).__name__}")
        if config.device == "cuda" and not torch.cuda.is_available():
            raise ValueError("config.device is 'cuda' but CUDA is not available")
        for name, ds in (("train_set", train_set), ("val_set", val_set)):
            self._check_dataset(name, ds, config.model)
        self.config = config
        self.clean_train_set = train_set  # BatchNorm calibration reads the exact inputs
        if config.correspondence_noise > 0:
            noise = NoiseConfig(max_error=config.correspondence_noise, share=config.noise_share)
            train_set = CorrespondenceNoise(train_set, noise)
        self.train_set, self.val_set = train_set, val_set
        self.out_dir = Path(out_dir)
        self.progress = progress
        self.log_epochs = progress if log_epochs is None else log_epochs
        self.device = torch.device(config.device)
        self.amp_dtype = self._resolve_amp()
        self.last_path = self.out_dir / "last.pt"
        if self.last_path.exists() and not resume:
            raise ValueError(
                f"out_dir {self.out_dir} already holds a checkpoint: resume it (resume=True, "
                "--resume on the command line) or choose another out_dir"
            )
        torch.manual_seed(config.seed)
        # (resuming, the checkpoint's weights replace the initial ones: init_weights unread)
        self._resuming = resume and self.last_path.exists()
        self.model = self.build_model().to(self.device)
        if config.channels_last:
            self.model = self.model.to(memory_format=torch.channels_last_3d)
        self.net = torch.compile(self.model) if config.compile else self.model
        self.loss_fn = self.build_loss()
        self.optimizer = self.build_optimizer(self.model)
        self.steps_per_epoch = math.ceil(len(train_set) / config.batch_size)
        self.scheduler = self.build_scheduler(self.optimizer, self.steps_per_epoch)
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp_dtype == torch.float16)
        self.ema = self.build_ema(self.model) if config.ema_decay > 0 else None
        # Draws the training items' symmetries (`TrainConfig.symmetries`); reseeded every epoch.
        self.symmetry_generator = torch.Generator().manual_seed(_epoch_seed(config.seed, 0, 1))
        self.epoch = 0  # completed epochs
        self.history: list[dict] = []
        self.best_dsc = -math.inf
        self.best_ema_dsc = -math.inf
        self._preloaded: dict[int, _Preloaded] = {}
        if resume and self.last_path.exists():
            self.load_checkpoint(self.last_path)

    # ---- hooks -------------------------------------------------------------------------------

    def build_model(self) -> UNet:
        if self.config.init_weights and not self._resuming:
            return self._initial_weights(self.config.init_weights)
        # Attached cells are about 0.1 % of the grid: starting every voxel at probability 0.5
        # spends the first epochs on BCE pushing all of them down before Dice can act.
        model = UNet(self.config.model)
        p = self.config.output_prior
        with torch.no_grad():
            model.head.bias.fill_(math.log(p / (1.0 - p)))
        return model

    def build_loss(self) -> DiceBCELoss:
        return DiceBCELoss(smooth=self.config.dice_smooth)

    def build_optimizer(self, model: torch.nn.Module) -> torch.optim.Optimizer:
        c = self.config
        return torch.optim.AdamW(model.parameters(), lr=c.lr, weight_decay=c.weight_decay)

    def build_scheduler(self, optimizer: torch.optim.Optimizer, steps_per_epoch: int):
        c = self.config
        return torch.optim.lr_scheduler.OneCycleLR(
            optimizer,
            max_lr=c.lr,
            total_steps=c.epochs * steps_per_epoch,
            pct_start=c.pct_start,
            div_factor=c.div_factor,
            final_div_factor=c.final_div_factor,
        )

    def build_ema(self, model: torch.nn.Module) -> torch.optim.swa_utils.AveragedModel:
        """The moving average of ``model``'s weights (BatchNorm statistics averaged too)."""
        swa = torch.optim.swa_utils
        avg = swa.get_ema_multi_avg_fn(self.config.ema_decay)
        return swa.AveragedModel(model, multi_avg_fn=avg, use_buffers=True)

    def batch_indices(self, n: int, shuffle: bool, seed: int) -> list[list[int]]:
        """Sample indices of each batch: a permutation drawn from ``seed``, or in order."""
        if shuffle:
            order = torch.randperm(n, generator=torch.Generator().manual_seed(seed)).tolist()
        else:
            order = list(range(n))
        bs = self.config.batch_size
        return [order[i : i + bs] for i in range(0, n, bs)]

    def make_loader(self, dataset: Dataset, batches: list[list[int]]) -> Iterable[dict]:
        """Batches of ``dataset`` (dicts of stacked tensors) in the order of ``batches``."""
        cached = self._preloaded.get(id(dataset))
        if cached is not None:
            return cached.batches(batches)
        return DataLoader(
            dataset,
            batch_sampler=batches,
            num_workers=self.config.num_workers,
            pin_memory=self.device.type == "cuda",
            generator=torch.Generator().manual_seed(0),
        )

    def train_step(self, batch: dict) -> dict[str, float]:
        """One optimizer step on ``batch``; returns the loss parts (floats)."""
        x, y = self._to_device(batch)
        if self.config.symmetries:
            x, y = random_symmetry(x, y, self.symmetry_generator)
            if self.config.channels_last:
                x = x.contiguous(memory_format=torch.channels_last_3d)
        self.optimizer.zero_grad(set_to_none=True)
        with self._autocast():
            logits = self.net(x)
        terms = self.loss_fn.terms(logits, y)
        loss = terms["loss"]
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite training loss at epoch {self.epoch + 1}")
        self.scaler.scale(loss).backward()
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.scheduler.step()
        if self.ema is not None:
            self.ema.update_parameters(self.model)
        return {k: float(v.detach()) for k, v in terms.items()}

    @torch.inference_mode()
    def evaluate(
        self, dataset: Dataset | None = None, net: torch.nn.Module | None = None
    ) -> dict[str, float]:
        """Loss parts and DSC/TPR summaries of ``net`` (default: the model being trained) on
        ``dataset`` (default: the validation set)."""
        dataset = self.val_set if dataset is None else dataset
        net = self.net if net is None else net
        net.eval()
        sums = {"loss": 0.0, "dice": 0.0, "bce": 0.0}
        tp, fp, fn = [], [], []
        n = 0
        thr = math.log(self.config.threshold / (1 - self.config.threshold))  # on the logits
        for batch in self.make_loader(dataset, self.batch_indices(len(dataset), False, 0)):
            x, y = self._to_device(batch)
            with self._autocast():
                logits = net(x)
            logits = logits.float()
            b = x.shape[0]
            for k, v in self.loss_fn.terms(logits, y).items():
                sums[k] += float(v) * b
            pred = (logits >= thr).flatten(1)
            lab = y.flatten(1) > 0.5
            tp.append((pred & lab).sum(1).cpu())
            fp.append((pred & ~lab).sum(1).cpu())
            fn.append((~pred & lab).sum(1).cpu())
            n += b
        tp_, fp_, fn_ = (torch.cat(t).numpy() for t in (tp, fp, fn))
        dsc = summarize(dice_from_counts(tp_, fp_, fn_))
        tpr = summarize(tpr_from_counts(tp_, fn_))
        out = {f"val_{k}": v / n for k, v in sums.items()}
        for name, s in (("dsc", dsc), ("tpr", tpr)):
            out.update({f"val_{name}_{q}": getattr(s, q) for q in ("median", "q25", "q75")})
            out[f"val_{name}_mean"] = s.mean
        return out

    def calibrate(self, net: torch.nn.Module | None = None) -> int:
        """Re-estimate the BatchNorm statistics of ``net`` (default: the model being trained)
        over `TrainConfig.calibrate_samples` training items (always the same ones, drawn from
        the run's seed); returns the items read."""
        c = self.config
        ds = self.clean_train_set
        batches = calibration_batches(
            len(ds), c.calibrate_samples, c.batch_size, _epoch_seed(c.seed, 0, stream=2)
        )
        inputs = (self._to_device(b)[0] for b in self.make_loader(ds, batches))
        seed = _epoch_seed(c.seed, 0, stream=3)
        net = self.model if net is None else net
        return recalibrate_batchnorm(net, inputs, seed=seed, amp=self.amp_dtype)

    def on_epoch_end(self, epoch: int, row: dict) -> None:
        """Called after epoch ``epoch`` (1-based) was checkpointed and logged."""

    # ---- the loop ----------------------------------------------------------------------------

    def fit(self, max_seconds: float | None = None) -> list[dict]:
        """Train the remaining epochs; returns the history (one dict per epoch).

        ``max_seconds``: stop early, after a checkpointed epoch, when one more epoch (timed as
        the slowest so far) would end past this budget; each call trains at least one epoch.
        `epoch` < ``config.epochs`` then, and a later `fit` with ``resume=True`` continues: for
        runs split over time-limited jobs.
        """
        from tqdm.auto import tqdm

        if max_seconds is not None and max_seconds <= 0:
            raise ValueError(f"max_seconds must be > 0, got {max_seconds}")
        start = time.perf_counter()
        slowest = 0.0

        self.out_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.out_dir / "config.json", json.dumps(self.config.to_dict(), indent=2))
        writer = self._tensorboard()
        c = self.config
        if c.preload:
            # noisy training items change every epoch: only the validation set is held
            kept = (self.val_set,) if c.correspondence_noise > 0 else (self.train_set, self.val_set)
            for ds in kept:
                if id(ds) not in self._preloaded:
                    self._preloaded[id(ds)] = _Preloaded(ds, self, tqdm)
        with self._cudnn_mode():
            while self.epoch < c.epochs:
                elapsed = time.perf_counter() - start
                if max_seconds is not None and slowest > 0 and elapsed + slowest > max_seconds:
                    if self.log_epochs:
                        tqdm.write(
                            f"stopping after epoch {self.epoch}: another would pass the "
                            f"{max_seconds:.0f} s budget"
                        )
                    break
                epoch = self.epoch + 1
                seed = _epoch_seed(c.seed, epoch)
                torch.manual_seed(seed)
                self.symmetry_generator.manual_seed(_epoch_seed(c.seed, epoch, stream=1))
                t0 = time.perf_counter()
                self.net.train()
                sums, n = {"loss": 0.0, "dice": 0.0, "bce": 0.0}, 0
                batches = self.batch_indices(len(self.train_set), shuffle=True, seed=seed)
                bar = tqdm(
                    self.make_loader(self.train_set, batches),
                    total=len(batches),
                    desc=f"epoch {epoch}/{c.epochs}",
                    disable=not self.progress,
                    leave=False,
                )
                for batch in bar:
                    terms = self.train_step(batch)
                    b = len(batch["input"])
                    for k in sums:
                        sums[k] += terms[k] * b
                    n += b
                    bar.set_postfix(loss=f"{terms['loss']:.4f}")
                row = {"epoch": epoch, "lr": self.optimizer.param_groups[0]["lr"]}
                row.update({f"train_{k}": v / n for k, v in sums.items()})
                if c.calibrate_samples > 0:
                    self.calibrate()
                row.update(self.evaluate())
                if self.ema is not None:
                    ema_row = self._validate_ema()
                    row.update(ema_row)
                row["time_s"] = time.perf_counter() - t0
                self.epoch = epoch
                self.history.append(row)
                if row["val_dsc_median"] > self.best_dsc:
                    self.best_dsc = row["val_dsc_median"]
                    save_weights(self.model, self.out_dir / "best.pt", extra=self._meta(row))
                if self.ema is not None:  # the latest average, whatever its validation noise
                    meta = self._meta({**row, **{k[4:]: v for k, v in ema_row.items()}})
                    meta["ema_decay"] = c.ema_decay
                    save_weights(self.ema.module, self.out_dir / "ema_last.pt", extra=meta)
                    if row["ema_val_dsc_median"] > self.best_ema_dsc:
                        self.best_ema_dsc = row["ema_val_dsc_median"]
                        save_weights(self.ema.module, self.out_dir / "ema_best.pt", extra=meta)
                self.save_checkpoint(self.last_path)
                self._write_csv()
                if writer is not None:
                    for k, v in row.items():
                        if k != "epoch":
                            writer.add_scalar(k, v, epoch)
                    writer.flush()
                if self.log_epochs:
                    tqdm.write(
                        f"epoch {epoch}/{c.epochs}: train loss {row['train_loss']:.4f}, "
                        f"val loss {row['val_loss']:.4f}, DSC {row['val_dsc_median']:.3f}, "
                        f"TPR {row['val_tpr_median']:.3f}"
                        + (
                            f", moving average DSC {row['ema_val_dsc_median']:.3f}"
                            if self.ema is not None
                            else ""
                        )
                        + f" ({row['time_s']:.1f} s)"
                    )
                slowest = max(slowest, time.perf_counter() - t0)
                self.on_epoch_end(epoch, row)
        if writer is not None:
            writer.close()
        return self.history

    # ---- checkpoints ------------------------------------------------------------------------

    def save_checkpoint(self, path: str | os.PathLike) -> None:
        """Everything `load_checkpoint` needs to continue, written atomically.

        The main file holds the weights, schedule and history; AdamW's two moments (twice the
        weights' size) and the moving average go to side files named in it,
        ``<stem>.optim-<epoch>-<k>.pt`` and ``<stem>.ema-<epoch>-<k>.pt``, each at most
        ``checkpoint_file_bytes`` of tensors, so that every file of a model of up to about 15
        MiB of weights fits the 16 MiB a GPU call brings back (a single tensor over the limit
        gets a file of its own). A random token in the main file and in every part ties them
        to one save. The side files are written first: a kill before the main file leaves the
        previous set intact, and older side files are removed only afterwards. Copy a running
        checkpoint with `checkpoint_files`.
        """
        path = Path(path)
        token = os.urandom(8).hex()  # ties the parts to this save: no mix of two runs' files
        optim = self.optimizer.state_dict()
        moments = {f"{i}.{k}": v for i, st in optim["state"].items() for k, v in st.items()}
        names = self._save_parts(path, "optim", moments, token)
        ema_state = {} if self.ema is None else self.ema.state_dict()
        ema = self._save_parts(path, "ema", ema_state, token) if ema_state else []
        state = {
            "format": CHECKPOINT_FORMAT,
            "token": token,
            "epoch": self.epoch,
            "config": self.config.to_dict(),
            "model": self.model.state_dict(),
            "optimizer_groups": optim["param_groups"],
            "optimizer_files": names,
            "ema_files": ema,
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "history": self.history,
            "best_dsc": self.best_dsc,
            "best_ema_dsc": self.best_ema_dsc,
        }
        self._save(state, path)
        keep = set(names) | set(ema)
        for kind in ("optim", "ema"):
            for old in path.parent.glob(f"{path.stem}.{kind}-*.pt"):
                if old.name not in keep:
                    old.unlink(missing_ok=True)

    def _save_parts(self, path: Path, kind: str, items: dict, token: str) -> list[str]:
        """Write ``items`` (a mapping of tensors) as consecutive groups of at most
        ``checkpoint_file_bytes`` each (a larger tensor alone in its file); returns the file
        names in order."""
        names = []
        for k, group in enumerate(_split_by_bytes(items, self.checkpoint_file_bytes)):
            name = f"{path.stem}.{kind}-{self.epoch:04d}-{k}.pt"
            part = {"epoch": self.epoch, "kind": kind, "token": token, "items": group}
            self._save(part, path.parent / name)
            names.append(name)
        return names

    @staticmethod
    def _save(obj: dict, path: Path) -> None:
        buf = io.BytesIO()
        torch.save(obj, buf)
        atomic_write_bytes(path, buf.getvalue())

    def _load_parts(self, path: Path, kind: str, names: list[str], state: dict) -> dict:
        """The mapping `_save_parts` split into ``names``, checked complete and written by
        the same save as the main file ``state``."""
        epoch = state["epoch"]
        items: dict = {}
        for name in names:
            part = path.parent / name
            if not part.exists():
                what = "optimizer state" if kind == "optim" else "moving average"
                raise ValueError(f"{path} needs its {what} {part}, which is missing")
            saved = torch.load(part, map_location=self.device, weights_only=True)
            if saved.get("epoch") != epoch or saved.get("kind") != kind:
                raise ValueError(
                    f"{part} is the {saved.get('kind')} of epoch {saved.get('epoch')}, "
                    f"not the {kind} of epoch {epoch}"
                )
            if saved.get("token") != state["token"]:
                raise ValueError(f"{part} was written by another save than {path}")
            items.update(saved["items"])
        return items

    def load_checkpoint(self, path: str | os.PathLike) -> None:
        """Restore the state saved by `save_checkpoint` (its config must match, but for
        device, workers, determinism and preloading); checkpoints of the earlier format, with
        one optimizer file and the moving average inline, load too."""
        path = Path(path)
        state = _load_main_file(path, self.device)
        saved = TrainConfig.from_dict(state["config"])
        diff = [
            f.name
            for f in fields(TrainConfig)
            if f.name not in _RUNTIME_FIELDS
            and getattr(saved, f.name) != getattr(self.config, f.name)
        ]
        if diff:
            raise ValueError(
                f"cannot resume {path}: its config differs in {diff} "
                f"(checkpoint: {[getattr(saved, d) for d in diff]}, "
                f"now: {[getattr(self.config, d) for d in diff]})"
            )
        epoch = int(state["epoch"])
        if "optimizer_file" in state:  # format 1
            optim_path = path.parent / state["optimizer_file"]
            if not optim_path.exists():
                raise ValueError(f"{path} needs its optimizer state {optim_path}, which is missing")
            optim = torch.load(optim_path, map_location=self.device, weights_only=True)
            if optim.get("epoch") != epoch:
                raise ValueError(f"{optim_path} is from epoch {optim.get('epoch')}, not {epoch}")
            optim, ema = optim["optimizer"], state["ema"]
        else:
            moments: dict[int, dict] = {}
            for key, v in self._load_parts(path, "optim", state["optimizer_files"], state).items():
                i, name = key.split(".", 1)
                moments.setdefault(int(i), {})[name] = v
            optim = {"state": moments, "param_groups": state["optimizer_groups"]}
            ema = self._load_parts(path, "ema", state["ema_files"], state) or None
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(optim)
        self.scheduler.load_state_dict(state["scheduler"])
        self.scaler.load_state_dict(state["scaler"])
        self.epoch = epoch
        self.history = list(state["history"])
        self.best_dsc = float(state["best_dsc"])
        if self.ema is not None:
            if ema is None:
                raise ValueError(f"{path} holds no moving average to continue")
            self.ema.load_state_dict(ema)
            self.best_ema_dsc = float(state["best_ema_dsc"])

    # ---- helpers ----------------------------------------------------------------------------

    def _validate_ema(self) -> dict[str, float]:
        """The moving average's validation (calibrated like the model's): ``ema_val_*`` keys."""
        if self.config.calibrate_samples > 0:
            self.calibrate(self.ema.module)
        out = self.evaluate(net=self.ema.module)
        return {f"ema_{k}": v for k, v in out.items()}

    def _initial_weights(self, path: str) -> UNet:
        """The network of ``path``, checked against the configured architecture."""
        if not Path(path).is_file():
            raise ValueError(f"init_weights: {path} is not a file")
        model, _ = load_weights(path)
        if model.config != self.config.model:
            raise ValueError(
                f"init_weights: {path} holds a network of config {model.config}, but the run "
                f"is configured for {self.config.model}"
            )
        return model.train()

    @staticmethod
    def _check_dataset(name: str, ds: Dataset, model: UNetConfig) -> None:
        try:
            n = len(ds)
        except TypeError:
            raise ValueError(f"{name} must be a sized Dataset") from None
        if n < 1:
            raise ValueError(f"{name} is empty")
        item = ds[0]
        if not isinstance(item, dict) or "input" not in item or "label" not in item:
            raise ValueError(f"{name} items must be dicts with 'input' and 'label'")
        x, y = item["input"], item["label"]
        if x.dim() != 4 or x.shape[0] != model.in_channels:
            raise ValueError(
                f"{name}: input must have shape ({model.in_channels}, D, D, D), "
                f"got {tuple(x.shape)}"
            )
        if tuple(y.shape) != (1, *x.shape[1:]):
            raise ValueError(
                f"{name}: label must have shape (1, {', '.join(map(str, x.shape[1:]))}), "
                f"got {tuple(y.shape)}"
            )
        if any(s % model.min_size for s in x.shape[1:]):
            raise ValueError(
                f"{name}: grid sizes {tuple(x.shape[1:])} must be multiples of {model.min_size}"
            )

    def _resolve_amp(self) -> torch.dtype | None:
        amp = self.config.amp
        if amp == "off" or (amp == "auto" and self.device.type != "cuda"):
            return None
        if self.device.type != "cuda":
            return torch.bfloat16
        if amp == "auto":
            return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        return torch.bfloat16 if amp == "bf16" else torch.float16

    def _autocast(self):
        if self.amp_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=self.amp_dtype)

    def _to_device(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        nb = self.device.type == "cuda"
        x = batch["input"].to(self.device, non_blocking=nb).float()
        y = batch["label"].to(self.device, non_blocking=nb).float()
        if self.config.channels_last:
            x = x.contiguous(memory_format=torch.channels_last_3d)
        return x, y

    @contextlib.contextmanager
    def _cudnn_mode(self):
        """cuDNN flags for `fit` from the config; the caller's settings restored after."""
        old = torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark
        det = self.config.deterministic
        torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = det, not det
        try:
            yield
        finally:
            torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = old

    def _meta(self, row: dict) -> dict:
        return {
            "epoch": row["epoch"],
            "val_dsc_median": row["val_dsc_median"],
            "val_tpr_median": row["val_tpr_median"],
            "train_config": self.config.to_dict(),
        }

    def _write_csv(self) -> None:
        buf = io.StringIO()
        columns = LOG_COLUMNS + (EMA_LOG_COLUMNS if self.ema is not None else ())
        w = csv.DictWriter(buf, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        for row in self.history:
            w.writerow({k: row.get(k, "") for k in columns})
        atomic_write_text(self.out_dir / "log.csv", buf.getvalue())

    def _tensorboard(self):
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # tensorboard not installed: CSV only
            return None
        return SummaryWriter(str(self.out_dir / "tb"), purge_step=self.epoch + 1)
