import sys

from occupancy_client.cli import main

sys.exit(main())
