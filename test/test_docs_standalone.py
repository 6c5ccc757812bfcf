"""The repository's documentation stands alone.

- No tracked file cites a document outside the repository: the working notes the project
  started from (by their names), or paths into the machine's shared folders. What the code
  relies on is restated in ``docs/`` and cited there, or by the theory's equation numbers.
- Every ``docs/<name>.md`` a tracked file cites exists, and every ``section N`` cited right
  after it is a numbered heading (``## N. ...``) of that file; a quoted heading cited right
  after it (``docs/mavlink.md ("What PX4 requires")``) is a heading of that file.
- Every relative Markdown link between the pages of ``docs/`` resolves.

The tracked files are those of ``git ls-files``; outside a git checkout (an unpacked
archive) every file under the repository except build and environment folders.
"""

from pathlib import Path
import re
import subprocess

REPO_ROOT = Path(__file__).resolve().parents[1]
#: Folders never scanned when git cannot list the tracked files.
UNTRACKED_DIRS = {'.git', '.venv', 'build', 'install', 'log', 'runs', 'results',
                  '__pycache__', '.pytest_cache'}
#: Documents outside the repository. Written in two halves so that this file, which is
#: scanned too, does not cite them itself.
OUTSIDE_NAMES = tuple(a + b for a, b in (('THEORY', '_NOTES'), ('ARCHITECTURE', '_BRIEF'),
                                         ('PX4', '_OFFBOARD'), ('ROS', '_CONVENTIONS'),
                                         ('STYLE', '_EXAMPLES')))
OUTSIDE_PATHS = ('/' + 'work/', '..' + '/shared', 'shared' + '/docs')
OUTSIDE = re.compile('|'.join(re.escape(s) for s in OUTSIDE_NAMES + OUTSIDE_PATHS))

DOC_CITATION = re.compile(r'docs/([A-Za-z0-9_./-]+?\.md)')
#: What may follow a cited path: a closing backtick or parenthesis, a comma, then
#: "section N", "sections N and M", "sections N, M" or a quoted heading.
SECTIONS_AFTER = re.compile(r'^`{0,2}\)?,?\s+sections?\s+(\d+(?:(?:\s*,\s*|\s+and\s+)\d+)*)\b')
HEADING_AFTER = re.compile(r'^`{0,2}\)?,?\s*\(?"([^"\n]+)"')
NUMBERED_HEADING = re.compile(r'^#{1,4}\s+(\d+)\.\s', re.MULTILINE)
ANY_HEADING = re.compile(r'^#{1,6}\s+(.+?)\s*$', re.MULTILINE)
MARKDOWN_LINK = re.compile(r'\]\(([^)#\s]+\.md)(?:#[^)]*)?\)')
#: A line break inside a comment or docstring, with the continuation's indentation and
#: comment marker, reads as one space.
LINE_BREAK = re.compile(r'[ \t]*\n[ \t]*(?:#+:?[ \t]*)?')


def tracked_files(root: Path = REPO_ROOT) -> list[Path]:
    """The files under ``root`` that git tracks (all files when it is no git checkout)."""
    try:
        listed = subprocess.run(['git', 'ls-files', '-z'], cwd=root, capture_output=True,
                                check=True, timeout=60).stdout
    except (OSError, subprocess.CalledProcessError):
        return sorted(path for path in root.rglob('*') if path.is_file()
                      and not UNTRACKED_DIRS.intersection(path.relative_to(root).parts))
    return [root / name for name in listed.decode().split('\0') if name]


def read_text(path: Path) -> str:
    """The file as text; undecodable bytes (images, binaries) are dropped."""
    return path.read_bytes().decode('utf-8', errors='ignore')


def outside_citations(text: str) -> list[tuple[int, str]]:
    """``(line number, line)`` of every line citing a document outside the repository."""
    return [(number, line.strip()) for number, line in enumerate(text.splitlines(), 1)
            if OUTSIDE.search(line)]


