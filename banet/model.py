"""BA-Net's 3D UNet (Tagliabue et al. 2021, Section III-B, Fig. 2c).

Input: (B, 4, D, D, D) voxel grids (channel 0 signed distance, channels 1-3 visible displacement),
D = 64 for the paper's grid; any D divisible by ``2**(len(widths) - 1)`` works (tests use 16^3).
Output: (B, 1, D, D, D) attachment *logits*; apply a sigmoid for probabilities.

The encoder contracts with 2^3 max-pooling down to D / 16 (4^3 at 64^3, so that a displacement on
one side of the tissue can influence the opposite side); the decoder expands with trilinear
interpolation (no transposed convolutions) and concatenates the encoder features of the same level
(skip connections); dropout follows every max-pool and every interpolation; a final 1^3
convolution gives one logit channel.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import io
import os
import tempfile
from collections.abc import Iterator
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from dissect_env.fileio import atomic_write_bytes

__all__ = [
    "PRECISIONS",
    "InferenceUNet",
    "UNet",
    "UNetConfig",
    "cpu_has_fast_bf16",
    "fuse_batchnorm",
    "load_weights",
    "num_parameters",
    "optimize_for_inference",
    "random_weights_file",
    "resolve_precision",
    "save_weights",
    "weights_nbytes",
]

_NORMS = ("batch", "none")
_DROPOUTS = ("element", "channel")


@dataclass(frozen=True)
class UNetConfig:
    """Architecture of the UNet; every field is stored with the weights.

    Attributes:
        in_channels: input channels (4: SDF + 3 displacement components).
        widths: feature channels per resolution level, finest first; ``len(widths) - 1`` max-pools.
            The paper gives no widths. Default 8-16-48-96-192, the shipped model's: five levels
            take 64^3 down to the paper's 4^3; the finest level's 262k voxels dominate the CPU
            time and set its width (the input has only 4 smooth channels, SDF and a
            kernel-smoothed displacement, so 8 features suffice there), while the coarse
            levels, which do the global reasoning (a grasp on one side, attachments on the
            other), hold almost all of the 3.25M parameters (12.4 MiB as float32, under the 16
            MiB limit without float16). It replaced 8-16-32-64-128 (1.47M parameters), which
            underfit: trained on 15000 samples it scored no better on its own training
            samples than on new ones (median DSC 0.805 and 0.808); widened (`banet.widen`) and
            trained 26 more epochs it scores 0.812 on the held-out set. The coarse levels cost
            little time: with `optimize_for_inference` the whole CPU prediction takes about
            7 % longer. 16-32-64-128-256 (5.9M parameters, 11.2 MiB as float16) was measured
            too: about 200-240 ms in float32 on 2 cores, over the CPU budget, because it
            doubles the finest level.
        convs: 3^3 convolutions per level, finest first, used in the encoder and the decoder of
            that level (the coarsest entry is the bottleneck). Default: UNet's usual two
            everywhere. One convolution at full resolution was measured too: with
            `optimize_for_inference` it saves only about 15 ms (float32) or 4 ms (bfloat16) of
            the CPU latency (examples/bench_banet.py), too little to give up the capacity that
            delineates the attachment boundary, which the DSC scores.
        norm: "batch" (BatchNorm3d after each convolution, folded into the convolution for
            inference by `fuse_batchnorm`) or "none".
        dropout: dropout probability after every max-pool and interpolation (paper: 0.5).
        dropout_mode: "element" (nn.Dropout, independent voxels) or "channel" (nn.Dropout3d,
            whole feature maps). Default "element": the paper says only "dropout", and with
            8-16 channels per level, dropping whole maps at p = 0.5 would often remove most of a
            level's features (at 8 channels, 1 time in 256 all of them), which is far harsher
            than the element-wise regularization the paper describes.
    """

    in_channels: int = 4
    widths: tuple[int, ...] = (8, 16, 48, 96, 192)
    convs: tuple[int, ...] = (2, 2, 2, 2, 2)
    norm: str = "batch"
    dropout: float = 0.5
    dropout_mode: str = "element"

    def __post_init__(self) -> None:
        if self.in_channels < 1:
            raise ValueError(f"in_channels must be >= 1, got {self.in_channels}")
        if len(self.widths) < 2 or any(int(w) < 1 for w in self.widths):
            raise ValueError(f"widths must hold >= 2 positive ints, got {self.widths!r}")
        if len(self.convs) != len(self.widths) or any(int(c) < 1 for c in self.convs):
            raise ValueError(
                f"convs must hold one int >= 1 per level ({len(self.widths)}), got {self.convs!r}"
            )
        if self.norm not in _NORMS:
            raise ValueError(f"norm must be one of {_NORMS}, got {self.norm!r}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.dropout_mode not in _DROPOUTS:
            raise ValueError(f"dropout_mode must be one of {_DROPOUTS}, got {self.dropout_mode!r}")
        # Normalize lists (e.g. from JSON) to tuples so configs compare and hash equal.
        object.__setattr__(self, "widths", tuple(int(w) for w in self.widths))
        object.__setattr__(self, "convs", tuple(int(c) for c in self.convs))

    @property
    def min_size(self) -> int:
        """Grid side lengths must be multiples of this (one halving per max-pool)."""
        return 2 ** (len(self.widths) - 1)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> UNetConfig:
        return cls(**d)


class _ConvBlock(nn.Sequential):
    """``n`` x (3^3 convolution, optional BatchNorm, ReLU)."""

    def __init__(self, cin: int, cout: int, n: int, norm: str) -> None:
        layers: list[nn.Module] = []
        for i in range(n):
            layers.append(
                nn.Conv3d(cin if i == 0 else cout, cout, 3, padding=1, bias=norm == "none")
            )
            if norm == "batch":
                layers.append(nn.BatchNorm3d(cout))
            layers.append(nn.ReLU(inplace=True))
        super().__init__(*layers)


class UNet(nn.Module):
    """BA-Net UNet: (B, in_channels, D, D, D) -> (B, 1, D, D, D) attachment logits."""

    def __init__(self, config: UNetConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or UNetConfig()
        w, c = cfg.widths, cfg.convs
        drop = nn.Dropout if cfg.dropout_mode == "element" else nn.Dropout3d
        self.enc = nn.ModuleList()
        cin = cfg.in_channels
        for level in range(len(w)):
            self.enc.append(_ConvBlock(cin, w[level], c[level], cfg.norm))
            cin = w[level]
        self.dec = nn.ModuleList(
            _ConvBlock(w[level + 1] + w[level], w[level], c[level], cfg.norm)
            for level in range(len(w) - 1)
        )
        # One dropout module per site keeps the structure explicit; they hold no parameters.
        self.drop_down = nn.ModuleList(drop(cfg.dropout) for _ in range(len(w) - 1))
        self.drop_up = nn.ModuleList(drop(cfg.dropout) for _ in range(len(w) - 1))
        self.head = nn.Conv3d(w[0], 1, 1)

    def check_input(self, x: torch.Tensor) -> None:
        """Raise a clear error unless ``x`` is (B, in_channels, D, D, D) with D a multiple of
        `UNetConfig.min_size`."""
        cfg = self.config
        if x.dim() != 5 or x.shape[1] != cfg.in_channels:
            raise ValueError(
                f"x must have shape (B, {cfg.in_channels}, D, D, D), got {tuple(x.shape)}"
            )
        if any(s % cfg.min_size for s in x.shape[2:]):
            raise ValueError(
                f"x's spatial sizes must be multiples of {cfg.min_size}, got {tuple(x.shape[2:])}"
            )

    def encode(self, x: torch.Tensor) -> list[torch.Tensor]:
        """The encoder's output at every level, finest first (the skips and the bottleneck)."""
        skips = []
        for level, block in enumerate(self.enc):
            if level > 0:
                x = self.drop_down[level - 1](F.max_pool3d(x, 2))
            x = block(x)
            skips.append(x)
        return skips

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.check_input(x)
        skips = self.encode(x)
        x = skips[-1]
        for level in range(len(self.dec) - 1, -1, -1):
            skip = skips[level]
            x = F.interpolate(x, size=skip.shape[2:], mode="trilinear", align_corners=False)
            x = self.drop_up[level](x)
            x = self.dec[level](torch.cat([x, skip], dim=1))
        return self.head(x)


