"""Every command block of README.md and docs/*.md runs as written and succeeds.

The blocks are read from the files when the tests are collected, so an edited example is
tested as edited; tests/docblocks.py says how a block's info string (```sh daemon, ...) tells
how it runs. Each runs in a fresh copy of the repository, as in a fresh clone.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from docblocks import REPO, Block, all_blocks, commands, problems

BLOCKS = all_blocks()
RUNNABLE = [b for b in BLOCKS if b.runs]
BLOCK_TIMEOUT = 300.0  # s: the longest example (README's first command: a venv, pip, a 10 s run)
# What an apt package of the README provides, checked instead of installing it under pytest
# (.ci/run installs them for real); a package not listed must be installed per dpkg.
PROVIDES = {"python3-venv": "python3 -c 'import ensurepip, venv'", "chromium": "command -v chromium",
            "rt-tests": "command -v cyclictest", "systemd": "command -v systemd-analyze"}


def has_can() -> bool:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        return True
    except (AttributeError, OSError):
        return False


@pytest.fixture(scope="session")
def pristine(tmp_path_factory) -> Path:
    """The repository's files as a clone has them (tracked and new, never ignored ones)."""
    dst = tmp_path_factory.mktemp("clone") / "pneuservo"
    try:
        names = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=REPO,
                               capture_output=True, check=True).stdout.decode().split("\0")
    except (OSError, subprocess.CalledProcessError):  # not a git checkout: everything but the caches
        shutil.copytree(REPO, dst, ignore=shutil.ignore_patterns(".git", ".venv", "__pycache__", "*.egg-info"))
        return dst
    for name in filter(None, names):
        src, out = REPO / name, dst / name
        out.parent.mkdir(parents=True, exist_ok=True)
        if src.is_symlink():  # as git keeps it (pneuservo/data -> ../configs)
            os.symlink(os.readlink(src), out)
        elif src.is_file():
            shutil.copy2(src, out)
    return dst


@pytest.fixture
def clone(pristine, tmp_path) -> Path:
    dst = tmp_path / "pneuservo"
    shutil.copytree(pristine, dst, symlinks=True)
    return dst


def block_env(tmp: Path) -> dict[str, str]:
    runtime = tmp / "runtime"
    runtime.mkdir(mode=0o700)
    bindir = str(Path(sys.executable).parent)  # the test's venv: its pneuservo, python, pip
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTEST_", "COV_"))}
    env.update(XDG_RUNTIME_DIR=str(runtime), PATH=bindir + os.pathsep + env.get("PATH", ""),
               PYTHONUNBUFFERED="1", MPLBACKEND="Agg")
    return env


def setup_script(body: str) -> str:
    """The README's first command with its apt-get lines turned into checks of what they install."""
    out = []
    for line in commands(body):
        if "apt-get" not in line:
            out.append(line)
            continue
        for part in re.split(r"&&|;", line):
            words = shlex.split(part.replace("$(command -v sudo)", ""))
            if "install" in words:
                for pkg in (w for w in words[words.index("install") + 1:] if not w.startswith("-")):
                    check = PROVIDES.get(pkg, f"dpkg-query -W -f='${{Status}}' {pkg} | grep -q 'ok installed'")
                    out.append(f"{check} >/dev/null || {{ echo 'apt package {pkg} is missing' >&2; exit 1; }}")
    return "\n".join(out) + "\n"


def run_script(b: Block, cwd: Path, env: dict[str, str]) -> subprocess.CompletedProcess:
    if b.lang == "python":
        argv = [sys.executable, "-c", b.body]
    else:
        script = setup_script(b.body) if "setup" in b.tags else b.body
        argv = ["bash", "-euo", "pipefail", "-c", script]
        if "netns" in b.tags:
            argv = [str(cwd / "hal/bench/netns.sh"), *argv]
    # Files, not pipes: a block's background job (`pneuservo run &`) would hold a pipe open
    # after the block's last command, and the block would seem to hang.
    out_path, err_path = cwd.parent / "block.out", cwd.parent / "block.err"
    with open(out_path, "w") as out, open(err_path, "w") as err:
        proc = subprocess.Popen(argv, cwd=cwd, env=env, stdout=out, stderr=err, start_new_session=True)
        try:
            proc.wait(timeout=BLOCK_TIMEOUT)
            timed_out = ""
        except subprocess.TimeoutExpired:
            timed_out = f"\ntimed out after {BLOCK_TIMEOUT:g} s"
        finally:
            end_group(proc.pid)
        proc.wait()
    return subprocess.CompletedProcess(argv, proc.returncode, out_path.read_text(), err_path.read_text() + timed_out)


def end_group(pgid: int) -> None:
    """Background jobs a block left running (`pneuservo run &`): SIGTERM, then SIGKILL."""
    for sig, grace in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 0.0)):
        try:
            os.killpg(pgid, sig)
        except ProcessLookupError:
            return
        deadline = time.monotonic() + grace
        while time.monotonic() < deadline:
            try:
                os.killpg(pgid, 0)
            except ProcessLookupError:
                return
            time.sleep(0.1)


