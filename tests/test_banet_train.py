"""BA-Net training: learning on synthetic data, exact resume, logs, CLI (tiny grids, CPU)."""

from __future__ import annotations

import csv
import io
import math

import numpy as np
import pytest
import torch

from banet.cli import main
from banet.metrics import binarize, dice_score, true_positive_rate
from banet.model import UNetConfig, load_weights
from banet.synthetic import SyntheticBlobs
from banet.train import EMA_LOG_COLUMNS, LOG_COLUMNS, TrainConfig, Trainer, checkpoint_files

TINY = UNetConfig(widths=(4, 8, 16), convs=(1, 1, 1), dropout=0.1)


pytestmark = pytest.mark.usefixtures("two_torch_threads")


def _config(**kw) -> TrainConfig:
    base = {"model": TINY, "epochs": 2, "batch_size": 8, "lr": 3e-2, "seed": 7}
    return TrainConfig(**{**base, **kw})


class _Stop(Exception):
    pass


class _StopAfter(Trainer):
    """Simulates a run killed right after an epoch's checkpoint."""

    stop_at = 1

    def on_epoch_end(self, epoch, row):
        if epoch == self.stop_at:
            raise _Stop


def _cut_and_resume(full: Trainer, cfg, train, val, out) -> Trainer:
    """A run of ``cfg`` killed after epoch 1 and resumed, checked equal to ``full`` (fitted)."""
    with pytest.raises(_Stop):
        _StopAfter(cfg, train, val, out, progress=False).fit()
    resumed = Trainer(cfg, train, val, out, resume=True, progress=False)
    resumed.fit()
    for k, v in full.model.state_dict().items():
        assert torch.equal(v, resumed.model.state_dict()[k]), k
    return resumed


def test_training_reduces_the_loss(tmp_path):
    train, val = SyntheticBlobs(48, 16, seed=0), SyntheticBlobs(16, 16, seed=1)
    trainer = Trainer(_config(epochs=4), train, val, tmp_path, progress=False)
    before = trainer.evaluate()
    history = trainer.fit()
    after = history[-1]
    assert len(history) == 4 and trainer.epoch == 4
    assert after["val_loss"] < 0.9 * before["val_loss"]
    assert history[-1]["train_loss"] < history[0]["train_loss"]
    assert all(math.isfinite(v) for r in history for v in r.values())


def test_bf16_on_cpu_learns_and_validates_in_bf16(tmp_path):
    train, val = SyntheticBlobs(48, 16, seed=0), SyntheticBlobs(16, 16, seed=1)
    trainer = Trainer(_config(epochs=4, amp="bf16"), train, val, tmp_path, progress=False)
    assert trainer.amp_dtype == torch.bfloat16
    with trainer._autocast():
        out = trainer.net(train[0]["input"][None].float())
    assert out.dtype == torch.bfloat16
    before = trainer.evaluate()
    history = trainer.fit()
    assert history[-1]["val_loss"] < 0.9 * before["val_loss"]
    assert all(math.isfinite(v) for r in history for v in r.values())
    # auto stays float32 on CPU, so that CPU runs are the same on every CPU
    assert Trainer(_config(), train, val, tmp_path / "auto", progress=False).amp_dtype is None


def test_head_starts_at_the_output_prior(tmp_path):
    data = SyntheticBlobs(4, 16, seed=0)
    trainer = Trainer(_config(output_prior=0.01), data, data, tmp_path, progress=False)
    assert trainer.model.head.bias.item() == pytest.approx(math.log(0.01 / 0.99))
    with torch.no_grad():
        p = torch.sigmoid(trainer.model.eval()(data[0]["input"][None].float()))
    assert 0.001 < float(p.median()) < 0.1


