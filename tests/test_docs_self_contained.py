"""The repository's docs stand on their own.

No docstring, comment or doc names a file that lives outside the repository (the project's spec
notes, a data folder beside the checkout) or a path of one particular machine; every
``docs/*.md`` that a docstring or a doc cites exists, with the section or anchor it cites. The
method notes and wire formats the code relies on are ``docs/method.md`` and
``docs/wire-formats.md``.

Scanned: the docstrings and comments of every ``.py`` file, and the whole text of every ``.md``,
``.yaml``, ``.toml``, ``Makefile``, ``systemd/`` and ``.ci/`` file, except the folders a checkout
makes for itself (virtual environments, ``runs/``, ``results/``, caches, builds).
"""

from __future__ import annotations

import ast
import io
import os
import re
import sys
import tokenize
from functools import cache
from pathlib import Path

from cfu.evaluation.report import portable_command

ROOT = Path(__file__).resolve().parents[1]
THIS = Path(__file__).resolve()

#: Folders never scanned: what a checkout makes for itself, and run outputs.
SKIP_DIRS = {".git", ".venv", "venv", "runs", "results", "build", "dist", "__pycache__", ".pytest_cache",
             ".hypothesis", ".ruff_cache", ".mypy_cache", ".cache", "node_modules"}
TEXT_SUFFIXES = {".md", ".yaml", ".yml", ".toml"}

#: Files another change is editing right now; their replacement lines are listed for the lead
#: (issue 30, item 6). Apply them, then EMPTY THIS SET: a file listed here that no longer
#: violates anything fails `test_pending_files_still_need_their_fix`.
PENDING: set[str] = set()  # files waiting for their fix (none)

#: The only absolute paths docs may name: places of the installed robot product and of the
#: operating system interfaces the code uses. Everything else absolute is one machine's.
ALLOWED_ABSOLUTE = (
    "/opt/cfu-onboard",  # the install location (docs/jetson.md, systemd/cfu-onboard.service)
    "/etc/cfu-onboard",  # the robot's configuration
    "/etc/default/cfu-can",  # the CAN set-up's settings
    "/etc/systemd/system/",
    "/etc/udev/rules.d/",
    "/var/lib/cfu-onboard",  # StateDirectory: run logs
    "/var/cache/cfu-onboard",  # CacheDirectory: C-Uniform tables, TensorRT engines
    "/run/cfu-onboard/",  # RuntimeDirectory: the command socket
    "/cfu/",  # not a path: the run log's ROS 2 topics (onboard/channels.py)
    "/usr/local/sbin/cfu-can-setup",
    "/usr/src/tensorrt/",  # JetPack's trtexec
    "/usr/bin/env",  # shebangs
    "/dev/rplidar",  # the udev name of the LiDAR
    "/dev/pts/",  # the fake LiDAR's pty
    "/dev/ttyUSB",  # the LiDAR's USB serial device before udev names it
    "/dev/zero",
    "/proc/",
    "/path/to/",  # the usual placeholder, not a path
)

#: Names of files outside the repository, with what to cite instead.
OUTSIDE = [
    (re.compile(r"shared/spec"), "the spec folder outside the repository: cite docs/method.md or docs/wire-formats.md"),
    (re.compile(r"\.\./(?:shared|paper)\b"), "a folder beside the checkout: describe it (docs/method.md section 9) instead"),
    (re.compile(r"(?<![\w.-])(?<!docs/)(?:hardware|onnx-tensorrt|anchors)\.md"), "a spec file outside the repository: cite docs/wire-formats.md"),
]
#: ``method.md`` outside ``docs/`` files must be written ``docs/method.md``.
BARE_METHOD = re.compile(r"(?<![\w./-])method\.md")
#: A path token: starts after a blank, a quote, a backtick or an opening bracket; two components or more.
ABSOLUTE = re.compile(r"(?:(?<=[\s`'\"(\[<=,])|^)(/[\w.@+-]+(?:/[\w.@*+-]*)+)", re.MULTILINE)
#: ``docs/name.md`` (optionally in backticks), then a section list or an anchor.
CITATION = re.compile(
    r"(?P<path>(?:\.\./)?docs/[\w-]+\.md)`{0,2}(?:#(?P<anchor>[\w-]+)|,?\s+(?:§|sections?)\s+"
    r"(?P<sections>\d+(?:\.\d+)*(?:\s*(?:-|and|,)\s*\d+(?:\.\d+)*)*))?"
)
#: A Markdown link to a local ``.md`` file, and ``[name.md](name.md) section N`` in docs.
MD_LINK = re.compile(r"\]\((?P<path>[\w./-]+\.md)(?:#(?P<anchor>[\w-]+))?\)(?:\s+(?:§|sections?)\s+"
                     r"(?P<sections>\d+(?:\.\d+)*(?:\s*(?:-|and|,)\s*\d+(?:\.\d+)*)*))?")


