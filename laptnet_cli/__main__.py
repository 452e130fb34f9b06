from laptnet_cli.cli import main

main()
