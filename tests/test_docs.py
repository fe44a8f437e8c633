"""The documentation stays true to the repository.

* README.md is a front door: at most 250 lines, the two commands, the files a newcomer
  follows a scan through, and a link to every page of docs/.
* Every relative link (and its #anchor) in README.md and docs/*.md resolves.
* Every path of this repository named in code (backticks or code blocks) exists.
* Every ``zenloc <command>`` in the docs is a real command, every option given to one is
  its option, and docs/cli.md documents every command with exactly its options.
* The robot example in docs/robot-api.md runs against a real service and gets its pose.

The checks are functions of text, and ``test_the_checks_fail_on_broken_docs`` feeds them
broken pages, so a check that can no longer fail is caught too.
"""

from __future__ import annotations

import functools
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"
MAX_README_LINES = 250
#: top-level folders of the repository: a code token starting with one of them is a path
REPO_DIRS = ("proto", "frontends", "graph", "maps", "pipelines", "formats", "evaluation", "client", "service",
             "tests", "benchmarks", "docs", "datasets", "docker")
SKIP_DIRS = {".git", ".venv", "__pycache__", "node_modules", ".pytest_cache"}


def pages() -> list[Path]:
    return [README, *sorted(DOCS.glob("*.md"))]


# --------------------------------------------------------------------------- markdown helpers

_FENCE = re.compile(r"^(?P<fence>```|~~~)(?P<info>[^\n]*)\n(?P<body>.*?)^(?P=fence)[ \t]*$", re.M | re.S)
_SPAN = re.compile(r"`([^`]+)`")
_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
_HEADING = re.compile(r"^#{1,6}[ \t]+(.+?)[ \t]*#*[ \t]*$", re.M)


def split_fences(text: str) -> tuple[str, list[tuple[str, str]]]:
    """(the text with fenced code blocks blanked out, [(info string, body), ...])."""
    blocks = [(m.group("info").strip(), m.group("body")) for m in _FENCE.finditer(text)]
    return _FENCE.sub("", text), blocks


def code_texts(text: str) -> list[str]:
    """Every piece of code in a page: inline spans (whitespace folded) and code-block lines
    (with shell continuations joined)."""
    prose, blocks = split_fences(text)
    out = [" ".join(s.split()) for s in _SPAN.findall(prose)]
    for _, body in blocks:
        out.extend(body.replace("\\\n", " ").splitlines())
    return out


def slug(heading: str) -> str:
    """GitHub's anchor for a heading."""
    h = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link's text
    h = re.sub(r"[^\w\- ]", "", h.strip().lower())
    return h.replace(" ", "-")


def anchors(text: str) -> set[str]:
    prose, _ = split_fences(text)
    seen: dict[str, int] = {}
    out = set()
    for h in _HEADING.findall(prose):
        s = slug(h)
        n = seen.get(s, 0)
        seen[s] = n + 1
        out.add(s if n == 0 else f"{s}-{n}")
    return out


def links(text: str) -> list[str]:
    prose, _ = split_fences(text)
    return _LINK.findall(_SPAN.sub("", prose))


def broken_links(page: Path, text: str) -> list[str]:
    """Relative links of ``page`` whose file (or #anchor in it) does not exist."""
    bad = []
    for target in links(text):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        path_part, _, anchor = target.partition("#")
        dest = (page.parent / path_part).resolve() if path_part else page
        if not dest.exists():
            bad.append(f"{target} (no {dest.relative_to(ROOT) if dest.is_relative_to(ROOT) else dest})")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest.read_text()):
            bad.append(f"{target} (no heading #{anchor} in {dest.name})")
    return bad


@functools.cache
def file_names() -> frozenset[str]:
    names = set()
    for _, dirs, files in os.walk(ROOT):
        dirs[:] = [d for d in dirs if d not in SKIP_DIRS and not d.endswith(".egg-info")]
        names.update(files)
    return frozenset(names)


def _tokens(code: str) -> list[str]:
    return [t.strip(".,;:'\"()[]{}") for t in re.split(r"[\s,;()\[\]'\"=|]+", code) if t]


def missing_paths(text: str) -> list[str]:
    """Paths of this repository named in code that do not exist: tokens starting with a
    top-level folder (``service/queries.py``, ``service/cli/``), and bare ``*.py`` names."""
    bad = []
    for code in code_texts(text):
        for tok in _tokens(code):
            tok = tok.split(":")[0]
            if not tok or "<" in tok or "{" in tok:
                continue
            if tok.split("/")[0] in REPO_DIRS and "/" in tok:
                ok = any(ROOT.glob(tok.rstrip("/"))) if "*" in tok else (ROOT / tok).exists()
                if not ok:
                    bad.append(tok)
            elif re.fullmatch(r"[\w-]+\.py", tok) and tok not in file_names():
                bad.append(tok)
    return sorted(set(bad))