def _scanned_files() -> list[Path]:
    out = []
    for folder, dirs, files in os.walk(ROOT):
        here = Path(folder)
        dirs[:] = sorted(d for d in dirs if d not in SKIP_DIRS and not d.endswith(".egg-info") and not d.startswith(".venv")
                         and not (here == ROOT and d == "data"))  # /data/: a local output folder (.gitignore)
        top = here.relative_to(ROOT).parts[:1]
        for name in sorted(files):
            path = here / name
            if path == THIS:
                continue  # it names what it forbids
            if path.suffix in TEXT_SUFFIXES or path.suffix == ".py" or name == "Makefile" or top in (("systemd",), (".ci",)):
                out.append(path)
    return out


@cache
def _prose(path: Path) -> list[tuple[int, str]]:
    """``(line, text)`` of what a reader reads: a Python file's docstrings and comments, or the
    whole text of any other file."""
    text = path.read_text(encoding="utf-8", errors="replace")
    if path.suffix != ".py":
        return [(1, text)]
    out = []
    try:
        tree = ast.parse(text)
    except SyntaxError:
        return [(1, text)]
    for node in ast.walk(tree):
        # Docstrings, and bare strings documenting an attribute.
        if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
            out.append((node.lineno, node.value.value))
    for tok in tokenize.generate_tokens(io.StringIO(text).readline):
        if tok.type == tokenize.COMMENT:
            out.append((tok.start[0], tok.string))
    return out


def _line(start: int, text: str, offset: int) -> int:
    return start + text.count("\n", 0, offset)


def violations(path: Path) -> list[str]:
    """What ``path`` names that lies outside the repository or on one machine."""
    rel = path.relative_to(ROOT).as_posix()
    in_docs = rel.startswith("docs/")
    found = []
    for start, text in _prose(path):
        for pattern, why in OUTSIDE:
            for m in pattern.finditer(text):
                found.append(f"{rel}:{_line(start, text, m.start())}: {m.group(0)!r}: {why}")
        if not in_docs:
            for m in BARE_METHOD.finditer(text):
                found.append(f"{rel}:{_line(start, text, m.start())}: 'method.md': write docs/method.md")
        for m in ABSOLUTE.finditer(text):
            p = m.group(1)
            if not p.startswith(ALLOWED_ABSOLUTE):
                found.append(f"{rel}:{_line(start, text, m.start())}: {p!r}: an absolute path of one machine")
    return found


@cache
def _headings(doc: Path) -> tuple[set[str], set[str]]:
    """Section numbers (``"3"``, ``"1.6"``) and GitHub anchors of a Markdown file's headings."""
    numbers, anchors = set(), set()
    for line in doc.read_text(encoding="utf-8").splitlines():
        m = re.match(r"#+\s+(.*?)\s*$", line)
        if not m:
            continue
        title = m.group(1)
        n = re.match(r"(\d+(?:\.\d+)*)\.?\s", title)
        if n:
            numbers.add(n.group(1))
        anchors.add(re.sub(r"\s", "-", re.sub(r"[^\w\s-]", "", title.lower())))
    return numbers, anchors


def _section_list(spec: str) -> list[str]:
    """``"2-5"`` -> 2, 3, 4, 5; ``"2 and 7"`` -> 2, 7; ``"1.6"`` -> 1.6."""
    out: list[str] = []
    for part in re.split(r"\s*(?:and|,)\s*", spec) if spec else []:
        if "-" in part and "." not in part:
            lo, hi = (int(x) for x in part.split("-"))
            out += [str(i) for i in range(lo, hi + 1)]
        else:
            out.append(part.strip())
    return out


