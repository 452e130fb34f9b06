"""``python -m laptnet_cli``: the ``laptnet`` command (what torchrun starts with ``-m laptnet_cli``)."""

from laptnet_cli.cli import main

main()
