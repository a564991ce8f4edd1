"""Every ``docs/method.md`` citation in the repository points at a section, equation or erratum that exists.

Code, task files and documents cite the specification as ``docs/method.md §3.3``, ``docs/method.md section 11``,
``docs/method.md 8.1``, ``docs/method.md sections 1-4``, ``docs/method.md S-1`` or ``docs/method.md E8``; a
citation whose target heading is missing (a renumbered or deleted section) fails here with file and line.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SPEC = ROOT / "docs" / "method.md"
TEXT_SUFFIXES = (".md", ".py", ".toml", ".txt", ".json", ".csv")
# one item of a citation: §3.5, 11, 3-5, S-12, T-1, E8 (separated by ", ", " and ")
_ITEM = r"(?:§?\d+(?:\.\d+)?(?:\s*[-–]\s*\d+(?:\.\d+)?)?|\(?[ST]-\d+\)?|E\d+)"
CITATION = re.compile(
    r"docs/method\.md(?:'s)?:?\s+(?:sections?\s+|§)?(?P<ref>" + _ITEM + r"(?:(?:\s*,\s*|\s+and\s+)" + _ITEM + r")*)"
)


def cited_targets(ref: str) -> list[str]:
    """The targets of one citation tail: section numbers (ranges expanded), ``S-k``/``T-k`` labels, ``Ek``."""
    out: list[str] = []
    for item in re.split(r"\s*,\s*|\s+and\s+", ref.strip()):
        item = item.strip("§() ")
        if re.fullmatch(r"[ST]-\d+|E\d+", item):
            out.append(item)
            continue
        m = re.fullmatch(r"(\d+(?:\.\d+)?)(?:\s*[-–]\s*(\d+(?:\.\d+)?))?", item)
        if not m:
            continue
        a, b = m.group(1), m.group(2)
        if b and "." not in a and "." not in b:
            out += [str(k) for k in range(int(a), int(b) + 1)]
        else:
            out += [a] + ([b] if b else [])
    return out


def spec_targets(text: str) -> set[str]:
    """What the spec defines: ``## N.`` / ``### N.M`` headings, ``(S-k)``/``(T-k)`` labels, ``**Ek**`` errata."""
    have = set(re.findall(r"^#{2,4}\s+(\d+(?:\.\d+)?)[.\s]", text, flags=re.M))
    have |= set(re.findall(r"\(([ST]-\d+)\)", text))
    have |= set(re.findall(r"\*\*(E\d+)\*\*", text))
    return have


def tracked_files() -> list[Path]:
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    p = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True)
    if p.returncode != 0:
        pytest.skip("not a git checkout")
    return [ROOT / f for f in p.stdout.splitlines() if f.endswith(TEXT_SUFFIXES) and (ROOT / f).is_file()]


def test_the_parser_reads_every_citation_form():
    forms = {
        "see docs/method.md §3.3.": ["3.3"],
        "(docs/method.md section 11).": ["11"],
        "docs/method.md sections 1-4": ["1", "2", "3", "4"],
        "docs/method.md 5, 10)": ["5", "10"],
        "docs/method.md §5, §10).": ["5", "10"],
        "docs/method.md 8.1 reference": ["8.1"],
        "(docs/method.md S-1)": ["S-1"],
        "docs/method.md E8": ["E8"],
        "docs/method.md §4, E12).": ["4", "E12"],
        "docs/method.md's 3.5": ["3.5"],
        "docs/method.md 11: 504 vs": ["11"],
    }
    for text, want in forms.items():
        got = [t for m in CITATION.finditer(text) for t in cited_targets(m.group("ref"))]
        assert got == want, (text, got)


def test_a_missing_section_is_detected():
    spec = "## 1. One\n### 1.1 Sub\n## 2. Two\n(S-1) and **E1**\n"
    have = spec_targets(spec)
    assert {"1", "1.1", "2", "S-1", "E1"} <= have
    cites = [t for m in CITATION.finditer("docs/method.md §1.2 and docs/method.md E2") for t in cited_targets(m["ref"])]
    assert [c for c in cites if c not in have] == ["1.2", "E2"]


def test_every_citation_points_at_an_existing_section():
    assert SPEC.is_file(), "docs/method.md is missing"
    have = spec_targets(SPEC.read_text(encoding="utf-8"))
    missing: list[str] = []
    count = 0
    for path in tracked_files():
        if path == Path(__file__).resolve():  # this file's examples cite missing sections on purpose
            continue
        try:
            lines = path.read_text(encoding="utf-8").splitlines()
        except UnicodeDecodeError:
            continue
        for no, line in enumerate(lines, 1):
            for m in CITATION.finditer(line):
                for target in cited_targets(m.group("ref")):
                    count += 1
                    if target not in have:
                        missing.append(f"{path.relative_to(ROOT)}:{no}: docs/method.md {target}")
    assert count > 100, f"only {count} citations found: the parser no longer reads them"
    assert not missing, "citations of sections docs/method.md does not have:\n" + "\n".join(missing)


def test_the_spec_keeps_the_shared_numbering():
    have = spec_targets(SPEC.read_text(encoding="utf-8"))
    want = {str(k) for k in range(1, 12)} | {"3.1", "3.2", "3.3", "3.4", "3.5", "3.6", "6.1", "6.2", "6.3", "8.1"}
    want |= {f"E{k}" for k in range(1, 19)} | {f"S-{k}" for k in range(1, 16)} | {"T-1"}
    assert not want - have, sorted(want - have)
