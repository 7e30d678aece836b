"""The --internals file keeps its size cap: rotated to NAME.1, the newest lines in NAME."""

from __future__ import annotations

import json

import pytest

from controller.node.internals_log import InternalsLog


def test_the_file_rotates_at_its_cap_and_keeps_the_newest_lines(tmp_path) -> None:
    path = tmp_path / "internals.jsonl"
    log = InternalsLog(path, max_bytes=1000)
    lines = [json.dumps({"cycle": i, "pad": "x" * 40}) for i in range(200)]
    for line in lines:
        log.write_line(line)
    log.close()
    newest = path.read_text().splitlines()
    older = (tmp_path / "internals.jsonl.1").read_text().splitlines()
    assert path.stat().st_size <= 1000 and (tmp_path / "internals.jsonl.1").stat().st_size <= 1000
    assert log.rotations > 10
    # the two files hold the last lines, in order, without a gap
    assert older + newest == lines[-len(older + newest):]
    assert newest[-1] == lines[-1]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["internals.jsonl", "internals.jsonl.1"]


def test_a_line_longer_than_the_cap_is_still_written(tmp_path) -> None:
    log = InternalsLog(tmp_path / "i.jsonl", max_bytes=10)
    log.write_line("a" * 50)
    log.write_line("b" * 50)
    log.close()
    assert (tmp_path / "i.jsonl").read_text() == "b" * 50 + "\n"
    assert (tmp_path / "i.jsonl.1").read_text() == "a" * 50 + "\n"


def test_a_bad_cap_is_refused(tmp_path) -> None:
    with pytest.raises(ValueError, match="max_bytes"):
        InternalsLog(tmp_path / "i.jsonl", max_bytes=0)


@pytest.mark.parametrize("value", ["0", "-1", "nan", "1e9"])
def test_controller_run_refuses_a_bad_cap_naming_it(value: str, tmp_path, capsys) -> None:
    from controller.__main__ import main

    csv = tmp_path / "path.csv"
    csv.write_text("x_m,y_m\n0,0\n10,0\n20,0\n30,0\n")
    assert main(["run", "--path", str(csv), "--internals-max-mb", value]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--internals-max-mb" in err[0]
