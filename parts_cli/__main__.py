from parts_cli.cli.app import main

main()
