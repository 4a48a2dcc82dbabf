"""notebooks/walkthrough.ipynb runs end to end (nbclient), with its small built-in settings."""
import importlib.util

import pytest

from arm_idp.config import REPO_ROOT

_NOTEBOOK = REPO_ROOT / "notebooks" / "walkthrough.ipynb"
_TIMEOUT = 600  # s per cell; the whole notebook takes about a minute on 2 cores
_MISSING = [m for m in ("nbclient", "nbformat", "ipykernel") if importlib.util.find_spec(m) is None]


@pytest.mark.slow
@pytest.mark.skipif(bool(_MISSING), reason=f"notebook execution needs {_MISSING}")
def test_walkthrough_notebook_executes(tmp_path):
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(_NOTEBOOK, as_version=4)
    NotebookClient(nb, timeout=_TIMEOUT, kernel_name="python3",
                   resources={"metadata": {"path": str(tmp_path)}}).execute()
    outputs = [o for cell in nb.cells if cell.cell_type == "code" for o in cell.get("outputs", [])]
    assert not [o for o in outputs if o.output_type == "error"]
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    data = [o.get("data", {}) for o in outputs if o.output_type in ("display_data", "execute_result")]
    assert any("image/png" in d for d in data)                  # the scene / C-space / image figure
    assert any("<video" in d.get("text/html", "") for d in data)  # the embedded MP4
    assert "published planner: reached" in text  # results/'s planner on the notebook's scene
    assert any("image/gif" in d for d in data)                  # the embedded GIF
    assert "'success': True" in text                             # the expert's report
    assert text.count("executed success") == 4
    assert "expert       kinematic: executed success 1.000" in text


def test_the_committed_notebook_shows_its_outputs():
    """The repository's walkthrough is committed executed (`make notebook`), so a reader browsing
    it sees every figure: each code cell ran, in order, without an error, and the figures are
    there."""
    import json

    cells = [c for c in json.loads(_NOTEBOOK.read_text())["cells"] if c["cell_type"] == "code"]
    assert [c["execution_count"] for c in cells] == list(range(1, len(cells) + 1)), \
        "the notebook is not committed executed: run `make notebook`"
    outputs = [o for c in cells for o in c["outputs"]]
    assert not [o for o in outputs if o["output_type"] == "error"]
    kinds = {k for o in outputs for k in o.get("data", {})}
    assert {"image/png", "image/gif", "text/html"} <= kinds
