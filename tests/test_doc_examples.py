"""Every example in the README and docs/ runs against a live service and gives the output shown.

An example is a ``$ curl …`` line in a ```` ```console ```` block, followed by its output. The
command runs as written (``localhost:8000`` pointed at a served densitrack with its default
settings); the output is compared as JSON where it is JSON — numbers to 1e-6 relative, timings,
times and progress snapshots aside, job ids mapped to the ones this run created — and as text
otherwise, its numbers compared the same way.

``python tests/test_doc_examples.py --write`` runs them all and writes their outputs into the
files: how the documented outputs are made.
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import start_bound

ROOT = Path(__file__).resolve().parent.parent
FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
#: keys whose values depend on the moment or the machine, not on the service's answer
VOLATILE = {"seconds", "build_seconds", "elapsed", "created", "started", "finished", "progress", "solvers"}
#: states a job may be seen in, either way, depending on when one looks
TRANSIENT = {"queued", "running"}
_NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")
_ID = re.compile(r"\b[0-9a-f]{32}\b")


def examples(path: Path) -> list[tuple[int, str, list[str]]]:
    """(line number, command, expected output lines) of every ``$ `` command in console blocks."""
    out, block, current = [], False, None
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if line.startswith("```"):
            if block and current is not None:
                out.append(current)
            block, current = line.strip() == "```console", None
            continue
        if not block:
            continue
        if line.startswith("$ "):
            if current is not None:
                out.append(current)
            current = (number, line[2:], [])
        elif current is not None:
            current[2].append(line)
    for i, (n, cmd, lines) in enumerate(out):
        while lines and not lines[-1].strip():
            lines.pop()
        out[i] = (n, cmd, lines)
    return out


def run(command: str, url: str, ids: dict[str, str]) -> list[str]:
    for documented, live in ids.items():
        command = command.replace(documented, live)
    command = command.replace("localhost:8000", url.removeprefix("http://"))
    done = subprocess.run(["bash", "-c", command], capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode == 0, (command, done.stderr)
    return done.stdout.replace("\r\n", "\n").rstrip("\n").split("\n")


def _close(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-9)


def same_json(doc, live, ids: dict[str, str], where: str = "") -> None:
    if isinstance(doc, dict):
        assert isinstance(live, dict) and set(doc) == set(live), (where, sorted(doc), sorted(live))
        for k in doc:
            if k in VOLATILE:
                continue
            if k == "id" and isinstance(doc[k], str):
                ids.setdefault(doc[k], live[k])
                assert ids[doc[k]] == live[k], (where, k)
                continue
            if k == "state" and doc[k] in TRANSIENT and live[k] in TRANSIENT:
                continue
            same_json(doc[k], live[k], ids, f"{where}.{k}")
    elif isinstance(doc, list):
        assert isinstance(live, list) and len(doc) == len(live), (
            where,
            len(doc),
            len(live) if isinstance(live, list) else live,
        )
        for i, (d, v) in enumerate(zip(doc, live, strict=True)):
            same_json(d, v, ids, f"{where}[{i}]")
    elif isinstance(doc, bool) or doc is None or isinstance(doc, str):
        if isinstance(doc, str) and _ID.fullmatch(doc):
            ids.setdefault(doc, live)
            doc = ids[doc]
        if isinstance(doc, str) and isinstance(live, str):
            doc = _ID.sub(lambda m: ids.get(m.group(), m.group()), doc)
        assert doc == live, (where, doc, live)
    else:
        assert isinstance(live, (int, float)) and _close(float(doc), float(live)), (where, doc, live)


def same_text(doc: str, live: str, ids: dict[str, str], truncated: bool = False) -> None:
    """The same text but for ids and numbers (close). ``truncated`` (``head -c``): cut at a byte
    count, which the digits of the numbers before it move, so the two are compared up to the
    shorter one's end, and a number the cut runs into is not compared."""
    for documented in set(_ID.findall(doc)):
        found = _ID.search(live[doc.index(documented) :]) if doc.index(documented) < len(live) else None
        if found is not None:
            ids.setdefault(documented, found.group())
    doc = _ID.sub(lambda m: ids.get(m.group(), m.group()), doc)
    masked_doc, masked_live = _NUMBER.sub("#", doc), _NUMBER.sub("#", live)
    if truncated:
        n = min(len(masked_doc), len(masked_live))
        masked_doc, masked_live = masked_doc[:n], masked_live[:n]
        doc, live = (
            text[: m.start()] if (m := re.search(_NUMBER.pattern + "$", text)) else text for text in (doc, live)
        )
    assert masked_doc == masked_live, (doc, live)
    for a, b in zip(_NUMBER.findall(doc), _NUMBER.findall(live), strict=not truncated):
        assert _close(float(a), float(b)), (a, b)


