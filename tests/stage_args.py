"""The command line of a stage that reads the session's synthetic dataset, GT and depth folders, and the
one check of a refused command line (spec §8: exit 2, one ``error: ...`` line, no traceback)."""

import pytest


def stage_args(command: str, inputs: dict, *extra) -> list:
    """``[command, --dataroot, --version, --gt, --depth, *extra]`` for the ``train_inputs`` fixture."""
    return [command, "--dataroot", str(inputs["root"]), "--version", "v1.0-synth", "--gt", str(inputs["gt"]),
            "--depth", str(inputs["depth"]), *extra]


def refused(argv, capsys) -> str:
    """Run laptnet in this process on ``argv``; it must exit 2 with one ``error: ...`` line on stderr and
    no traceback. Returns that line (earlier output of the test is discarded first)."""
    from laptnet_cli.cli import main

    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main(argv)
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2, err
    assert err.startswith("error: ") and len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err
