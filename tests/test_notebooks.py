"""The notebooks run top to bottom (on an untrained tiny model when no trained work directory exists)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["intent_cfg_fanout.ipynb"])
def test_notebook_runs(tmp_path, name):
    nb = json.loads((ROOT / "notebooks" / name).read_text())
    code = "\n\n".join("".join(c["source"]) for c in nb["cells"] if c["cell_type"] == "code")
    script = tmp_path / "nb.py"
    script.write_text(code)
    env = dict(os.environ, MINDVLA_WORKDIR=str(tmp_path / "no-such-run"), PYTHONPATH=str(ROOT))
    res = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "cfg scale  0.0: mean end-point spread across intents 0.000 m" in res.stdout
    assert (tmp_path / "intent_cfg_fanout.png").exists()
