"""CUDA gives the CPU's results: FEM solves, voxelization, BA-Net prediction and the vector env.

Skipped where Warp or PyTorch sees no GPU (CI); run on the GPU machine (examples/gpu/call2.sh).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import warp as wp

from banet.model import UNet, UNetConfig, save_weights
from banet.predict import AttachmentPredictor
from banet.voxelize import voxelize
from dissect_env.sim import Material, StaticSolver, displacement_grasp, select_grasp_nodes
from dissect_env.tissue import generate_tissue

pytestmark = pytest.mark.skipif(
    not (wp.is_cuda_available() and torch.cuda.is_available()), reason="needs a CUDA device"
)


@pytest.fixture(scope="module")
def tissue():
    mesh = generate_tissue(rng=3)
    x = mesh.nodes[:, 0]
    attached = mesh.bottom_nodes() & (x < np.median(x))
    return mesh, attached


@pytest.mark.parametrize("model", ["stvk", "neohookean_log", "linear"])
def test_single_solve_matches(tissue, model):
    mesh, attached = tissue
    surface = np.flatnonzero(mesh.surface_mask())
    centre = mesh.nodes[surface[np.argmax(mesh.nodes[surface, 0] + mesh.nodes[surface, 2])]]
    grasped = select_grasp_nodes(mesh, centre, 0.006)
    bcs = displacement_grasp(mesh, np.flatnonzero(attached), grasped, (0.0, 0.01, 0.02))
    mat = Material(young=8e3, poisson=0.43, model=model)
    cpu = StaticSolver(mesh, mat, device="cpu").solve(bcs)
    gpu = StaticSolver(mesh, mat, device="cuda").solve(bcs)
    assert cpu.converged and gpu.converged, (cpu.message, gpu.message)
    scale = np.abs(cpu.displacement).max()
    assert scale > 0.01
    assert np.abs(cpu.displacement - gpu.displacement).max() <= 1e-3 * scale


def test_voxelize_matches(tissue):
    mesh, attached = tissue
    visible = mesh.surface_mask() & ~attached
    rng = np.random.default_rng(0)
    disp = np.where(visible[:, None], rng.normal(0, 0.005, (mesh.num_nodes, 3)), 0.0)
    a = voxelize(mesh, disp.astype(np.float32), visible, device="cpu")
    b = voxelize(mesh, disp.astype(np.float32), visible, device="cuda")
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_prediction_matches(tmp_path, tissue):
    mesh, attached = tissue
    torch.manual_seed(0)
    save_weights(UNet(UNetConfig()), tmp_path / "w.pt")
    visible = mesh.surface_mask() & ~attached
    disp = np.where(visible[:, None], 0.01, 0.0) * np.ones((1, 3), dtype=np.float32)
    probs = [
        AttachmentPredictor.from_pretrained(tmp_path / "w.pt", device=d, precision="fp32")
        .predict(mesh, visible, disp.astype(np.float32))
        .probabilities
        for d in ("cpu", "cuda")
    ]
    # cuDNN and oneDNN sum in different orders (TF32 is off for fp32 inference).
    np.testing.assert_allclose(probs[0], probs[1], atol=2e-3)


def test_tissue_region_on_cuda_matches_the_whole_grid(tissue):
    """`region="tissue"` on CUDA (fp16, the default there) gives the whole grid's nodes."""
    mesh, attached = tissue
    visible = mesh.surface_mask() & ~attached
    disp = np.where(visible[:, None], 0.01, 0.0) * np.ones((1, 3), dtype=np.float32)
    probs = [
        AttachmentPredictor.from_pretrained(device="cuda", region=r)
        .predict(mesh, visible, disp.astype(np.float32))
        .probabilities
        for r in ("grid", "tissue")
    ]
    np.testing.assert_allclose(probs[0], probs[1], atol=2e-3)


def test_float32_scores_match(tmp_path, tissue):
    """`banet score --device cuda --precision fp32` (how a GPU run's candidates are chosen)
    gives the CPU's float32 scores."""
    from banet.score import score_weights

    mesh, attached = tissue
    torch.manual_seed(0)
    save_weights(UNet(UNetConfig()), tmp_path / "w.pt")
    visible = mesh.surface_mask() & ~attached
    disp = np.where(visible[:, None], 0.01, 0.0) * np.ones((1, 3), dtype=np.float32)
    x = torch.from_numpy(voxelize(mesh, disp.astype(np.float32), visible)).half()
    x = torch.stack([x, x.flip(-1)])
    y = torch.rand(2, 1, 64, 64, 64, generator=torch.Generator().manual_seed(1)) > 0.7
    tf32 = torch.backends.cudnn.allow_tf32
    cpu, cuda = (
        score_weights(tmp_path / "w.pt", x, y, device=d, precision="fp32") for d in ("cpu", "cuda")
    )
    np.testing.assert_allclose(cpu.dsc, cuda.dsc, atol=2e-3)
    np.testing.assert_allclose(cpu.tpr, cuda.tpr, atol=2e-3)
    assert torch.backends.cudnn.allow_tf32 == tf32  # restored afterwards