# --------------------------------------------------------------------------- the command line

@functools.cache
def cli_commands() -> dict[tuple[str, ...], frozenset[str] | None]:
    """Every registered ``zenloc`` command path -> its options (None for a group)."""
    import typer.main

    from service.cli import app

    out: dict[tuple[str, ...], frozenset[str] | None] = {}

    def walk(cmd, path: tuple[str, ...]) -> None:
        subs = getattr(cmd, "commands", None)
        if subs:
            out[path] = None
            for name, sub in subs.items():
                walk(sub, path + (name,))
            return
        out[path] = frozenset(o for p in cmd.params if p.param_type_name == "option"
                              for o in (*p.opts, *p.secondary_opts))

    walk(typer.main.get_command(app), ())
    return out


#: ``zenloc serve ...``, ``.venv/bin/zenloc serve ...``; the rest of the line up to the next invocation
_INVOCATION = re.compile(r"(?:^|[\s(`]|bin/)zenloc((?: [a-z][a-z0-9-]*)+)(?P<rest>(?:(?!zenloc )[^\n])*)")


def cli_problems(text: str, commands: dict) -> list[str]:
    """``zenloc <command>`` invocations in code that name no command, a group without its
    subcommand, or an option the command does not have."""
    bad = []
    for code in code_texts(text):
        for m in _INVOCATION.finditer(code):
            words = m.group(1).split()
            path: tuple[str, ...] = ()
            for w in words:
                if path + (w,) in commands:
                    path += (w,)
                else:
                    break
            if not path:
                bad.append(f"zenloc {words[0]}: no such command")
                continue
            if commands[path] is None:
                bad.append(f"zenloc {' '.join(path)}: a group; name its subcommand")
                continue
            rest = " ".join(words[len(path):]) + m.group("rest")
            rest = re.split(r"\s#|\s\||&&|;|\s>|\)", " " + rest)[0]
            for tok in rest.split():
                opt = tok.strip("[]").split("=")[0]
                if opt.startswith("--") and opt != "--help" and opt not in commands[path]:
                    bad.append(f"zenloc {' '.join(path)}: no option {opt}")
    return bad


def cli_sections(text: str) -> dict[tuple[str, ...], set[str]]:
    """docs/cli.md's sections (## `zenloc a b`) -> the options in the first column of their tables."""
    out = {}
    parts = re.split(r"(?m)^## (.*)$", split_fences(text)[0])
    for heading, body in zip(parts[1::2], parts[2::2]):
        m = re.fullmatch(r"`zenloc ([^`]+)`\s*", heading)
        if not m:
            continue
        name = m.group(1)
        opts = set()
        for row in re.findall(r"(?m)^\|([^|\n]*)\|", body):
            opts.update(re.findall(r"`(--[\w-]+)`", row))
        out[tuple(name.split())] = opts
    return out


# --------------------------------------------------------------------------- the tests


def test_readme_is_a_front_door():
    text = README.read_text()
    lines = text.count("\n") + (not text.endswith("\n"))
    assert lines <= MAX_README_LINES, f"README.md has {lines} lines (at most {MAX_README_LINES}: move it to docs/)"
    for command in ("./setup.sh && .venv/bin/zenloc run datasets/intel.clf.bz2 --relations datasets/intel.relations",
                    "./setup.sh && .venv/bin/pytest -q"):
        assert command in text, f"README.md lost its command {command!r}"
    # a newcomer finds from the README alone where a scan is decoded, matched, where the loop
    # is closed and where the pose query is answered
    for path in ("service/robot.py", "proto/wire.py", "frontends/laser2d.py", "pipelines/mapping2d.py",
                 "graph/loop_closer.py", "frontends/loop_closure.py", "service/queries.py"):
        assert f"`{path}`" in text, f"README.md does not name {path}"


def test_readme_links_every_docs_page_and_each_exists():
    linked = {(README.parent / t.partition("#")[0]).resolve() for t in links(README.read_text())
              if t.startswith("docs/") and t.partition("#")[0].endswith(".md")}
    assert linked, "README.md links no docs page"
    for page in sorted(linked):
        assert page.is_file(), f"README.md links {page.relative_to(ROOT)}, which does not exist"
    unlinked = [p.name for p in DOCS.glob("*.md") if p.resolve() not in linked]
    assert not unlinked, f"docs pages the README's Documentation list does not link: {unlinked}"


