"""Reading the Dockerfile and .dockerignore the way Docker does, as far as the deploy tests need."""
from __future__ import annotations

import json
import re
import shlex
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
DOCKERFILE = REPO / "Dockerfile"
DOCKERIGNORE = REPO / ".dockerignore"
DEPLOY = REPO / "deploy"


@dataclass(frozen=True)
class Instruction:
    keyword: str  # upper case
    args: str  # the rest of the (joined) line
    stage: int  # index of the FROM this instruction belongs to

    def exec_form(self) -> list[str]:
        """The JSON array of an exec-form instruction (ENTRYPOINT, CMD, HEALTHCHECK's CMD)."""
        text = self.args
        if self.keyword == "HEALTHCHECK":
            text = text[text.index("CMD") + len("CMD"):]
        value = json.loads(text)
        assert isinstance(value, list) and all(isinstance(v, str) for v in value), self.args
        return value

    def flags_and_words(self) -> tuple[dict[str, str], list[str]]:
        """Leading ``--name=value`` flags and the remaining words (of a COPY, say)."""
        flags, words = {}, []
        for word in shlex.split(self.args):
            if word.startswith("--") and "=" in word and not words:
                name, value = word[2:].split("=", 1)
                flags[name] = value
            else:
                words.append(word)
        return flags, words


@lru_cache
def instructions(path: Path = DOCKERFILE) -> tuple[Instruction, ...]:
    """The Dockerfile's instructions, continuation lines joined and comments dropped (Docker drops
    comment lines inside a continued instruction too)."""
    result, pending, stage = [], "", -1
    for line in path.read_text().splitlines():
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        if stripped.endswith("\\"):
            pending += stripped[:-1] + " "
            continue
        full = (pending + stripped).strip()
        pending = ""
        keyword, _, args = full.partition(" ")
        keyword = keyword.upper()
        if keyword == "FROM":
            stage += 1
        result.append(Instruction(keyword, args.strip(), stage))
    assert not pending, "Dockerfile ends inside a continued line"
    return tuple(result)


def final_stage() -> list[Instruction]:
    all_ = instructions()
    last = max(i.stage for i in all_)
    return [i for i in all_ if i.stage == last]


def one(keyword: str, stage: list[Instruction] | None = None) -> Instruction:
    found = [i for i in (stage if stage is not None else instructions()) if i.keyword == keyword]
    assert len(found) == 1, f"expected one {keyword}, found {len(found)}"
    return found[0]


# -- .dockerignore ---------------------------------------------------------------------------------
def _pattern_regex(pattern: str) -> re.Pattern[str]:
    """Docker's pattern syntax (Go's filepath.Match plus ``**``): ``*`` and ``?`` stay inside one
    path element, ``**`` spans any number of them."""
    out, i = "", 0
    while i < len(pattern):
        if pattern.startswith("**/", i):
            out, i = out + "(?:.*/)?", i + 3
        elif pattern.startswith("**", i):
            out, i = out + ".*", i + 2
        elif pattern[i] == "*":
            out, i = out + "[^/]*", i + 1
        elif pattern[i] == "?":
            out, i = out + "[^/]", i + 1
        elif pattern[i] == "[":
            end = pattern.index("]", i)
            out, i = out + pattern[i:end + 1], end + 1
        else:
            out, i = out + re.escape(pattern[i]), i + 1
    return re.compile(out)


@lru_cache
def ignore_patterns() -> tuple[tuple[bool, re.Pattern[str]], ...]:
    """``(is_exception, regex)`` in file order."""
    patterns = []
    for line in DOCKERIGNORE.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        exception = line.startswith("!")
        pattern = line[1:] if exception else line
        pattern = pattern.strip().strip("/")  # a leading / means the context root, as does none
        patterns.append((exception, _pattern_regex(pattern)))
    return tuple(patterns)


def is_excluded(relative: str) -> bool:
    """Whether Docker leaves ``relative`` (a path in the context) out of the build context: the
    last pattern that matches the path or one of its parent folders decides."""
    parts = relative.strip("/").split("/")
    candidates = ["/".join(parts[: n + 1]) for n in range(len(parts))]
    excluded = False
    for exception, regex in ignore_patterns():
        if any(regex.fullmatch(c) for c in candidates):
            excluded = not exception
    return excluded
