"""Every ``spp`` command in README.md and deploy/INSTALL.md is one the program takes.

Every ``spp`` command line of the two documents' code blocks (their
shorthand expanded: ``a | b`` alternatives, ``[optional]`` parts, the
placeholders, ``$Z``) parses with the real ``spp`` parser. The commands that
need no robot, no cell and no root also run as written, in document order:
tests/deploy/test_documented_commands.py (each command has a rule there).
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DOCS = {"README.md": ROOT / "README.md", "INSTALL.md": ROOT / "deploy" / "INSTALL.md"}
PLACEHOLDERS = {
    "S": "1", "N": "5", "K": "5", "FILE": "trace.jsonl", "DIR": "lab-pki", "JOB_ID": "j1",
    "ENDPOINT": "tls/127.0.0.1:7447",
}  # fmt: skip


def _code_lines(path: Path) -> list[str]:
    lines, inside, pending = [], False, ""
    for line in path.read_text().splitlines():
        if line.startswith("```"):
            inside = not inside
            continue
        if not inside:
            continue
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        lines.append(pending + line)
        pending = ""
    return lines


def _is_spp(word: str, previous: str) -> bool:
    """The program, not the user or group ``spp`` (``sudo -u spp``, ``useradd ... spp``)."""
    if word.endswith("/bin/spp"):
        return True
    return word == "spp" and (previous in ("", "sudo") or "=" in previous)


def _spp_commands(path: Path) -> list[list[str]]:
    """Every spp command's arguments (after ``spp``), shorthand expanded."""
    variables: dict[str, list[str]] = {}
    out: list[list[str]] = []
    for line in _code_lines(path):
        for part in re.split(r" ; | && ", line):
            try:
                words = shlex.split(part, comments=True)
            except ValueError:  # a quoted remote command cut at && (no spp command in it)
                continue
            if len(words) == 1 and re.fullmatch(r"[A-Z]+=.*", words[0]):
                name, value = words[0].split("=", 1)
                variables[name] = shlex.split(value)
                continue
            starts = [i for i, w in enumerate(words) if _is_spp(w, words[i - 1] if i else "")]
            if not starts:
                continue
            args: list[str] = []
            for w in words[starts[0] + 1 :]:
                args.extend(variables.get(w[1:], [w]) if w.startswith("$") else [w])
            out.extend(_expand(args))
    return out


def _expand(args: list[str]) -> list[list[str]]:
    """``a | b`` alternatives (the last word before the first bar starts them), ``x|y``
    words, ``[optional]`` parts kept, placeholders filled."""
    words = [PLACEHOLDERS.get(w.strip("[]"), w.strip("[]")) for w in args if w not in ("[", "]")]
    if "|" in words:
        first = words.index("|")
        prefix, alternatives = words[: first - 1], [[words[first - 1]]]
        current: list[str] = []
        for w in words[first + 1 :]:
            if w == "|":
                alternatives.append(current)
                current = []
            else:
                current.append(w)
        alternatives.append(current)
        return [cmd for alt in alternatives for cmd in _expand(prefix + alt)]
    for i, w in enumerate(words):
        if "|" in w and not w.startswith("-"):
            return [
                cmd for alt in w.split("|") for cmd in _expand([*words[:i], alt, *words[i + 1 :]])
            ]
    return [words]


@pytest.mark.parametrize("doc", sorted(DOCS))
def test_every_spp_command_in_the_docs_parses(doc: str) -> None:
    from spp_service.cli.main import build_parser, expand_tilde

    commands = _spp_commands(DOCS[doc])
    assert len(commands) > 10, commands
    for argv in commands:
        argv = expand_tilde(argv)
        if argv == ["--version"]:
            continue
        try:
            build_parser(argv).parse_args(argv)
        except SystemExit as exc:
            pytest.fail(f"{doc}: spp {shlex.join(argv)} does not parse (exit {exc.code})")
