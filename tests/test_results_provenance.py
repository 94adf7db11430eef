"""Figures for the bundled models come from the bundled files: every results file the README or docs/ cite
that names a bundled model (``runtime/models/...``) must name that file's SHA-256 as it is now.

A docs paragraph may quote a figure measured with an earlier bundled model only by saying so: it names the
first 8 hex digits of that model's SHA-256 beside the figure.  The README quotes the shipped model alone.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"
BUNDLED = {f"runtime/models/{path.name}": path for path in (REPO / "runtime" / "models").glob("*.onnx")}
CITED = re.compile(r"([A-Za-z0-9_.-]+\.(?:json|txt))")


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def named_model(results_file: Path) -> tuple[str | None, str | None]:
    """The model path and SHA-256 a results file's provenance names (``bench/record.py``)."""
    text = results_file.read_text(errors="replace")
    if results_file.suffix == ".json":
        provenance = json.loads(text).get("provenance", {})
        return provenance.get("model"), provenance.get("model_sha256")
    header = dict(line[2:].split(": ", 1) for line in text.splitlines() if line.startswith("# ") and ": " in line)
    return header.get("model"), header.get("model_sha256")


def citations(document: Path) -> list[tuple[str, str]]:
    """``(results file name, the paragraph citing it)`` for every results file a markdown file cites outside
    its code blocks."""
    found = []
    text = re.sub(r"```.*?```", "", document.read_text(), flags=re.S)   # commands that write a file quote no figure
    for paragraph in re.split(r"\n\s*\n", text):
        for name in set(CITED.findall(paragraph)):
            if (RESULTS / name).is_file():
                found.append((name, paragraph))
    return found


DOCUMENTS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]


@pytest.mark.parametrize("document", DOCUMENTS, ids=lambda path: path.name)
def test_figures_of_a_bundled_model_come_from_the_bundled_file(document):
    current = {path: sha256(file) for path, file in BUNDLED.items()}
    wrong = []
    for name, paragraph in citations(document):
        model, digest = named_model(RESULTS / name)
        if model not in current or digest == current[model]:
            continue
        said_earlier = document.name != "README.md" and digest and digest[:8] in paragraph
        if not said_earlier:
            wrong.append(f"{name}: {model} sha256 {str(digest)[:12]}, the bundled file is {current[model][:12]}")
    assert not wrong, f"{document.name} quotes figures of another model than the bundled one:\n" + "\n".join(wrong)


def test_the_check_sees_a_stale_figure(tmp_path, monkeypatch):
    """The check itself: a results file naming the bundled path with another SHA fails it."""
    stale = tmp_path / "stale.txt"
    stale.write_text("# model: runtime/models/m3vsnet_d192.onnx\n# model_sha256: " + "0" * 64 + "\nfigure\n")
    document = tmp_path / "README.md"
    document.write_text("Made by `python bench/x.py` (results file `stale.txt`).\n")
    monkeypatch.setattr(__import__(__name__), "RESULTS", tmp_path)
    with pytest.raises(AssertionError, match="stale.txt"):
        test_figures_of_a_bundled_model_come_from_the_bundled_file(document)
    document.write_text("Made with an earlier model, sha256 00000000 (`stale.txt`).\n")
    with pytest.raises(AssertionError, match="stale.txt"):       # the README may not quote an earlier model
        test_figures_of_a_bundled_model_come_from_the_bundled_file(document)
    docs_page = tmp_path / "benchmarks.md"
    docs_page.write_text(document.read_text())
    test_figures_of_a_bundled_model_come_from_the_bundled_file(docs_page)
