"""The repository cites only documents it contains.

A clone has no working notes from outside the checkout, so no tracked text file may point at
them, and every ``docs/MODEL.md §N`` (or ``§N.M``) reference must name a section that
``docs/MODEL.md`` has. Sections there are headings ``## N. Title``, subsections
``### N.M Title``.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
MODEL = ROOT / "docs" / "MODEL.md"
#: Tracked file types whose text is checked.
SUFFIXES = frozenset({".py", ".md", ".toml", ".txt", ".cfg", ".yml", ".yaml"})
#: Documents outside the repository (built by concatenation so this file does not match).
FORBIDDEN = (
    "../" + "shared",
    "SPEC" + ".md",
    "PAPER" + "_NOTES",
    "ECOSYSTEM" + "_NOTES",
)

_SECTION = re.compile(r"^## (\d+)\. \S", re.MULTILINE)
_SUBSECTION = re.compile(r"^### (\d+\.\d+) \S", re.MULTILINE)
_NUMBER = r"§?\s?\d+(?:\.\d+)?"
_ITEM = rf"\s*(?:,|;|and)?\s*§\s?\d+(?:\.\d+)?(?:\s*[-–]\s*{_NUMBER})?"
#: ``docs/MODEL.md §1-4, §9``, ``MODEL.md §2.3`` (also across a line break).
_REFERENCE = re.compile(rf"(?:docs/)?MODEL\.md`?((?:{_ITEM})+)")
_RANGE = re.compile(r"§?\s?(\d+(?:\.\d+)?)(?:\s*[-–]\s*§?\s?(\d+(?:\.\d+)?))?")


def _tracked_text_files() -> list[Path]:
    """The tracked files of the checkout with a checked suffix (skips without git)."""
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    try:
        out = subprocess.run(
            ["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True, timeout=60
        ).stdout
    except (OSError, subprocess.SubprocessError):
        pytest.skip(f"{ROOT} is not a git checkout")
    files = [ROOT / name for name in out.decode("utf-8", "replace").split("\0") if name]
    # a file deleted in the working tree but not yet in the index is not checked
    return sorted(f for f in files if f.suffix in SUFFIXES and f.is_file())


def _read(path: Path) -> str:
    return path.read_text(encoding="utf-8", errors="replace")


def _model_sections() -> set[str]:
    """Section numbers (``"3"``) and subsection numbers (``"3.2"``) of docs/MODEL.md."""
    text = _read(MODEL)
    return set(_SECTION.findall(text)) | set(_SUBSECTION.findall(text))


def _cited(group: str) -> list[str]:
    """The section numbers one reference names; an integer range names each section in it."""
    out: list[str] = []
    for first, last in _RANGE.findall(group):
        if last and "." not in first and "." not in last:
            out += [str(n) for n in range(int(first), int(last) + 1)]
        else:
            out += [first] + ([last] if last else [])
    return out


def test_no_citation_of_documents_outside_the_repository() -> None:
    hits = []
    for path in _tracked_text_files():
        for number, line in enumerate(_read(path).splitlines(), start=1):
            if any(name in line for name in FORBIDDEN):
                hits.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()}")
    assert not hits, (
        "these lines cite documents that are not in the repository (cite docs/MODEL.md §N "
        "or docs/DESIGN.md instead):\n" + "\n".join(hits)
    )


def test_model_sections_are_numbered_in_order() -> None:
    text = _read(MODEL)
    numbers = [int(n) for n in _SECTION.findall(text)]
    assert numbers, f"{MODEL} has no '## N. Title' sections"
    assert numbers == list(range(1, len(numbers) + 1)), numbers
    for sub in _SUBSECTION.findall(text):
        assert sub.split(".")[0] in {str(n) for n in numbers}, f"§{sub} has no section"


def test_model_references_name_existing_sections() -> None:
    sections = _model_sections()
    bad = []
    found = 0
    for path in sorted({*_tracked_text_files(), MODEL}):
        text = _read(path)
        for match in _REFERENCE.finditer(text):
            line = text.count("\n", 0, match.start()) + 1
            for number in _cited(match.group(1)):
                found += 1
                if number not in sections:
                    bad.append(f"{path.relative_to(ROOT)}:{line}: §{number} ({match.group(0)!r})")
    assert found, "no docs/MODEL.md §N reference found: is the reference pattern still right?"
    assert not bad, (
        f"references to sections that docs/MODEL.md does not have (it has "
        f"{', '.join(sorted(sections, key=lambda s: [int(x) for x in s.split('.')]))}):\n"
        + "\n".join(bad)
    )


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("docs/MODEL.md §3", ["3"]),
        ("(docs/MODEL.md §1-4, §11)", ["1", "2", "3", "4", "11"]),
        ("docs/MODEL.md §4.4, §1.2)", ["4.4", "1.2"]),
        ("docs/MODEL.md\n§2.6 and §6", ["2.6", "6"]),
        ("`docs/MODEL.md` §6.3–§6.5", ["6.3", "6.5"]),
        ("MODEL.md §2–3", ["2", "3"]),
        ("docs/MODEL.md first", []),
    ],
)
def test_reference_pattern(text: str, expected: list[str]) -> None:
    assert [n for m in _REFERENCE.finditer(text) for n in _cited(m.group(1))] == expected


def _module_map() -> set[str]:
    """The files ``docs/DESIGN.md``'s module table names: a row's first cell lists
    ``pkg/mod.py`` paths, later bare ``other.py`` names in the same folder, or a sub-package
    folder ``pkg/sub/`` (its modules together)."""
    named: set[str] = set()
    for line in (ROOT / "docs" / "DESIGN.md").read_text(encoding="utf-8").splitlines():
        if not line.startswith("| `"):
            continue
        folder = None
        for name in re.findall(r"`([^`]+)`", line.split("|")[1]):
            if "/" in name:
                folder = name.rstrip("/") if name.endswith("/") else name.rsplit("/", 1)[0]
                named.add(name)
            elif name.endswith(".py") and folder:
                named.add(f"{folder}/{name}")
    return named


def test_the_design_module_map_names_every_module_and_nothing_else() -> None:
    named = _module_map()
    subpackages = {n.rstrip("/") for n in named if n.endswith("/") and n.count("/") >= 2}
    modules = [
        p.relative_to(ROOT).as_posix()
        for pkg in ("parts_env", "estimators", "baselines", "leaderboard")
        for p in sorted((ROOT / pkg).rglob("*.py"))
        if p.name != "__init__.py"
    ]
    missing = [
        m for m in modules if m not in named and not any(m.startswith(d + "/") for d in subpackages)
    ]
    assert not missing, f"modules docs/DESIGN.md's module map does not name: {missing}"
    stale = sorted(n for n in named if not list(ROOT.glob(n.rstrip("/"))))
    assert not stale, f"docs/DESIGN.md's module map names what does not exist: {stale}"
