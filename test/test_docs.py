"""The docs name what exists: every repository path, `make` target and `geonn-ros` subcommand that
README.md and docs/*.md name is there, and no text of the project refers to a file outside it.

A path is a backticked span that looks like one (a ``/`` inside, or a file name with an extension
the repository uses), read relative to the repository root, to ``geonn_ros/`` (the docs name package
modules as ``nodes/common.py``), ``test/`` or ``bench/``. Globs must match something. What a
command writes (``out/...``, colcon's ``install/``, ``build/``, ``log/``) and placeholders
(``FILE.mcap``, ``<i>``) are not repository paths.
"""
from __future__ import annotations

import glob
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / 'README.md', *sorted((ROOT / 'docs').glob('*.md'))]
#: where the docs' relative paths may start
BASES = (ROOT, ROOT / 'geonn_ros', ROOT / 'test', ROOT / 'bench')
EXTENSIONS = ('py', 'md', 'yaml', 'yml', 'toml', 'cfg', 'ini', 'xml', 'txt', 'json', 'mcap', 'png', 'msg')
#: produced by running something, not part of the repository
PRODUCTS = ('out/', 'install/', 'build/', 'log/', '/tmp/', '~/')
#: files this project once referred to that are not in it (nor anywhere it can point to)
OUTSIDE = re.compile(r'\.\./shared|\b(?:STYLE|SPEC|FINDINGS)\.md\b')

SPAN = re.compile(r'`([^`\n]+)`')
PATHLIKE = re.compile(r'^[\w.*/-]+$')
MAKE = re.compile(r'\bmake ([a-z][\w-]*)')
CLI = re.compile(r'\bgeonn-ros ((?:[a-z]+\|)*[a-z]+)\b')


def _spans(text: str):
    """(line, span) of every inline code span, and every line of a fenced block as one span."""
    fenced = False
    for n, line in enumerate(text.splitlines(), 1):
        if line.lstrip().startswith('```'):
            fenced = not fenced
            continue
        if fenced:
            yield n, line
        else:
            for m in SPAN.finditer(line):
                yield n, m.group(1)


def _entries() -> set[str]:
    """Names a relative path in the docs may start with: the entries of the repository root and of BASES."""
    return {p.name for base in BASES for p in base.iterdir()}


def _clean(span: str) -> str:
    return span.strip().rstrip('.,;:)')


def _is_path(span: str) -> bool:
    span = _clean(span)
    if not PATHLIKE.match(span) or span.startswith(PRODUCTS) or span.startswith('/') or '..' in span:
        return False
    if span[0].isupper() and span.split('.')[0].isupper():            # FILE.mcap, OTHER.mcap: placeholders
        return False
    name = span.rstrip('/').rsplit('/', 1)[-1]
    stem, _, ext = name.rpartition('.')
    return bool(stem and ext in EXTENSIONS) or ('/' in span and span.split('/')[0] in _entries())


def _exists(span: str, doc: Path) -> bool:
    """The path (a glob) from one of BASES or the doc's folder; ``a/b.Name``: ``a/b.py`` defines ``Name``."""
    span = _clean(span)
    head, _, last = span.rpartition('/')
    stem, _, attr = last.rpartition('.')
    module = None
    if stem and attr.isidentifier() and attr not in EXTENSIONS and '*' not in span:
        span, module = (f'{head}/' if head else '') + f'{stem}.py', attr
    for base in (*BASES, doc.parent):
        for hit in glob.glob(str(base / span)):
            if module is None or re.search(rf'\b{module}\b', Path(hit).read_text()):
                return True
    return False


def _make_targets() -> set[str]:
    text = (ROOT / 'Makefile').read_text()
    return set(re.findall(r'^([a-z][\w-]*):', text, re.M))


def _subcommands() -> set[str]:
    from geonn_ros.cli import build_parser
    sub = next(a for a in build_parser()._actions if a.dest == 'command')
    return set(sub.choices)


@pytest.mark.parametrize('doc', DOCS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_named_paths_exist(doc):
    text = doc.read_text()
    missing = [f'{doc.name}:{n} `{s}`' for n, span in _spans(text) for s in span.split()
               if _is_path(s) and not _exists(s, doc)]
    assert not missing, 'not in the repository: ' + '; '.join(missing)


@pytest.mark.parametrize('doc', DOCS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_named_make_targets_and_subcommands_exist(doc):
    text = doc.read_text()
    targets, subcommands = _make_targets(), _subcommands()
    bad = [f'{doc.name}:{n} make {t}' for n, span in _spans(text) for t in MAKE.findall(span) if t not in targets]
    bad += [f'{doc.name}: geonn-ros {c}' for group in CLI.findall(text) for c in group.split('|')
            if c not in subcommands]
    assert not bad, '; '.join(bad)


def test_nothing_refers_outside_the_repository():
    texts = [*DOCS, *ROOT.glob('bench/**/*.md'), *(p for d in ('geonn_ros', 'msg_adapters', 'bench', 'test')
                                                     for p in (ROOT / d).rglob('*.py'))]
    found = [f'{p.relative_to(ROOT)}:{n}: {m.group(0)}' for p in texts if p.name != 'test_docs.py'
             for n, line in enumerate(p.read_text().splitlines(), 1) for m in OUTSIDE.finditer(line)]
    assert not found, 'refers to a file outside the repository: ' + '; '.join(found)


def test_the_checker_sees_paths_targets_and_outside_files(tmp_path):
    doc = tmp_path / 'd.md'
    assert _is_path('geonn_ros/nosuch.py') and not _exists('geonn_ros/nosuch.py', doc)
    assert _is_path('nodes/common.py') and _exists('nodes/common.py', doc)
    assert _is_path('config/stress/*.yaml') and _exists('config/stress/*.yaml', doc)
    assert not _is_path('out/paper.mcap') and not _is_path('FILE.mcap') and not _is_path('/agent_<i>/pose')
    assert not _is_path('--duration') and not _is_path('nn.variant') and not _is_path('geometry_msgs/PoseStamped')
    assert _exists('nodes/common.LOCKSTEP_QOS', doc) and not _exists('nodes/common.NO_SUCH_NAME', doc)
    assert 'nosuch' not in _make_targets() and 'test-unit' in _make_targets()
    assert 'sim' in _subcommands() and 'simulate' not in _subcommands()
    assert OUTSIDE.search('as in ' + 'STYLE' + '.md') and OUTSIDE.search('see ' + '..' + '/shared/x') \
        and not OUTSIDE.search('DESIGN.md')


def test_the_design_test_table_lists_every_test_module():
    text = (ROOT / 'docs' / 'DESIGN.md').read_text()
    section = text[text.index('## 10. Tests'):text.index('## 11.')]
    table = {m for line in section.splitlines() if line.startswith('|') for m in re.findall(r'`(test_\w+\.py)`', line)}
    modules = {p.name for p in (ROOT / 'test').glob('test_*.py')}
    assert modules - table == set(), f'add to docs/DESIGN.md section 10: {sorted(modules - table)}'
    assert table - modules == set(), f'no such test module: {sorted(table - modules)}'
