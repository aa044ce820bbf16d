from orchardmap.cli.app import main

main()