def test_symmetric_prediction_matches(tmp_path, tissue):
    mesh, attached = tissue
    torch.manual_seed(1)
    save_weights(UNet(UNetConfig()), tmp_path / "w.pt")
    visible = mesh.surface_mask() & ~attached
    disp = (np.where(visible[:, None], 0.01, 0.0) * np.array([[1.0, -0.5, 0.3]])).astype(np.float32)
    probs = [
        AttachmentPredictor.from_pretrained(
            tmp_path / "w.pt", device=d, precision="fp32", symmetric=True
        )
        .predict(mesh, visible, disp)
        .probabilities
        for d in ("cpu", "cuda")
    ]
    np.testing.assert_allclose(probs[0], probs[1], atol=2e-3)


def test_random_symmetry_on_cuda_matches_cpu():
    from banet.symmetry import random_symmetry

    x = torch.randn(32, 4, 16, 16, 8)
    y = (torch.rand(32, 1, 16, 16, 8) > 0.7).float()
    cpu = random_symmetry(x, y, torch.Generator().manual_seed(5))
    gpu = random_symmetry(x.cuda(), y.cuda(), torch.Generator().manual_seed(5))
    for a, b in zip(cpu, gpu, strict=True):
        assert b.device.type == "cuda"
        assert torch.equal(a, b.cpu())


def test_batchnorm_calibration_matches_and_keeps_the_cuda_random_state():
    from banet.calibrate import batchnorm_layers, recalibrate_batchnorm

    torch.manual_seed(2)
    x = [torch.randn(4, 4, 16, 16, 16) for _ in range(2)]
    nets = [UNet(UNetConfig(widths=(4, 8, 16), convs=(1, 1, 1))).to(d) for d in ("cpu", "cuda")]
    nets[1].load_state_dict(nets[0].state_dict())
    for net in nets:
        recalibrate_batchnorm(net, x, dropout=False)
    for a, b in zip(*(batchnorm_layers(n) for n in nets), strict=True):
        # float32 calibration turns cuDNN's default TF32 off (which was up to 3e-4 off here)
        torch.testing.assert_close(a.running_var, b.running_var.cpu(), rtol=1e-4, atol=1e-5)
    assert torch.backends.cudnn.allow_tf32  # PyTorch's default, restored afterwards
    state = torch.cuda.get_rng_state()
    recalibrate_batchnorm(nets[1], x, seed=3)
    assert torch.equal(torch.cuda.get_rng_state(), state)


def test_training_on_cuda_with_preload_calibration_and_moving_average(tmp_path):
    """`banet train`'s CUDA path as the GPU runs use it (AMP, preload, calibration, average)."""
    from banet.model import load_weights
    from banet.synthetic import SyntheticBlobs
    from banet.train import TrainConfig, Trainer

    tiny = UNetConfig(widths=(4, 8, 16), convs=(1, 1, 1), dropout=0.1)
    cfg = TrainConfig(
        model=tiny, epochs=2, batch_size=8, lr=3e-2, device="cuda", preload=True,
        calibrate_samples=8, ema_decay=0.8, symmetries=True,
    )  # fmt: skip
    train, val = SyntheticBlobs(24, 16, seed=0), SyntheticBlobs(8, 16, seed=1)
    trainer = Trainer(cfg, train, val, tmp_path, progress=False)
    history = trainer.fit()
    assert all(np.isfinite(r["val_loss"]) and np.isfinite(r["ema_val_loss"]) for r in history)
    assert history[-1]["ema_val_loss"] != history[-1]["val_loss"]
    assert load_weights(tmp_path / "ema_best.pt")[0].config == tiny


def _split(obs, infos, i):
    o = {k: v[i] for k, v in obs.items()}
    info = {k: v[i] for k, v in infos.items() if not k.startswith("_") and not isinstance(v, dict)}
    return o, info


def test_vector_env_matches():
    from agents.scripted import ScriptedConfig, ScriptedRetraction
    from dissect_env.envs.vector import TissueRetractionVectorEnv

    runs = []
    for device in ("cpu", "cuda"):
        venv = TissueRetractionVectorEnv(2, device=device)
        obs, infos = venv.reset(seed=7)
        policies = [ScriptedRetraction(ScriptedConfig(source="oracle")) for _ in range(2)]
        for i, p in enumerate(policies):
            p.reset(*_split(obs, infos, i))
        trace = []
        for _ in range(12):
            acts = np.stack([p.act(*_split(obs, infos, i)) for i, p in enumerate(policies)])
            obs, rew, term, trunc, infos = venv.step(acts)
            trace.append((obs["tissue_visible"].copy(), rew.copy()))
            if term.any() or trunc.any():
                break
        runs.append(trace)
    assert len(runs[0]) == len(runs[1])
    for (oa, ra), (ob, rb) in zip(*runs, strict=True):
        np.testing.assert_allclose(oa, ob, atol=2e-5)
        np.testing.assert_allclose(ra, rb, rtol=1e-3, atol=1e-6)
