from qgf_cli.main import main

main()
