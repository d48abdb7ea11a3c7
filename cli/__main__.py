import sys

from occupancy_cli.main import main

main(sys.argv[1:])
