"""docs/design.md is the design the code cites: every citation in the repository resolves there.

Scanned: the package, the kernels, the tests, the scripts, the example scenes, README.md,
docs/*.md and pyproject.toml. A citation is an equation label (E1..E8, K1, K2), a design section
(the § sign followed by its number) or another paper's equation ("Wang 2015, Eq. 12"). Nothing
may cite a file outside the repository.
"""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DESIGN = REPO / "docs" / "design.md"

#: what is scanned, as globs under the repository's root
SCANNED = ("pbfcli/**/*.py", "kernels/*", "tests/**/*.py", "tests/*.c", "scripts/*",
           "configs/**/*.toml", "configs/**/*.yaml", "README.md", "docs/*.md", "pyproject.toml")
#: not scanned: the design itself, this file (its patterns name what they look for) and
#: BENCHMARKS.md (the lead's record of measurements)
NOT_SCANNED = {DESIGN, Path(__file__).resolve(), REPO / "BENCHMARKS.md"}

#: E1..E8, K1, K2 as whole tokens: not flake8's E402, not the exponent of 1E1
LABEL = re.compile(r"(?<![\w.])([EK][0-9])(?!\w)")
SECTION = re.compile("\u00a7" + r"\s?(\d+)")
EQUATION = re.compile(r"\bEqs?\.\s*\(?(\d+)\)?(?:\s*[\u2013-]\s*\(?(\d+)\)?)?")
#: a paper as the code names it: "Wang 2015", "Macklin et al. 2014", "Macklin & Müller 2013"
PAPER = re.compile(r"([A-Z][^\W\d_]+(?: et al\.| & [A-Z][^\W\d_]+)?),?\s+(\d{4})\b")
#: how far before "Eq." its paper may be named (a title may stand between them)
PAPER_REACH = 200
#: citations of files outside the repository
OUTSIDE = [re.compile(p) for p in (r"/work/", r"\.\./shared\b", r"\bshared/DESIGN", r"\bDESIGN\b")]


def scanned_files() -> list[Path]:
    files = set()
    for pattern in SCANNED:
        for path in REPO.glob(pattern):
            if path.is_file() and "__pycache__" not in path.parts and path not in NOT_SCANNED:
                files.add(path)
    return sorted(files)


def citations(pattern: re.Pattern) -> list[tuple[str, int, re.Match]]:
    """(file, line, match) of every match of ``pattern`` in the scanned files."""
    found = []
    for path in scanned_files():
        text = path.read_text(encoding="utf-8", errors="replace")
        for match in pattern.finditer(text):
            found.append((str(path.relative_to(REPO)), text.count("\n", 0, match.start()) + 1,
                          match))
    return found


def design_text() -> str:
    assert DESIGN.is_file(), "docs/design.md is missing: the code's citations resolve there"
    return DESIGN.read_text(encoding="utf-8")


def headings(level: str) -> list[str]:
    """The text of docs/design.md's headings of one level ("##", "###")."""
    return [m.group(1).strip() for m in re.finditer(rf"^{level} (.+)$", design_text(), re.M)]


def labels_defined() -> set[str]:
    """Labels with a heading of their own: ``### E4 λ`` defines E4."""
    return {h.split()[0] for h in headings("###") if LABEL.fullmatch(h.split()[0])}


def sections_defined() -> set[str]:
    """Section numbers with a heading of their own: ``## §2 Neighbour search`` defines 2."""
    out = set()
    for h in headings("##"):
        match = SECTION.match(h)
        if match:
            out.add(match.group(1))
    return out


def equations_listed() -> dict[str, set[int]]:
    """Per paper of docs/design.md's References, the equation numbers its entry lists."""
    text = design_text()
    start = text.index("\n## References")
    end = text.find("\n## ", start + 1)
    listed: dict[str, set[int]] = {}
    for entry in re.split(r"\n- ", text[start:end if end > 0 else None])[1:]:
        key = re.match(r"\*\*(.+?)\*\*", entry)
        if not key:
            continue
        numbers = listed.setdefault(key.group(1), set())
        for match in EQUATION.finditer(entry):
            first = int(match.group(1))
            numbers.update(range(first, int(match.group(2) or first) + 1))
    return listed


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.lower()).replace(" ", "-")


def test_design_defines_every_label_and_section():
    missing = ({f"E{k}" for k in range(1, 9)} | {"K1", "K2"}) - labels_defined()
    assert not missing, f"labels without a heading in docs/design.md: {sorted(missing)}"
    numbers = [SECTION.match(h).group(1) for h in headings("##") if SECTION.match(h)]
    assert len(numbers) == len(set(numbers)), f"a section number is used twice: {numbers}"


def test_every_cited_label_has_a_heading():
    defined = labels_defined()
    missing = [f"{f}:{line}: {m.group(1)}" for f, line, m in citations(LABEL)
               if m.group(1) not in defined]
    assert not missing, "labels without a heading in docs/design.md:\n" + "\n".join(missing)


def test_every_cited_section_has_a_heading():
    defined = sections_defined()
    missing = [f"{f}:{line}: \u00a7{m.group(1)}" for f, line, m in citations(SECTION)
               if m.group(1) not in defined]
    assert not missing, "sections without a heading in docs/design.md:\n" + "\n".join(missing)


def test_every_cited_paper_equation_is_listed():
    listed = equations_listed()
    problems = []
    for path in scanned_files():
        text = path.read_text(encoding="utf-8", errors="replace")
        for match in EQUATION.finditer(text):
            where = f"{path.relative_to(REPO)}:{text.count(chr(10), 0, match.start()) + 1}"
            papers = list(PAPER.finditer(text, max(0, match.start() - PAPER_REACH),
                                         match.start()))
            if not papers:
                problems.append(f"{where}: {match.group(0)!r} names no paper before it")
                continue
            paper = f"{papers[-1].group(1)} {papers[-1].group(2)}"
            number = int(match.group(1))
            if number not in listed.get(paper, set()):
                problems.append(f"{where}: {paper}, Eq. {number} is not in docs/design.md's "
                                "References")
    assert not problems, "\n".join(problems)


def test_nothing_cites_a_file_outside_the_repository():
    found = [f"{f}:{line}: {m.group(0)!r}" for pattern in OUTSIDE
             for f, line, m in citations(pattern)]
    found += [f"docs/design.md: {m.group(0)!r}" for pattern in OUTSIDE
              for m in pattern.finditer(design_text())]
    assert not found, "citations outside the repository:\n" + "\n".join(found)


def test_design_links_resolve():
    text = design_text()
    anchors = {slug(h) for level in ("#", "##", "###", "####") for h in headings(level)}
    broken = []
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+:", target):
            continue
        path, _, anchor = target.partition("#")
        if path and not (DESIGN.parent / path).exists():
            broken.append(target)
        elif not path and anchor not in anchors:
            broken.append(target)
    assert not broken, f"links of docs/design.md that lead nowhere: {broken}"


def test_readme_links_the_design():
    assert "(docs/design.md)" in (REPO / "README.md").read_text(encoding="utf-8")