def doc_citations(text: str) -> list[tuple[str, tuple[int, ...], str | None]]:
    """``(docs path, cited section numbers, cited heading)`` of every ``docs/*.md`` cited."""
    flat = LINE_BREAK.sub(' ', text)
    found = []
    for match in DOC_CITATION.finditer(flat):
        rest = flat[match.end():match.end() + 120]
        sections = SECTIONS_AFTER.match(rest)
        numbers = (tuple(int(n) for n in re.findall(r'\d+', sections.group(1)))
                   if sections else ())
        heading = HEADING_AFTER.match(rest)
        found.append(('docs/' + match.group(1), numbers, heading.group(1) if heading else None))
    return found


def citation_problems(root: Path, files: list[Path]) -> list[str]:
    """Every cited page, section or heading of ``docs/`` that does not exist."""
    problems = []
    for path in files:
        for doc, numbers, heading in doc_citations(read_text(path)):
            target = root / doc
            where = f'{path.relative_to(root)} cites {doc}'
            if not target.is_file():
                problems.append(f'{where}: no such file')
                continue
            page = read_text(target)
            present = {int(n) for n in NUMBERED_HEADING.findall(page)}
            problems += [f'{where}, section {n}: no heading "## {n}. ..."'
                         for n in numbers if n not in present]
            if heading is not None and heading not in ANY_HEADING.findall(page):
                problems.append(f'{where} ("{heading}"): no such heading')
    return problems


def test_no_tracked_file_cites_a_document_outside_the_repository():
    offenders = [f'{path.relative_to(REPO_ROOT)}:{number}: {line}'
                 for path in tracked_files() for number, line in outside_citations(
                     read_text(path))]
    assert not offenders, ('cite docs/ or the theory\'s equation numbers instead:\n'
                           + '\n'.join(offenders))


def test_cited_docs_sections_and_headings_exist():
    problems = citation_problems(REPO_ROOT, tracked_files())
    assert not problems, '\n'.join(problems)


def test_links_between_doc_pages_resolve():
    broken = []
    for page in sorted((REPO_ROOT / 'docs').glob('*.md')):
        for target in MARKDOWN_LINK.findall(read_text(page)):
            if '://' not in target and not (page.parent / target).is_file():
                broken.append(f'docs/{page.name} -> {target}')
    assert not broken, '\n'.join(broken)


def test_the_checks_can_fail(tmp_path):
    """Each check flags what it must: outside names and paths, a missing page, a missing
    section of a present page (also across a wrapped comment line), a missing heading."""
    outside = '\n'.join(f'see {name} for the rule' for name in OUTSIDE_NAMES + OUTSIDE_PATHS)
    assert len(outside_citations(outside)) == len(OUTSIDE_NAMES) + len(OUTSIDE_PATHS)
    assert not outside_citations('see docs/conventions_and_model.md, section 6 and (4.93)')

    # The synthetic citations name their folder indirectly: this file is scanned too.
    docs = 'do' + 'cs'
    (tmp_path / docs).mkdir()
    (tmp_path / docs / 'page.md').write_text('# Page\n\n## 1. One\n\n## Named part\n')
    source = tmp_path / 'module.py'
    source.write_text(f'# ({docs}/page.md, section 1) and {docs}/page.md ("Named part")\n'
                      f'# {docs}/page.md, sections 1 and 2; {docs}/missing.md\n'
                      f'# a wrapped citation of {docs}/page.md,\n#     section 3.\n'
                      f'# {docs}/page.md ("No such part")\n')
    problems = citation_problems(tmp_path, [source])
    assert problems == [
        f'module.py cites {docs}/page.md, section 2: no heading "## 2. ..."',
        f'module.py cites {docs}/missing.md: no such file',
        f'module.py cites {docs}/page.md, section 3: no heading "## 3. ..."',
        f'module.py cites {docs}/page.md ("No such part"): no such heading',
    ], problems
