"""The README's "embedding the pure functions" example (examples/embed.py) runs as shown."""

import os
import runpy

import numpy as np

EMBED = os.path.join(os.path.dirname(__file__), "..", "examples", "embed.py")


def test_embed_example(capsys):
    ns = runpy.run_path(EMBED, run_name="embed_example")
    out = ns["main"]()
    text = capsys.readouterr().out
    assert text.count("KL bound") == 3 and "IRL loss" in text
    # the C-step meets each KL bound (within the dual search's 10% tolerance), looser bounds need smaller eta
    np.testing.assert_allclose(np.asarray(out["kl"]), [0.5, 2.0, 8.0], rtol=0.1)
    assert np.all(np.diff(np.asarray(out["eta"])) < 0)
    assert np.isfinite(float(out["loss"])) and np.all(np.isfinite(np.asarray(out["grad"])))


def test_docs_show_the_examples_verbatim():
    """docs/usage.md carries the complete example files, so what it shows is what the tests run."""
    root = os.path.join(os.path.dirname(__file__), "..")
    with open(os.path.join(root, "docs", "usage.md")) as f:
        docs = f.read()
    for name in ("custom_task.py", "embed.py"):
        with open(os.path.join(root, "examples", name)) as f:
            code = f.read()
        assert f"```python\n{code}```" in docs, f"docs/usage.md is out of date with examples/{name}"
