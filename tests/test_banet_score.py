"""`banet score`: grid DSC and TPR of weight files on a dataset split (tiny UNets, CPU)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from banet.cli import main
from banet.data import open_dataset
from banet.metrics import dice_score, true_positive_rate
from banet.model import UNet, UNetConfig, save_weights
from banet.score import load_split, score_weights

pytestmark = pytest.mark.usefixtures("two_torch_threads")
TINY = UNetConfig(widths=(4, 8), convs=(1, 1))


@pytest.fixture
def dataset(three_sample_dataset):
    return three_sample_dataset


def _weights(path, bias: float | None = None, seed: int = 0):
    """A tiny UNet's weights; with `bias`, its head says the same logit everywhere."""
    torch.manual_seed(seed)
    net = UNet(TINY).eval()
    if bias is not None:
        with torch.no_grad():
            net.head.weight.zero_()
            net.head.bias.fill_(bias)
    save_weights(net, path)
    return path, net


def test_constant_predictions_give_the_exact_scores(dataset, tmp_path):
    x, y = load_split(dataset, "all")
    assert x.dtype == torch.float16 and y.dtype == torch.bool and len(x) == 3
    labels = y.flatten(1).numpy()
    everywhere = score_weights(_weights(tmp_path / "all.pt", 10.0)[0], x, y, batch_size=2)
    expected = 2 * labels.sum(1) / (labels.sum(1) + labels.shape[1])
    np.testing.assert_allclose(everywhere.dsc, expected, rtol=1e-6)
    np.testing.assert_array_equal(everywhere.tpr, 1.0)
    nowhere = score_weights(_weights(tmp_path / "none.pt", -10.0)[0], x, y)
    np.testing.assert_array_equal(nowhere.dsc, 0.0)
    np.testing.assert_array_equal(nowhere.tpr, 0.0)


def test_scores_match_the_network_run_by_hand(dataset, tmp_path):
    x, y = load_split(dataset, "all", limit=2)
    assert len(x) == 2
    path, net = _weights(tmp_path / "w.pt", seed=3)
    got = score_weights(path, x, y, batch_size=1)
    with torch.no_grad():
        pred = (torch.sigmoid(net(x.float())) >= 0.5).numpy()
    # the inference copy fuses BatchNorm: a voxel or two may fall on the other side of 0.5
    np.testing.assert_allclose(got.dsc, dice_score(pred, y.numpy()), atol=2e-3)
    np.testing.assert_allclose(got.tpr, true_positive_rate(pred, y.numpy()), atol=2e-3)
    constant = _weights(tmp_path / "c.pt", 10.0)[0]
    symmetric = score_weights(constant, x, y, symmetric=True)  # the 8 passes agree everywhere
    np.testing.assert_array_equal(symmetric.dsc, score_weights(constant, x, y).dsc)


def test_cli_scores_each_file_and_pairs_them(dataset, tmp_path, capsys):
    a = _weights(tmp_path / "a.pt", 10.0)[0]
    b = _weights(tmp_path / "b.pt", -10.0)[0]
    assert main(["score", str(a), str(b), "--data", str(dataset), "--split", "all"]) == 0
    out = capsys.readouterr().out.splitlines()
    n = len(open_dataset(dataset))
    assert out[0] == f"banet score: {n} all samples of {dataset}"
    assert out[1].startswith(f"{a}: DSC ") and out[2].startswith(f"{b}: DSC 0.0000")
    assert out[3].endswith(f"higher on 0 and lower on {n} of {n}")
    assert main(["score", str(tmp_path / "no.pt"), "--data", str(dataset)]) == 2
    assert "weights: no file" in capsys.readouterr().err
    assert main(["score", str(a), "--data", str(dataset), "--split", "all", "--limit", "0"]) == 2
    assert main(["score", str(a), "--data", str(dataset), "--threshold", "1.5"]) == 2