def start_daemon(cwd: Path, env: dict[str, str]) -> subprocess.Popen:
    from pneuservo.cli.ctl import Client
    from pneuservo.daemon import paths
    from pneuservo.errors import CommandError

    log = open(cwd.parent / "daemon.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "pneuservo.cli.main", "run", "--enable",
                             "--set", "safety.overrun_max=1000"],  # a shared CI machine stalls for ms
                            cwd=cwd, env=env, stdout=log, stderr=subprocess.STDOUT)
    sock = Path(env["XDG_RUNTIME_DIR"]) / paths.NAME
    deadline = time.monotonic() + 60
    while True:
        assert proc.poll() is None, (cwd.parent / "daemon.log").read_text()[-3000:]
        assert time.monotonic() < deadline, "the daemon did not answer within 60 s"
        try:
            c = Client([sock], 2.0)
            st = c.request("status")[0]
            c.close()
            if st.get("ok") and st["result"].get("state") == "enabled":
                return proc
        except CommandError:
            pass
        time.sleep(0.2)


def stop_daemon(proc: subprocess.Popen, log: Path) -> None:
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    assert proc.returncode == 0, f"the daemon exited {proc.returncode}: {log.read_text()[-3000:]}"


# --- the blocks ---------------------------------------------------------------------------------

def test_every_fence_says_what_it_is():
    assert BLOCKS and [p for b in BLOCKS for p in problems(b)] == []


def test_no_command_hides_in_an_unfenced_code_block():
    """An indented code block is not tested: commands go in fences."""
    found = []
    for path in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]:
        inside = False
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if line.lstrip().startswith(("```", "~~~")):
                inside = not inside
            elif not inside and re.match(r"( {4}|\t)\s*(\$ )?(pneuservo|python|pip|sudo|hal/)\b", line):
                found.append(f"{path.relative_to(REPO)}:{n}: {line.strip()}")
    assert found == []


def test_the_repository_points_nowhere_outside_it():
    pattern = r"\.\./share[d]|/work/share[d]"  # [d]: so that this line does not match itself
    res = subprocess.run(["git", "grep", "-n", "-E", pattern], cwd=REPO, capture_output=True, text=True)
    assert res.returncode in (0, 1) and res.stdout == ""


def test_ci_runs_the_readmes_commands():
    """.ci/run takes the README's first command and its test command from README.md itself."""
    ci = (REPO / ".ci/run").read_text()
    tags = {t for b in BLOCKS if b.file == "README.md" for t in b.tags}
    assert {"setup", "ci"} <= tags
    assert "tests/docblocks.py README.md setup" in ci and "tests/docblocks.py README.md ci" in ci
    first = [b for b in BLOCKS if b.file == "README.md"][:2]
    assert [sorted(b.tags) for b in first] == [["setup"], ["ci"]]  # the README opens with them


def option_strings(parser) -> tuple[set[str], dict]:
    import argparse

    opts, subs = set(), {}
    for a in parser._actions:
        opts.update(a.option_strings)
        if isinstance(a, argparse._SubParsersAction):
            subs.update(a.choices)
    return opts, subs


@pytest.mark.parametrize("b", [b for b in BLOCKS if b.lang == "sh"], ids=lambda b: b.id)
def test_pneuservo_commands_name_real_options(b):
    """Every `pneuservo ...` line (a synopsis or not) names real subcommands and options."""
    from pneuservo.cli.main import build_parser

    wrong = []
    for cmd in commands(b.body):
        for m in re.finditer(r"(?<![\w/.-])pneuservo(?![\w/.-])(?P<args>[^;&|()'\"]*)", cmd):
            words = m["args"].split()
            name = next((w for w in words if not w.startswith(("-", "["))), None)
            if name is None:
                continue
            top, subs = option_strings(build_parser([name]))
            if name not in subs:
                wrong.append(f"{name}: no such command")
                continue
            opts, nested = option_strings(subs[name])
            for p in nested.values():
                opts |= option_strings(p)[0]
            for opt in re.findall(r"(?<![\w=/.-])(--?[A-Za-z][\w-]*)", m["args"]):
                if opt not in opts | top:
                    wrong.append(f"pneuservo {name}: no option {opt}")
    assert wrong == [], f"{b.id}: {wrong}"


@pytest.mark.slow
@pytest.mark.parametrize("b", RUNNABLE, ids=lambda b: b.id)
def test_the_example_runs_as_written(b, clone, tmp_path):
    if "can" in b.tags and not has_can():
        pytest.skip("needs kernel CAN (AF_CAN): this kernel has none")
    env = block_env(tmp_path)
    daemon = start_daemon(clone, env) if "daemon" in b.tags else None
    try:
        res = run_script(b, clone, env)
    finally:
        if daemon is not None:
            stop_daemon(daemon, tmp_path / "daemon.log")
    shown = f"{b.id} exited {res.returncode}\n--- stdout\n{res.stdout[-3000:]}\n--- stderr\n{res.stderr[-3000:]}"
    assert res.returncode == 0, shown
    assert "Traceback" not in res.stderr, shown