def test_resume_equals_uninterrupted_run(tmp_path):
    train, val = SyntheticBlobs(16, 16, seed=0), SyntheticBlobs(8, 16, seed=1)
    cfg = _config(epochs=3)
    full = Trainer(cfg, train, val, tmp_path / "full", progress=False)
    full.fit()

    with pytest.raises(_Stop):
        _StopAfter(cfg, train, val, tmp_path / "cut", progress=False).fit()
    with pytest.raises(ValueError, match="resume=True"):
        Trainer(cfg, train, val, tmp_path / "cut", progress=False)
    resumed = Trainer(cfg, train, val, tmp_path / "cut", resume=True, progress=False)
    assert resumed.epoch == 1
    resumed.fit()

    assert resumed.epoch == 3
    for k, v in full.model.state_dict().items():
        assert torch.equal(v, resumed.model.state_dict()[k]), k
    opt_a, opt_b = full.optimizer.state_dict()["state"], resumed.optimizer.state_dict()["state"]
    for i in opt_a:
        assert torch.equal(opt_a[i]["exp_avg_sq"], opt_b[i]["exp_avg_sq"])
    assert full.scheduler.state_dict() == resumed.scheduler.state_dict()
    drop_time = [{k: v for k, v in r.items() if k != "time_s"} for r in full.history]
    assert drop_time == [{k: v for k, v in r.items() if k != "time_s"} for r in resumed.history]
    # A different seed trains to different weights: the equality above is not vacuous.
    other = Trainer(_config(epochs=3, seed=8), train, val, tmp_path / "other", progress=False)
    other.fit()
    assert not torch.equal(other.model.head.weight, full.model.head.weight)


def test_resume_refuses_a_changed_config(tmp_path):
    train, val = SyntheticBlobs(8, 16, seed=0), SyntheticBlobs(8, 16, seed=1)
    with pytest.raises(_Stop):
        _StopAfter(_config(), train, val, tmp_path, progress=False).fit()
    with pytest.raises(ValueError, match="lr"):
        Trainer(_config(lr=1e-2), train, val, tmp_path, resume=True, progress=False)
    # The checkpoint holds the weights too: banet.model.load_weights reads it.
    model, extra = load_weights(tmp_path / "last.pt")
    assert model.config == TINY and extra["epoch"] == 1
    # Without its optimizer file the checkpoint cannot continue, and says so.
    (tmp_path / "last.optim-0001-0.pt").unlink()
    with pytest.raises(ValueError, match="optimizer state"):
        Trainer(_config(), train, val, tmp_path, resume=True, progress=False)


