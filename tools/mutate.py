"""Mutation testing of the safety code (``python -m tools.mutate``; ``make mutate``). Not a test.

Each mutant changes one thing in one of the functions that keep a command within its limits
or refuse a frame (:data:`TARGETS`): a comparison made strict or loose or turned round, ``abs``
dropped, ``and`` for ``or``, a number moved, ``+`` for ``-``, a ``not`` dropped, an ``if`` never
taken, ``min``/``max`` of two reduced to its first. The mutated module is written into a
private copy of the checkout as it is (a ``git worktree`` of HEAD with the files changed since
copied in), and the tests that guard that code run against it: a mutant is killed when they
fail (or time out), and survives when they pass. What a survivor means is for a reader to
decide: some are equivalent (the same behaviour written otherwise), the others are a test
missing. The report (``docs/mutation.md`` by default) lists every survivor with its line.

As panda's safety code is: every command checked in one place, and a test at the limit and one
step past it for each check, so that no mutant that loosens a limit survives.
"""

from __future__ import annotations

import argparse
import ast
import copy
import json
import shutil
import subprocess
import sys
import tempfile
import tomllib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: the survivors known to be equivalent, with why
EQUIVALENTS = Path(__file__).with_name("mutation_equivalents.toml")

#: file -> (the functions mutated, the tests that guard them)
TARGETS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "controller/law/limiter.py": (
        ("limit", "_floor_quanta", "_to_float", "_clamp", "__post_init__", "max_angle_quanta",
         "max_step_quanta"),
        ("tests/test_limiter.py",)),
    "plant_emulator/node.py": (
        ("_on_command", "_step_excess", "_driver_overrides"),
        ("tests/test_plant_eps_acceptance.py", "tests/test_plant_node.py")),
    "dbc/e2e.py": (
        ("crc8_sae_j1850", "e2e_p01_crc", "counter_delta"),
        ("tests/test_e2e.py", "tests/test_dbc.py")),
    "dbc/codec.py": (
        ("encode", "decode", "check", "_range_checks"),
        ("tests/test_e2e.py", "tests/test_dbc.py", "tests/test_secoc.py")),
    "dbc/secoc_layout.py": (
        ("fields", "sign", "verify", "_byte_field", "secoc_layout"),
        ("tests/test_secoc.py",)),
    "dbc/secoc.py": (
        ("read_key", "mac", "take", "take_sync", "verify", "verify_sync", "reserve", "reset",
         "_recorded", "_read", "open_for", "admits", "advance"),
        ("tests/test_secoc.py", "tests/test_secoc_accepted.py")),
}
_SWAP = {ast.Lt: ast.LtE, ast.LtE: ast.Lt, ast.Gt: ast.GtE, ast.GtE: ast.Gt, ast.Eq: ast.NotEq,
         ast.NotEq: ast.Eq}
_TURN = {ast.Lt: ast.Gt, ast.LtE: ast.GtE, ast.Gt: ast.Lt, ast.GtE: ast.LtE}


@dataclass(frozen=True)
class Mutant:
    """One change: in ``file`` at ``line`` (which reads ``code``), ``what`` (for the report),
    and the index of the mutation point in :func:`mutation_points`' order."""

    file: str
    line: int
    code: str
    what: str
    index: int


def equivalents(path: Path = EQUIVALENTS) -> dict[tuple[str, str, str], str]:
    """(file, code, what) -> why, of the survivors known to be equivalent (the file's
    ``[[equivalent]]`` tables)."""
    doc = tomllib.loads(path.read_text(encoding="utf-8"))
    return {(e["file"], e["code"], what): e["why"] for e in doc.get("equivalent", [])
            for what in e["what"]}


def _in_targets(tree: ast.Module, names: tuple[str, ...]) -> list[ast.AST]:
    """The nodes inside the named functions (methods included)."""
    nodes: list[ast.AST] = []
    for fn in ast.walk(tree):
        if isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef) and fn.name in names:
            for stmt in fn.body:
                nodes.extend(ast.walk(stmt))
    return nodes


