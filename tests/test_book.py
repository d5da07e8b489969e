"""Every chapter downloads as a notebook that runs on its own (book/_ext/notebooks.py).

The book's build is that notebook's run: myst-nb executes each chapter — the install cell that
the extension puts first, then the chapter's cells — with nbclient in a fresh kernel, in a
temporary folder outside the repository (``execute.run_in_temp``), and the download button
offers exactly the executed notebook. So these tests check the downloaded file: it is the
jupytext conversion of the chapter's source behind that first cell, every code cell ran once, in
order, in one kernel, without an error; and its first cell, where rlcourse cannot be imported,
stops with the install command.
"""

from __future__ import annotations

import importlib.util
import re
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import jupytext
import nbformat
import pytest
import yaml
from myst_nb.core.read import is_myst_markdown_notebook
from nbclient import NotebookClient
from toc import book_pages

ROOT = Path(__file__).resolve().parent.parent
BOOK = ROOT / "book"


def chapters() -> list[str]:
    """The chapter pages of the book's table of contents (01_… to 07_…, sections included),
    each a MyST notebook."""
    return [name for name in book_pages() if name[:2].isdigit()]


def extension():
    """book/_ext/notebooks.py, the Sphinx extension, as a module."""
    spec = importlib.util.spec_from_file_location("notebooks", BOOK / "_ext" / "notebooks.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def downloaded(book_html: Path, name: str) -> nbformat.NotebookNode:
    return nbformat.read(book_html / "_sources" / f"{name}.ipynb", as_version=4)


def test_the_book_executes_its_notebooks_outside_the_repository():
    # What makes the build's run the check that a downloaded chapter needs no file of the
    # repository: its working directory is a fresh temporary folder.
    config = yaml.safe_load((BOOK / "_config.yml").read_text())
    assert config["execute"]["run_in_temp"] is True


@pytest.mark.parametrize("name", chapters())
def test_the_download_is_the_executed_chapter(book_html, name):
    assert is_myst_markdown_notebook((BOOK / f"{name}.md").read_text())
    page = (book_html / f"{name}.html").read_text()
    assert f'href="_sources/{name}.ipynb"' in page, f"{name}: no .ipynb on the download button"
    notebook = downloaded(book_html, name)
    nbformat.validate(notebook)
    assert notebook.metadata.kernelspec.name == "python3"  # the kernel a plain Jupyter has

    source = jupytext.read(BOOK / f"{name}.md")
    expected = [("code", extension().install_cell())]  # the book names no repository
    expected += [(cell.cell_type, cell.source) for cell in source.cells]
    assert [(cell.cell_type, cell.source) for cell in notebook.cells] == expected
    assert notebook.cells[0].metadata.tags == ["remove-cell"]  # hidden in the HTML book

    code = [cell for cell in notebook.cells if cell.cell_type == "code"]
    # Execution counts 1, 2, 3, …: every cell ran, top to bottom, in one fresh kernel.
    assert [cell.execution_count for cell in code] == list(range(1, len(code) + 1))
    errors = [(i, out.ename) for i, cell in enumerate(code) for out in cell.outputs
              if out.output_type == "error"]
    assert errors == [], f"{name}: cells that failed {errors}"
    assert code[0].outputs == []  # rlcourse imported: the install cell says nothing


def run_without_rlcourse(sources: list[str], cwd: Path) -> list[nbformat.NotebookNode]:
    """Run ``sources`` as cells in a fresh kernel in which ``import rlcourse`` fails (as in a
    Python without it: ``None`` in ``sys.modules`` makes the import raise); their outputs."""
    notebook = nbformat.v4.new_notebook(cells=[
        nbformat.v4.new_code_cell("import sys\nsys.modules['rlcourse'] = None"),
        *(nbformat.v4.new_code_cell(source) for source in sources)])
    NotebookClient(notebook, timeout=60, kernel_name="python3", allow_errors=True,
                   resources={"metadata": {"path": str(cwd)}}).execute()
    return [cell.outputs for cell in notebook.cells[1:]]


def test_the_first_cell_says_how_to_install_rlcourse(book_html, tmp_path):
    first_cells = {name: downloaded(book_html, name).cells[0].source for name in chapters()}
    assert len(set(first_cells.values())) == 1, "the chapters' first cells differ"
    from_clone = next(iter(first_cells.values()))
    url = "https://github.com/example/rlcourse"
    from_repository = extension().install_cell(url, "main")

    clone, repository = run_without_rlcourse([from_clone, from_repository], tmp_path)
    for outputs in (clone, repository):
        assert [out.output_type for out in outputs] == ["error"]
        assert outputs[0].ename == "ModuleNotFoundError"
        assert "restart the kernel and run the notebook from the top" in outputs[0].evalue
        # The kernel's own Python, which is where rlcourse must go.
        assert re.search(r"in the Python that runs this kernel \(/\S+python[\d.]*\)",
                         outputs[0].evalue), outputs[0].evalue
    assert re.search(r'\n    "/\S+" -m pip install -c requirements\.lock -e \.\n',
                     clone[0].evalue), clone[0].evalue
    assert "from a clone of the course repository" in clone[0].evalue
    assert f'\n    %pip install "rlcourse @ git+{url}@main"\n' in repository[0].evalue
    assert f"from the course repository, {url}," in repository[0].evalue


def test_a_repository_url_that_cannot_go_into_a_pip_command_is_refused():
    from sphinx.errors import ExtensionError

    with pytest.raises(ExtensionError, match="pip command"):
        extension().install_cell('https://example.org/x"; rm -rf ~; "', "main")



def test_a_launch_button_without_a_repository_is_refused():
    from sphinx.errors import ExtensionError

    config = SimpleNamespace(html_theme_options={
        "repository_url": "", "launch_buttons": {"binderhub_url": "https://binder.example.org"}})
    with pytest.raises(ExtensionError, match="binderhub_url is set .* set repository.url too"):
        extension().remember_repository(None, config)
    config.html_theme_options["repository_url"] = "https://github.com/example/rlcourse"
    extension().remember_repository(None, config)
    assert "git+https://github.com/example/rlcourse@main" in config.rlcourse_install_cell


# --- every result number in the prose comes from a cell -------------------------------------------

KEY_ADMONITIONS = {"Where the answer key is wrong": "error",
                   "Where the answer key is imprecise": "warning"}


@pytest.mark.parametrize("path", sorted(BOOK.glob("0*.md")), ids=lambda p: p.stem)
def test_corrections_of_the_key_use_one_title_and_class_each(path):
    text = path.read_text(encoding="utf-8")
    found = re.findall(r"^:::\{admonition\} (.*)\n:class: (\w+)$", text, re.M)
    about_key = [(title, cls) for title, cls in found if "answer key" in title]
    assert len(about_key) == text.count("answer key is") - text.count("answer key is right"), (
        f"{path.name}: an admonition about the key without a :class: line under its title")
    for title, cls in about_key:
        assert KEY_ADMONITIONS.get(title) == cls, (
            f"{path.name}: {title!r} with class {cls!r}; use one of {KEY_ADMONITIONS}")


# Prose is the markdown of a chapter minus what is not a claim of ours: quoted quiz questions,
# headings, math, code, glued values ({glue:text}`…`), links, citations and cross-references.
_NOT_PROSE = [re.compile(r"^(>|#|:class:).*$", re.M), re.compile(r"\$\$.*?\$\$", re.S)] + [
    re.compile(p) for p in (
        r"\$[^$]+\$", r"\{[a-z:]+\}`[^`]*`", r"`[^`]*`", r"\]\([^)]*\)",
        r"(et al\.|[A-Z][\w'’]+)(,|\s+and\s+[A-Z][\w'’]+,?|\s+&\s+[A-Z][\w'’]+,?)?\s+\(?"
        r"(19|20)\d\d[a-z]?\)?",
        r"\b([Cc]hapters?|Qs?|[Qq]uestions?|[Ss]ections?|Examples?|Figure|Exercise|Algorithm|"
        r"Theorem|Lemma|[Ee]quations?) ?\d+"
        r"(\.\d+)?([–-]\d+)?")]
_NUMBER = re.compile(r"(?<![\w.])[-−+]?\d[\d,]*(?:\.\d+)?(?![\w])")
# Numbers in the prose that are facts, not results of a run (the reason is the value).
NOT_RESULTS = {
    ("04_ppo", "32"): "settings: train_ppo's 32 steps per env; the PPO paper's 32 minibatches",
    ("04_ppo", "256"): "a setting: a rollout of 32 steps × 8 envs, one minibatch of 256",
    ("04_ppo", "320"): "the PPO paper's MuJoCo setting: 10 epochs of 32 minibatches",
    ("04_ppo", "128"): "a setting: TRPOConfig's rollouts of 8 envs × 128 steps",
    ("06_gradient_flow", "0.001"): "the DDPG paper's τ, a setting quoted from the paper",
    ("05_sac", "−1600"): "Pendulum's return range, a property of the environment",
    ("05_td3", "3,000"): "a setting: the td3 exercise's training check trains 3,000 steps",
    ("05_td3", "50"): "ArmReach-v0's time limit, a property of the environment",
}


def _value(text: str) -> float:
    return abs(float(text.replace(",", "").replace("_", "").replace("−", "-")))


def numbers_cells_produced(notebook: nbformat.NotebookNode) -> set[float]:
    """Every number in a code cell's source or in any of its text outputs (glued values too)."""
    texts = []
    for cell in notebook.cells:
        if cell.cell_type == "code":
            texts.append(cell.source)
            for out in cell.get("outputs", []):
                texts.append(out.get("text", ""))
                texts += ["".join(v) if isinstance(v, list) else str(v)
                          for k, v in out.get("data", {}).items() if "text/" in k]
    return {_value(m) for text in texts
            for m in re.findall(r"\d[\d,_]*(?:\.\d+)?", text) if m.strip(",_")}


def prose_numbers(notebook: nbformat.NotebookNode) -> list[tuple[str, str]]:
    """(number, its context) for every number written in the chapter's prose."""
    found = []
    for cell in notebook.cells:
        if cell.cell_type == "markdown":
            text = cell.source
            for pattern in _NOT_PROSE:
                text = pattern.sub(" ", text)
            found += [(m.group(), " ".join(text[max(0, m.start() - 40):m.end() + 30].split()))
                      for m in _NUMBER.finditer(text)]
    return found


def test_prose_numbers_are_found_and_checked():
    notebook = nbformat.v4.new_notebook(cells=[
        nbformat.v4.new_markdown_cell("> Q: 17 seeds?\n\nWe measured 0.37 and $x = 2.5$, "
                                      "`n = 99` (Mnih et al., 2015), Chapter 3, and 1,200 steps."),
        nbformat.v4.new_code_cell("n = 1_200", outputs=[nbformat.v4.new_output(
            "stream", text="0.370\n")])])
    assert [n for n, _ in prose_numbers(notebook)] == ["0.37", "1,200"]
    assert {0.37, 1200.0} <= numbers_cells_produced(notebook)


@pytest.mark.parametrize("name", chapters())
def test_every_result_number_in_the_prose_comes_from_a_cell(book_html, name):
    """A number the prose states (digits, outside math and code) must appear in a cell's source
    or output — glue it from the cell that computes it — unless it is a listed fact. Whole
    numbers below 10 are counts and ordinals ("3 seeds", "2 joints") and are not checked."""
    notebook = downloaded(book_html, name)
    made = numbers_cells_produced(notebook)
    unproduced = [(number, context) for number, context in prose_numbers(notebook)
                  if (name, number) not in NOT_RESULTS and _value(number) not in made
                  and not (_value(number) < 10 and _value(number).is_integer())]
    assert not unproduced, (f"{name}: numbers in the prose that no cell produced — glue them "
                            f"or list them in NOT_RESULTS with the reason: {unproduced}")


# --- the algorithm boxes point at the code that implements each line ---------------------------

ALGORITHM = re.compile(
    r"^:::\{admonition\} (Algorithm [\d.]+)[^\n]*\n:class: algorithm\n(.*?)^:::$", re.M | re.S)


def resolves(name: str) -> bool:
    """Whether ``module.attribute[.attribute]`` names something in the rlcourse package."""
    module, *attributes = name.split(".")
    try:
        target = importlib.import_module(f"rlcourse.{module}")
    except ImportError:
        return False
    for attribute in attributes:
        if not hasattr(target, attribute):
            return False
        target = getattr(target, attribute)
    return True


def test_every_algorithm_box_names_the_rules_that_implement_it():
    boxes = [(path.stem, *box) for path in sorted(BOOK.glob("0*.md"))
             for box in ALGORITHM.findall(path.read_text(encoding="utf-8"))]
    assert len(boxes) >= 5, "DQN, REINFORCE, A2C, PPO and TRPO each have a numbered box"
    numbers = [number for _, number, _ in boxes]
    assert len(numbers) == len(set(numbers)), f"two boxes share a number: {numbers}"
    for chapter, number, body in boxes:
        steps = re.findall(r"^\d+\. (.*?)(?=^\d+\. |\Z)", body, re.M | re.S)
        assert steps, f"{chapter}, {number}: no numbered lines"
        for step in steps:
            names = re.findall(r"`([a-z_][a-z0-9_]*\.[A-Za-z_][A-Za-z0-9_.]*)`", step)
            assert names, f"{chapter}, {number}: a line names no rlcourse rule: {step[:60]!r}"
            missing = [n for n in names if not resolves(n)]
            assert not missing, f"{chapter}, {number}: {missing} are not in rlcourse"


PAGE = """---
jupytext:
  text_representation:
    format_name: myst
kernelspec:
  name: python3
  display_name: Python 3
---
# Page {i}

```{{code-cell}} ipython3
import os
print(os.getppid(), "page {i}")
```
"""


def test_the_build_reads_pages_in_parallel(tmp_path):
    """``book/build.py`` on a book of eight one-cell pages, with the book's own config and
    extensions: it builds, and the pages' kernels were started by two processes (Sphinx's
    parallel read; a serial build starts every kernel from one). Run cold, so the reading
    processes meet no cache: they would both create its database (book/_ext/parallel_read.py).
    Each page's code differs (it prints the page's number): pages with the same code would race
    for one cache record (parallel_read.py says why)."""
    book = tmp_path / "book"
    for folder in ("_ext", "_static"):
        shutil.copytree(BOOK / folder, book / folder)
    for name in ("_config.yml", "references.bib", "references.md", "build.py"):
        shutil.copy(BOOK / name, book)
    (book / "intro.md").write_text("# A book of eight pages\n")
    pages = [f"p{i}" for i in range(8)]
    for i, name in enumerate(pages):
        (book / f"{name}.md").write_text(PAGE.format(i=i))
    (book / "_toc.yml").write_text(yaml.safe_dump({
        "format": "jb-book", "root": "intro",
        "chapters": [{"file": name} for name in [*pages, "references"]]}))

    done = subprocess.run([sys.executable, book / "build.py", "--jobs", "2"],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, f"the book did not build:\n{done.stderr[-3000:]}"
    parents = {downloaded(book / "_build" / "html", name).cells[-1].outputs[0].text.split()[0]
               for name in pages}
    assert len(parents) == 2, f"the kernels' parent processes: {parents}"
