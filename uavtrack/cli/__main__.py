import sys

from uavtrack.cli import main

sys.exit(main())