def broken_citations(path: Path) -> list[str]:
    """Cited docs that do not exist, or lack the cited section or anchor."""
    rel = path.relative_to(ROOT).as_posix()
    found = []
    for start, text in _prose(path):
        cites = [(m, ROOT / m.group("path").removeprefix("../")) for m in CITATION.finditer(text)]
        if path.suffix == ".md":
            cites += [(m, (path.parent / m.group("path")).resolve()) for m in MD_LINK.finditer(text)]
        for m, target in cites:
            where = f"{rel}:{_line(start, text, m.start())}: {m.group(0)!r}"
            if not target.is_file():
                found.append(f"{where}: no such file in the repository")
                continue
            numbers, anchors = _headings(target)
            if m.group("anchor") and m.group("anchor") not in anchors:
                found.append(f"{where}: no heading with anchor #{m.group('anchor')}")
            for s in _section_list(m.group("sections") or ""):
                if s not in numbers:
                    found.append(f"{where}: no section {s}")
    return found


FILES = _scanned_files()


def test_the_scan_sees_the_repository():
    names = {p.relative_to(ROOT).as_posix() for p in FILES}
    assert {"docs/method.md", "docs/wire-formats.md", "cfu/dynamics.py", "config/robot.yaml", "README.md"} <= names
    assert not any(n.startswith((".venv/", "runs/", "results/")) for n in names)


def test_no_doc_names_a_file_outside_the_repository_or_a_machine_path():
    found = [v for p in FILES if p.relative_to(ROOT).as_posix() not in PENDING for v in violations(p)]
    assert not found, "\n".join(found)


def test_cited_docs_and_sections_exist():
    found = [v for p in FILES for v in broken_citations(p)]
    assert not found, "\n".join(found)


def test_pending_files_still_need_their_fix():
    """PENDING is a to-do list, not an allow-list: a fixed file must leave it."""
    fixed = [rel for rel in sorted(PENDING) if not violations(ROOT / rel)]
    assert not fixed, f"clean now, remove from PENDING: {fixed}"


def test_the_checks_catch_what_they_forbid(tmp_path, monkeypatch):
    """Each rule fires on a docstring, a comment and a doc (built from parts, so that this file
    itself names none of them)."""
    bad = {
        "a.py": f'"""Per ``shared/{"spec"}/hard{"ware"}.md`` section 1."""\nX = 1  # see {"method"}.md section 3\n',
        "b.md": f"run `cfu eval --barn-dir /{'work'}/data/barn` or ../{'shared'}/data/barn; out /{'tmp'}/x/y\n",
        "c.yaml": f"# /{'home'}/me/robot.yaml\nport: /dev/rplidar\ncache: /var/cache/cfu-onboard/trt\n",
    }
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    for name, text in bad.items():
        (tmp_path / name).write_text(text)
    found = {name: violations(tmp_path / name) for name in bad}
    assert len(found["a.py"]) == 3, found  # shared/spec, the spec file name, bare method.md
    assert len(found["b.md"]) == 3, found  # /work/..., ../shared, /tmp/...
    assert len(found["c.yaml"]) == 1, found  # /home/...; the robot's own paths are allowed
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "m.md").write_text("# M\n\n## 1. One\n\n### 1.2 Sub\n\n## 2. Two (`X_Y`)\n")
    cite = tmp_path / "d.py"
    cite.write_text('"""``docs/m.md`` sections 1-2, docs/m.md section 1.2, docs/m.md#2-two-x_y;\n'
                    'docs/m.md section 3, docs/m.md#nope and docs/gone.md."""\n')
    assert len(broken_citations(cite)) == 3, broken_citations(cite)


def test_results_commands_show_the_barn_placeholder():
    cmd = "cfu eval uniformity --out results/final --barn-dir /some/machine/barn/grids --lidar reference"
    assert portable_command(cmd) == "cfu eval uniformity --out results/final --barn-dir BARN_DIR --lidar reference"
    assert portable_command("cfu eval scaling --quick") == "cfu eval scaling --quick"