@pytest.mark.parametrize("page", pages(), ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(page):
    bad = broken_links(page, page.read_text())
    assert not bad, f"{page.relative_to(ROOT)}: broken links: {bad}"


@pytest.mark.parametrize("page", pages(), ids=lambda p: str(p.relative_to(ROOT)))
def test_repository_paths_in_code_exist(page):
    bad = missing_paths(page.read_text())
    assert not bad, f"{page.relative_to(ROOT)} names paths that do not exist: {bad}"


@pytest.mark.parametrize("page", pages(), ids=lambda p: str(p.relative_to(ROOT)))
def test_zenloc_commands_in_the_docs_are_real(page):
    bad = cli_problems(page.read_text(), cli_commands())
    assert not bad, f"{page.relative_to(ROOT)}: {bad}"


def test_cli_md_documents_every_command_with_its_options():
    from typer.testing import CliRunner

    from service.cli import app

    commands = cli_commands()
    text = (DOCS / "cli.md").read_text()
    sections = cli_sections(text)
    leaves = {path for path, opts in commands.items() if opts is not None}
    assert set(sections) == leaves, (f"undocumented: {sorted(leaves - set(sections))}; "
                                     f"not commands: {sorted(set(sections) - leaves)}")
    runner = CliRunner()
    for path, documented in sections.items():
        actual = set(commands[path]) - {"--help"}
        assert documented == actual, (f"zenloc {' '.join(path)}: options missing from docs/cli.md "
                                      f"{sorted(actual - documented)}, not its options {sorted(documented - actual)}")
        result = runner.invoke(app, [*path, "--help"])
        assert result.exit_code == 0, f"zenloc {' '.join(path)} --help: {result.output[-500:]}"
    named = {m.group(1).split()[0] for code in code_texts(text) for m in _INVOCATION.finditer(code)}
    assert {p[0] for p in leaves} <= named


def test_the_checks_fail_on_broken_docs(tmp_path):
    page = tmp_path / "page.md"
    text = ("# Title\n\n## A section\n\n[ok](#a-section) [gone](nowhere.md) [bad anchor](#no-such)\n"
            "`service/no_such_module.py` and `service/queries.py`, `no_such_script.py`\n\n"
            "```bash\nzenloc serve --no-such-flag\nzenloc frobnicate\nzenloc map\nzenloc status --robot r1\n```\n")
    page.write_text(text)
    assert broken_links(page, text) == ["nowhere.md (no " + str((tmp_path / "nowhere.md").resolve()) + ")",
                                        "#no-such (no heading #no-such in page.md)"]
    assert missing_paths(text) == ["no_such_script.py", "service/no_such_module.py"]
    assert cli_problems(text, cli_commands()) == ["zenloc serve: no option --no-such-flag",
                                                  "zenloc frobnicate: no such command",
                                                  "zenloc map: a group; name its subcommand"]
    assert cli_sections("## `zenloc serve`\n\n| option | |\n|---|---|\n| `--listen` | x |\n") == \
        {("serve",): {"--listen"}}
    assert slug("`zenloc serve`") == "zenloc-serve" and slug("Frames (REP-105)") == "frames-rep-105"


# --------------------------------------------------------------------------- the robot example


def robot_example() -> str:
    """The one complete example of docs/robot-api.md: the python block reading ZENLOC_CONNECT."""
    _, blocks = split_fences((DOCS / "robot-api.md").read_text())
    found = [body for info, body in blocks if info == "python" and "ZENLOC_CONNECT" in body]
    assert len(found) == 1, f"docs/robot-api.md should hold one example reading ZENLOC_CONNECT, found {len(found)}"
    return found[0]


@pytest.mark.integration
def test_the_robot_example_runs_against_a_real_service(tmp_path):
    from client.session import loopback_pair
    from service.server import ZenlocService

    script = tmp_path / "robot_example.py"
    script.write_text(robot_example())
    service_settings, robot_settings = loopback_pair()
    env = dict(os.environ, ZENLOC_CONNECT=robot_settings.connect[0],
               PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    with ZenlocService(service_settings, workers="thread", prewarm=False):
        done = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True,
                              text=True, timeout=60)
    assert done.returncode == 0, done.stderr[-3000:]
    out = done.stdout
    acks = re.search(r"acks: (\d+), refused: \[\], errors: \[\]", out)
    assert acks and int(acks.group(1)) > 0, out
    pose = re.search(r"pose: x=(\S+) y=(\S+) theta=(\S+) frame=map source=fused sigma=\((\S+) m", out)
    truth = re.search(r"odometry says x=(\S+), the robot is at x=(\S+)", out)
    assert pose and truth and re.search(r"pose at [\d.]+: x=", out), out
    x, y, theta, sigma = map(float, pose.groups())
    odom_x, true_x = map(float, truth.groups())
    assert abs(x - true_x) < 0.03 and abs(y) < 0.03 and abs(theta) < 0.02, out
    assert abs(x - true_x) < abs(odom_x - true_x), out      # the scans corrected the odometry
    assert 0 < sigma < 0.5, out
