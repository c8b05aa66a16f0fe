"""Writes ``tests/durations.json`` from the ``--durations`` report of a full run, for conftest's ordering:

    python -m pytest -q -n auto --dist worksteal --durations=60 | python tests/record_durations.py
"""
import json
import re
import sys
from pathlib import Path

LINE = re.compile(r"^\s*([\d.]+)s\s+call\s+(\S+)")  # the test itself: a shared fixture's setup stays put


def main() -> None:
    seconds: dict[str, float] = {}
    for line in sys.stdin:
        match = LINE.match(line)
        if match:
            seconds[match.group(2)] = float(match.group(1))
    if not seconds:
        sys.exit("no --durations lines on stdin")
    path = Path(__file__).with_name("durations.json")
    path.write_text(json.dumps({k: round(v, 1) for k, v in sorted(seconds.items(), key=lambda kv: -kv[1])},
                               indent=1) + "\n")
    print(f"wrote {len(seconds)} tests to {path}")


if __name__ == "__main__":
    main()
