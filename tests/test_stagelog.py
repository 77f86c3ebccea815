"""``stage_log``: the console is kept in the stage folder, and a folder that cannot take the log
never stops the command."""

import sys
from pathlib import Path

import pytest

from geoworld_cli.cli.stagelog import stage_log


def test_the_console_is_kept_without_colour_codes(tmp_path: Path):
    log = tmp_path / "sft" / "sft.log"
    with stage_log(log):
        print("\x1b[1mdone\x1b[0m 3 steps")
    text = log.read_text()
    assert text.startswith("==> ") and text.endswith("done 3 steps\n")


def test_a_log_that_cannot_be_created_is_skipped(tmp_path: Path, capsys):
    blocker = tmp_path / "sft"
    blocker.write_text("a file where the stage folder should be")
    with stage_log(blocker / "sft.log"):
        print("still runs")
    assert capsys.readouterr().out == "still runs\n"
    assert blocker.read_text().startswith("a file")


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full (Linux)")
def test_a_log_whose_disk_is_full_is_dropped_not_raised(capsys):
    # /dev/full opens, and every write to it fails with ENOSPC
    with stage_log(Path("/dev/full")):
        print("x" * 10_000)
        sys.stdout.flush()
        print("after")
    assert capsys.readouterr().out.endswith("after\n")
