"""tools/mutate.py, the mutation testing of the safety code: its mutants, and its list of the
equivalent ones kept in step with the code."""

from __future__ import annotations

import ast

from tools.mutate import REPO, TARGETS, equivalents, mutated_source, mutation_points

SOURCE = '''
def gate(x, limit):
    if abs(x) > limit + 1e-9 and not x < 0:
        return min(x, limit)
    return 0


def other(x):
    return x <= 1
'''


def test_each_mutant_changes_one_thing_in_the_named_functions_only():
    points = mutation_points(SOURCE, ("gate",))
    mutants = {what: [] for _, what in points}
    for i, (_, what) in enumerate(points):
        mutants[what].append(mutated_source(SOURCE, ("gate",), i).split("def other")[0])
    assert sorted(what for _, what in points) == sorted([
        "if ...: never taken", "And -> Or", "Gt -> GtE", "Gt -> Lt", "abs(x) -> x",
        "Add -> Sub", "1e-09 -> 2e-09", "not x -> x", "Lt -> LtE", "Lt -> Gt", "0 -> 1",
        "0 -> 1", "min(a, b) -> a"])
    assert "if False:" in mutants["if ...: never taken"][0]
    assert "if x > limit + 1e-09" in mutants["abs(x) -> x"][0]
    assert "return x\n" in mutants["min(a, b) -> a"][0]
    assert "and x < 0:" in mutants["not x -> x"][0]
    assert {"not x < 1" in m or "return 1" in m for m in mutants["0 -> 1"]} == {True}
    original = ast.dump(ast.parse(SOURCE))
    every = [mutated_source(SOURCE, ("gate",), i) for i in range(len(points))]
    assert len(set(every)) == len(every)
    for m in every:
        assert ast.dump(ast.parse(m)) != original
        assert "return x <= 1" in m  # the other function untouched


def test_every_equivalent_names_a_line_of_its_file_and_a_mutant_of_it():
    """The list of equivalent survivors is kept in step with the code: each entry's line is
    still in its file and still has the mutation it names."""
    for (file, code, what), _why in equivalents().items():
        assert file in TARGETS, file
        source = (REPO / file).read_text(encoding="utf-8")
        lines = source.splitlines()
        at = [line for line, w in mutation_points(source, TARGETS[file][0])
              if w == what and lines[line - 1].strip() == code]
        assert at, (file, code, what)
