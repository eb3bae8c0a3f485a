"""The repository stands on its own.

No tracked file (code, docs, notebooks, benchmarks, configuration; only binary files are
skipped) refers to a path outside the repository: a design brief, a sibling folder, the
machine it was written on, a home directory, or a Markdown link that climbs out of the
checkout. Every relative Markdown link points to a file (and heading) that exists, and
every citation of a docs/DESIGN.md section names a section that exists (the citation
style is described at the top of docs/DESIGN.md). No test compares against
floating-point results stored in the repository: such bits depend on the CPU (FMA, vector
width) and the installed versions, so a test computes both sides of a comparison in its own
process, and ``tests/`` tracks no array or pickle files.

The patterns below are written so that this file does not match them itself.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

#: What refers outside the repository, by kind (each pattern avoids matching its own text).
OUTSIDE = {
    "a citation of a design brief that is not in the repository": re.compile(r"\bSPEC\s*§"),
    "the design brief's file name": re.compile(r"\bSPEC\.md\b"),
    "the paper's text file (cite the paper by title and equation)": re.compile(r"\bpaper\.txt\b"),
    "a sibling folder of the checkout": re.compile(r"\.\./shared\b"),
    "the build machine's work folder": re.compile(r"/wor[k]/"),
    "an absolute home path": re.compile(
        r"(?:(?<![\w.-])/(?:home|Users|root)/[\w.-]"
        r"|(?<![\w.-])~/[\w.-]"
        r"|\b[A-Za-z]:\\Users\\)"
    ),
}

#: The sections of docs/DESIGN.md that code and docs cite by title (docs/DESIGN.md, top).
DESIGN_SECTIONS = (
    "Layers",
    "Scope",
    "Conventions",
    "The batch spec and the runner",
    "Robot",
    "References",
    "Tracking error and observation",
    "Scenarios",
    "SMC",
    "NNFZ",
    "LQR",
    "Controllers",
    "The hierarchy and the environment",
    "TD3",
    "Metrics",
    "Results and claims",
    "Scale",
    "Bad input and NaN handling",
)

CITATION = re.compile(r"DESIGN\.md,[\s#*/]*\"([^\"]+)\"")
#: A cited section of any doc: ``docs/NAME.md, "Title"`` or ``docs/NAME.md ("Title")``.
DOC_CITATION = re.compile(r"docs/([A-Z_]+\.md),?[\s#*/(]*\"([^\"]+)\"")
FENCE = re.compile(r"^\s*(```|~~~)")
INLINE_CODE = re.compile(r"(`+)(?:(?!\1).)+?\1")
INLINE_LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^()\s<>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
REFERENCE_LINK = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s|$)")
HTML_LINK = re.compile(r"(?:href|src)\s*=\s*\"([^\"]+)\"")
SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")
HEADING = re.compile(r"^\s{0,3}(#{1,6})\s+(.*?)\s*#*\s*$")


# --------------------------------------------------------------------------------------
# The checks, as functions of text (so that they can be tested on known-bad input)
# --------------------------------------------------------------------------------------


def outside_references(text: str) -> list[tuple[int, str, str]]:
    """``(line, kind, match)`` for every reference to a path outside the repository."""
    found = []
    for number, line in enumerate(text.splitlines(), 1):
        for kind, pattern in OUTSIDE.items():
            for match in pattern.finditer(line):
                found.append((number, kind, match.group(0)))
    return found


def _prose_lines(markdown: str, strip_code: bool = True):
    """``(line number, line)`` of Markdown outside fenced code (inline code removed unless
    ``strip_code`` is false)."""
    fenced = None
    for number, line in enumerate(markdown.splitlines(), 1):
        fence = FENCE.match(line)
        if fence:
            if fenced is None:
                fenced = fence.group(1)
            elif fence.group(1) == fenced:
                fenced = None
            continue
        if fenced is None:
            yield number, INLINE_CODE.sub("", line) if strip_code else line


def markdown_links(markdown: str) -> list[tuple[int, str]]:
    """``(line, target)`` of every inline, reference-style or HTML link in prose."""
    links = []
    for number, line in _prose_lines(markdown):
        for pattern in (INLINE_LINK, REFERENCE_LINK, HTML_LINK):
            links.extend((number, m.group(1)) for m in pattern.finditer(line))
    return links


def heading_anchors(markdown: str) -> set[str]:
    """GitHub-style anchors of the headings of a Markdown text."""
    anchors = set()
    for _, line in _prose_lines(markdown, strip_code=False):
        match = HEADING.match(line)
        if match:
            title = re.sub(r"[^\w\- ]", "", match.group(2).strip().lower())
            anchors.add(title.replace(" ", "-"))
    return anchors


def section_titles(markdown: str) -> list[str]:
    """Titles of the level-2 headings (``## Title``)."""
    titles = []
    for _, line in _prose_lines(markdown, strip_code=False):
        match = HEADING.match(line)
        if match and len(match.group(1)) == 2:
            titles.append(match.group(2).strip())
    return titles


def link_problems(markdown: str, source: Path, root: Path) -> list[str]:
    """Why each relative link of ``markdown`` (a file at ``source``) is broken, if it is:
    it escapes ``root``, names no existing file, or names a heading the file lacks."""
    problems = []
    for number, target in markdown_links(markdown):
        if SCHEME.match(target) or target.startswith("//"):
            continue  # a URL (https:, mailto:, ...)
        path_part, _, fragment = target.partition("#")
        where = f"{source.relative_to(root)}:{number}: link {target!r}"
        if not path_part:  # a heading of this same file
            if fragment.lower() not in heading_anchors(markdown):
                problems.append(f"{where} names a heading that this file does not have")
            continue
        base = root if path_part.startswith("/") else source.parent
        resolved = Path(os.path.normpath(base / path_part.lstrip("/")))
        if os.path.commonpath([root, resolved]) != str(root):
            problems.append(f"{where} leads outside the repository")
        elif not resolved.exists():
            problems.append(f"{where} points to a file that does not exist")
        elif fragment and resolved.suffix == ".md":
            if fragment.lower() not in heading_anchors(resolved.read_text(encoding="utf-8")):
                problems.append(f"{where} names a heading that {resolved.name} does not have")
    return problems


# --------------------------------------------------------------------------------------
# The repository's files
# --------------------------------------------------------------------------------------


#: Suffixes of files that store computed arrays (NumPy, pickles, msgpack, HDF5, tensors).
STORED_ARRAY_SUFFIXES = (
    ".npy",
    ".npz",
    ".pkl",
    ".pickle",
    ".msgpack",
    ".h5",
    ".hdf5",
    ".safetensors",
    ".pt",
)


def stored_results_under_tests(names: list[str]) -> list[str]:
    """The tracked files under ``tests/`` that store computed arrays (module docstring)."""
    return [
        name
        for name in names
        if name.startswith("tests/") and name.lower().endswith(STORED_ARRAY_SUFFIXES)
    ]


def _tracked_names() -> list[str]:
    """Every tracked file's path, relative to the repository root."""
    try:
        listing = subprocess.run(
            ["git", "-C", str(ROOT), "ls-files", "-z"],
            capture_output=True,
            check=True,
            timeout=60,
        ).stdout
    except (OSError, subprocess.CalledProcessError) as error:
        pytest.skip(f"not a git checkout, so there is no list of tracked files ({error}).")
    return sorted(filter(None, listing.decode("utf-8").split("\0")))


def _tracked_text_files() -> dict[str, str]:
    """``{path: text}`` of every tracked file that is text (binary files are skipped)."""
    texts = {}
    for name in _tracked_names():
        path = ROOT / name
        if not path.is_file():
            continue  # deleted in the working tree, not yet committed
        data = path.read_bytes()
        if b"\0" in data:
            continue
        try:
            texts[name] = data.decode("utf-8")
        except UnicodeDecodeError:
            continue
    return texts


@pytest.fixture(scope="module")
def tracked() -> dict[str, str]:
    texts = _tracked_text_files()
    assert "README.md" in texts and "pyproject.toml" in texts, sorted(texts)[:10]
    return texts


def _markdown_of(name: str, text: str) -> str | None:
    """The Markdown in a tracked file: the file itself, or a notebook's Markdown cells."""
    if name.endswith(".md"):
        return text
    if name.endswith(".ipynb"):
        cells = json.loads(text).get("cells", [])
        return "\n".join(
            "".join(cell["source"]) if isinstance(cell["source"], list) else cell["source"]
            for cell in cells
            if cell.get("cell_type") == "markdown"
        )
    return None


def test_no_tracked_file_refers_to_a_path_outside_the_repository(tracked):
    found = {name: outside_references(text) for name, text in tracked.items()}
    found = {name: hits for name, hits in found.items() if hits}
    summary = [f"{len(hits):3d}  {name}" for name, hits in found.items()]
    details = [
        f"{name}:{line}: {match!r} ({kind})"
        for name, hits in found.items()
        for line, kind, match in hits
    ]
    assert not found, (
        f"{len(details)} references outside the repository in {len(found)} files:\n"
        + "\n".join(summary + [""] + details)
    )


def test_no_test_compares_against_stored_floating_point_results():
    stored = [
        name for name in stored_results_under_tests(_tracked_names()) if (ROOT / name).exists()
    ]
    assert stored == [], (
        "tests/ tracks stored computed arrays; compute both sides of the comparison in the "
        f"test instead (module docstring): {stored}"
    )


def test_relative_markdown_links_stay_inside_and_point_to_existing_files(tracked):
    problems = []
    for name, text in tracked.items():
        markdown = _markdown_of(name, text)
        if markdown is not None:
            problems += link_problems(markdown, ROOT / name, ROOT)
    assert not problems, "\n".join(problems)


def _one_line(title: str) -> str:
    """A section title as cited across a wrapped docstring or comment line."""
    return " ".join(title.replace("#", " ").split())


def test_design_sections_exist_and_every_citation_names_one(tracked):
    titles = section_titles(tracked["docs/DESIGN.md"])
    missing = [s for s in DESIGN_SECTIONS if s not in titles]
    assert not missing, f"docs/DESIGN.md lacks the sections {missing}."
    wrong = [
        f"{name}: cites docs/DESIGN.md section {title!r}, which does not exist"
        for name, text in tracked.items()
        for title in (_one_line(t) for t in CITATION.findall(text))
        if title not in titles
    ]
    assert not wrong, "\n".join(wrong)


def test_every_cited_section_of_any_doc_exists(tracked):
    """``docs/HYBRID.md, "Reward"`` and the like: the doc has a heading (any level) with
    that title, or one that continues it with a parenthesis ("Lyapunov check" for
    "Lyapunov check (eq. 33-36)"). This file is left out: its strings are examples."""
    headings = {}
    for name, text in tracked.items():
        if name.startswith("docs/") and name.endswith(".md"):
            headings[name[len("docs/") :]] = {
                m.group(2).strip()
                for _, line in _prose_lines(text, strip_code=False)
                if (m := HEADING.match(line))
            }

    def exists(doc: str, title: str) -> bool:
        return any(h == title or h.startswith(title + " (") for h in headings[doc])

    wrong = [
        f"{name}: cites docs/{doc} section {title!r}, which does not exist"
        for name, text in tracked.items()
        if name != "tests/test_repository.py"
        for doc, raw in DOC_CITATION.findall(text)
        if doc in headings and not exists(doc, title := _one_line(raw))
    ]
    assert not wrong, "\n".join(wrong)


# --------------------------------------------------------------------------------------
# The checks themselves catch what they are meant to catch
# --------------------------------------------------------------------------------------


def test_each_kind_of_outside_reference_is_caught():
    # Assembled from pieces so that this file does not contain the patterns it looks for.
    spec, shared, work = "SPEC", ".." + "/shared", "/" + "work/"
    bad = [
        f"see {spec} §3 for the design",
        f"see {spec}§11",
        f"read {spec}.md first",
        "the text is in paper" + ".txt",
        f"open {shared}/notes",
        f"installed under {work}main/.venv",
        "cache in /" + "home/alice/.cache",
        "logs in /" + "Users/bob/logs",
        "config in /" + "root/.config",
        "run ~" + "/bin/tool",
        "C:" + "\\Users\\carol\\x",
    ]
    for line in bad:
        assert outside_references(line), line
    fine = "cite docs/DESIGN.md and eq. 31; SPECIAL cases; /homework/; a/home/b; 5 ~ 6"
    assert outside_references(fine) == []


def test_stored_result_files_under_tests_are_caught():
    names = [
        "tests/rl/data/reference_run.npz",
        "tests/data/weights.MSGPACK",
        "tests/golden/trajectory.npy",
        "tests/x/state.pkl",
        "models/hybrid-seed0/actor.msgpack",  # shipped models are not test data
        "tests/rl/test_rl_many.py",
        "docs/results/sweep_1024.md",
    ]
    assert stored_results_under_tests(names) == names[:4]


def test_broken_and_escaping_markdown_links_are_caught(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "A.md").write_text("# A\n\n## Metrics and more\n", encoding="utf-8")
    source = tmp_path / "README.md"
    markdown = "\n".join(
        [
            "# Top",
            "[ok](docs/A.md) [ok anchor](docs/A.md#metrics-and-more) [web](https://x.org/y)",
            "[mail](mailto:a@b.c) [self](#top) ![img](docs/A.md)",
            "```",
            "[ignored in code](../../outside.md)",
            "```",
            "`[ignored inline](missing.md)`",
            "[escapes](../outside.md)",
            "[missing](docs/B.md)",
            "[bad anchor](docs/A.md#nowhere) [bad self](#bottom)",
            '[ref]: docs/C.md "title"',
            '<a href="docs/D.md">d</a>',
        ]
    )
    problems = link_problems(markdown, source, tmp_path)
    assert len(problems) == 6, problems
    assert "../outside.md" in problems[0] and "outside the repository" in problems[0]
    targets = ["B.md", "nowhere", "bottom", "C.md", "D.md"]
    for problem, target in zip(problems[1:], targets, strict=True):
        assert target in problem


def test_citations_of_design_sections_are_parsed_across_lines():
    text = 'see docs/DESIGN.md,\n    "Robot" and docs/DESIGN.md, "Metrics";\n'
    text += '# docs/DESIGN.md,\n# "Scale"'
    assert CITATION.findall(text) == ["Robot", "Metrics", "Scale"]
    assert section_titles("# T\n## Robot\n```\n## Not a heading\n```\n### Sub\n") == ["Robot"]
