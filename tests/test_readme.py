"""The README's commands are the ones CI runs, and its command-line reference lists every command."""

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from core.cli import build_parser

REPO = Path(__file__).resolve().parent.parent


def readme_block(marker: str) -> str:
    text = (REPO / "README.md").read_text()
    match = re.search(rf"<!-- {marker} -->\s*```(?:bash|sh)?\n(.*?)```", text, re.S)
    assert match, f"README.md has no code block after <!-- {marker} -->"
    return match.group(1).strip()


def test_ci_runs_exactly_the_readme_test_command():
    """Both lines: the system packages' install line and the test line."""
    lines = readme_block("test-command").splitlines()
    assert len(lines) == 2
    ci_lines = [line.strip() for line in (REPO / ".ci" / "run").read_text().splitlines()]
    for line in lines:
        assert line in ci_lines


def _system_packages() -> list[str]:
    text = (REPO / ".ci" / "system-packages.txt").read_text()
    return [line.strip() for line in text.splitlines() if line.strip() and not line.startswith("#")]


def _fake_tools(folder: Path, names: dict[str, str]) -> None:
    folder.mkdir()
    for name, body in names.items():
        tool = folder / name
        tool.write_text("#!/bin/sh\n" + body + "\n")
        tool.chmod(0o755)


@pytest.mark.parametrize("with_sudo", [False, True], ids=["root-without-sudo", "user-with-sudo"])
def test_readme_install_line_installs_the_one_package_list(tmp_path, with_sudo):
    """The install line runs as root on a machine without sudo (`sudo: command not found` before) and through sudo
    where there is one; it installs exactly .ci/system-packages.txt. apt-get and sudo are stand-ins that record."""
    install_line = readme_block("test-command").splitlines()[0]
    log = tmp_path / "calls.txt"
    tools = {"apt-get": f'echo "apt-get $*" >> {log}', "dpkg-query": "exit 1"}
    if with_sudo:
        tools["sudo"] = f'echo "sudo $1" >> {log}; exec "$@"'
    _fake_tools(tmp_path / "bin", tools)
    needed = ("env", "grep", "sh", "cat")
    path = [str(tmp_path / "bin"), str(tmp_path / "base")]
    (tmp_path / "base").mkdir()
    for name in needed:  # only these from the system: no sudo unless the stand-in
        (tmp_path / "base" / name).symlink_to(shutil.which(name))
    done = subprocess.run([shutil.which("bash"), "-c", install_line], cwd=REPO, capture_output=True, text=True,
                          env={"PATH": os.pathsep.join(path), "HOME": str(tmp_path)}, timeout=60)
    assert done.returncode == 0, done.stderr
    calls = log.read_text().splitlines()
    apt = [c for c in calls if c.startswith("apt-get install")]
    assert calls[0].startswith("sudo" if with_sudo else "apt-get update")
    assert len(apt) == 1
    assert apt[0].split()[-len(_system_packages()):] == _system_packages()


def test_the_test_line_runs_the_gui_tests_even_when_the_core_tests_fail(tmp_path):
    """`a && b` skipped the GUI tests when one core test failed; now both parts run and the line still fails."""
    test_line = readme_block("test-command").splitlines()[1]
    log = tmp_path / "calls.txt"
    for core_code in (1, 0):
        log.write_text("")
        _fake_tools(tmp_path / f"bin{core_code}", {
            "python": f'echo "python $*" >> {log}; case "$*" in *tests/core*) exit {core_code};; esac; exit 0',
            "lint-imports": "exit 0",
            "xvfb-run": 'shift 3; exec "$@"'})
        done = subprocess.run([shutil.which("bash"), "-euo", "pipefail", "-c", test_line], cwd=tmp_path,
                              capture_output=True, text=True, timeout=60,
                              env={"PATH": f"{tmp_path / f'bin{core_code}'}{os.pathsep}{os.environ['PATH']}"})
        calls = log.read_text()
        assert "tests/gui" in calls, (core_code, calls, done.stderr)
        assert done.returncode == (1 if core_code else 0)


def test_readme_documents_every_subcommand():
    text = (REPO / "README.md").read_text()
    parser = build_parser()
    names = parser._subparsers._group_actions[0].choices.keys()
    for name in names:
        assert f"omote {name}" in text, f"README.md does not document `omote {name}`"