def _changes(node: ast.AST) -> list[tuple[str, object]]:
    """The mutations of one node: (description, what to apply) pairs."""
    out: list[tuple[str, object]] = []
    if isinstance(node, ast.Compare) and len(node.ops) == 1:
        op = type(node.ops[0])
        if op in _SWAP:
            out.append((f"{op.__name__} -> {_SWAP[op].__name__}", ("op", _SWAP[op])))
        if op in _TURN:
            out.append((f"{op.__name__} -> {_TURN[op].__name__}", ("op", _TURN[op])))
    elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
        if node.func.id == "abs" and len(node.args) == 1:
            out.append(("abs(x) -> x", ("unwrap", 0)))
        if node.func.id in ("min", "max") and len(node.args) == 2:
            out.append((f"{node.func.id}(a, b) -> a", ("unwrap", 0)))
    elif isinstance(node, ast.BoolOp):
        other = ast.Or if isinstance(node.op, ast.And) else ast.And
        out.append((f"{type(node.op).__name__} -> {other.__name__}", ("boolop", other)))
    elif isinstance(node, ast.Constant) and type(node.value) in (int, float):
        value = node.value
        moved = value + 1 if isinstance(value, int) else (value * 2.0 if value else 1e-6)
        out.append((f"{value!r} -> {moved!r}", ("const", moved)))
    elif isinstance(node, ast.BinOp) and isinstance(node.op, ast.Add | ast.Sub):
        other = ast.Sub if isinstance(node.op, ast.Add) else ast.Add
        out.append((f"{type(node.op).__name__} -> {other.__name__}", ("binop", other)))
    elif isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.Not):
        out.append(("not x -> x", ("unwrap_unary", None)))
    elif isinstance(node, ast.If):
        out.append(("if ...: never taken", ("never", None)))
    return out


def mutation_points(source: str, names: tuple[str, ...]) -> list[tuple[int, str]]:
    """(line, description) of every mutant of ``source``'s functions ``names``, in order."""
    tree = ast.parse(source)
    return [(getattr(node, "lineno", 0), what) for node in _in_targets(tree, names)
            for what, _ in _changes(node)]


def mutated_source(source: str, names: tuple[str, ...], index: int) -> str:
    """``source`` with its ``index``-th mutation (in :func:`mutation_points`' order) applied."""
    tree = ast.parse(source)
    k = 0
    for node in _in_targets(tree, names):
        for _, (kind, arg) in _changes(node):
            if k == index:
                _apply(tree, node, kind, arg)
                return ast.unparse(ast.fix_missing_locations(tree))
            k += 1
    raise IndexError(index)


def _apply(tree: ast.Module, node: ast.AST, kind: str, arg: object) -> None:
    if kind == "op":
        node.ops = [arg()]  # type: ignore[attr-defined, operator]
    elif kind in ("boolop", "binop"):
        node.op = arg()  # type: ignore[attr-defined, operator]
    elif kind == "const":
        node.value = arg  # type: ignore[attr-defined]
    elif kind == "never":
        node.test = ast.Constant(False)  # type: ignore[attr-defined]
    else:  # replace the node by its (first) argument or operand, in its parent
        inner = node.args[0] if kind == "unwrap" else node.operand  # type: ignore[attr-defined]
        for parent in ast.walk(tree):
            for field, value in ast.iter_fields(parent):
                if value is node:
                    setattr(parent, field, copy.deepcopy(inner))
                elif isinstance(value, list) and any(v is node for v in value):
                    setattr(parent, field, [copy.deepcopy(inner) if v is node else v
                                            for v in value])


def _run(mutant: Mutant, work: Path, tests: tuple[str, ...], timeout_s: float) -> bool:
    """Whether the tests kill ``mutant`` in the checkout ``work``."""
    target = work / mutant.file
    original = target.read_text(encoding="utf-8")
    names = TARGETS[mutant.file][0]
    target.write_text(mutated_source(original, names, mutant.index), encoding="utf-8")
    try:
        done = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider",
                               *tests], cwd=work, capture_output=True, timeout=timeout_s,
                              # no bytecode cache: a mutant of the same size written in the
                              # same second as the last would be read from its stale .pyc
                              env={"PYTHONPATH": str(work), "OPENBLAS_NUM_THREADS": "1",
                                   "PYTHONDONTWRITEBYTECODE": "1", "PATH": "/usr/bin:/bin"})
        return done.returncode != 0
    except subprocess.TimeoutExpired:
        return True
    finally:
        target.write_text(original, encoding="utf-8")


def _uncommitted() -> list[str]:
    """The files of the checkout that differ from HEAD or are new (not ignored), deleted ones
    left out."""
    def lines(*args: str) -> list[str]:
        out = subprocess.run(["git", *args], cwd=REPO, check=True, capture_output=True,
                             text=True).stdout
        return [line for line in out.splitlines() if line]
    names = lines("diff", "--name-only", "HEAD") + lines("ls-files", "--others",
                                                          "--exclude-standard")
    return [n for n in names if (REPO / n).is_file()]


