"""Every code block of README.md and docs/*.md runs as shown (see examples.py for the rules)."""

from __future__ import annotations

import contextlib
from pathlib import Path

import pytest

from . import examples as ex


def _cases():
    for name in ex.DOCUMENTS:
        document = ex.parse(name)
        for index, example in enumerate(document):
            mark = ex.mark_of(document, example.region)
            marks = []
            if mark and mark[0] == "skip":
                marks.append(pytest.mark.skip(reason=f"{name}:{example.line}: {mark[1]}"))
            elif mark and mark[0] == "slow":
                marks.append(pytest.mark.slow)
            yield pytest.param(name, index, id=f"{name}:{example.line}", marks=marks)


class DocumentRun:
    """One document's examples in one folder, each evaluated once, in order."""

    def __init__(self, name: str, folder: Path) -> None:
        self.document = ex.parse(name)
        self.examples = list(self.document)
        self.folder = folder
        ex.prepare(folder)
        self.document.namespace["cwd"] = folder
        self.done: set[int] = set()

    def evaluate(self, index: int) -> None:
        __tracebackhide__ = True
        mark = ex.mark_of(self.document, self.examples[index].region)
        slow_ok = bool(mark and mark[0] == "slow")
        for earlier in range(index):  # what the block builds on (a session an earlier one ran)
            m = ex.mark_of(self.document, self.examples[earlier].region)
            if earlier in self.done or (m and (m[0] == "skip" or (m[0] == "slow" and not slow_ok))):
                continue
            self._evaluate(earlier)
        self._evaluate(index)

    def _evaluate(self, index: int) -> None:
        __tracebackhide__ = True
        self.done.add(index)
        with contextlib.chdir(self.folder):
            self.examples[index].evaluate()


_runs: dict[str, DocumentRun] = {}


@pytest.mark.parametrize(("document", "index"), list(_cases()))
def test_doc_example(document: str, index: int, tmp_path_factory: pytest.TempPathFactory) -> None:
    if document not in _runs:
        folder = tmp_path_factory.mktemp(document.replace("/", "-").removesuffix(".md"))
        _runs[document] = DocumentRun(document, folder)
    _runs[document].evaluate(index)