def test_logs_and_best_weights(tmp_path):
    train, val = SyntheticBlobs(8, 16, seed=0), SyntheticBlobs(8, 16, seed=1)
    trainer = Trainer(_config(), train, val, tmp_path, progress=False)
    trainer.fit()
    with open(tmp_path / "log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0].keys()) == LOG_COLUMNS
    assert [int(r["epoch"]) for r in rows] == [1, 2]
    for r in rows:
        vals = {k: float(v) for k, v in r.items()}
        assert all(math.isfinite(v) for v in vals.values())
        assert 0.0 <= vals["val_dsc_median"] <= 1.0 and 0.0 <= vals["val_tpr_median"] <= 1.0
        assert vals["val_dsc_q25"] <= vals["val_dsc_median"] <= vals["val_dsc_q75"]
    assert float(rows[1]["val_loss"]) == pytest.approx(trainer.history[1]["val_loss"])
    model, extra = load_weights(tmp_path / "best.pt")
    best = max(trainer.history, key=lambda r: r["val_dsc_median"])
    assert extra["epoch"] == best["epoch"] and model.config == TINY
    assert (tmp_path / "config.json").exists()
    # One optimizer file, of the last epoch: older ones are removed once the pair is complete;
    # without a moving average there is no file for one.
    assert sorted(p.name for p in tmp_path.glob("last.*-*.pt")) == ["last.optim-0002-0.pt"]
    assert checkpoint_files(tmp_path / "last.pt") == [
        tmp_path / "last.pt",
        tmp_path / "last.optim-0002-0.pt",
    ]
    with pytest.raises(ValueError, match="not a checkpoint of"):
        checkpoint_files(tmp_path / "best.pt")  # weights, not a training checkpoint


def test_bad_datasets_and_configs(tmp_path):
    good = SyntheticBlobs(4, 16)
    with pytest.raises(ValueError, match="multiples of 4"):
        Trainer(_config(), SyntheticBlobs(4, 18), good, tmp_path)

    class WrongLabel(SyntheticBlobs):
        def __getitem__(self, i):
            item = super().__getitem__(i)
            return {**item, "label": item["label"][:, :8]}

    with pytest.raises(ValueError, match="label must have shape"):
        Trainer(_config(), good, WrongLabel(4, 16), tmp_path)
    with pytest.raises(ValueError, match="CUDA only"):
        TrainConfig(amp="fp16")
    with pytest.raises(ValueError, match="epochs"):
        TrainConfig(epochs=0)
    with pytest.raises(ValueError, match="output_prior"):
        TrainConfig(output_prior=1.0)
    cfg = _config()
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg


def test_cli_train_on_synthetic(tmp_path, capsys):
    args = ["train", "--synthetic", "20", "--synthetic-size", "16", "--out", str(tmp_path)]
    args += ["--widths", "4", "8", "16", "--convs", "1", "1", "1", "--epochs", "1"]
    args += ["--batch-size", "8", "--no-progress"]
    assert main(args) == 0
    assert (tmp_path / "log.csv").exists() and (tmp_path / "last.pt").exists()
    assert "best epoch 1" in capsys.readouterr().err
    # Running it again without --resume is refused with a clear message, not a traceback.
    assert main(args) == 2
    assert "resume" in capsys.readouterr().err
    assert main([*args, "--resume"]) == 0  # already finished: nothing to do
    with pytest.raises(SystemExit):
        main(["train", "--out", str(tmp_path)])  # neither --data nor --synthetic


def test_preload_trains_identically(tmp_path):
    train, val = SyntheticBlobs(12, 16, seed=0), SyntheticBlobs(4, 16, seed=1)
    a = Trainer(_config(epochs=1), train, val, tmp_path / "a", progress=False)
    b = Trainer(_config(epochs=1, preload=True), train, val, tmp_path / "b", progress=False)
    a.fit()
    b.fit()
    for k, v in a.model.state_dict().items():
        assert torch.equal(v, b.model.state_dict()[k]), k


def test_validation_metrics_agree_with_numpy_metrics(tmp_path):
    train, val = SyntheticBlobs(16, 16, seed=0), SyntheticBlobs(6, 16, seed=1)
    trainer = Trainer(_config(epochs=2, batch_size=4), train, val, tmp_path, progress=False)
    trainer.fit()
    trainer.model.eval()
    with torch.no_grad():
        x = torch.stack([val[i]["input"] for i in range(len(val))]).float()
        prob = torch.sigmoid(trainer.model(x)).numpy()
    label = torch.stack([val[i]["label"] for i in range(len(val))]).numpy()
    pred = binarize(prob, 0.5)
    got = trainer.evaluate()
    assert got["val_dsc_median"] == pytest.approx(float(np.median(dice_score(pred, label))))
    assert got["val_tpr_mean"] == pytest.approx(float(true_positive_rate(pred, label).mean()))


def test_time_budget_pauses_and_resume_finishes(tmp_path):
    train, val = SyntheticBlobs(8, 16, seed=0), SyntheticBlobs(4, 16, seed=1)
    cfg = _config(epochs=3)
    # A budget too small for a second epoch: one epoch runs, is checkpointed, and fit returns.
    paused = Trainer(cfg, train, val, tmp_path, progress=False)
    paused.fit(max_seconds=1e-6)
    assert paused.epoch == 1
    again = Trainer(cfg, train, val, tmp_path, resume=True, progress=False)
    again.fit()
    assert again.epoch == 3 and [r["epoch"] for r in again.history] == [1, 2, 3]
    with pytest.raises(ValueError, match="max_seconds"):
        again.fit(max_seconds=0)


def test_init_weights_warm_starts_a_new_schedule(tmp_path):
    train, val = SyntheticBlobs(16, 16, seed=0), SyntheticBlobs(8, 16, seed=1)
    first = Trainer(_config(epochs=2), train, val, tmp_path / "a", progress=False)
    first.fit()
    trained, _ = load_weights(tmp_path / "a" / "best.pt")
    warm = Trainer(
        _config(epochs=1, lr=1e-3, init_weights=str(tmp_path / "a" / "best.pt")),
        train,
        val,
        tmp_path / "b",
        progress=False,
    )
    for k, v in trained.state_dict().items():
        assert torch.equal(warm.model.state_dict()[k], v), k
    # The optimizer and the one-cycle schedule start afresh.
    assert not warm.optimizer.state
    assert warm.scheduler.last_epoch == 0 and warm.epoch == 0
    warm.fit()
    assert warm.epoch == 1
    _, extra = load_weights(tmp_path / "b" / "best.pt")
    assert extra["train_config"]["init_weights"] == str(tmp_path / "a" / "best.pt")
    # A resumed warm-started run takes its weights from its checkpoint, not the initial file.
    init = tmp_path / "init.pt"
    init.write_bytes((tmp_path / "a" / "best.pt").read_bytes())
    cfg = _config(epochs=2, init_weights=str(init))
    with pytest.raises(_Stop):
        _StopAfter(cfg, train, val, tmp_path / "e", progress=False).fit()
    init.unlink()
    resumed = Trainer(cfg, train, val, tmp_path / "e", resume=True, progress=False)
    assert resumed.epoch == 1
    resumed.fit()
    assert resumed.epoch == 2
    with pytest.raises(ValueError, match=r"init_weights: .* is not a file"):
        Trainer(_config(init_weights=str(tmp_path / "none.pt")), train, val, tmp_path / "c")
    other = UNetConfig(widths=(4, 8), convs=(1, 1), dropout=0.1)
    with pytest.raises(ValueError, match=r"init_weights: .* holds a network of config"):
        Trainer(
            _config(model=other, init_weights=str(tmp_path / "a" / "best.pt")),
            train,
            val,
            tmp_path / "d",
        )


def test_symmetries_train_on_transformed_items_and_resume_exactly(tmp_path):
    from banet.symmetry import SYMMETRIES, transform_field, transform_input

    train, val = SyntheticBlobs(16, 16, seed=0), SyntheticBlobs(8, 16, seed=1)
    cfg = _config(epochs=2, symmetries=True)
    trainer = Trainer(cfg, train, val, tmp_path / "step", progress=False)
    seen, labels = [], []
    trainer.model.register_forward_pre_hook(lambda m, a: seen.append(a[0].detach().clone()))
    terms = trainer.loss_fn.terms
    trainer.loss_fn.terms = lambda logits, y: labels.append(y.clone()) or terms(logits, y)
    batch = {k: torch.stack([train[i][k] for i in range(8)]) for k in ("input", "label")}
    trainer.symmetry_generator.manual_seed(5)
    trainer.train_step(batch)
    codes = torch.randint(0, len(SYMMETRIES), (8,), generator=torch.Generator().manual_seed(5))
    codes = codes.tolist()
    assert len(set(codes)) > 1
    x = batch["input"].float()
    want = torch.cat([transform_input(x[i : i + 1], SYMMETRIES[c]) for i, c in enumerate(codes)])
    assert torch.equal(seen[0], want)
    assert not torch.equal(seen[0], x)
    # The loss saw the labels moved the same way.
    y = batch["label"].float()
    ys = torch.cat([transform_field(y[i : i + 1], SYMMETRIES[c]) for i, c in enumerate(codes)])
    assert torch.equal(labels[0], ys) and not torch.equal(ys, y)

    full = Trainer(cfg, train, val, tmp_path / "full", progress=False)
    full.fit()
    _cut_and_resume(full, cfg, train, val, tmp_path / "cut")
    plain = Trainer(_config(epochs=2), train, val, tmp_path / "plain", progress=False)
    plain.fit()
    assert not torch.equal(plain.model.head.weight, full.model.head.weight)


def test_calibration_sets_validation_statistics_and_resumes_exactly(tmp_path):
    from banet.calibrate import batchnorm_layers

    train, val = SyntheticBlobs(24, 16, seed=0), SyntheticBlobs(8, 16, seed=1)
    cfg = _config(epochs=2, calibrate_samples=12, symmetries=True)
    full = Trainer(cfg, train, val, tmp_path / "full", progress=False)
    means = []
    evaluate = full.evaluate
    full.evaluate = lambda: (
        means.append([m.running_mean.clone() for m in batchnorm_layers(full.model)]) or evaluate()
    )
    full.fit()
    # Validation saw the statistics of 12 fixed training items with dropout off, and the
    # checkpoint holds them.
    saved = batchnorm_layers(load_weights(tmp_path / "full" / "last.pt")[0])
    assert full.calibrate() == 12
    for a, b, c in zip(means[-1], batchnorm_layers(full.model), saved, strict=True):
        torch.testing.assert_close(a, b.running_mean)
        assert torch.equal(a, c.running_mean)
    # ... which differ from training's running averages, and the run still resumes exactly.
    off = _config(epochs=2, symmetries=True, calibrate_samples=0)
    plain = Trainer(off, train, val, tmp_path / "p", progress=False)
    plain.fit()
    assert not torch.equal(plain.model.enc[0][1].running_var, full.model.enc[0][1].running_var)
    for k, v in plain.model.state_dict().items():
        if "running" not in k and "num_batches" not in k:
            assert torch.equal(v, full.model.state_dict()[k]), k
    resumed = _cut_and_resume(full, cfg, train, val, tmp_path / "cut")
    assert [r["val_loss"] for r in resumed.history] == [r["val_loss"] for r in full.history]
    with pytest.raises(ValueError, match="calibrate_samples"):
        _config(calibrate_samples=-1)


class _Snapshots(Trainer):
    """Records the model's parameters after every optimizer step."""

    def train_step(self, batch):
        out = super().train_step(batch)
        self.snapshots.append([p.detach().clone() for p in self.model.parameters()])
        return out


def test_moving_average_of_the_weights_is_kept_validated_saved_and_resumed(tmp_path):
    train, val = SyntheticBlobs(24, 16, seed=0), SyntheticBlobs(8, 16, seed=1)
    cfg = _config(epochs=2, ema_decay=0.8, calibrate_samples=8)
    full = _Snapshots(cfg, train, val, tmp_path / "full", progress=False)
    full.snapshots = []
    full.fit()
    # The average follows w_ema <- 0.8 w_ema + 0.2 w after each of the 6 steps, from the first.
    want = full.snapshots[0]
    for snap in full.snapshots[1:]:
        want = [0.8 * a + 0.2 * b for a, b in zip(want, snap, strict=True)]
    got = list(full.ema.module.parameters())
    assert len(full.snapshots) == 6
    for a, b in zip(want, got, strict=True):
        torch.testing.assert_close(a, b)
    assert not torch.equal(got[-1], full.snapshots[-1][-1])
    # It is validated on its own, logged, and its best epoch saved with its own scores.
    rows = list(csv.DictReader(open(tmp_path / "full" / "log.csv")))
    assert all(r["ema_val_dsc_median"] != "" for r in rows)
    assert all(r["ema_val_loss"] != r["val_loss"] for r in rows)
    best = max(full.history, key=lambda r: r["ema_val_dsc_median"])
    model, extra = load_weights(tmp_path / "full" / "ema_best.pt")
    assert extra["val_dsc_median"] == best["ema_val_dsc_median"]
    assert extra["ema_decay"] == 0.8 and model.config == TINY
    last, extra = load_weights(tmp_path / "full" / "ema_last.pt")
    assert extra["epoch"] == 2 and extra["val_dsc_median"] == full.history[-1]["ema_val_dsc_median"]
    for a, b in zip(last.parameters(), full.ema.module.parameters(), strict=True):
        assert torch.equal(a, b)
    # The model itself trains exactly as without the average, and the run resumes exactly.
    off = _config(epochs=2, calibrate_samples=8)
    plain = Trainer(off, train, val, tmp_path / "p", progress=False)
    plain.fit()
    for k, v in plain.model.state_dict().items():
        assert torch.equal(v, full.model.state_dict()[k]), k
    assert not (tmp_path / "p" / "ema_best.pt").exists()
    assert tuple(rows[0]) == LOG_COLUMNS + EMA_LOG_COLUMNS
    assert tuple(next(csv.DictReader(open(tmp_path / "p" / "log.csv")))) == LOG_COLUMNS
    resumed = _cut_and_resume(full, cfg, train, val, tmp_path / "cut")
    for k, v in full.ema.state_dict().items():
        assert torch.equal(v, resumed.ema.state_dict()[k]), k
    assert [r["ema_val_loss"] for r in resumed.history] == [r["ema_val_loss"] for r in full.history]
    with pytest.raises(ValueError, match="ema_decay"):
        _config(ema_decay=1.0)


class _SmallFiles(_StopAfter):
    """Checkpoint side files of at most 3 kB of tensors, so that every state is split."""

    checkpoint_file_bytes = 3000


def _ema_run_and_cut(tmp_path, stopper):
    """A 2-epoch run with a moving average, and the same run cut after epoch 1 by
    ``stopper``: (config, train set, validation set, the finished trainer, the cut's folder)."""
    train, val = SyntheticBlobs(16, 16, seed=0), SyntheticBlobs(8, 16, seed=1)
    cfg = _config(epochs=2, ema_decay=0.8, calibrate_samples=8)
    full = Trainer(cfg, train, val, tmp_path / "full", progress=False)
    full.fit()
    cut = tmp_path / "cut"
    with pytest.raises(_Stop):
        stopper(cfg, train, val, cut, progress=False).fit()
    return cfg, train, val, full, cut


def _assert_same_weights_and_average(a: Trainer, b: Trainer) -> None:
    for k, v in a.model.state_dict().items():
        assert torch.equal(v, b.model.state_dict()[k]), k
    for k, v in a.ema.state_dict().items():
        assert torch.equal(v, b.ema.state_dict()[k]), k


def test_checkpoint_side_files_are_split_by_size_and_resume_exactly(tmp_path):
    cfg, train, val, full, cut = _ema_run_and_cut(tmp_path, _SmallFiles)
    optim, ema = sorted(cut.glob("last.optim-*.pt")), sorted(cut.glob("last.ema-*.pt"))
    # TINY's AdamW moments (2 x 4 bytes x ~5.7k weights) and its average need several files.
    assert len(optim) >= 3 and len(ema) >= 2
    assert all(p.name.startswith("last.optim-0001-") for p in optim)
    state = torch.load(cut / "last.pt", weights_only=True)
    assert state["optimizer_files"] == [f"last.optim-0001-{k}.pt" for k in range(len(optim))]
    for p in optim + ema:
        part = torch.load(p, weights_only=True)
        assert sum(v.numel() * v.element_size() for v in _tensors(part["items"])) <= 3000 or (
            len(part["items"]) == 1
        )
    # Resumed with the default size (one file each), it ends where the run without a cut did.
    resumed = Trainer(cfg, train, val, cut, resume=True, progress=False)
    resumed.fit()
    _assert_same_weights_and_average(full, resumed)
    opt_a, opt_b = full.optimizer.state_dict()["state"], resumed.optimizer.state_dict()["state"]
    assert opt_a.keys() == opt_b.keys()
    for i in opt_a:
        assert torch.equal(opt_a[i]["exp_avg"], opt_b[i]["exp_avg"])
    # The split files of epoch 1 are gone once epoch 2's are complete.
    assert sorted(p.name for p in cut.glob("last.*-*.pt")) == [
        "last.ema-0002-0.pt",
        "last.optim-0002-0.pt",
    ]


def test_resume_names_a_missing_or_stale_side_file(tmp_path):
    train, val = SyntheticBlobs(8, 16, seed=0), SyntheticBlobs(8, 16, seed=1)
    cfg = _config(epochs=3, ema_decay=0.8, calibrate_samples=0)
    with pytest.raises(_Stop):
        _SmallFiles(cfg, train, val, tmp_path, progress=False).fit()
    last_ema = sorted(tmp_path.glob("last.ema-*.pt"))[-1]
    saved = last_ema.read_bytes()
    last_ema.unlink()
    with pytest.raises(ValueError, match=r"moving average .*missing"):
        Trainer(cfg, train, val, tmp_path, resume=True, progress=False)
    # A side file of another epoch (a copy mixed up between runs) is refused, not loaded.
    part = torch.load(io.BytesIO(saved), weights_only=True)
    torch.save({**part, "epoch": 7}, last_ema)
    with pytest.raises(ValueError, match="epoch 7"):
        Trainer(cfg, train, val, tmp_path, resume=True, progress=False)
    # So is one of the same epoch written by another save (two machines resumed from one copy).
    torch.save({**part, "token": "0" * 16}, last_ema)
    with pytest.raises(ValueError, match="another save"):
        Trainer(cfg, train, val, tmp_path, resume=True, progress=False)
    last_ema.write_bytes(saved)
    assert Trainer(cfg, train, val, tmp_path, resume=True, progress=False).epoch == 1


def test_checkpoints_of_the_first_format_still_resume(tmp_path):
    """Format 1 (one optimizer file, the moving average inside last.pt), as runs before
    2026-12-22 wrote it, continues exactly like the current format."""
    cfg, train, val, full, cut = _ema_run_and_cut(tmp_path, _StopAfter)
    new = torch.load(cut / "last.pt", weights_only=True)
    moments = torch.load(cut / new["optimizer_files"][0], weights_only=True)["items"]
    optim: dict = {}
    for key, v in moments.items():
        i, name = key.split(".", 1)
        optim.setdefault(int(i), {})[name] = v
    ema = torch.load(cut / new["ema_files"][0], weights_only=True)["items"]
    for p in cut.glob("last.*-*.pt"):
        p.unlink()
    dropped = ("optimizer_groups", "optimizer_files", "ema_files", "token")
    old = {k: v for k, v in new.items() if k not in dropped}
    optimizer = {"state": optim, "param_groups": new["optimizer_groups"]}
    torch.save({"epoch": 1, "optimizer": optimizer}, cut / "last.optim-0001.pt")
    old.update(format="banet-train-checkpoint/1", optimizer_file="last.optim-0001.pt", ema=ema)
    torch.save(old, cut / "last.pt")
    resumed = Trainer(cfg, train, val, cut, resume=True, progress=False)
    resumed.fit()
    _assert_same_weights_and_average(full, resumed)


def _tensors(items):
    for v in items.values():
        if isinstance(v, dict):
            yield from _tensors(v)
        elif isinstance(v, torch.Tensor):
            yield v


def test_copy_checkpoint_copies_what_last_pt_names_while_the_run_moves_on(tmp_path):
    """examples/gpu/copy_checkpoint.py: a copy taken between two saves is retried, and the copy
    holds exactly one complete, resumable checkpoint."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "examples" / "gpu" / "copy_checkpoint.py"
    spec = importlib.util.spec_from_file_location("copy_checkpoint", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    cfg, train, val, full, cut = _ema_run_and_cut(tmp_path, _SmallFiles)
    # A run that saved epoch 2's last.pt but whose side files the copy missed: the first
    # attempt fails on a missing file; the retry (after epoch 2's files appear) succeeds.
    names = [p.name for p in checkpoint_files(cut / "last.pt")[1:]]
    hidden = cut / names[-1]
    kept = hidden.read_bytes()
    hidden.unlink()
    real_sleep = mod.time.sleep
    mod.time.sleep = lambda s: hidden.write_bytes(kept)
    try:
        assert mod.copy_checkpoint(cut, tmp_path / "copy")
    finally:
        mod.time.sleep = real_sleep
    copied = sorted(p.name for p in (tmp_path / "copy").iterdir())
    assert copied == sorted(["last.pt", "config.json", "log.csv", *names])
    resumed = Trainer(cfg, train, val, tmp_path / "copy", resume=True, progress=False)
    resumed.fit()
    _assert_same_weights_and_average(full, resumed)
    # With the file gone for good, no partial copy is left behind and the old copy is kept.
    hidden.unlink()
    mod.time.sleep = lambda s: None
    try:
        assert not mod.copy_checkpoint(cut, tmp_path / "copy", attempts=2)
    finally:
        mod.time.sleep = real_sleep
    assert not (tmp_path / "copy.partial").exists() and (tmp_path / "copy" / "last.pt").exists()
