"""The command blocks of README.md and docs/*.md, read from the files as they are now.

A fenced block's info string says what it is and how it runs: the language, then tags.

    ```sh                 run in a fresh copy of the repository (a fresh clone) with bash -eu -o pipefail
    ```sh daemon          the same, with a fresh `pneuservo run --enable` started first and stopped after
    ```sh netns           inside a private network namespace (hal/bench/netns.sh): the udp_multicast bench
    ```sh can             needs kernel CAN (socketcan); where AF_CAN is missing its commands are only
                          checked like a synopsis
    ```sh synopsis        not run: each `pneuservo ...` line must name real subcommands and options
    ```sh setup           the README's first command: run, in a fresh copy, with its own fresh venv;
                          its apt-get lines are checked (each package installed) instead of run
    ```sh ci              the README's test command, which .ci/run runs (this is the test suite itself)
    ```python             run with the test's Python in a fresh copy of the repository
    ```text, ```yaml, ... not commands: not run

Every block that runs gets its own $XDG_RUNTIME_DIR, so a daemon it starts (or the `daemon`
tag's) binds a socket nobody else's commands find. Background jobs of a block are ended
with its process group. `python3 tests/docblocks.py FILE TAG` prints the blocks of FILE with
that tag (.ci/run takes the README's setup and test commands that way).
"""

from __future__ import annotations

import re
import sys
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
RUN_LANGS = {"sh", "python"}
TAGS = {"daemon", "netns", "can", "synopsis", "setup", "ci"}
OTHER_LANGS = {"text", "yaml", "json", "ini", "console-output"}
FENCE = re.compile(r"^(?P<fence>```+|~~~+)(?P<info>[^\n`]*)\n(?P<body>.*?)^(?P=fence)[ \t]*$", re.M | re.S)


@dataclass(frozen=True)
class Block:
    file: str  # relative to the repository
    line: int  # of the opening fence
    lang: str
    tags: frozenset[str]
    body: str

    @property
    def id(self) -> str:
        return f"{self.file}:{self.line}"

    @property
    def runs(self) -> bool:
        return self.lang in RUN_LANGS and not self.tags & {"synopsis", "ci"}


def doc_files() -> list[Path]:
    return [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]


def blocks(path: Path) -> list[Block]:
    text = path.read_text()
    out = []
    for m in FENCE.finditer(text):
        words = m["info"].split()
        lang, tags = (words[0], frozenset(words[1:])) if words else ("", frozenset())
        out.append(Block(str(path.relative_to(REPO)), text.count("\n", 0, m.start()) + 1, lang, tags, m["body"]))
    return out


def all_blocks() -> list[Block]:
    return [b for p in doc_files() for b in blocks(p)]


def problems(b: Block) -> list[str]:
    """What is wrong with a block's info string (nothing, for a well-labelled block)."""
    if not b.lang:
        return [f"{b.id}: a fence without a language: say sh, python, text, ..."]
    if b.lang not in RUN_LANGS | OTHER_LANGS:
        return [f"{b.id}: unknown language {b.lang!r}"]
    bad = b.tags - TAGS
    return [f"{b.id}: unknown tag(s) {', '.join(sorted(bad))} (known: {', '.join(sorted(TAGS))})"] if bad else []


def commands(body: str) -> list[str]:
    """The shell commands of a block: continuation lines joined, comments and blank lines dropped."""
    joined = re.sub(r"\\\n\s*", " ", body)
    out = []
    for line in joined.splitlines():
        line = re.sub(r"(^|\s)#.*$", "", line).strip()
        if line:
            out.append(line)
    return out


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print("usage: docblocks.py FILE TAG", file=sys.stderr)
        return 2
    found = [b for b in blocks(Path(argv[0]).resolve()) if argv[1] in b.tags]
    if not found:
        print(f"docblocks.py: no block tagged {argv[1]!r} in {argv[0]}", file=sys.stderr)
        return 1
    sys.stdout.write("".join(b.body for b in found))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
