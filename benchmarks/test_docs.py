"""Every number the hand-written documents quote from the study is the number of the file that generates it: each
"x [lo, hi]" and each "k of n" count in README.md, docs/, results/README.md and benchmarks/README.md is found, to
the digits quoted, in results/summary.md (benchmarks/plot.py) or results/lqr/table.md (benchmarks/lqr_study.py);
each "`file` (n lines)" is that file's length."""
import os
import pathlib
import re

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOCS = ["README.md", "docs/usage.md", "docs/validation.md", "results/README.md", "benchmarks/README.md"]
SOURCES = ["results/summary.md", "results/lqr/table.md"]
NUM = r"-?\d+(?:\.\d+)?(?:e-?\d+)?"
TRIPLE = re.compile(rf"({NUM}) \[({NUM}), ({NUM})\]")
COUNT = re.compile(r"\b(\d+) of (\d+)\b")
LINES = re.compile(r"`([\w./-]+)`\]?(?:\([\w./-]+\))? \((\d+) lines\)")  # `f` (n lines) or [`f`](f) (n lines)


def text(path):
    """The file's text with the line breaks and indentation of wrapped lines folded into single spaces."""
    with open(os.path.join(ROOT, path)) as f:
        return re.sub(r"\s+", " ", f.read())


def agrees(value, quoted):
    """A generated value agrees with a quoted one if it rounds to it: within half a unit of the quote's last digit
    (a value shown as 1322.5 may be quoted as 1322 or 1323)."""
    digits = quoted.split("e")[0]
    unit = 10.0 ** -(len(digits.split(".")[1]) if "." in digits else 0) * (10.0 ** int(quoted.split("e")[1])
                                                                          if "e" in quoted else 1.0)
    return abs(float(value) - float(quoted)) <= unit / 2 * (1 + 1e-9)


def found(triple, sources):
    return any(all(agrees(v, q) for v, q in zip(src, triple)) for src in sources)


@pytest.fixture(scope="module")
def sources():
    return {"triples": [m for path in SOURCES for m in TRIPLE.findall(text(path))],
            "counts": {m for path in SOURCES for m in COUNT.findall(text(path))}}


@pytest.mark.parametrize("doc", DOCS)
def test_every_quoted_ci_is_its_sources(doc, sources):
    missing = [f"{x} [{lo}, {hi}]" for x, lo, hi in TRIPLE.findall(text(doc))
               if not found((x, lo, hi), sources["triples"])]
    assert not missing, f"{doc} quotes CIs found in no generated file: {missing}"


@pytest.mark.parametrize("doc", DOCS)
def test_every_quoted_count_is_its_sources(doc, sources):
    missing = [f"{k} of {n}" for k, n in COUNT.findall(text(doc)) if (k, n) not in sources["counts"]]
    assert not missing, f"{doc} quotes counts found in no generated file: {missing}"


@pytest.mark.parametrize("doc", DOCS)
def test_every_quoted_line_count_is_its_files(doc):
    quoted = LINES.findall(text(doc))
    with_length = [(path, n, len(pathlib.Path(ROOT, path).read_text().splitlines())) for path, n in quoted]
    wrong = [f"{path}: {n} lines quoted, {length} in the file" for path, n, length in with_length if int(n) != length]
    assert not wrong, f"{doc} quotes line counts that are not its files': {wrong}"
