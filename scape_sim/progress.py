"""Progress of long work on stderr: a bar on a terminal, plain lines elsewhere, none with ``--quiet``.

One :class:`Progress` display per command or scenario stage holds one or more :class:`Task`\\ s; a
task is also a scape_core progress callback ``progress(done, total, what)``::

    with Progress() as p:
        scans = p.task("register", total=len(files), unit="scans")
        for f in files:
            with p.task(f"  {f.name}", unit="steps", transient=True) as steps:
                register_scan(..., progress=steps)
            scans.advance()

:func:`progress_task` is the one-task shorthand (``with progress_task("sweep", n, "cases") as t:``).

The display's mode is chosen when it is made:

* ``"off"``: with ``scape --quiet`` (:data:`SETTINGS`), nothing;
* ``"bar"``: stderr is a terminal: a rich bar per task (description, bar, done/total, unit,
  elapsed, time left); a transient task's bar goes when it closes;
* ``"lines"``: stderr is not a terminal (CI logs, a pipe, a file): plain lines, at most one per
  task every ``SETTINGS.every`` seconds and one when a task closes (none for a transient one)::

      register: 3/10 scans (pose_003.ply), 41 s elapsed, ~96 s left
      register: 10/10 scans, done in 2 min 17 s

While a bar is live, stderr (``typer.echo(err=True)``, and the log through :class:`StderrHandler`)
prints above it; :meth:`Progress.echo` does the same for a line of standard output when that is the
terminal too. The only state kept outside a display is :data:`SETTINGS` (set by the CLI callback)
and a fork hook that hands a forked child (the completion's restarts) the plain streams back.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import IO, Callable, Iterator

from rich.file_proxy import FileProxy

MODES = ("bar", "lines", "off")


@dataclass
class ProgressSettings:
    """What the ``scape`` callback sets for every display: ``quiet`` (``--quiet``: mode "off") and
    ``every`` (s: the least time between two plain lines of one task)."""

    quiet: bool = False
    every: float = 5.0


#: the settings every :class:`Progress` made without explicit arguments follows
SETTINGS = ProgressSettings()


def duration(seconds: float) -> str:
    """``41 s``, ``2 min 17 s``, ``1 h 05 min``."""
    s = int(round(max(0.0, seconds)))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


def is_terminal(stream: IO) -> bool:
    """Whether ``stream`` is a terminal (as rich decides: ``isatty``, ``FORCE_COLOR``, ``TTY_COMPATIBLE``)."""
    from rich.console import Console

    return Console(file=stream).is_terminal


class Task:
    """One counted piece of work on a :class:`Progress` display (made by :meth:`Progress.task`).

    ``update(done, total=None, what=None)`` sets the count (``total`` may change: a stage list
    whose length is known only later; a new count without a ``what`` clears the old one),
    ``advance(n)`` adds to it; calling the task,
    ``task(done, total, what)``, is the scape_core callback. ``what`` names the step now running
    and shows after the label. ``close()`` (or leaving ``with task:``) ends it: the closing line in
    "lines" mode, the bar removed when ``transient``."""

    def __init__(self, display: "Progress", label: str, total: int | None, unit: str, transient: bool):
        self.display, self.label, self.total, self.unit, self.transient = display, label, total, unit, transient
        self.done = 0
        self.what = ""
        self.closed = False
        self.started = self.last_line = display.clock()
        self.bar_id = None
        if display.bar is not None:
            self.bar_id = display.bar.add_task(self.description(), total=total, unit=unit)

    def update(self, done: int, total: int | None = None, what: str | None = None) -> None:
        if self.closed:
            return
        if what is None and int(done) != self.done:
            self.what = ""                      # the step it named is over
        self.done = int(done)
        if total is not None:
            self.total = int(total)
        if what is not None:
            self.what = str(what)
        self.display.show(self)

    def advance(self, n: int = 1, what: str | None = None) -> None:
        self.update(self.done + n, what=what)

    def __call__(self, done: int, total: int, what: str = "") -> None:
        self.update(done, total, what)

    def close(self, final: bool = True) -> None:
        """End the task; ``final`` False (an exception ends it) leaves out the closing line."""
        if not self.closed:
            self.closed = True
            self.display.close(self, final)

    def __enter__(self) -> "Task":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(final=exc_type is None)

    def description(self) -> str:
        return f"{self.label}: {self.what}" if self.what else self.label

    def line(self, now: float, final: bool = False) -> str:
        """The plain line: ``LABEL: DONE/TOTAL UNIT (WHAT), E elapsed, ~L left`` (``done in E`` when final)."""
        count = f"{self.done}/{self.total}" if self.total is not None else f"{self.done}"
        head = f"{self.label}: {count}{' ' + self.unit if self.unit else ''}"
        if self.what and not final:
            head += f" ({self.what})"
        elapsed = now - self.started
        if final:
            return f"{head}, done in {duration(elapsed)}"
        out = f"{head}, {duration(elapsed)} elapsed"
        if self.total and 0 < self.done < self.total:
            out += f", ~{duration(elapsed / self.done * (self.total - self.done))} left"
        return out


class Progress:
    """A progress display on ``stream`` (default: stderr) for the tasks of one command or stage;
    use it as a context manager (the bar starts and stops with it; tasks still open when it ends
    are closed). ``mode``: "bar", "lines" or "off" (default: "off" when :data:`SETTINGS` is quiet,
    else "bar" on a terminal, else "lines"); ``every``: s between two plain lines of a task
    (default ``SETTINGS.every``); ``clock``: the time source (tests)."""

    def __init__(self, mode: str | None = None, *, stream: IO | None = None, every: float | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.stream = stream if stream is not None else sys.stderr
        if isinstance(self.stream, FileProxy):     # inside another live bar: its real stream
            self.stream = self.stream.rich_proxied_file
        if mode is None:
            mode = "off" if SETTINGS.quiet else ("bar" if is_terminal(self.stream) else "lines")
        if mode not in MODES:
            raise ValueError(f"progress mode {mode!r}: allowed {', '.join(MODES)}")
        self.mode = mode
        self.every = SETTINGS.every if every is None else float(every)
        self.clock = clock
        self.bar = None
        self.tasks: list[Task] = []

    def __enter__(self) -> "Progress":
        if self.mode == "bar":
            from rich.console import Console
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress as RichProgress, TextColumn,
                                       TimeElapsedColumn, TimeRemainingColumn)

            # stdout is not redirected: what a command prints there must stay on stdout (a pipe)
            self.bar = RichProgress(
                TextColumn("{task.description}", style="bold", markup=False), BarColumn(), MofNCompleteColumn(),
                TextColumn("{task.fields[unit]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                console=Console(file=self.stream), redirect_stdout=False, redirect_stderr=True)
            self.bar.start()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        for t in list(self.tasks):
            t.close(final=exc_type is None)
        if self.bar is not None:
            self.bar.stop()
            self.bar = None

    def task(self, label: str, total: int | None = None, unit: str = "steps", transient: bool = False) -> Task:
        """A new task: ``label`` (e.g. the command's name), ``total`` steps (None: not known yet),
        ``unit`` (plural: "scans", "frames"); a ``transient`` one (a sub-step of another) leaves
        no closing line and no bar behind."""
        if self.mode == "bar" and self.bar is None:
            raise RuntimeError("Progress: make tasks inside `with Progress() as p:`")
        t = Task(self, label, total, unit, transient)
        self.tasks.append(t)
        return t

    def show(self, t: Task) -> None:
        """Called by a task that changed."""
        if self.bar is not None:
            self.bar.update(t.bar_id, completed=t.done, total=t.total, description=t.description())
        elif self.mode == "lines":
            now = self.clock()
            if now - t.last_line >= self.every and (t.total is None or t.done < t.total):   # else: the closing line
                t.last_line = now
                self.write(t.line(now))

    def close(self, t: Task, final: bool) -> None:
        """Called by a task that ends."""
        if t in self.tasks:
            self.tasks.remove(t)
        if self.bar is not None:
            if t.transient:
                self.bar.remove_task(t.bar_id)
            else:
                self.bar.update(t.bar_id, description=t.label)
        elif self.mode == "lines" and final and not t.transient:
            self.write(t.line(self.clock(), final=True))

    def write(self, line: str) -> None:
        self.stream.write(line + "\n")
        self.stream.flush()

    def echo(self, message: str, err: bool = False) -> None:
        """``typer.echo(message, err=err)`` that does not run through a live bar: a line for a
        standard output that is a terminal too prints above the bar (where the bar's stream is)."""
        import typer

        if self.bar is not None and (err or is_terminal(sys.stdout)):
            self.bar.console.print(message, markup=False, highlight=False, soft_wrap=True)
        else:
            typer.echo(message, err=err)


@contextmanager
def progress_task(label: str, total: int | None = None, unit: str = "steps", **display: object) -> Iterator[Task]:
    """One task on its own display: ``with progress_task("sweep", len(cases), "cases") as t:``;
    ``display``: the :class:`Progress` arguments (mode, stream, every, clock)."""
    with Progress(**display) as p, p.task(label, total, unit) as t:
        yield t


def dataset_tasks(display: Progress, label: str) -> Callable[[str, int, int], None]:
    """A ``progress(kind, done, total)`` callback (:func:`scape_sim.subjects.generate_datasets`)
    with one task per kind on ``display``: ``LABEL: KIND``, counted in meshes."""
    tasks: dict[str, Task] = {}

    def report(kind: str, done: int, total: int) -> None:
        if kind not in tasks:
            tasks[kind] = display.task(f"{label}: {kind}", total, "meshes")
        tasks[kind].update(done, total)

    return report


class StderrHandler(logging.StreamHandler):
    """A log handler writing to whatever ``sys.stderr`` is when a record comes (the standard
    StreamHandler keeps the stream it was given): under a live bar, which redirects stderr, log
    lines print above the bar instead of through it; under typer's CliRunner they are captured."""

    def __init__(self) -> None:
        logging.Handler.__init__(self)

    @property
    def stream(self) -> IO:  # type: ignore[override]
        return sys.stderr


def _plain_streams_in_child() -> None:
    """After a fork: the child (a completion restart, a pose-search worker) writes to the real
    streams, never through the parent's live bar (whose lock another thread may have held)."""
    for name in ("stdout", "stderr"):
        s = getattr(sys, name)
        if isinstance(s, FileProxy):
            setattr(sys, name, s.rich_proxied_file)


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_plain_streams_in_child)