def fuse_batchnorm(model: UNet) -> UNet:
    """A copy of ``model`` in eval mode with every BatchNorm folded into its convolution.

    Same outputs in eval mode (to float rounding), one memory pass less per convolution.
    """
    fused = copy.deepcopy(model).eval()
    for block in [*fused.enc, *fused.dec]:
        layers = list(block)
        out: list[nn.Module] = []
        i = 0
        while i < len(layers):
            nxt = layers[i + 1] if i + 1 < len(layers) else None
            if isinstance(layers[i], nn.Conv3d) and isinstance(nxt, nn.BatchNorm3d):
                out.append(fuse_conv_bn_eval(layers[i], nxt))
                i += 2
            else:
                out.append(layers[i])
                i += 1
        for name in list(block._modules):
            del block._modules[name]
        for j, layer in enumerate(out):
            block.add_module(str(j), layer)
    return fused


class _OneDnnConv3d(nn.Conv3d):
    """Conv3d that always runs oneDNN (MKLDNN) on CPU.

    For a batch of one, PyTorch's CPU heuristic sends 3D convolutions with few channels
    (N * C * D * H <= 20480, e.g. the 4-channel input at 64^3) to its im2col fallback, which is
    several times slower here (examples/bench_banet.py); oneDNN gives the same result.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if (
            x.device.type == "cpu"
            and torch.backends.mkldnn.is_available()
            and (x.dtype == torch.float32 or cpu_has_fast_bf16())
            and not torch.compiler.is_compiling()  # Inductor picks its own convolution
        ):
            try:
                return torch.ops.aten.mkldnn_convolution(
                    x, self.weight, self.bias, self.padding, self.stride, self.dilation, self.groups
                )
            except (AttributeError, RuntimeError):  # op missing or refused: the default path
                pass
        return super().forward(x)


def _to_onednn_convs(module: nn.Module) -> None:
    for name, child in module.named_children():
        if type(child) is nn.Conv3d:
            new = _OneDnnConv3d(
                child.in_channels,
                child.out_channels,
                child.kernel_size,
                padding=child.padding,
                bias=child.bias is not None,
            )
            new.load_state_dict(child.state_dict())
            setattr(module, name, new)
        else:
            _to_onednn_convs(child)


@functools.cache
def cpu_has_fast_bf16() -> bool:
    """Whether this CPU runs bfloat16 convolutions natively (AMX or AVX512-BF16)."""
    try:
        return bool(torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())
    except AttributeError:  # private helpers missing in some torch builds: be conservative
        return False


@contextlib.contextmanager
def strict_float32():
    """Within the block, float32 convolutions and matmuls on CUDA are float32, not cuDNN's and
    cuBLAS's default TF32 (10-bit mantissa), so GPU results match the CPU's float32 path; the
    previous settings are restored afterwards. No effect on CPU work."""
    saved = torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32
    torch.backends.cudnn.allow_tf32 = torch.backends.cuda.matmul.allow_tf32 = False
    try:
        yield
    finally:
        torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32 = saved


def _check_device(device: str | torch.device) -> torch.device:
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        dev = None
    if dev is None or dev.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'cpu' or 'cuda', got {device!r}")
    return dev


_PRECISIONS = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}
PRECISIONS = ("auto", *_PRECISIONS)
"""What `resolve_precision` accepts."""


def resolve_precision(precision: str, device: str | torch.device) -> torch.dtype:
    """ "auto" -> fp32 on CPU, fp16 on CUDA; or the named one.

    Not bf16 on CPU by default, although a CPU with AMX runs it faster (`banet bench`: network
    38.6 against 66.1 ms on 2 cores): with BatchNorm folded into the convolutions, bf16's 8-bit
    mantissa moved one trained checkpoint's median test DSC from 0.750 (fp32) to 0.706 and its
    TPR from 76 % to 71 % (another lost 0.002); fp16 (11 bits, emulated on the CPU) stayed
    within 0.003 of fp32. fp32 meets the 250 ms CPU budget (84.7 ms for a whole prediction).
    """
    dev = _check_device(device)
    if precision == "auto":
        return torch.float16 if dev.type == "cuda" else torch.float32
    if precision not in _PRECISIONS:
        raise ValueError(
            f"precision must be 'auto' or one of {list(_PRECISIONS)}, got {precision!r}"
        )
    if dev.type == "cpu" and precision == "fp16":
        raise ValueError("precision 'fp16' is not supported on CPU; use 'bf16' or 'fp32'")
    return _PRECISIONS[precision]


class InferenceUNet(nn.Module):
    """A `UNet` prepared for fast prediction: float32 input in, float32 logits out.

    Built by `optimize_for_inference`; internally BatchNorm is folded, dropout removed, the
    tensors are channels-last (NDHWC) and in ``dtype``.
    """

    def __init__(self, net: UNet, dtype: torch.dtype, channels_last: bool) -> None:
        super().__init__()
        self.net, self.dtype, self.channels_last = net, dtype, channels_last
        self.config = net.config

    def prepare(self, x: torch.Tensor) -> torch.Tensor:
        """Float32 input as the folded network takes it: its dtype and memory format."""
        x = x.to(self.dtype)
        return x.contiguous(memory_format=torch.channels_last_3d) if self.channels_last else x

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(self.prepare(x)).float().contiguous()


def optimize_for_inference(
    model: UNet, device: str = "cpu", precision: str = "auto", channels_last: bool = True
) -> InferenceUNet:
    """A copy of ``model`` for prediction on ``device``; ``model`` itself is left untouched.

    precision: "auto" (fp32 on CPU, fp16 on CUDA; see `resolve_precision`), "fp32", "bf16"
    or "fp16" (CUDA only). The result maps float32 (B, C, D, D, D) input on ``device``
    to float32 logits; use it under `torch.inference_mode()`.
    """
    dev = _check_device(device)
    dtype = resolve_precision(precision, dev)
    net = fuse_batchnorm(model)
    for i in range(len(net.drop_down)):
        net.drop_down[i] = nn.Identity()
        net.drop_up[i] = nn.Identity()
    if dev.type == "cpu":
        _to_onednn_convs(net)
    net = net.to(device=dev, dtype=dtype)
    if channels_last:
        net = net.to(memory_format=torch.channels_last_3d)
    return InferenceUNet(net, dtype, channels_last).eval()


WEIGHTS_FORMAT = "banet-weights/1"


def save_weights(
    model: UNet,
    path: str | os.PathLike,
    dtype: torch.dtype = torch.float32,
    extra: dict | None = None,
) -> None:
    """Write ``model``'s config and weights (cast to ``dtype``) to ``path``, atomically.

    ``extra`` holds JSON-like metadata (training config, data version, metrics) kept beside them.
    Float16 halves the file at a relative rounding of 5e-4 per weight (BatchNorm statistics
    included), which changes the logits far less than the decision threshold's margin.
    """
    if dtype not in (torch.float32, torch.float16, torch.bfloat16):
        raise ValueError(f"dtype must be float32, float16 or bfloat16, got {dtype}")
    state = {
        k: (v.detach().to("cpu", dtype) if v.is_floating_point() else v.detach().cpu())
        for k, v in model.state_dict().items()
    }
    blob = {
        "format": WEIGHTS_FORMAT,
        "config": model.config.to_dict(),
        "state_dict": state,
        "extra": extra or {},
    }
    buf = io.BytesIO()
    torch.save(blob, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_weights(path: str | os.PathLike, device: str = "cpu") -> tuple[UNet, dict]:
    """(model in eval mode, float32, on ``device``; its ``extra`` metadata) from `save_weights`.

    Also reads a `banet.train` checkpoint (``last.pt``), taking its model part.
    """
    blob = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(blob, dict):
        raise ValueError(f"{path} is not a BA-Net weights file")
    if blob.get("format") == WEIGHTS_FORMAT:
        cfg, state, extra = blob["config"], blob["state_dict"], dict(blob["extra"])
    elif str(blob.get("format", "")).startswith("banet-train-checkpoint/"):
        cfg, state = blob["config"]["model"], blob["model"]
        extra = {"epoch": blob["epoch"], "train_config": blob["config"]}
    else:
        raise ValueError(f"{path} is not a BA-Net weights file (format {blob.get('format')!r})")
    model = UNet(UNetConfig.from_dict(cfg))
    model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state.items()})
    return model.to(device).eval(), extra


@contextlib.contextmanager
def random_weights_file(seed: int = 0, config: UNetConfig | None = None) -> Iterator[str]:
    """The path of an untrained network (``config``, default `UNetConfig()`, initialised from
    ``seed``) saved in a temporary folder that is removed on exit: what ``--random-weights``
    runs load, also in worker processes, without leaving a file behind. The caller's torch
    random state is left as it was."""
    with tempfile.TemporaryDirectory(prefix="banet-random-") as folder:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            model = UNet(config or UNetConfig())
        path = os.path.join(folder, "random.pt")
        save_weights(model, path)
        yield path


def num_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def weights_nbytes(model: nn.Module, dtype: torch.dtype = torch.float32) -> int:
    """Bytes of the parameters and buffers (BatchNorm statistics) when stored as ``dtype``."""
    n = sum(t.numel() for t in model.state_dict().values() if t.is_floating_point())
    return n * torch.empty((), dtype=dtype).element_size()