def run(workers: int, timeout_s: float, only: str | None = None) -> list[dict]:
    """Every mutant of :data:`TARGETS` (or of the file ``only``), each against its tests."""
    mutants = []
    for file, (names, _) in TARGETS.items():
        if only and file != only:
            continue
        source = (REPO / file).read_text(encoding="utf-8")
        lines = source.splitlines()
        mutants += [Mutant(file, line, lines[line - 1].strip(), what, i)
                    for i, (line, what) in enumerate(mutation_points(source, names))]
    with tempfile.TemporaryDirectory(prefix="mutate-") as tmp:
        works: list[Path] = []
        changed = _uncommitted()
        try:
            for w in range(workers):
                work = Path(tmp) / f"w{w}"
                works.append(work)
                subprocess.run(["git", "worktree", "add", "-f", "--detach", str(work), "HEAD"],
                               cwd=REPO, check=True, capture_output=True)
                for name in changed:  # the checkout as it is, not as committed
                    (work / name).parent.mkdir(parents=True, exist_ok=True)
                    shutil.copy2(REPO / name, work / name)

            def job(k: int) -> dict:
                m = mutants[k]
                killed = _run(m, works[k % workers], TARGETS[m.file][1], timeout_s)
                print(f"{k + 1}/{len(mutants)} {m.file}:{m.line} {m.what}: "
                      f"{'killed' if killed else 'SURVIVED'}", file=sys.stderr, flush=True)
                return {**asdict(m), "killed": killed}
            # one worker per checkout: mutant k runs in checkout k % workers, in order
            with ThreadPoolExecutor(workers) as pool:
                lanes = [pool.submit(lambda w=w: [job(k) for k in range(w, len(mutants),
                                                                         workers)])
                         for w in range(workers)]
                rows = sorted((r for lane in lanes for r in lane.result()),
                              key=lambda r: (r["file"], r["index"]))
        finally:
            for work in works:
                subprocess.run(["git", "worktree", "remove", "--force", str(work)], cwd=REPO,
                               capture_output=True)
            subprocess.run(["git", "worktree", "prune"], cwd=REPO, capture_output=True)
    return rows


def report(rows: list[dict]) -> str:
    lines = ["# Mutation testing of the safety code", "",
             "Made by `python -m tools.mutate` (`make mutate`): each mutant changes one thing in "
             "the functions that keep a command within its limits or refuse a frame, and the "
             "tests that guard them run against it (tools/mutate.py says which).", "",
             "| file | mutants | killed | equivalent | score (killed of the rest) |",
             "|---|---|---|---|---|"]
    known = equivalents()
    for f in sorted({r["file"] for r in rows}):
        rs = [r for r in rows if r["file"] == f]
        killed = sum(r["killed"] for r in rs)
        same = sum(not r["killed"] and (r["file"], r["code"], r["what"]) in known for r in rs)
        lines.append(f"| `{f}` | {len(rs)} | {killed} | {same} | "
                     f"{killed / max(len(rs) - same, 1):.0%} |")
    known = equivalents()
    survivors = [r for r in rows if not r["killed"]]
    missing = [r for r in survivors if (r["file"], r["code"], r["what"]) not in known]
    same = [r for r in survivors if (r["file"], r["code"], r["what"]) in known]
    lines += ["", "Survivors that no test kills (each a test missing):", ""]
    lines += [f"- `{r['file']}:{r['line']}` {r['what']}: `{r['code']}`" for r in missing] or [
        "- none"]
    lines += ["", "Survivors that are equivalent (`tools/mutation_equivalents.toml` says why):",
              ""]
    lines += [f"- `{r['file']}:{r['line']}` {r['what']}: "
              f"{known[(r['file'], r['code'], r['what'])]}" for r in same] or ["- none"]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.mutate",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--workers", type=int, default=2, help="checkouts run at once")
    parser.add_argument("--timeout", type=float, default=120.0, metavar="S",
                        help="a mutant whose tests run longer is counted killed")
    parser.add_argument("--only", metavar="FILE", choices=sorted(TARGETS),
                        help="mutate this file alone")
    parser.add_argument("--output", default="docs/mutation.md", metavar="FILE.md")
    parser.add_argument("--json", metavar="FILE.json", help="also write the rows as JSON")
    parser.add_argument("--from-json", metavar="FILE.json",
                        help="no run: the report of the rows a --json run wrote (after the "
                             "equivalents file changed)")
    args = parser.parse_args(argv)
    if args.workers < 1:
        parser.error("--workers must be at least 1")
    if args.from_json:
        rows = json.loads(Path(args.from_json).read_text(encoding="utf-8"))
    else:
        rows = run(args.workers, args.timeout, args.only)
    Path(args.output).write_text(report(rows), encoding="utf-8")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n", encoding="utf-8")
    print(report(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
