"""The measured numbers in the docs point at rows that exist, each written by the command the doc shows."""

import json
import re
import shlex

from benchmarks.doc_numbers import SECTIONS, _merge
from tests.helpers import REPO

DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md")), *sorted((REPO / "diffpcr" / "weights").glob("*.md"))]


def _doc_commands() -> list:
    """Every ``python -m benchmarks.doc_numbers ...`` command quoted in the docs, as argument lists."""
    found = []
    for doc in DOCS:
        text = doc.read_text().replace("\\\n", " ")
        for line in text.splitlines():  # code blocks: one command per line
            if line.strip().startswith("python -m benchmarks.doc_numbers "):
                found.append((doc.name, shlex.split(line.strip())[3:]))
        for span in re.findall(r"`(python -m benchmarks\.doc_numbers\s[^`]+)`", text):  # inline, maybe wrapped
            found.append((doc.name, shlex.split(" ".join(span.split()))[3:]))
    return found


def _option(argv: list, name: str):
    return argv[argv.index(name) + 1] if name in argv else None


def test_every_quoted_command_names_a_section_and_its_row_exists():
    commands = _doc_commands()
    assert len(commands) >= 26
    for doc, argv in commands:
        assert argv[0] in SECTIONS, (doc, argv)
        out, label = _option(argv, "--out"), _option(argv, "--label") or argv[0]
        if "$" in out:  # a shell variable the doc sets just above
            continue
        rows = json.loads((REPO / out).read_text())
        assert label in rows, (doc, out, label)
        recorded = shlex.split(rows[label]["command"])[3:]
        assert recorded == argv or recorded[: len(argv)] == argv, (doc, argv, recorded)


def test_every_row_keeps_the_command_that_wrote_it():
    files = {_option(argv, "--out") for _, argv in _doc_commands()} - {None}
    files = {f for f in files if "$" not in f} | {"docs/pruning_numbers.json"}
    for name in files:
        for label, row in json.loads((REPO / name).read_text()).items():
            argv = shlex.split(row["command"])
            assert argv[:3] == ["python", "-m", "benchmarks.doc_numbers"] and argv[3] in SECTIONS, (name, label)
            assert (_option(argv, "--label") or argv[3]) == label and _option(argv, "--out") == name, (name, label)
            assert re.match(r"\d{4}-\d\d-\d\d \d\d:\d\d UTC", row["date"]) and "load_average_before" in row


def test_merge_keeps_the_other_rows(tmp_path):
    out = tmp_path / "rows.json"
    _merge(out, "b", {"x": 1})
    _merge(out, "a", {"x": 2})
    _merge(out, "b", {"x": 3})
    assert json.loads(out.read_text()) == {"a": {"x": 2}, "b": {"x": 3}}
