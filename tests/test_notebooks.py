"""The notebooks: each runs headless through a real Jupyter kernel at the small budget, and the committed ones
are their percent sources' cells with the outputs of a full-size run."""

import importlib.util
import json
import re
import sys
from pathlib import Path

import nbformat
import pytest

from experiments.analysis.comparison import RECORD_MIME, Comparison, conclusion_markdown

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "notebooks"


def _load_builder():
    spec = importlib.util.spec_from_file_location("build_notebooks", NOTEBOOKS / "build_notebooks.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


builder = _load_builder()
NAMES = builder.NAMES


def _outputs(nb):
    return [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]


def _images(nb) -> int:
    return sum("image/png" in o.get("data", {}) for o in _outputs(nb))


def _errors(nb) -> list:
    return [o for o in _outputs(nb) if o.output_type == "error"]


def _last_cell_data(nb, mime: str) -> list:
    last = nb.cells[-1]
    assert last.cell_type == "code"
    return [o["data"][mime] for o in last.outputs if mime in o.get("data", {})]


def _conclusion(nb) -> str:
    """The Markdown that the last cell of the comparison displays."""
    texts = _last_cell_data(nb, "text/markdown")
    assert len(texts) == 1, "the last cell displays the conclusion as Markdown"
    return texts[0]


def _recorded(nb) -> Comparison:
    """The numbers that the last cell of the comparison recorded."""
    records = _last_cell_data(nb, RECORD_MIME)
    assert len(records) == 1, "the last cell records the comparison's numbers"
    return Comparison.from_dict(records[0])


def _squash(text: str) -> str:
    """Markdown as prose: no quote marks, bold or line breaks."""
    return re.sub(r"\s+", " ", text.replace("> ", " ").replace("**", "")).strip()


def test_there_are_three_notebooks():
    assert NAMES == ["01_quickstart", "02_paper_figures", "03_tabular_vs_dqn"]
    assert sorted(p.stem for p in NOTEBOOKS.glob("*.ipynb")) == NAMES


@pytest.mark.parametrize("name", NAMES)
def test_source_is_plain_percent_cells(name):
    """Every cell starts at a `# %%` marker and carries no jupytext metadata, so the .py reads as it runs."""
    text = (NOTEBOOKS / f"{name}.py").read_text()
    nb = builder.read_source(name)
    markers = re.findall(r"^# %%(.*)$", text, flags=re.MULTILINE)
    assert len(markers) == len(nb.cells) > 1
    assert [m.strip() for m in markers] == ["[markdown]" if c.cell_type == "markdown" else "" for c in nb.cells]
    assert all(not c.metadata for c in nb.cells)


@pytest.mark.parametrize("name", NAMES)
def test_committed_notebook_is_the_sources_with_full_size_outputs(name):
    nb = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
    nbformat.validate(nb)
    fresh = builder.read_source(name)
    assert [(c.cell_type, c.source) for c in nb.cells] == [(c.cell_type, c.source) for c in fresh.cells], \
        f"notebooks/{name}.ipynb differs from notebooks/{name}.py: run notebooks/build_notebooks.py {name}"
    assert nb.metadata["ems"]["budget"] == "full"
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(c.execution_count is not None for c in code), "every cell was executed"
    assert not _errors(nb)
    assert _images(nb) >= 1
    for c in code:  # figures are embedded, never links to files
        for o in c.outputs:
            if "image/png" in o.get("data", {}):
                assert len(o["data"]["image/png"]) > 1000


def test_committed_conclusion_is_the_modules_from_the_recorded_numbers():
    nb = nbformat.read(NOTEBOOKS / "03_tabular_vs_dqn.ipynb", as_version=4)
    comparison = _recorded(nb)
    assert (comparison.seeds, comparison.episodes, comparison.cycle_steps) == (10, 30, 3600), "a full-size run"
    assert conclusion_markdown(comparison) == _conclusion(nb)


def test_readme_states_the_committed_comparison():
    """The README's "Tabular vs neural learners" section quotes the conclusion written from the committed run."""
    nb = nbformat.read(NOTEBOOKS / "03_tabular_vs_dqn.ipynb", as_version=4)
    conclusion = conclusion_markdown(_recorded(nb))
    readme = (ROOT / "README.md").read_text()
    section = readme.split("## Tabular vs neural learners", 1)
    assert len(section) == 2, "README has a 'Tabular vs neural learners' section"
    body = _squash(section[1].split("\n## ", 1)[0])
    assert _squash(conclusion) in body


def test_builder_refuses_an_unknown_name(capsys):
    with pytest.raises(SystemExit):
        builder.main(["04_nonexistent", "--build-only", "--no-save"])
    assert "no notebook source 04_nonexistent" in capsys.readouterr().err


@pytest.mark.parametrize("name", NAMES)
def test_notebook_executes_at_the_small_budget(name, monkeypatch, tmp_path):
    monkeypatch.setenv(builder.BUDGET_VAR, "small")
    monkeypatch.setenv("TMPDIR", str(tmp_path))  # the notebooks' temporary folders land in pytest's
    nb = builder.read_source(name)
    probe = nbformat.v4.new_code_cell('import json, sys\nprint(json.dumps({"prefix": sys.prefix, "small": SMALL}))')
    nb.cells.append(probe)
    builder.execute(nb, timeout=300)  # raises CellExecutionError at the first failing cell
    assert not _errors(nb)
    assert _images(nb) >= 1
    seen = json.loads(probe.outputs[0]["text"])
    assert seen == {"prefix": sys.prefix, "small": True}, "the kernel is this interpreter and saw the small budget"
    if name == "03_tabular_vs_dqn":
        nb.cells.pop()
        nb = nbformat.reads(nbformat.writes(nb), as_version=4)  # as saved: a file's JSON has its keys sorted
        comparison = _recorded(nb)
        assert comparison.seeds == 2 and comparison.episodes == 3
        assert _conclusion(nb) == conclusion_markdown(comparison)
        assert _conclusion(nb).startswith("**Conclusion (2 seeds x 3 episodes")
