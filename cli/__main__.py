from vmnav.cli.main import main

main()
