"""The command line of a stage that reads the session's synthetic dataset, GT and depth folders."""


def stage_args(command: str, inputs: dict, *extra) -> list:
    """``[command, --dataroot, --version, --gt, --depth, *extra]`` for the ``train_inputs`` fixture."""
    return [command, "--dataroot", str(inputs["root"]), "--version", "v1.0-synth", "--gt", str(inputs["gt"]),
            "--depth", str(inputs["depth"]), *extra]
