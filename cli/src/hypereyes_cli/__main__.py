from hypereyes_cli.main import main

main()
