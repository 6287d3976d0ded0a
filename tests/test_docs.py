"""The project explains itself: no file cites a design document outside the repository, and every
citation of docs/design.md or docs/format.md names a section that exists there."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOCS = {"design": ROOT / "docs" / "design.md", "format": ROOT / "docs" / "format.md"}
SKIP_DIRS = {".git", "__pycache__", ".hypothesis", ".pytest_cache", "build", ".venv", "node_modules"}

# the absent documents (the brief and the format fact sheet kept in a folder beside the repository),
# spelled so that this file does not name them itself
OUTSIDE = re.compile(r"\bDESIGN\b|MERF_" r"FORMAT|shared" r"/")
HEADING = re.compile(r"^#{2,4} (\d+(?:\.\d+)*)\.? \S", re.M)
CITE = re.compile(r"docs/(design|format)\.md`?,? (§\d+(?:\.\d+)*(?:(?:, | and | or )§\d+(?:\.\d+)*)*)")
BARE = re.compile(r"§(\d+(?:\.\d+)*)")


def project_files() -> list[Path]:
    """Tracked and untracked-but-not-ignored text files (generated and ignored folders excluded)."""
    try:
        out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                             capture_output=True, check=True, timeout=60).stdout
        paths = [ROOT / p for p in out.decode().split("\0") if p]
    except (OSError, subprocess.SubprocessError):
        paths = [p for p in ROOT.rglob("*")
                 if not SKIP_DIRS & set(p.relative_to(ROOT).parts) and "egg-info" not in str(p)
                 and not p.relative_to(ROOT).as_posix().startswith(("configs/.store", "configs/scenes"))]
    files = []
    for p in paths:
        if p.is_file():
            data = p.read_bytes()
            if b"\0" not in data[:8192]:
                files.append(p)
    return files


def sections(doc: Path) -> set[str]:
    return set(HEADING.findall(doc.read_text()))


def test_no_file_cites_a_document_outside_the_repository():
    files = project_files()
    assert len(files) > 100
    hits = []
    for p in files:
        for n, line in enumerate(p.read_text(errors="replace").splitlines(), 1):
            if OUTSIDE.search(line):
                hits.append(f"{p.relative_to(ROOT)}:{n}: {line.strip()[:120]}")
    assert not hits, "cites a document outside the repository:\n" + "\n".join(hits)


def test_design_documents_have_numbered_sections():
    for name, doc in DOCS.items():
        secs = sections(doc)
        tops = sorted(int(s) for s in secs if "." not in s)
        assert tops == list(range(1, len(tops) + 1)), (name, tops)
        for s in secs:  # a subsection's parent exists
            assert "." not in s or s.rsplit(".", 1)[0] in secs, (name, s)


def test_every_section_citation_exists():
    known = {name: sections(doc) for name, doc in DOCS.items()}
    bad, n_cites = [], 0
    for p in project_files():
        text = p.read_text(errors="replace")
        for m in CITE.finditer(text):
            for sec in BARE.findall(m.group(2)):
                n_cites += 1
                if sec not in known[m.group(1)]:
                    bad.append(f"{p.relative_to(ROOT)}: docs/{m.group(1)}.md §{sec}")
        for name, doc in DOCS.items():  # a document's bare § refers to its own sections
            if p == doc:
                own = CITE.sub("", text)
                bad += [f"{p.relative_to(ROOT)}: §{s}" for s in BARE.findall(own) if s not in known[name]]
    assert n_cites > 20
    assert not bad, "cites sections that do not exist:\n" + "\n".join(bad)


def test_the_citation_patterns_catch_what_they_must():
    d = "DES" "IGN"
    absent = [f"see {d}.md", f"({d} §4)", f"{d} section 3", f"we follow {d} (ties)",
              "MERF_" "FORMAT §2", "../" "shared" "/x.md", "Store('/" "shared" "/cityweb')"]
    assert all(OUTSIDE.search(s) for s in absent), [s for s in absent if not OUTSIDE.search(s)]
    assert not OUTSIDE.search("the shared deferred MLP, store.shared: true, a DESIGNATED design")
    m = CITE.search("(docs/design.md §4.2, §5 and §12.3)")
    assert m and BARE.findall(m.group(2)) == ["4.2", "5", "12.3"]
