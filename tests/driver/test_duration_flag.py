"""``--duration-s`` carries its unit; the old ``--duration`` spelling stays an alias (issue #15.5)."""

from __future__ import annotations

import pytest

from speechact.driver.cli import build_parser, main


@pytest.mark.parametrize("command", [["stream", "--motion", "x.npz"], ["say", "hello"]])
def test_duration_s_and_its_old_spelling_set_the_same_option(command):
    p = build_parser()
    assert p.parse_args([*command, "--duration-s", "2.5"]).duration == 2.5
    assert p.parse_args([*command, "--duration", "2.5"]).duration == 2.5
    assert p.parse_args(command).duration is None


def test_a_non_positive_duration_is_a_one_line_error_naming_the_new_flag(capsys):
    assert main(["stream", "--motion", "x.npz", "--duration-s", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--duration-s must be > 0" in err[0]
