"""Comments and docstrings give reasons, not run logs: measured figures belong in
docs/performance.md (generated from saved results by `tileloc perf doc`), where they carry their
date, machine and revision. This counts the comment and docstring lines of the shipped code that
quote a timing, and keeps them few."""

from __future__ import annotations

import ast
import io
import re
import tokenize
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("tileloc", "runtime", "drivers", "sim")
LIMIT = 12
# A figure with a time unit, "N× faster/slower", or a median/p99 with a number after it.
TIMING = re.compile(
    r"\d(?:[\d.,–-]*\d)?\s?(?:ms|µs|us)\b|\d\s?[x×]\s(?:faster|slower)|\b(?:p99|median)\b[^.]*\d"
)


def prose_lines(source: str) -> dict[int, str]:
    """Line number → the comment and docstring text on that line."""
    out: dict[int, list[str]] = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            out.setdefault(tok.start[0], []).append(tok.string)
    lines = source.splitlines()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Module | ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                if isinstance(first.value.value, str) and first.end_lineno is not None:
                    for n in range(first.lineno, first.end_lineno + 1):
                        out.setdefault(n, []).append(lines[n - 1])
    return {n: " ".join(parts) for n, parts in out.items()}


def timing_lines() -> list[str]:
    hits = []
    for folder in FOLDERS:
        for path in sorted((ROOT / folder).rglob("*.py")):
            for n, text in sorted(prose_lines(path.read_text()).items()):
                if TIMING.search(text):
                    hits.append(f"{path.relative_to(ROOT)}:{n}: {text.strip()}")
    return hits


def test_the_counter_sees_comments_and_docstrings() -> None:
    src = '"""Module: 3.1 ms a frame."""\nx = 1  # 5x faster\ny = "12 ms"  # a string, not prose\n'
    assert [n for n, text in sorted(prose_lines(src).items()) if TIMING.search(text)] == [1, 2]


def test_few_comment_lines_quote_timings() -> None:
    hits = timing_lines()
    assert len(hits) <= LIMIT, "\n".join(hits)
