"""The documentation holds together: the README's shape and test command, links that resolve, results
files that say what they were measured with, and the reliability page's count of the test's table."""

from __future__ import annotations

import ast
import json
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCS = sorted((REPO / "docs").glob("*.md"))
PAGES = [REPO / "README.md", REPO / "CHANGELOG.md", *DOCS]
RESULTS = REPO / "bench" / "results"
ABSOLUTE = re.compile(r"(?<![\w.])/(work|tmp|home|root|Users|mnt)/")


def test_the_readme_is_short_and_ci_finds_its_test_command():
    lines = (REPO / "README.md").read_text().splitlines()
    assert len(lines) < 250
    marker = lines.index("<!-- test-command -->")
    # .ci/run takes the second line after the marker (awk: getline; getline).
    assert lines[marker + 1] == "```bash"
    command = lines[marker + 2]
    assert command.startswith("python3 -m venv .venv-test") and "python -m pytest" in command


def test_the_docs_pages_exist_and_the_readme_links_them():
    names = {p.name for p in DOCS}
    assert {"network.md", "model-card.md", "benchmarks.md", "reliability.md", "design.md", "onnx.md"} <= names
    readme = (REPO / "README.md").read_text()
    for name in names:
        assert f"docs/{name}" in readme, name


@pytest.mark.parametrize("page", PAGES, ids=[p.name for p in PAGES])
def test_relative_links_resolve(page):
    text = page.read_text()
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            continue
        path = (page.parent / target.split("#", 1)[0]).resolve()
        assert path.exists(), f"{page.name}: {target}"


@pytest.mark.parametrize("page", PAGES, ids=[p.name for p in PAGES])
def test_pages_name_only_what_a_clone_has(page):
    """No absolute paths of one machine, and data sets by ``$M3VSNET_DATA`` (docs/data.md), not by a folder
    beside the repository."""
    text = page.read_text()
    assert not ABSOLUTE.search(text), ABSOLUTE.search(text).group(0)
    assert "../shared" not in text


def test_every_data_set_the_docs_tests_and_benchmarks_use_is_listed():
    """docs/data.md names each data set found under ``$M3VSNET_DATA`` by the docs, tests and benchmarks."""
    listed = (REPO / "docs" / "data.md").read_text()
    sources = [*PAGES, *(REPO / "tests").glob("*.py"), *(REPO / "bench").glob("*.py")]
    used = set()
    for path in sources:
        text = path.read_text()
        used |= set(re.findall(r"\$M3VSNET_DATA/([\w/.-]+)", text))
        used |= {"/".join(parts) for parts in re.findall(r'shared_path\("([\w.-]+)"(?:, "([\w.-]+)")?', text)}
        used |= {f"dtu/{name}" for name in re.findall(r'DATA / "dtu" / "([\w.-]+)"', text)}
    used = {name.strip("/`.") for name in used}
    assert used, "no data set found: the check looks in the wrong places"
    missing = sorted(name for name in used if f"`{name}`" not in listed and f"`{name}/`" not in listed)
    assert not missing, f"docs/data.md does not list {missing}"


def test_every_results_file_the_docs_name_is_committed():
    text = "\n".join(p.read_text() for p in PAGES)
    for name in set(re.findall(r"bench/results/([\w.-]+\.\w+)", text)):
        assert (RESULTS / name).is_file(), name
    # Results named in the tables without their folder (the run folders' own records aside).
    records = {"input.json", "settings.json", "report.json", "model.json", "config.json", "adapt.json", "scene.json", "sfm.json",
               "batch.json", "pseudo_labels.json", "summary.json", "transforms.json", "transforms_train.json"}
    for name in set(re.findall(r"`([\w-]+\.(?:json|txt))`", text)) - records:
        if name in {"pair.txt"}:
            continue
        assert (RESULTS / name).is_file(), name


@pytest.mark.parametrize("path", sorted(RESULTS.glob("*.json")), ids=lambda p: p.name)
def test_json_results_record_what_they_were_measured_with(path):
    text = path.read_text()
    assert not ABSOLUTE.search(text), ABSOLUTE.search(text).group(0)
    provenance = json.loads(text)["provenance"]
    for key in ("command", "date", "cpu"):
        assert provenance.get(key), key
    assert "model_sha256" in provenance
    if provenance["model_sha256"] is None:
        assert provenance.get("checkpoint_sha256") or provenance.get("model") is None
    else:
        assert re.fullmatch(r"[0-9a-f]{64}", provenance["model_sha256"])


@pytest.mark.parametrize("path", sorted(RESULTS.glob("*.txt")), ids=lambda p: p.name)
def test_text_results_record_what_they_were_measured_with(path):
    text = path.read_text()
    assert not ABSOLUTE.search(text), ABSOLUTE.search(text).group(0)
    header = [line for line in text.splitlines()[:12] if line.startswith("#")]
    joined = "\n".join(header)
    assert re.search(r"^# date: \d{4}-\d\d-\d\d", joined, re.MULTILINE)
    assert re.search(r"^# cpu: \S", joined, re.MULTILINE)
    assert re.search(r"^# model[^\n]*: (none|null|[^\n]*[0-9a-f]{64})", joined, re.MULTILINE), joined


def test_run_configs_carry_no_machine_paths():
    for path in (REPO / "training" / "runs").glob("*/config.json"):
        assert not ABSOLUTE.search(path.read_text()), path


def test_the_reliability_page_counts_the_tests_table():
    tree = ast.parse((REPO / "tests" / "test_reliability.py").read_text())
    cases = next(node.value for node in tree.body
                 if isinstance(node, ast.AnnAssign) and getattr(node.target, "id", "") == "CASES")
    commands = {case.elts[1].elts[0].value for case in cases.elts}
    page = (REPO / "docs" / "reliability.md").read_text()
    assert f"{len(cases.elts)} such cases over all {len(commands)} commands" in page
