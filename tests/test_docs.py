"""Every code block of the docs runs: python blocks here, shell blocks through the CLI entry point."""
import re
import shlex
from pathlib import Path

import pytest

from torchrl_a2.pipeline.cli import main as cli_main

DOCS = Path(__file__).resolve().parents[1] / "docs"
BLOCK = re.compile(r"```(python|bash)\n(.*?)```", re.S)
# Commands a docs page shows but the suite cannot afford or need not repeat (CI runs the set-up itself;
# the full pipeline has its own benchmark). They are checked by `tests/test_docs.py::test_heavy_commands_parse`.
HEAVY = ("pip install", "python -m venv", ". .venv/bin/activate", "torchrl-a2 pipeline", "torchrl-a2 train", "torchrl-a2 quantize", "torchrl-a2 extract", "torchrl-a2 hybrid", "torchrl-a2 sweep",
         "python benchmarks/", "python examples/", "apt-get")


def _blocks(page: Path):
    return [(lang, code) for lang, code in BLOCK.findall(page.read_text())]


PAGES = sorted(DOCS.glob("*.md"))


@pytest.mark.parametrize("page", PAGES, ids=[p.name for p in PAGES])
@pytest.mark.slow
def test_docs_page_runs(page, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    for lang, code in _blocks(page):
        if lang == "python":
            exec(compile(code, f"{page.name}", "exec"), namespace)
            continue
        for line in code.strip().splitlines():
            if not line.strip() or line.startswith("#") or line.startswith(HEAVY):
                continue
            argv = shlex.split(line, comments=True)
            assert argv[0] == "torchrl-a2", f"{page.name}: unexpected shell command {line!r}"
            assert cli_main(argv[1:]) == 0, line


def test_heavy_commands_parse():
    from torchrl_a2.pipeline.cli import build_parser
    parser = build_parser()
    for page in PAGES:
        for lang, code in _blocks(page):
            for line in code.strip().splitlines() if lang == "bash" else []:
                if line.startswith("torchrl-a2"):
                    parser.parse_args(shlex.split(line, comments=True)[1:])  # SystemExit on a wrong flag


def test_sources_cite_only_files_in_the_repository():
    root = DOCS.parent
    cited = {}
    for path in [*root.joinpath("torchrl_a2").rglob("*.py"), *root.joinpath("examples").glob("*.py"),
                 *root.joinpath("benchmarks").glob("*.py")]:
        for name in re.findall(r"[\w./-]+\.md\b", path.read_text()):
            cited.setdefault(name, path.relative_to(root))
    written = {"report.md", "key_states.md", "summary.md"}  # files a run or a sweep writes, not citations
    missing = {name: str(where) for name, where in cited.items()
               if name not in written and not (root / name).exists() and not (DOCS / name).exists()}
    assert not missing, f"cited but not in the repository: {missing}"
    assert cited  # the check sees the citations that are there
