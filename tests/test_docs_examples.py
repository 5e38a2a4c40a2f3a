"""docs/python.md runs: every ```python block, in order, in a fresh folder, as one script; what
each block prints must match the output block under it (text exactly, numbers within a
tolerance, since BLAS and CPUs differ in the last digits and a fit may land a little elsewhere).

The default suite runs the blocks that are not marked slow (first line ends "(slow)"), the slow
suite the whole page."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

PAGE = Path(__file__).resolve().parents[1] / "docs" / "python.md"
NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:e[-+]?\d+)?")
SEPARATOR = "=====block {}====="


@dataclass(frozen=True)
class Example:
    code: str
    expected: str | None      # the output block under it, None when there is none
    slow: bool


def examples(page: Path = PAGE) -> list[Example]:
    """The page's python blocks, each with the plain block that follows it (its printed output)."""
    text = page.read_text()
    blocks = list(re.finditer(r"^```(\w*)\n(.*?)^```$", text, re.S | re.M))
    out = []
    for k, b in enumerate(blocks):
        if b.group(1) != "python":
            continue
        nxt = blocks[k + 1] if k + 1 < len(blocks) else None
        expected = None
        if nxt is not None and nxt.group(1) == "" and text[b.end():nxt.start()].strip() == "":
            expected = nxt.group(2)
        first = b.group(2).splitlines()[0] if b.group(2).strip() else ""
        out.append(Example(b.group(2), expected, first.rstrip().endswith("(slow)")))
    return out


def same_output(got: str, want: str, rel: float = 0.3, abs_tol: float = 1.0) -> str | None:
    """None when ``got`` matches ``want`` line by line (non-numeric text exactly, each number
    within ``rel`` of the page's or ``abs_tol``); else what differs."""
    g, w = got.strip().splitlines(), want.strip().splitlines()
    if len(g) != len(w):
        return f"{len(g)} lines printed, the page shows {len(w)}:\n{got}"
    for a, b in zip(g, w):
        if NUMBER.sub("#", a) != NUMBER.sub("#", b):
            return f"printed {a!r}, the page shows {b!r}"
        for x, y in zip(NUMBER.findall(a), NUMBER.findall(b)):
            if abs(float(x) - float(y)) > max(rel * abs(float(y)), abs_tol):
                return f"printed {a!r}, the page shows {b!r} ({x} vs {y})"
    return None


def run_page(folder: Path, include_slow: bool) -> None:
    chosen = [e for e in examples() if include_slow or not e.slow]
    script = "".join(f"print({SEPARATOR.format(i)!r}, flush=True)\n{e.code}\n" for i, e in enumerate(chosen))
    (folder / "page.py").write_text(script)
    env = {k: v for k, v in os.environ.items() if k != "MPLBACKEND"}
    res = subprocess.run([sys.executable, "page.py"], cwd=folder, capture_output=True, text=True, env=env,
                         timeout=1800)
    assert res.returncode == 0, f"the page's code failed:\n{res.stdout[-3000:]}\n{res.stderr[-5000:]}"
    printed = re.split(r"=====block (\d+)=====\n", res.stdout)
    outputs = {int(printed[i]): printed[i + 1] for i in range(1, len(printed), 2)}
    for i, e in enumerate(chosen):
        if e.expected is not None:
            diff = same_output(outputs.get(i, ""), e.expected)
            assert diff is None, f"block {i} ({e.code.splitlines()[0]}): {diff}"


def test_the_page_has_examples_and_the_comparison_can_fail():
    ex = examples()
    assert len(ex) >= 8 and any(e.slow for e in ex) and any(not e.slow for e in ex)
    assert ex[0].expected is None and all(e.expected for e in ex[1:])
    assert same_output("a 1.05 mm\n", "a 1.0 mm\n") is None
    assert same_output("a 9.0 mm\n", "a 1.0 mm\n") is not None
    assert same_output("b 1.0 mm\n", "a 1.0 mm\n") is not None
    assert same_output("a 1.0 mm\nx\n", "a 1.0 mm\n") is not None


def test_the_quick_examples_of_the_python_page_run(tmp_path):
    run_page(tmp_path, include_slow=False)


@pytest.mark.slow
def test_every_example_of_the_python_page_runs(tmp_path):
    run_page(tmp_path, include_slow=True)