def compare(
    expected: list[str], actual: list[str], ids: dict[str, str], volatile_headers: bool, truncated: bool = False
) -> None:
    if volatile_headers:  # curl -i: the status line and the header names, then the body
        split = expected.index("") if "" in expected else len(expected)
        live_split = actual.index("") if "" in actual else len(actual)
        assert expected[0] == actual[0]
        names = lambda lines: sorted(h.split(":", 1)[0].lower() for h in lines[1:])  # noqa: E731
        assert names(expected[:split]) == names(actual[:live_split])
        for h in expected[1:split]:
            if h.lower().startswith("location:"):
                live = next(x for x in actual[1:live_split] if x.lower().startswith("location:"))
                ids.setdefault(h.rsplit("/", 1)[1].strip(), live.rsplit("/", 1)[1].strip())
        expected, actual = expected[split + 1 :], actual[live_split + 1 :]
    doc_text, live_text = "\n".join(expected), "\n".join(actual)
    try:
        doc, live = json.loads(doc_text), json.loads(live_text)
    except ValueError:
        same_text(doc_text, live_text, ids, truncated)
    else:
        same_json(doc, live, ids)


#: the job states a job passes through before each documented one
_BEFORE = {"running": ("queued",), "succeeded": ("queued", "running")}


def _job_state(lines: list[str]) -> str | None:
    """The ``state`` of a job status in ``lines`` (a JSON body), or None."""
    try:
        body = json.loads("\n".join(lines))
    except ValueError:
        return None
    return body.get("state") if isinstance(body, dict) and "kind" in body and "created" in body else None


def _progress(lines: list[str]) -> object:
    """A job status's state and progress (what changes while it moves), or None."""
    try:
        body = json.loads("\n".join(lines))
    except ValueError:
        return None
    return (body.get("state"), body.get("progress")) if isinstance(body, dict) else None


@pytest.fixture(scope="module")
def served():
    from tests.conftest import start_server, stop_server

    proc, url = start_server([str(Path(sys.executable).with_name("densitrack")), "serve"])
    yield url
    stop_server(proc)


@pytest.mark.slow
@pytest.mark.parametrize("path", FILES, ids=[p.name for p in FILES])
def test_every_example_gives_the_output_shown(served, path):
    ids: dict[str, str] = {}
    cases = examples(path)
    for number, command, expected in cases:
        actual = run(command, served, ids)
        # a job shown in a state it passes through (queued, running): wait for the worker to
        # reach it, however loaded the machine is — as long as the job moves (its progress
        # changes) within the slowest start measured; a niced batch worker beside busy processes
        # gets a tenth of a core, so a total bound would be one on the machine's load
        documented = _job_state(expected) if " -d " not in command and " -X " not in command else None  # GETs only
        t0, seen = time.monotonic(), _progress(actual)
        while (
            documented and _job_state(actual) in _BEFORE.get(documented, ()) and time.monotonic() - t0 < start_bound()
        ):
            time.sleep(0.02)
            actual = run(command, served, ids)
            if _progress(actual) != seen:
                t0, seen = time.monotonic(), _progress(actual)
        try:
            compare(expected, actual, ids, " -si " in f" {command} " or "curl -si" in command, "| head -c" in command)
        except AssertionError as exc:
            raise AssertionError(f"{path.name}:{number}: {command[:120]}\n{exc}") from None


def test_the_docs_have_examples_and_the_parser_finds_them():
    found = {p.name: len(examples(p)) for p in FILES}
    assert found["README.md"] >= 2 and found["api.md"] >= 10, found


def _write() -> None:
    from tests.conftest import start_server, stop_server

    proc, url = start_server([str(Path(sys.executable).with_name("densitrack")), "serve"])
    try:
        for path in FILES:
            lines = path.read_text().splitlines()
            cases = {n: (c, e) for n, c, e in examples(path)}
            ids: dict[str, str] = {}
            out, i = [], 0
            while i < len(lines):
                if i + 1 not in cases:
                    out.append(lines[i])
                    i += 1
                    continue
                command, expected = cases[i + 1]
                actual = run(command, url, ids)
                # the ids this run gave, in the order the old output had them: later commands use them
                for old, new in zip(_ID.findall("\n".join(expected)), _ID.findall("\n".join(actual)), strict=False):
                    ids.setdefault(old, new)
                for old, new in ids.items():
                    command = command.replace(old, new)
                out.extend([f"$ {command}", *actual])
                i += 1 + len(expected)
            path.write_text("\n".join(out) + "\n")
            print(f"{path.relative_to(ROOT)}: {len(cases)} examples written")
    finally:
        stop_server(proc)


if __name__ == "__main__":
    if sys.argv[1:] == ["--write"]:
        sys.path.insert(0, str(ROOT))
        _write()
    else:
        sys.exit(pytest.main([__file__, "-v"]))
