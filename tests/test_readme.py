"""The README's prediction snippet runs as written, with the shipped weights."""

import re
from pathlib import Path

import numpy as np
from small_samples import SMALL

from banet.generate import generate

README = Path(__file__).resolve().parents[1] / "README.md"


def _snippet() -> str:
    text = README.read_text()
    at_a_glance = text[text.index("**At a glance.**") :]
    return re.search(r"```python\n(.*?)```", at_a_glance, re.S).group(1)


def test_at_a_glance_snippet_predicts(tmp_path, monkeypatch):
    generate(tmp_path / "test", 1, seed=5, config=SMALL, progress=False)
    monkeypatch.chdir(tmp_path)  # the snippet opens the dataset "test"
    ns: dict = {}
    exec(compile(_snippet(), str(README), "exec"), ns)
    mesh, pred = ns["mesh"], ns["pred"]
    assert pred.probabilities.shape == (mesh.num_nodes,)
    assert np.all((pred.probabilities >= 0) & (pred.probabilities <= 1))
    attached = pred.attached_nodes(mesh=mesh)
    assert not np.any(attached & ~mesh.surface_mask())
    assert pred.threshold == 0.5  # the shipped card's, as the snippet's comment says
    raw = ns["raw"]
    fast = ns["fast"].predict(mesh, raw["visible"], raw["displacement"])
    np.testing.assert_allclose(fast.probabilities, pred.probabilities, atol=1e-5)
