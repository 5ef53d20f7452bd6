"""Test order: the longest files first, so that parallel workers (pytest-xdist) end together.

With ``-n auto`` (the README's test command) every file goes whole to one worker (``--dist
loadfile`` in ``pyproject.toml``: a file's module fixtures are built once) and files are handed
out in collection order (``--no-loadscope-reorder``). Left in path order, the end-to-end files
came last and one worker ran them alone for minutes; handed out first, the short files fill the
other worker's time around them. Seconds are a 2-core run of the whole suite, one process.
"""

from __future__ import annotations

from pathlib import Path

#: The files that take longest, longest first (2-core CPU, seconds of setup + calls, serial).
LONGEST_FIRST = (
    "test_distributed.py",  # ~345 s: trains in subprocesses, kills and resumes them
    "sim/test_xpbd.py",  # ~215 s
    "test_train.py",  # ~130 s: the whole loop on the smoke preset
    "data/test_splits.py",  # ~110 s
    "test_notebooks.py",  # ~110 s: executes the quickstart
    "tasks/test_registry.py",  # ~85 s
)


def pytest_collection_modifyitems(config, items):
    tests_dir = Path(__file__).parent
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}

    def key(item):
        path = Path(str(item.path))
        relative = path.relative_to(tests_dir).as_posix() if path.is_relative_to(tests_dir) else None
        return rank.get(relative, len(rank))

    items.sort(key=key)  # stable: every other file, and each file's tests, keep their order
