"""The notebooks: each runs headless through a real Jupyter kernel at the small budget, and the committed ones
are the generator's cells with the outputs of a full-size run."""

import importlib.util
import json
import re
import sys
from pathlib import Path

import nbformat
import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "notebooks"


def _load_builder():
    spec = importlib.util.spec_from_file_location("build_notebooks", NOTEBOOKS / "build_notebooks.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


builder = _load_builder()
NAMES = list(builder.NOTEBOOKS)


def _outputs(nb):
    return [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]


def _images(nb) -> int:
    return sum("image/png" in o.get("data", {}) for o in _outputs(nb))


def _errors(nb) -> list:
    return [o for o in _outputs(nb) if o.output_type == "error"]


def _conclusion(nb) -> str:
    """The Markdown that the last cell of the comparison displays."""
    last = nb.cells[-1]
    assert last.cell_type == "code"
    texts = [o["data"]["text/markdown"] for o in last.outputs if "text/markdown" in o.get("data", {})]
    assert len(texts) == 1, "the last cell displays the conclusion as Markdown"
    return texts[0]


def test_there_are_three_notebooks():
    assert NAMES == ["01_quickstart", "02_paper_figures", "03_tabular_vs_dqn"]
    assert sorted(p.stem for p in NOTEBOOKS.glob("*.ipynb")) == NAMES


@pytest.mark.parametrize("name", NAMES)
def test_committed_notebook_is_the_generators_with_full_size_outputs(name):
    nb = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
    nbformat.validate(nb)
    fresh = builder.build(name)
    assert [(c.cell_type, c.source) for c in nb.cells] == [(c.cell_type, c.source) for c in fresh.cells], \
        "the notebook differs from notebooks/build_notebooks.py: rebuild it"
    assert nb.metadata["ems"]["budget"] == "full"
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(c.execution_count is not None for c in code), "every cell was executed"
    assert not _errors(nb)
    assert _images(nb) >= 1
    for c in code:  # figures are embedded, never links to files
        for o in c.outputs:
            if "image/png" in o.get("data", {}):
                assert len(o["data"]["image/png"]) > 1000


def test_readme_states_the_committed_comparison():
    """The README's "Tabular vs neural learners" section quotes the full run's conclusion."""
    nb = nbformat.read(NOTEBOOKS / "03_tabular_vs_dqn.ipynb", as_version=4)
    conclusion = _conclusion(nb)
    readme = (ROOT / "README.md").read_text()
    section = readme.split("## Tabular vs neural learners", 1)
    assert len(section) == 2, "README has a 'Tabular vs neural learners' section"
    squash = lambda text: re.sub(r"\s+", " ", text.replace("> ", " ")).strip()  # noqa: E731
    body = squash(section[1].split("\n## ", 1)[0])
    assert squash(conclusion.replace("**", "")) in body.replace("**", "")


@pytest.mark.parametrize("name", NAMES)
def test_notebook_executes_at_the_small_budget(name, monkeypatch, tmp_path):
    monkeypatch.setenv(builder.BUDGET_VAR, "small")
    monkeypatch.setenv("TMPDIR", str(tmp_path))  # the notebooks' temporary folders land in pytest's
    nb = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "code":
            cell.outputs, cell.execution_count = [], None
    probe = nbformat.v4.new_code_cell('import json, sys\nprint(json.dumps({"prefix": sys.prefix, "small": SMALL}))')
    nb.cells.append(probe)
    builder.execute(nb, timeout=300)  # raises CellExecutionError at the first failing cell
    assert not _errors(nb)
    assert _images(nb) >= 1
    seen = json.loads(probe.outputs[0]["text"])
    assert seen == {"prefix": sys.prefix, "small": True}, "the kernel is this interpreter and saw the small budget"
    if name == "03_tabular_vs_dqn":
        nb.cells.pop()
        assert "Conclusion" in _conclusion(nb)
